//! Keeping the replicas of a data-parallel run equal: parameters broadcast from rank 0 (burn
//! initialises parameters lazily, so equal seeds do not give equal replicas), gradients and
//! loss terms flattened into one buffer and summed over the ranks once per step, and a
//! fingerprint of the weights to check that the ranks still agree.
//!
//! What it does not do: decide when to reduce (the trainers do) or move bytes between
//! processes ([`crate::collective`] does).

use burn::module::{ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::optim::GradientsParams;
use burn::prelude::*;
use burn::tensor::TensorData;

use crate::TrainError;
use crate::collective::World;
use crate::run::driver::Losses;

/// The loss terms of one rank's share of a step, each a mean over `rows` rows.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Share {
    /// Rows the means are over (the rank's weight in the global mean).
    pub(crate) rows: f64,
    /// Loss, v MSE, bound term.
    pub(crate) terms: Losses,
}

/// Where one step's gradient exchange spent its time.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct SyncTime {
    /// The whole exchange: gradients to the host, the all-reduce, back to the device.
    pub(crate) total: std::time::Duration,
    /// The MPI all-reduce alone.
    pub(crate) mpi: std::time::Duration,
}

/// The global batch's gradients and loss terms, or `None` for a skipped step;
/// an error when a rank could not read its gradients back from the device.
pub(crate) type Reduced = Result<Option<(GradientsParams, Losses)>, TrainError>;

/// Every trainable parameter in visit order: id, shape.
fn layout<M: Module>(m: &M) -> Vec<(ParamId, Vec<usize>)> {
    struct Layout(Vec<(ParamId, Vec<usize>)>);
    impl ModuleVisitor for Layout {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if param.val().is_require_grad() {
                self.0.push((param.id, param.val().dims().to_vec()));
            }
        }
    }
    let mut l = Layout(Vec::new());
    m.visit(&mut l);
    l.0
}

/// Takes `grads` out by parameter into one flat buffer (zeros, and a 0 flag, where this rank
/// has none), in the model's visit order so that every rank lays it out alike.
struct Flatten<'a> {
    grads: &'a mut GradientsParams,
    values: Vec<f32>,
    present: Vec<f32>,
    device: Option<Device>,
    /// The first gradient that could not be read back: the rank still takes part in the
    /// sum (with zeros), and every rank fails after it.
    failed: Option<String>,
}

impl ModuleVisitor for Flatten<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if !param.val().is_require_grad() {
            return;
        }
        let n: usize = param.val().dims().iter().product();
        match self.grads.remove::<D>(param.id) {
            Some(g) => {
                self.device.get_or_insert_with(|| g.device());
                let v = match g.into_data().convert::<f32>().try_into_vec::<f32>() {
                    Ok(v) => v,
                    Err(e) => {
                        self.failed.get_or_insert(format!("{e:?}"));
                        vec![0.0; n]
                    }
                };
                self.values.extend_from_slice(&v);
                self.present.push(1.0);
            }
            None => {
                self.values.extend(std::iter::repeat_n(0.0, n));
                self.present.push(0.0);
            }
        }
    }
}

/// Sums the ranks' gradients and loss terms, weighted by their rows, into the gradients and
/// terms of the global batch (the mean over all its rows, as one process would have had).
/// `local` is `None` when this rank's loss was not finite; the step is then skipped on every
/// rank (returns `None`), as it would be in one process.
pub(crate) fn all_reduce<M: Module>(
    world: &World,
    model: &M,
    local: Option<(GradientsParams, Share)>,
) -> (Reduced, SyncTime) {
    let clock = std::time::Instant::now();
    let mut time = SyncTime::default();
    let out = reduce(world, model, local, &mut time.mpi);
    time.total = clock.elapsed();
    (out, time)
}

fn reduce<M: Module>(
    world: &World,
    model: &M,
    local: Option<(GradientsParams, Share)>,
    mpi_time: &mut std::time::Duration,
) -> Reduced {
    let params = layout(model);
    let (mut grads, share) = match local {
        Some((g, s)) => (g, Some(s)),
        None => (GradientsParams::new(), None),
    };
    let mut f = Flatten {
        grads: &mut grads,
        values: Vec::new(),
        present: Vec::with_capacity(params.len()),
        device: None,
        failed: None,
    };
    model.visit(&mut f);
    let w = share.map_or(0.0, |s| s.rows);
    // Each rank's gradient is the mean over its rows: weight it by them, divide by the total.
    for v in &mut f.values {
        *v *= w as f32;
    }
    let n_values = f.values.len();
    let Losses { loss, mse, vb } = share.map_or(
        Losses {
            loss: f64::NAN,
            mse: 0.0,
            vb: 0.0,
        },
        |s| s.terms,
    );
    let failed = f.failed;
    let mut bucket = f.values;
    bucket.extend_from_slice(&f.present);
    bucket.extend_from_slice(&[
        if failed.is_some() { 1.0 } else { 0.0 },
        w as f32,
        (loss * w) as f32,
        (mse * w) as f32,
        (vb * w) as f32,
    ]);
    let clock = std::time::Instant::now();
    world.sum(&mut bucket);
    *mpi_time = clock.elapsed();
    let tail = &bucket[bucket.len() - 5..];
    if tail[0] > 0.0 {
        return Err(TrainError::Backend(match failed {
            Some(e) => format!("read a gradient back from the device on this rank ({e})"),
            None => format!(
                "read gradients back from the device on {} other rank(s)",
                tail[0]
            ),
        }));
    }
    let total = tail[1] as f64;
    let terms = Losses {
        loss: tail[2] as f64 / total,
        mse: tail[3] as f64 / total,
        vb: tail[4] as f64 / total,
    };
    if !(terms.loss.is_finite() && total > 0.0) {
        return Ok(None);
    }
    // Every rank had gradients (the loss was finite on all of them), so this is `Some`.
    let Some(device) = f.device else {
        return Ok(None);
    };
    Ok(Some((
        unflatten(&params, &bucket, n_values, total, &device),
        terms,
    )))
}

/// The summed gradients in `bucket` (the flat values of `params` in order, then one presence
/// flag per parameter from `n_values` on) divided by `total`, as burn's gradients; a parameter
/// no rank had a gradient for is left out.
fn unflatten(
    params: &[(ParamId, Vec<usize>)],
    bucket: &[f32],
    n_values: usize,
    total: f64,
    device: &Device,
) -> GradientsParams {
    let mut out = GradientsParams::new();
    let mut at = 0;
    for (i, (id, shape)) in params.iter().enumerate() {
        let n: usize = shape.iter().product();
        if bucket[n_values + i] > 0.0 {
            let v: Vec<f32> = bucket[at..at + n]
                .iter()
                .map(|g| (*g as f64 / total) as f32)
                .collect();
            register(&mut out, *id, v, shape, device);
        }
        at += n;
    }
    out
}

/// Registers a flat gradient under `id` with its rank (burn keys gradients by rank too).
fn register(out: &mut GradientsParams, id: ParamId, v: Vec<f32>, shape: &[usize], d: &Device) {
    let data = TensorData::new(v, shape.to_vec());
    match shape.len() {
        1 => out.register::<1>(id, Tensor::from_data(data, d)),
        2 => out.register::<2>(id, Tensor::from_data(data, d)),
        3 => out.register::<3>(id, Tensor::from_data(data, d)),
        4 => out.register::<4>(id, Tensor::from_data(data, d)),
        r => unreachable!("a parameter of rank {r}: the U-Nets have none above 4"),
    }
}

/// Every float parameter of `m` replaced by rank 0's (ids and trainability kept). A
/// parameter that cannot be read back from the device on any rank fails every rank, after
/// the collective (so that none is left waiting in it).
pub(crate) fn broadcast<M: Module>(world: &World, m: M) -> Result<M, TrainError> {
    if !world.is_parallel() {
        return Ok(m);
    }
    struct Bcast<'a>(&'a World, Option<String>);
    impl ModuleMapper for Bcast<'_> {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let t = param.val();
            let (shape, device, grad) = (t.dims(), t.device(), t.is_require_grad());
            let n: usize = shape.iter().product();
            let mut v = match t.into_data().convert::<f32>().try_into_vec::<f32>() {
                Ok(v) => v,
                Err(e) => {
                    self.1.get_or_insert(format!("{e:?}"));
                    vec![0.0; n]
                }
            };
            self.0.broadcast(&mut v);
            let t = Tensor::<D>::from_data(TensorData::new(v, shape), &device);
            let t = if grad { t.require_grad() } else { t };
            Param::initialized(param.id, t)
        }
    }
    let mut b = Bcast(world, None);
    let m = m.map(&mut b);
    let here = b.1;
    if world.any(here.is_some()) {
        return Err(TrainError::Backend(match here {
            Some(e) => format!("read a parameter back from the device to share it ({e})"),
            None => "read a parameter back from the device on another rank".into(),
        }));
    }
    Ok(m)
}

/// FNV-1a over the bits of every float parameter, in visit order: equal replicas, equal
/// fingerprints. A model that cannot be read back gets no fingerprint of its own (`None`):
/// it differs from every other, so the weights are shared again, which then fails by name.
pub(crate) fn fingerprint<M: Module>(m: &M) -> Option<u64> {
    let bits = crate::params::collect(m)
        .ok()?
        .into_iter()
        .flat_map(|(_, _, v)| v.into_iter().flat_map(|x| x.to_bits().to_le_bytes()));
    Some(crate::params::fnv1a(crate::params::FNV_OFFSET, bits))
}

/// The ranks whose weights differ from rank 0's.
pub(crate) fn drifted<M: Module>(world: &World, m: &M) -> Vec<usize> {
    if !world.is_parallel() {
        return Vec::new();
    }
    // An unreadable model sends an empty fingerprint, which no readable one equals.
    let bytes = fingerprint(m).map_or_else(Vec::new, |f| f.to_le_bytes().to_vec());
    world.differing_from_root(&bytes)
}

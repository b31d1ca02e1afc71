//! One step's share of the batch cut into parts that run at once, one per thread of the CPU,
//! each on a replica of the weights whose leaves are its own (so the parts' autodiff graphs
//! never meet); their gradients and loss terms summed, weighted by rows, into what one pass
//! over the whole share gives, up to float rounding. burn's CPU backend runs an op on one core
//! below its size thresholds (most of a small model's ops); cutting the batch keeps every core
//! busy whatever the op sizes.
//!
//! What it does not do: choose the number of parts (the caller's `threads`, see
//! [`crate::run::Job`]), draw anything (the stages draw the whole batch's timesteps and noise
//! first and slice them), or exchange anything between processes ([`crate::run::replicas`]).

use std::ops::Range;

use burn::module::{ModuleMapper, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::prelude::*;

use crate::diffusion::LossTerms;
use crate::error::TrainError;
use crate::run::driver::Losses;
use crate::run::replicas::Share;

/// The fewest rows (poses or frames) a part gets: below this the ops are too small for the
/// parts to pay for their replicas.
pub(crate) const MIN_PART_ROWS: usize = 32;

/// `units` (poses, or motions of `rows_per_unit` frames) cut into at most `threads` contiguous
/// ranges of near-equal size, none under [`MIN_PART_ROWS`] rows unless there is only one.
pub(crate) fn parts(units: usize, rows_per_unit: usize, threads: usize) -> Vec<Range<usize>> {
    let by_rows = (units * rows_per_unit.max(1)) / MIN_PART_ROWS;
    let n = threads.min(units).min(by_rows).max(1);
    (0..n).map(|i| i * units / n..(i + 1) * units / n).collect()
}

/// What one part computed: its loss terms and how many rows they are the mean over.
pub(crate) struct Part {
    /// The hybrid loss and its terms, means over `rows`.
    pub(crate) terms: LossTerms,
    /// Rows of the part (its weight in the share's mean).
    pub(crate) rows: usize,
}

/// The gradients and loss terms of a step's share, computed as `ranges` (of the stage's units)
/// at once: `loss_of(model, range)` runs the forward pass and the loss of one range. `None`
/// when a part's loss is not finite (the step is skipped: nothing is differentiated). One
/// range runs on `model` itself, exactly as an uncut step does.
pub(crate) fn gradients<M>(
    model: &M,
    ranges: &[Range<usize>],
    loss_of: &(dyn Fn(&M, Range<usize>) -> Part + Sync),
) -> Result<Option<(GradientsParams, Share)>, TrainError>
where
    M: Module + Sync,
{
    if let [range] = ranges {
        let part = loss_of(model, range.clone());
        let Some(terms) = host_terms(&part.terms) else {
            return Ok(None);
        };
        let grads = GradientsParams::from_grads(part.terms.loss.backward(), model);
        let share = Share {
            rows: part.rows as f64,
            terms,
        };
        return Ok(Some((grads, share)));
    }
    use rayon::prelude::*;
    // Each part: its forward pass and loss, then (all parts finite) its backward on its own
    // replica. The loss is first weighted by the part's rows, so that the gradients add up to
    // the share's mean.
    let forward: Vec<(M, Part)> = ranges
        .par_iter()
        .map(|r| {
            let replica = model.clone().map(&mut OwnLeaves);
            let part = loss_of(&replica, r.clone());
            (replica, part)
        })
        .collect();
    let total: usize = forward.iter().map(|(_, p)| p.rows).sum();
    let mut terms = Losses {
        loss: 0.0,
        mse: 0.0,
        vb: 0.0,
    };
    for (_, p) in &forward {
        let Some(t) = host_terms(&p.terms) else {
            return Ok(None);
        };
        let w = p.rows as f64 / total.max(1) as f64;
        terms.loss += w * t.loss;
        terms.mse += w * t.mse;
        terms.vb += w * t.vb;
    }
    let grads: Vec<GradientsParams> = forward
        .into_par_iter()
        .map(|(replica, p)| {
            let w = p.rows as f64 / total.max(1) as f64;
            GradientsParams::from_grads((p.terms.loss * w).backward(), &replica)
        })
        .collect();
    let mut sum = Sum {
        parts: grads,
        out: GradientsParams::new(),
    };
    model.visit(&mut sum);
    Ok(Some((
        sum.out,
        Share {
            rows: total as f64,
            terms,
        },
    )))
}

/// The loss terms read back, or `None` when the loss is not finite.
fn host_terms(t: &LossTerms) -> Option<Losses> {
    let loss = t.loss.clone().into_scalar::<f32>() as f64;
    loss.is_finite().then(|| Losses {
        loss,
        mse: t.mse.clone().into_scalar::<f32>() as f64,
        vb: t.vb.clone().into_scalar::<f32>() as f64,
    })
}

/// Every float parameter as a new leaf of the autodiff graph over the same values: the
/// replica's graph is its own, and its gradients are found by the same parameter ids.
struct OwnLeaves;

impl ModuleMapper for OwnLeaves {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        if !param.val().is_require_grad() {
            return param;
        }
        param.map(|t| t.detach().require_grad())
    }
}

/// The parts' gradients summed parameter by parameter, in part order.
struct Sum {
    parts: Vec<GradientsParams>,
    out: GradientsParams,
}

impl ModuleVisitor for Sum {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let mut acc: Option<Tensor<D>> = None;
        for g in &mut self.parts {
            if let Some(t) = g.remove::<D>(param.id) {
                acc = Some(match acc {
                    Some(a) => a + t,
                    None => t,
                });
            }
        }
        if let Some(a) = acc {
            self.out.register(param.id, a);
        }
    }
}

#[cfg(test)]
// A one-range slice is a step that is not cut: the case under test.
#[allow(clippy::single_range_in_vec_init)]
mod tests {
    use super::*;
    use burn::tensor::{Distribution, TensorData};

    use crate::diffusion::{Schedule, hybrid_loss};
    use crate::pose::PoseUNetConfig;

    /// Every parameter's gradient, flattened in visit order.
    fn flat(model: &crate::pose::PoseUNet, g: &GradientsParams) -> Vec<f32> {
        struct Flat<'a>(&'a GradientsParams, Vec<f32>);
        impl ModuleVisitor for Flat<'_> {
            fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
                let t = self
                    .0
                    .get::<D>(p.id)
                    .expect("every parameter has a gradient");
                self.1
                    .extend(t.into_data().try_to_vec::<f32>().expect("f32"));
            }
        }
        let mut f = Flat(g, Vec::new());
        model.visit(&mut f);
        f.1
    }

    #[test]
    fn a_cut_step_gives_the_uncut_gradients_and_losses() {
        let device = Device::flex().autodiff();
        device.seed(3);
        let cfg = PoseUNetConfig::new(vec![32, 64])
            .with_blocks_per_level(1)
            .with_heads(4)
            .with_text_dim(16)
            .with_input_skip(Some(true));
        let model = cfg.init(&device).expect("valid");
        // Two optimiser steps first: the zero-initialised layers must carry gradients too.
        let schedule = Schedule::cosine(1000);
        let (b, l) = (12usize, 5usize);
        let normal = Distribution::Normal(0.0, 1.0);
        let x0 = Tensor::<2>::random([b, 135], normal, &device);
        let noise = Tensor::<2>::random([b, 135], normal, &device);
        let tokens = Tensor::<3>::random([b, l, 16], normal, &device);
        // Rows of unequal caption lengths, so that a part's padding differs from another's.
        let pad: Vec<bool> = (0..b * l).map(|i| i % l >= 2 + (i / l) % 3).collect();
        let mask = Tensor::<2, Bool>::from_data(TensorData::new(pad, [b, l]), &device);
        let pooled = Tensor::<2>::random([b, 16], normal, &device);
        let t: Vec<usize> = (0..b).map(|i| (i * 83) % 1000).collect();
        let loss_of = |m: &crate::pose::PoseUNet, r: Range<usize>| {
            let rows = |x: &Tensor<2>| x.clone().slice([r.clone(), 0..135]);
            let tt = &t[r.clone()];
            let xt = schedule.q_sample(rows(&x0), tt, rows(&noise));
            let out = m.forward(
                xt.clone(),
                tt,
                tokens.clone().slice([r.clone(), 0..l, 0..16]),
                mask.clone().slice([r.clone(), 0..l]),
                pooled.clone().slice([r.clone(), 0..16]),
            );
            Part {
                terms: hybrid_loss(&schedule, out, rows(&x0), xt, rows(&noise), tt, 1e-3),
                rows: r.len(),
            }
        };
        let mut model = model;
        let mut opt = burn::optim::AdamWConfig::new().init();
        for _ in 0..2 {
            let (g, _) = gradients(&model, &[0..b], &loss_of)
                .expect("runs")
                .expect("finite");
            model = opt.step(1e-2, model, g);
        }
        let (whole, ws) = gradients(&model, &[0..b], &loss_of)
            .expect("runs")
            .expect("finite");
        let whole = flat(&model, &whole);
        for ranges in [vec![0..6, 6..12], vec![0..5, 5..9, 9..12]] {
            let (cut, cs) = gradients(&model, &ranges, &loss_of)
                .expect("runs")
                .expect("finite");
            let cut = flat(&model, &cut);
            let scale = whole.iter().fold(0f32, |m, v| m.max(v.abs()));
            let diff = whole
                .iter()
                .zip(&cut)
                .fold(0f32, |m, (a, c)| m.max((a - c).abs()));
            assert!(scale > 1e-3, "the gradients must not vanish ({scale})");
            assert!(diff <= 1e-5 * scale, "{ranges:?}: off by {diff} of {scale}");
            assert_eq!(cs.rows, ws.rows);
            for (a, c) in [
                (ws.terms.loss, cs.terms.loss),
                (ws.terms.mse, cs.terms.mse),
                (ws.terms.vb, cs.terms.vb),
            ] {
                assert!((a - c).abs() <= 1e-5 * a.abs().max(1e-3), "{a} vs {c}");
            }
        }
        // A non-finite part skips the step, however the share is cut.
        let poisoned = |m: &crate::pose::PoseUNet, r: Range<usize>| {
            let mut p = loss_of(m, r.clone());
            if r.start == 6 {
                p.terms.loss = p.terms.loss * f32::NAN;
            }
            p
        };
        assert!(
            gradients(&model, &[0..6, 6..12], &poisoned)
                .expect("runs")
                .is_none()
        );
    }

    #[test]
    fn parts_are_contiguous_near_equal_and_not_too_small() {
        let check = |units, per, threads, want: &[Range<usize>]| {
            assert_eq!(
                parts(units, per, threads),
                want,
                "{units} × {per}, {threads} threads"
            );
        };
        check(256, 1, 2, &[0..128, 128..256]);
        check(256, 1, 3, &[0..85, 85..170, 170..256]);
        check(256, 1, 1, &[0..256]);
        // 40 poses: one part of 32 at most... one part.
        check(40, 1, 4, &[0..40]);
        check(64, 1, 4, &[0..32, 32..64]);
        // Motions: never fewer than one per part, and 32 frames at least.
        check(3, 196, 8, &[0..1, 1..2, 2..3]);
        check(8, 4, 8, &[0..8]);
        check(1, 196, 2, &[0..1]);
        check(0, 1, 2, &[0..0]);
    }
}

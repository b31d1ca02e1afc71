//! Parameters by name: saving a module's float parameters to safetensors, loading them back,
//! and the exponential moving average of the weights. Names are the module paths
//! (`down.0.res.conv1.weight`), so files are readable by any safetensors tool.

use std::collections::HashMap;
use std::path::Path;

use burn::module::{ModuleMapper, ModuleVisitor, Param};
use burn::prelude::*;
use burn::tensor::TensorData;

/// Errors of parameter files; each names the file or the parameter.
#[derive(Debug, thiserror::Error)]
pub enum ParamsError {
    /// Reading or writing the file failed.
    #[error("failed to {op} {path}")]
    Io {
        /// What was being done.
        op: &'static str,
        /// The file.
        path: std::path::PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The file is not safetensors, or lacks or mis-shapes a parameter.
    #[error("{path}: {detail}")]
    Invalid {
        /// The file.
        path: std::path::PathBuf,
        /// What is wrong.
        detail: String,
    },
    /// Writing the file (through its temporary name, then renamed into place) failed.
    #[error("failed to write {path}")]
    Write {
        /// The file.
        path: std::path::PathBuf,
        /// What failed.
        #[source]
        source: dataset::Error,
    },
    /// A parameter could not be read back from the device (a backend failure).
    #[error("the tensor backend failed to read parameter {name} back as f32 ({detail})")]
    Device {
        /// The parameter.
        name: String,
        /// The backend's error.
        detail: String,
    },
}

impl ParamsError {
    /// A file that is not what it should be is the user's to fix; an I/O failure is not.
    pub fn is_user(&self) -> bool {
        matches!(self, ParamsError::Invalid { .. })
    }
}

#[derive(Default)]
struct Collect {
    path: Vec<String>,
    out: Vec<(String, Vec<usize>, Vec<f32>)>,
    ids: Vec<(String, u64)>,
    /// The first parameter that could not be read back.
    failed: Option<ParamsError>,
}

impl Collect {
    fn finish(self) -> Result<Self, ParamsError> {
        match self.failed {
            Some(e) => Err(e),
            None => Ok(self),
        }
    }
}

impl ModuleVisitor for Collect {
    fn enter_module(&mut self, name: &str, _container: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _name: &str, _container: &str) {
        self.path.pop();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let t = param.val();
        let shape = t.dims().to_vec();
        let data = match t.into_data().convert::<f32>().try_into_vec::<f32>() {
            Ok(d) => d,
            Err(e) => {
                self.failed.get_or_insert(ParamsError::Device {
                    name: self.path.join("."),
                    detail: format!("{e:?}"),
                });
                Vec::new()
            }
        };
        self.ids.push((self.path.join("."), param.id.val()));
        self.out.push((self.path.join("."), shape, data));
    }
}

/// A tensor's values on the host as f32; `what` names it in the error (a device that cannot
/// give its data back is a backend failure, never silently empty data).
pub(crate) fn to_host<const D: usize>(
    t: Tensor<D>,
    what: &str,
) -> Result<Vec<f32>, crate::TrainError> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .map_err(|e| crate::TrainError::Backend(format!("read {what} back as f32 ({e:?})")))
}

/// A parameter read back: (name, shape, values).
pub(crate) type NamedValues = (String, Vec<usize>, Vec<f32>);

/// Every float parameter of `m`.
pub fn collect<M: Module>(m: &M) -> Result<Vec<NamedValues>, ParamsError> {
    let mut c = Collect::default();
    m.visit(&mut c);
    Ok(c.finish()?.out)
}

/// The metadata key holding the parameters' ids: one JSON object, name → id, sorted by name
/// (a single key, because safetensors writes its metadata map in no fixed order).
const IDS_KEY: &str = "tpp.param_ids";

/// Writes the float parameters of `m` to a safetensors file (atomically). The parameters' ids
/// go into the metadata, so that a loaded model keeps them and optimiser state still matches.
/// The same parameters give the same bytes. Returns their sha256 (what a checkpoint records).
pub fn save<M: Module>(m: &M, path: &Path) -> Result<String, ParamsError> {
    let mut c = Collect::default();
    m.visit(&mut c);
    let c = c.finish()?;
    let sorted: std::collections::BTreeMap<String, String> = c
        .ids
        .into_iter()
        .map(|(n, id)| (n, id.to_string()))
        .collect();
    let ids: HashMap<String, String> = HashMap::from([(
        IDS_KEY.to_string(),
        serde_json::to_string(&sorted).map_err(|e| ParamsError::Invalid {
            path: path.to_path_buf(),
            detail: e.to_string(),
        })?,
    )]);
    let params = c.out;
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = params
        .into_iter()
        .map(|(n, s, d)| (n, s, d.iter().flat_map(|v| v.to_le_bytes()).collect()))
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = bytes
        .iter()
        .map(|(n, s, b)| {
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)
                .map(|v| (n.clone(), v))
                .map_err(|e| ParamsError::Invalid {
                    path: path.to_path_buf(),
                    detail: format!("{n}: {e}"),
                })
        })
        .collect::<Result<_, _>>()?;
    let data = safetensors::serialize(views, Some(ids)).map_err(|e| ParamsError::Invalid {
        path: path.to_path_buf(),
        detail: e.to_string(),
    })?;
    // Exclusive temporary file, fsync, rename, fsync the folder: a checkpoint killed half-way
    // leaves the old weights, and nothing at the temporary name is followed.
    dataset::write_atomically(path, &data).map_err(|source| ParamsError::Write {
        path: path.to_path_buf(),
        source,
    })?;
    Ok(dataset::sha256_hex(&data))
}

struct Load {
    path: Vec<String>,
    values: HashMap<String, (Vec<usize>, Vec<f32>)>,
    ids: HashMap<String, u64>,
    device: Device,
    errors: Vec<String>,
}

impl ModuleMapper for Load {
    fn enter_module(&mut self, name: &str, _container: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _name: &str, _container: &str) {
        self.path.pop();
    }
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let name = self.path.join(".");
        let want = param.val().dims().to_vec();
        match self.values.remove(&name) {
            Some((shape, data)) if shape == want => {
                let device = self.device.clone();
                let grad = param.val().is_require_grad();
                let t = Tensor::<D>::from_data(TensorData::new(data, shape), &device);
                let t = if grad { t.require_grad() } else { t };
                match self.ids.get(&name) {
                    Some(&id) => Param::initialized(burn::module::ParamId::from(id), t),
                    None => param.map(|_| t),
                }
            }
            Some((shape, _)) => {
                self.errors
                    .push(format!("`{name}` has shape {shape:?}, the model {want:?}"));
                param
            }
            None => {
                self.errors.push(format!("`{name}` is missing"));
                param
            }
        }
    }
}

/// Loads parameters saved by [`save`] into `m` (same architecture); with `sha256`, the file
/// must have that digest (what the run's `checkpoint.json` records of it).
pub fn load<M: Module>(
    m: M,
    path: &Path,
    sha256: Option<&str>,
    device: &Device,
) -> Result<M, ParamsError> {
    let bytes = read_checked(&m, path)?;
    if let Some(want) = sha256 {
        let got = dataset::sha256_hex(&bytes);
        if got != want {
            return Err(ParamsError::Invalid {
                path: path.to_path_buf(),
                detail: format!(
                    "sha256 {got}, but the run's checkpoint.json records {want}: the weights \
                     changed after the run wrote them (altered, damaged, or the run was killed \
                     while it refreshed its copies: resume it to finish the checkpoint)"
                ),
            });
        }
    }
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| ParamsError::Invalid {
        path: path.to_path_buf(),
        detail: e.to_string(),
    })?;
    // Every tensor f32 and finite: a file of another dtype is not reinterpreted, and weights
    // that hold NaN or inf (a diverged run) are refused by name rather than trained or sampled
    // from (every step would be skipped, every sample NaN).
    let invalid = |detail: String| ParamsError::Invalid {
        path: path.to_path_buf(),
        detail,
    };
    let values = st
        .tensors()
        .into_iter()
        .map(|(n, v)| {
            if v.dtype() != safetensors::Dtype::F32 {
                return Err(invalid(format!("{n} is {:?}, not F32", v.dtype())));
            }
            let d: Vec<f32> = v
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            if let Some(x) = d.iter().find(|x| !x.is_finite()) {
                return Err(invalid(format!(
                    "{n} holds {x}: the weights are not finite (a diverged run?)"
                )));
            }
            Ok((n, (v.shape().to_vec(), d)))
        })
        .collect::<Result<_, ParamsError>>()?;
    let ids = st_ids(&bytes);
    let mut l = Load {
        path: Vec::new(),
        values,
        ids,
        device: device.clone(),
        errors: Vec::new(),
    };
    let m = m.map(&mut l);
    if !l.errors.is_empty() {
        return Err(ParamsError::Invalid {
            path: path.to_path_buf(),
            detail: l.errors.join("; "),
        });
    }
    Ok(m)
}

/// The most bytes a weights file's header may take (the ids of a paper-size U-Net take
/// ~100 KiB; the safetensors crate's own limit is 100 MB).
pub(crate) const MAX_HEADER_BYTES: u64 = 16 << 20;

/// Every float parameter's name and shape, without reading any value.
fn shapes<M: Module>(m: &M) -> HashMap<String, Vec<usize>> {
    struct Shapes {
        path: Vec<String>,
        out: HashMap<String, Vec<usize>>,
    }
    impl ModuleVisitor for Shapes {
        fn enter_module(&mut self, name: &str, _container: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _name: &str, _container: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.out
                .insert(self.path.join("."), param.val().dims().to_vec());
        }
    }
    let mut v = Shapes {
        path: Vec::new(),
        out: HashMap::new(),
    };
    m.visit(&mut v);
    v.out
}

/// The bytes of weights file `path` for `m`, read only after its header has been checked
/// against `m`: at most [`MAX_HEADER_BYTES`] of header, every tensor one of `m`'s parameters
/// with its shape, in F32, and the file exactly as long as the header says. So a file cannot make
/// the reader allocate more than the model's own parameters (plus the header), and a file of
/// another model is refused by name before any value is read. Opened as inputs are
/// ([`dataset::paths::open_checked`]): a link, FIFO or device is refused.
fn read_checked<M: Module>(m: &M, path: &Path) -> Result<Vec<u8>, ParamsError> {
    use dataset::paths::{PathProblem, open_checked};
    use std::io::{Read, Seek};
    let invalid = |detail: String| ParamsError::Invalid {
        path: path.to_path_buf(),
        detail,
    };
    let io = |op, source| ParamsError::Io {
        op,
        path: path.to_path_buf(),
        source,
    };
    let name = path
        .file_name()
        .ok_or_else(|| invalid("not a file name".into()))?;
    let folder = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let root = folder.canonicalize().map_err(|e| io("read", e))?;
    let mut file = open_checked(&root, &root.join(name), "run folder").map_err(|p| match p {
        PathProblem::Absent => io(
            "read",
            std::io::Error::new(std::io::ErrorKind::NotFound, "no such file"),
        ),
        other => invalid(other.detail().to_string()),
    })?;
    let len = file.metadata().map_err(|e| io("stat", e))?.len();
    let mut head = [0u8; 8];
    file.read_exact(&mut head)
        .map_err(|_| invalid(format!("{len} bytes: too short for a safetensors header")))?;
    let n = u64::from_le_bytes(head);
    if n > MAX_HEADER_BYTES || n > len.saturating_sub(8) {
        return Err(invalid(format!(
            "its header says {n} bytes, over the {MAX_HEADER_BYTES}-byte cap or the file's {len}"
        )));
    }
    let mut header = vec![0u8; n as usize];
    file.read_exact(&mut header).map_err(|e| io("read", e))?;
    let header: serde_json::Map<String, serde_json::Value> = serde_json::from_slice(&header)
        .map_err(|e| invalid(format!("its header is not a safetensors header ({e})")))?;
    let end = check_header(&header, &shapes(m), &invalid)?;
    if 8 + n + end != len {
        return Err(invalid(format!(
            "{len} bytes, but its header describes {} (truncated, or not what tpp wrote)",
            8 + n + end
        )));
    }
    // The values come next; the safetensors crate checks the offsets themselves.
    let mut bytes = Vec::with_capacity(len as usize);
    bytes.extend_from_slice(&head);
    file.seek(std::io::SeekFrom::Start(8))
        .map_err(|e| io("read", e))?;
    file.take(len.saturating_sub(8))
        .read_to_end(&mut bytes)
        .map_err(|e| io("read", e))?;
    Ok(bytes)
}

/// Checks a safetensors header against the model's parameter shapes `want`; returns where the
/// data the header describes ends (relative to the data's start).
fn check_header(
    header: &serde_json::Map<String, serde_json::Value>,
    want: &HashMap<String, Vec<usize>>,
    invalid: &dyn Fn(String) -> ParamsError,
) -> Result<u64, ParamsError> {
    let mut end = 0u64;
    for (name, t) in header.iter().filter(|(k, _)| *k != "__metadata__") {
        let dtype = t.get("dtype").and_then(|d| d.as_str()).unwrap_or("?");
        if dtype != "F32" {
            return Err(invalid(format!("{name} is {dtype}, not F32")));
        }
        let shape: Option<Vec<usize>> = t.get("shape").and_then(|s| {
            s.as_array()?
                .iter()
                .map(|d| d.as_u64().map(|d| d as usize))
                .collect()
        });
        match (want.get(name), shape) {
            (None, _) => {
                return Err(invalid(format!(
                    "holds `{name}`, which the model has no parameter for (another model's weights?)"
                )));
            }
            (Some(w), Some(s)) if *w != s => {
                return Err(invalid(format!(
                    "`{name}` has shape {s:?}, the model {w:?}"
                )));
            }
            (Some(_), None) => return Err(invalid(format!("`{name}` has no valid shape"))),
            _ => {}
        }
        let stop = t
            .get("data_offsets")
            .and_then(|o| o.get(1))
            .and_then(|o| o.as_u64())
            .ok_or_else(|| invalid(format!("`{name}` has no data offsets")))?;
        end = end.max(stop);
    }
    Ok(end)
}

/// The parameter ids stored in a file's metadata (empty when there are none).
fn st_ids(bytes: &[u8]) -> HashMap<String, u64> {
    safetensors::SafeTensors::read_metadata(bytes)
        .ok()
        .and_then(|(_, m)| m.metadata().clone())
        .and_then(|m| m.get(IDS_KEY).cloned())
        .and_then(|json| serde_json::from_str::<HashMap<String, String>>(&json).ok())
        .map(|m| {
            m.into_iter()
                .filter_map(|(k, v)| v.parse().ok().map(|id| (k, id)))
                .collect()
        })
        .unwrap_or_default()
}

/// The model's parameters as flat device tensors, by name (no copy to the host).
#[derive(Default)]
struct CollectTensors {
    path: Vec<String>,
    out: HashMap<String, Tensor<1>>,
}

impl ModuleVisitor for CollectTensors {
    fn enter_module(&mut self, name: &str, _container: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _name: &str, _container: &str) {
        self.path.pop();
    }
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let t = param.val().detach();
        let n = t.dims().iter().product::<usize>();
        self.out.insert(self.path.join("."), t.reshape([n]));
    }
}

struct Ema {
    path: Vec<String>,
    current: HashMap<String, Tensor<1>>,
    decay: f32,
}

impl ModuleMapper for Ema {
    fn enter_module(&mut self, name: &str, _container: &str) {
        self.path.push(name.to_string());
    }
    fn exit_module(&mut self, _name: &str, _container: &str) {
        self.path.pop();
    }
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let Some(cur) = self.current.remove(&self.path.join(".")) else {
            return param;
        };
        let decay = self.decay;
        param.map(|ema| {
            let cur = cur.reshape(ema.dims());
            (ema * decay + cur * (1.0 - decay)).detach()
        })
    }
}

/// One EMA update: every parameter of `ema` becomes `decay · ema + (1 − decay) · model`, on
/// the device (nothing goes through the host).
pub(crate) fn ema_update<M: Module>(ema: M, model: &M, decay: f32) -> M {
    let mut c = CollectTensors::default();
    model.visit(&mut c);
    ema.map(&mut Ema {
        path: Vec::new(),
        current: c.out,
        decay,
    })
}

/// A module built by `build` with its initial weights drawn on the host — burn's CPU backend,
/// seeded with `seed` — and moved to `device`, so that a run starts from the same weights
/// whatever device it trains on (each backend's own generator draws other numbers from the
/// same seed). On the CPU itself this is `build(device)` after seeding it.
pub(crate) fn init_on_host<M: Module>(
    seed: u64,
    device: &Device,
    build: impl FnOnce(&Device) -> Result<M, crate::TrainError>,
) -> Result<M, crate::TrainError> {
    let host = match device.is_autodiff() {
        true => Device::flex().autodiff(),
        false => Device::flex(),
    };
    host.seed(seed);
    if host == *device {
        return build(device);
    }
    /// Reads every parameter once: burn draws a parameter's initial values when it is first
    /// read, on the device it is then on.
    struct Draw;
    impl ModuleVisitor for Draw {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let _ = param.val();
        }
    }
    let m = build(&host)?;
    m.visit(&mut Draw);
    Ok(m.fork(device))
}

/// FNV-1a's offset basis: the hash of no bytes.
pub(crate) const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;

/// FNV-1a of `bytes`, continuing from `h` (parameter ids from names, weight fingerprints).
pub(crate) fn fnv1a(h: u64, bytes: impl IntoIterator<Item = u8>) -> u64 {
    bytes
        .into_iter()
        .fold(h, |h, b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3))
}

/// Gives every float parameter an id derived from its name (FNV-1a of the path), so that a
/// run's files are the same bytes whatever the process (burn draws ids at random), and the
/// optimiser state, keyed by id, follows the names.
pub(crate) fn name_ids<M: Module>(m: M) -> M {
    struct Rename {
        path: Vec<String>,
    }
    impl ModuleMapper for Rename {
        fn enter_module(&mut self, name: &str, _container: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _name: &str, _container: &str) {
            self.path.pop();
        }
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let id = fnv1a(FNV_OFFSET, self.path.join(".").bytes());
            let t = param.val();
            Param::initialized(burn::module::ParamId::from(id), t)
        }
    }
    m.map(&mut Rename { path: Vec::new() })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose::model::PoseUNetConfig;

    fn cfg() -> PoseUNetConfig {
        PoseUNetConfig::new(vec![32])
            .with_blocks_per_level(1)
            .with_heads(4)
            .with_text_dim(16)
            .with_groups(8)
    }

    #[test]
    fn save_then_load_restores_every_parameter() {
        let device = Device::flex();
        let a = cfg().init(&device).expect("valid");
        let b = cfg().init(&device).expect("valid");
        let dir = std::env::temp_dir().join(format!("tpp-params-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("mkdir");
        let file = dir.join("w.safetensors");
        save(&a, &file).expect("save");
        let pa = collect(&a).expect("read back");
        assert_ne!(pa, collect(&b).expect("read back"), "two inits differ");
        let b = load(b, &file, None, &device).expect("load");
        assert_eq!(pa, collect(&b).expect("read back"));
        // The ids come back too (optimiser state is keyed by them).
        let ids = |m: &crate::pose::model::PoseUNet| {
            let mut c = Collect::default();
            m.visit(&mut c);
            c.ids
        };
        assert_eq!(ids(&a), ids(&b));
        assert!(
            pa.iter().any(|(n, _, _)| n.ends_with("conv1.weight")),
            "{:?}",
            pa.iter().map(|p| &p.0).collect::<Vec<_>>()
        );
        // Another architecture is refused, naming the parameter.
        let other = PoseUNetConfig::new(vec![64])
            .with_blocks_per_level(1)
            .with_heads(4)
            .with_text_dim(16)
            .with_groups(8);
        let err =
            load(other.init(&device).expect("valid"), &file, None, &device).expect_err("must fail");
        assert!(err.to_string().contains("has shape"), "{err}");
        // Weights that are not finite are refused, naming the tensor: a diverged run is not
        // trained on or sampled from.
        let mut bytes = std::fs::read(&file).expect("read");
        let n = bytes.len();
        bytes[n - 4..].copy_from_slice(&f32::NAN.to_le_bytes());
        std::fs::write(&file, &bytes).expect("write");
        let err = load(cfg().init(&device).expect("valid"), &file, None, &device).expect_err("NaN");
        assert!(err.to_string().contains("holds NaN"), "{err}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_header_that_does_not_fit_the_model_is_refused_before_any_value_is_read() {
        let device = Device::flex();
        let dir = tempfile::tempdir().expect("tmp");
        let file = dir.path().join("w.safetensors");
        let fresh = || cfg().init(&device).expect("valid");
        // Another model's weights (two levels where the model has one): named, not ignored.
        let two = PoseUNetConfig::new(vec![32, 32])
            .with_blocks_per_level(1)
            .with_heads(4)
            .with_text_dim(16)
            .with_groups(8);
        save(&two.init(&device).expect("valid"), &file).expect("save");
        let err = load(fresh(), &file, None, &device).expect_err("extra tensors");
        assert!(err.to_string().contains("no parameter for"), "{err}");
        save(&fresh(), &file).expect("save");
        let good = std::fs::read(&file).expect("read");
        let head = |n: u64, rest: &[u8]| [&n.to_le_bytes()[..], rest].concat();
        let n = u64::from_le_bytes(good[..8].try_into().expect("8 bytes"));
        let cases: Vec<(&str, Vec<u8>, &str)> = vec![
            // A header length of 1 TiB: refused from its 8 bytes, nothing allocated.
            ("huge header", head(1 << 40, &good[8..]), "over the"),
            ("empty", Vec::new(), "too short"),
            (
                "trailing bytes",
                [&good[..], &[0u8; 64][..]].concat(),
                "its header describes",
            ),
            (
                "truncated",
                good[..good.len() - 4].to_vec(),
                "its header describes",
            ),
            (
                "not JSON",
                head(n, &vec![b'x'; n as usize])
                    .into_iter()
                    .chain(good[8 + n as usize..].iter().copied())
                    .collect(),
                "not a safetensors header",
            ),
        ];
        for (what, bytes, says) in cases {
            std::fs::write(&file, &bytes).expect("write");
            let err = load(fresh(), &file, None, &device).expect_err(what);
            assert!(err.is_user(), "{what}: {err}");
            assert!(err.to_string().contains(says), "{what}: {err}");
        }
        // A FIFO at the name is refused, not waited on; a link is not followed.
        std::fs::remove_file(&file).expect("rm");
        let made = std::process::Command::new("mkfifo").arg(&file).status();
        assert!(made.expect("mkfifo").success());
        let err = load(fresh(), &file, None, &device).expect_err("fifo");
        assert!(err.to_string().contains("not a regular file"), "{err}");
        std::fs::remove_file(&file).expect("rm");
        let real = dir.path().join("real.safetensors");
        std::fs::write(&real, &good).expect("write");
        std::os::unix::fs::symlink(&real, &file).expect("link");
        assert!(
            load(fresh(), &file, None, &device).is_err(),
            "a link is not followed"
        );
    }

    /// A small fuzz harness over safetensors headers: random mutations of a valid file, most
    /// of them in its header, are errors or weights, never a panic. Deterministic, bounded.
    #[test]
    fn no_weights_header_makes_the_loader_panic() {
        let device = Device::flex();
        let dir = tempfile::tempdir().expect("tmp");
        let file = dir.path().join("w.safetensors");
        let net = PoseUNetConfig::new(vec![8])
            .with_blocks_per_level(1)
            .with_heads(2)
            .with_text_dim(8)
            .with_groups(4)
            .init(&device)
            .expect("valid");
        save(&net, &file).expect("save");
        let valid = std::fs::read(&file).expect("read");
        let header = 8 + u64::from_le_bytes(valid[..8].try_into().expect("8")) as usize;
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        for _ in 0..300 {
            let mut b = valid.clone();
            for _ in 0..(next() % 3 + 1) {
                let i = match next() % 4 {
                    0 => next() as usize % b.len(),
                    _ => next() as usize % header,
                };
                b[i] = match next() % 4 {
                    0 => next() as u8,
                    1 => b"0123456789[]{},:\"-"[(next() % 17) as usize],
                    2 => 0xff,
                    _ => 0,
                };
            }
            std::fs::write(&file, &b).expect("write");
            let _ = load(net.clone(), &file, None, &device);
        }
    }

    #[test]
    fn ema_moves_toward_the_model_by_one_minus_decay() {
        let device = Device::flex();
        let model = cfg().init(&device).expect("valid");
        let ema = cfg().init(&device).expect("valid");
        let before = collect(&ema).expect("read back");
        let ema = ema_update(ema, &model, 0.9);
        let after = collect(&ema).expect("read back");
        let cur = collect(&model).expect("read back");
        for ((b, m), a) in before.iter().zip(&cur).zip(&after) {
            for ((x, y), z) in b.2.iter().zip(&m.2).zip(&a.2) {
                assert!((z - (0.9 * x + 0.1 * y)).abs() < 1e-6, "{}", a.0);
            }
        }
    }
}

//! The ONNX Runtime boundary of tpp: load the runtime library once, build sessions from model
//! bytes, check a model's real tensors against what its manifest declares, and pack images into
//! input tensors.
//!
//! This crate knows no model format (YOLO, SMPL): `detect` and `pose_lift` say what they expect.
//! It reads no files other than the shared library it is told to load: model bytes come from the
//! caller, so the caller can hash exactly what it runs.

use std::fmt;
use std::path::{Path, PathBuf};

use ort::session::Session;
use ort::session::builder::GraphOptimizationLevel;
use ort::value::ValueType;

pub use ort::environment::Environment;
pub use ort::session::Session as OrtSession;

/// Errors of this crate; each names the operation that failed.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The shared library could not be loaded.
    #[error("failed to load the ONNX Runtime library {path}")]
    LoadLibrary {
        /// The library path that was tried.
        path: PathBuf,
        /// The loader's error.
        #[source]
        source: ort::LoadDynamicError,
    },
    /// The ONNX Runtime environment could not be created.
    #[error("failed to create the ONNX Runtime environment")]
    Environment(#[source] ort::Error),
    /// A session could not be built from the model bytes.
    #[error("failed to load the ONNX model `{model}`")]
    Session {
        /// The model's name (usually its path).
        model: String,
        /// ONNX Runtime's error.
        #[source]
        source: ort::Error,
    },
    /// The device asked for cannot run sessions (no CUDA provider in this ONNX Runtime, no GPU).
    #[error("model `{model}`: {detail}")]
    Device {
        /// The model's name (usually its path).
        model: String,
        /// What is missing, and what to do.
        detail: String,
    },
    /// The model's tensors disagree with its manifest.
    #[error("model `{model}` does not match its manifest: {detail}")]
    Mismatch {
        /// The model's name (usually its path).
        model: String,
        /// Which tensor, what the manifest expects and what the model has.
        detail: String,
    },
    /// Running the model failed.
    #[error("failed to run the model `{model}`")]
    Run {
        /// The model's name (usually its path).
        model: String,
        /// ONNX Runtime's error.
        #[source]
        source: ort::Error,
    },
    /// An output had the wrong shape at run time.
    #[error("model `{model}`: output `{tensor}` has shape {got:?}, expected {expected}")]
    OutputShape {
        /// The model's name (usually its path).
        model: String,
        /// The output tensor's name.
        tensor: String,
        /// The shape the model returned.
        got: Vec<usize>,
        /// The expected shape, written out.
        expected: String,
    },
}

/// Loads the ONNX Runtime shared library at `lib` and creates the process-wide environment.
/// Call once per process, before any session is built.
pub fn init(lib: &Path) -> Result<Environment, Error> {
    let builder = ort::init_from(lib).map_err(|source| Error::LoadLibrary {
        path: lib.to_path_buf(),
        source,
    })?;
    builder.with_name("tpp").build().map_err(Error::Environment)
}

/// One dimension of a declared tensor shape.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dim {
    /// Any size, dynamic or fixed (the batch dimension).
    Any,
    /// Exactly this size.
    Fixed(i64),
}

/// A declared tensor shape, printed like `[batch, 3, 640, 640]`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Declared(pub Vec<Dim>);

impl fmt::Display for Declared {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let dims: Vec<String> = self
            .0
            .iter()
            .map(|d| match d {
                Dim::Any => "batch".to_string(),
                Dim::Fixed(n) => n.to_string(),
            })
            .collect();
        write!(f, "[{}]", dims.join(", "))
    }
}

fn show_model_shape(shape: &[i64]) -> String {
    let dims: Vec<String> = shape
        .iter()
        .map(|&d| {
            if d < 0 {
                "?".to_string()
            } else {
                d.to_string()
            }
        })
        .collect();
    format!("[{}]", dims.join(", "))
}

/// Where sessions run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Device {
    /// ONNX Runtime's CPU provider.
    #[default]
    Cpu,
    /// The CUDA execution provider on GPU `N` (from the onnxruntime-gpu build).
    Cuda(u32),
}

impl Device {
    /// Parses `cpu`, `cuda` (GPU 0) or `cuda:N`.
    pub fn parse(s: &str) -> Result<Device, String> {
        match s.trim() {
            "cpu" => Ok(Device::Cpu),
            "cuda" => Ok(Device::Cuda(0)),
            other => other
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .map(Device::Cuda)
                .ok_or_else(|| format!("device `{other}`: expected cpu, cuda or cuda:N")),
        }
    }
}

impl fmt::Display for Device {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Device::Cpu => write!(f, "cpu"),
            Device::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

/// Settings for building a session.
#[derive(Debug, Clone, Copy)]
pub struct SessionOptions {
    /// Threads ONNX Runtime may use inside one operator.
    pub intra_threads: usize,
    /// Let idle intra-op threads spin (faster alone, slower beside other CPU work).
    pub spin: bool,
    /// Where the session runs.
    pub device: Device,
    /// ONNX Runtime's CPU memory arena (its default). Without it, memory returns to the system
    /// between runs, at a cost in time (the `ort_tuning` benchmark measures both).
    pub arena: bool,
}

impl Default for SessionOptions {
    fn default() -> Self {
        Self {
            intra_threads: 1,
            spin: false,
            device: Device::Cpu,
            arena: true,
        }
    }
}

/// A session plus the name it is reported under.
pub struct Model {
    /// The name used in messages (usually the model's path).
    pub name: String,
    /// The ONNX Runtime session.
    pub session: Session,
    /// The fixed batch size of the model's first input, if it has one.
    pub fixed_batch: Option<usize>,
}

impl fmt::Debug for Model {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Model")
            .field("name", &self.name)
            .field("fixed_batch", &self.fixed_batch)
            .finish()
    }
}

impl Model {
    /// Builds a session from model bytes.
    pub fn load(
        env: &Environment,
        name: &str,
        bytes: &[u8],
        opts: SessionOptions,
    ) -> Result<Self, Error> {
        let err = |source: ort::Error| Error::Session {
            model: name.to_string(),
            source,
        };
        let builder = Session::builder(env).map_err(err)?;
        let builder = match opts.device {
            Device::Cpu if !opts.arena => builder
                .with_execution_providers([ort::ep::CPU::default()
                    .with_arena_allocator(false)
                    .build()])
                .map_err(|e| err(e.into()))?,
            Device::Cpu => builder,
            Device::Cuda(n) => {
                use ort::ep::ExecutionProvider;
                let missing = |detail: String| Error::Device {
                    model: name.to_string(),
                    detail,
                };
                if !ort::ep::CUDA::is_available().unwrap_or(false) {
                    return Err(missing(
                        "--device cuda: this ONNX Runtime library has no CUDA execution provider \
                         (it is the CPU build): install the onnxruntime-gpu wheel \
                         (`scripts/setup.sh --gpu`) or pass its library with --ort-lib"
                            .into(),
                    ));
                }
                // Fail here, not by falling back to the CPU unnoticed.
                let cuda = ort::ep::CUDA::default()
                    .with_device_id(n as i32)
                    .build()
                    .error_on_failure();
                builder.with_execution_providers([cuda]).map_err(|e| {
                    missing(format!(
                        "--device cuda:{n}: the CUDA execution provider could not start ({e}): \
                         is there an NVIDIA GPU {n}, its driver, and the CUDA 12 and cuDNN 9 \
                         libraries the onnxruntime-gpu wheel needs?"
                    ))
                })?
            }
        };
        let session = builder
            .with_optimization_level(GraphOptimizationLevel::Level3)
            .map_err(|e| err(e.into()))?
            .with_intra_threads(opts.intra_threads.max(1))
            .map_err(|e| err(e.into()))?
            .with_inter_threads(1)
            .map_err(|e| err(e.into()))?
            // Spinning workers would steal the cores that decode the next batch meanwhile.
            .with_intra_op_spinning(opts.spin)
            .map_err(|e| err(e.into()))?
            .commit_from_memory(bytes)
            .map_err(err)?;
        Ok(Self {
            name: name.to_string(),
            session,
            fixed_batch: None,
        })
    }

    /// Checks that the model has a float input `name` of the declared shape.
    pub fn check_input(&mut self, name: &str, declared: &Declared) -> Result<(), Error> {
        let found = outlets(self.session.inputs());
        let shape = self.check(&found, "input", name, declared)?;
        if let Some(&b) = shape.first()
            && b > 0
        {
            self.fixed_batch = Some(b as usize);
        }
        Ok(())
    }

    /// Checks that the model has a float output `name` of the declared shape.
    pub fn check_output(&self, name: &str, declared: &Declared) -> Result<(), Error> {
        let found = outlets(self.session.outputs());
        self.check(&found, "output", name, declared).map(|_| ())
    }

    fn check(
        &self,
        found: &[(String, Option<Vec<i64>>)],
        what: &str,
        name: &str,
        declared: &Declared,
    ) -> Result<Vec<i64>, Error> {
        let mismatch = |detail: String| Error::Mismatch {
            model: self.name.clone(),
            detail,
        };
        let Some((_, shape)) = found.iter().find(|(n, _)| n == name) else {
            let names: Vec<&str> = found.iter().map(|(n, _)| n.as_str()).collect();
            return Err(mismatch(format!(
                "the manifest names {what} `{name}` {declared}, but the model's {what}s are {names:?}"
            )));
        };
        let Some(shape) = shape else {
            return Err(mismatch(format!("{what} `{name}` is not a float32 tensor")));
        };
        let fits = shape.len() == declared.0.len()
            && shape
                .iter()
                .zip(&declared.0)
                .all(|(&got, want)| match want {
                    Dim::Any => true,
                    // A dynamic dimension in the model accepts the declared size.
                    Dim::Fixed(n) => got < 0 || got == *n,
                });
        if !fits {
            return Err(mismatch(format!(
                "{what} `{name}`: the manifest declares {declared}, the model has {}",
                show_model_shape(shape)
            )));
        }
        Ok(shape.clone())
    }
}

/// Names and float shapes (`None` for other types) of a session's inputs or outputs.
fn outlets(list: &[ort::value::Outlet]) -> Vec<(String, Option<Vec<i64>>)> {
    list.iter()
        .map(|o| (o.name().to_string(), float_shape(o.dtype())))
        .collect()
}

fn float_shape(dtype: &ValueType) -> Option<Vec<i64>> {
    match dtype {
        ValueType::Tensor {
            ty: ort::value::TensorElementType::Float32,
            shape,
            ..
        } => Some(shape.to_vec()),
        _ => None,
    }
}

/// Channel order of a model's input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Color {
    /// Red, green, blue.
    Rgb,
    /// Blue, green, red (OpenCV's order).
    Bgr,
}

/// How pixels become input values: `(p / 255 - mean[c]) / std[c]`, channels in `color` order.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Normalize {
    /// Channel order of the model input.
    pub color: Color,
    /// Per-channel mean, in the model's channel order, on the [0, 1] scale.
    pub mean: [f32; 3],
    /// Per-channel standard deviation, in the model's channel order, on the [0, 1] scale.
    pub std: [f32; 3],
}

/// Writes an interleaved 8-bit BGR image (`width × height × 3`, rows `stride` bytes apart) into
/// `dst` as planar CHW floats (`3 × height × width`), normalised as `norm` says.
pub fn pack_chw(
    bgr: &[u8],
    width: usize,
    height: usize,
    stride: usize,
    norm: &Normalize,
    dst: &mut [f32],
) {
    pack_chw_into(bgr, width, height, stride, norm, dst, width, height, 0, 0);
}

/// Like [`pack_chw`], but into a `dst_w × dst_h` canvas at offset (`left`, `top`); the rest of
/// the canvas is left as it is (the caller fills the padding).
#[allow(clippy::too_many_arguments)]
pub fn pack_chw_into(
    bgr: &[u8],
    width: usize,
    height: usize,
    stride: usize,
    norm: &Normalize,
    dst: &mut [f32],
    dst_w: usize,
    dst_h: usize,
    left: usize,
    top: usize,
) {
    let plane = dst_w * dst_h;
    assert!(dst.len() >= 3 * plane && left + width <= dst_w && top + height <= dst_h);
    // Source channel index (in BGR) for each model channel.
    let src_ch = match norm.color {
        Color::Rgb => [2, 1, 0],
        Color::Bgr => [0, 1, 2],
    };
    // A lookup table per channel: 256 values instead of a multiply-add per sample.
    let lut: [[f32; 256]; 3] = std::array::from_fn(|c| {
        std::array::from_fn(|p| (p as f32 / 255.0 - norm.mean[c]) / norm.std[c])
    });
    let (d0, rest) = dst.split_at_mut(plane);
    let (d1, d2) = rest.split_at_mut(plane);
    for y in 0..height {
        let row = &bgr[y * stride..y * stride + width * 3];
        let o = (top + y) * dst_w + left;
        let (r0, r1, r2) = (
            &mut d0[o..o + width],
            &mut d1[o..o + width],
            &mut d2[o..o + width],
        );
        for (x, px) in row.chunks_exact(3).enumerate() {
            r0[x] = lut[0][px[src_ch[0]] as usize];
            r1[x] = lut[1][px[src_ch[1]] as usize];
            r2[x] = lut[2][px[src_ch[2]] as usize];
        }
    }
}

/// A rectangle of a canvas, in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rect {
    /// First column.
    pub left: usize,
    /// First row.
    pub top: usize,
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
}

/// Sets every value of a planar `3 × dst_h × dst_w` canvas outside `inner` to its channel's
/// `value` (the letterbox padding), and leaves `inner` as it is: only the border is written.
pub fn fill_outside(dst: &mut [f32], dst_w: usize, dst_h: usize, inner: Rect, value: [f32; 3]) {
    let plane = dst_w * dst_h;
    assert!(
        dst.len() >= 3 * plane
            && inner.left + inner.width <= dst_w
            && inner.top + inner.height <= dst_h
    );
    for (c, v) in value.iter().enumerate() {
        let p = &mut dst[c * plane..(c + 1) * plane];
        p[..inner.top * dst_w].fill(*v);
        p[(inner.top + inner.height) * dst_w..].fill(*v);
        for y in inner.top..inner.top + inner.height {
            let row = &mut p[y * dst_w..(y + 1) * dst_w];
            row[..inner.left].fill(*v);
            row[inner.left + inner.width..].fill(*v);
        }
    }
}

/// The normalised value of an 8-bit level in each model channel (for padding).
pub fn normalised_level(level: u8, norm: &Normalize) -> [f32; 3] {
    std::array::from_fn(|c| (level as f32 / 255.0 - norm.mean[c]) / norm.std[c])
}

/// One output tensor, owned: its shape and its values in row-major order.
pub type Output = (Vec<usize>, Vec<f32>);

/// Runs `model` on one float input and returns the named outputs as owned arrays (shape, data).
pub fn run(
    model: &mut Model,
    input: &str,
    shape: [usize; 4],
    data: &[f32],
    outputs: &[&str],
) -> Result<Vec<Output>, Error> {
    let err = |source: ort::Error| Error::Run {
        model: model.name.clone(),
        source,
    };
    let tensor = ort::value::TensorRef::from_array_view((shape, data)).map_err(err)?;
    let result = model
        .session
        .run(ort::inputs![input => tensor])
        .map_err(err)?;
    let mut out = Vec::with_capacity(outputs.len());
    for name in outputs {
        let value = result.get(*name).ok_or_else(|| Error::OutputShape {
            model: model.name.clone(),
            tensor: name.to_string(),
            got: vec![],
            expected: "an output of this name".into(),
        })?;
        let arr = value
            .try_extract_array::<f32>()
            .map_err(|source| Error::Run {
                model: model.name.clone(),
                source,
            })?;
        out.push((arr.shape().to_vec(), arr.iter().copied().collect()));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pack_chw_orders_and_normalises_channels() {
        // 2x1 image, BGR: pixel 0 = (b=10, g=20, r=30), pixel 1 = (b=255, g=0, r=51)
        let bgr = [10u8, 20, 30, 255, 0, 51];
        let norm = Normalize {
            color: Color::Rgb,
            mean: [0.0; 3],
            std: [1.0; 3],
        };
        let mut out = [0f32; 6];
        pack_chw(&bgr, 2, 1, 6, &norm, &mut out);
        let want = [
            30.0 / 255.0,
            51.0 / 255.0,
            20.0 / 255.0,
            0.0,
            10.0 / 255.0,
            1.0,
        ];
        for (a, b) in out.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{out:?}");
        }
        let norm = Normalize {
            color: Color::Bgr,
            mean: [0.5, 0.0, 0.0],
            std: [0.5, 1.0, 1.0],
        };
        pack_chw(&bgr, 2, 1, 6, &norm, &mut out);
        assert!((out[0] - (10.0 / 255.0 - 0.5) / 0.5).abs() < 1e-6);
        assert!((out[1] - (255.0 / 255.0 - 0.5) / 0.5).abs() < 1e-6);
        assert!((out[4] - 30.0 / 255.0).abs() < 1e-6);
    }

    #[test]
    fn pack_chw_honours_row_stride() {
        // 1x2 image whose rows are padded to 4 bytes.
        let bgr = [1u8, 2, 3, 99, 4, 5, 6, 99];
        let norm = Normalize {
            color: Color::Bgr,
            mean: [0.0; 3],
            std: [1.0 / 255.0; 3],
        };
        let mut out = [0f32; 6];
        pack_chw(&bgr, 1, 2, 4, &norm, &mut out);
        assert_eq!(out, [1.0, 4.0, 2.0, 5.0, 3.0, 6.0]);
    }

    #[test]
    fn pack_into_a_canvas_leaves_the_padding_alone() {
        let bgr = [0u8, 0, 255]; // one red pixel
        let norm = Normalize {
            color: Color::Rgb,
            mean: [0.0; 3],
            std: [1.0; 3],
        };
        let mut out = vec![-1f32; 3 * 4];
        pack_chw_into(&bgr, 1, 1, 3, &norm, &mut out, 2, 2, 1, 1);
        assert_eq!(
            out,
            [
                -1.0, -1.0, -1.0, 1.0, -1.0, -1.0, -1.0, 0.0, -1.0, -1.0, -1.0, 0.0
            ]
        );
        assert_eq!(
            normalised_level(
                51,
                &Normalize {
                    color: Color::Rgb,
                    mean: [0.1; 3],
                    std: [0.5; 3]
                }
            ),
            [0.2; 3]
        );
    }

    #[test]
    fn fill_outside_writes_the_border_only() {
        // A 4x3 canvas, inner 2x1 at (1, 1): 10 border values per plane.
        let mut out = vec![0f32; 3 * 12];
        let inner = Rect {
            left: 1,
            top: 1,
            width: 2,
            height: 1,
        };
        fill_outside(&mut out, 4, 3, inner, [1.0, 2.0, 3.0]);
        for c in 0..3 {
            let plane = &out[c * 12..(c + 1) * 12];
            let v = (c + 1) as f32;
            #[rustfmt::skip]
            let want = [v, v, v, v,
                        v, 0.0, 0.0, v,
                        v, v, v, v];
            assert_eq!(plane, want, "plane {c}");
        }
        // An inner rectangle that is the whole canvas leaves it untouched.
        let mut out = vec![7f32; 3 * 4];
        let whole = Rect {
            left: 0,
            top: 0,
            width: 2,
            height: 2,
        };
        fill_outside(&mut out, 2, 2, whole, [0.0; 3]);
        assert!(out.iter().all(|&x| x == 7.0));
    }

    #[test]
    fn declared_shapes_print_readably() {
        let d = Declared(vec![Dim::Any, Dim::Fixed(3), Dim::Fixed(640)]);
        assert_eq!(d.to_string(), "[batch, 3, 640]");
        assert_eq!(show_model_shape(&[-1, 56, 8400]), "[?, 56, 8400]");
    }
}

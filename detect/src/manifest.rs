//! The detector's model manifest (TOML), as documented in `manifests/README.md`.

use crate::detector::Error;
use runtime::{Color, Normalize};
use serde::{Deserialize, Serialize};

/// Output layouts the detector understands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
pub enum DetectorFormat {
    /// Ultralytics YOLOv8/YOLO11-pose export: `[B, 56, A]`, rows cx, cy, w, h, score, 17 × (x, y, score).
    #[serde(rename = "yolo-pose")]
    YoloPose,
}

/// A detector manifest.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct DetectorManifest {
    /// Must be `"detector"`.
    pub kind: String,
    /// The output layout.
    pub format: DetectorFormat,
    /// Path of the ONNX file, relative to the manifest.
    pub model: String,
    /// A synthetic stand-in (`scripts/make_demo.py`'s demo models), not a trained model:
    /// builds that use one say so in their manifest and in every summary.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub synthetic: bool,
    /// The input tensor.
    pub input: DetectorInput,
    /// The output tensor.
    pub output: DetectorOutput,
}

/// The detector's input tensor.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct DetectorInput {
    /// Tensor name.
    pub name: String,
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Channel order.
    pub color: Color,
    /// Per-channel mean on the [0, 1] scale (YOLO: 0).
    #[serde(default = "zeros")]
    pub mean: [f32; 3],
    /// Per-channel std on the [0, 1] scale (YOLO: 1).
    #[serde(default = "ones")]
    pub std: [f32; 3],
    /// Letterbox pad value (YOLO: 114).
    #[serde(default = "default_pad")]
    pub pad: u8,
}

/// The detector's output tensor.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct DetectorOutput {
    /// Tensor name.
    pub name: String,
}

fn zeros() -> [f32; 3] {
    [0.0; 3]
}
fn ones() -> [f32; 3] {
    [1.0; 3]
}
fn default_pad() -> u8 {
    114
}

impl DetectorManifest {
    /// Checks what serde cannot: the kind, positive sizes, non-zero std.
    pub fn validate(&self) -> Result<(), Error> {
        if self.kind != "detector" {
            return Err(Error::Manifest(format!(
                "kind is \"{}\", expected \"detector\"",
                self.kind
            )));
        }
        if self.input.width == 0 || self.input.height == 0 {
            return Err(Error::Manifest(
                "input width and height must be positive".into(),
            ));
        }
        if self.input.std.iter().any(|s| *s == 0.0 || !s.is_finite()) {
            return Err(Error::Manifest(
                "input std must be finite and non-zero".into(),
            ));
        }
        if self.input.mean.iter().any(|m| !m.is_finite()) {
            return Err(Error::Manifest("input mean must be finite".into()));
        }
        Ok(())
    }

    /// The input normalisation.
    pub fn normalize(&self) -> Normalize {
        Normalize {
            color: self.input.color,
            mean: self.input.mean,
            std: self.input.std,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_a_yolo_manifest_with_defaults() {
        let m: DetectorManifest = toml::from_str(
            r#"
kind = "detector"
format = "yolo-pose"
model = "yolo11n-pose.onnx"
[input]
name = "images"
width = 640
height = 640
color = "rgb"
[output]
name = "output0"
"#,
        )
        .expect("parses");
        assert_eq!(m.format, DetectorFormat::YoloPose);
        assert_eq!(m.input.pad, 114);
        assert_eq!(m.input.std, [1.0; 3]);
        m.validate().expect("valid");
    }

    #[test]
    fn rejects_unknown_keys_and_wrong_kind() {
        let bad = toml::from_str::<DetectorManifest>(
            "kind = \"detector\"\nformat = \"yolo-pose\"\nmodel = \"m\"\nthreshold = 1\n[input]\nname=\"i\"\nwidth=1\nheight=1\ncolor=\"rgb\"\n[output]\nname=\"o\"\n",
        );
        assert!(
            bad.expect_err("must fail")
                .to_string()
                .contains("threshold")
        );
        let m: DetectorManifest = toml::from_str(
            "kind = \"lifter\"\nformat = \"yolo-pose\"\nmodel = \"m\"\n[input]\nname=\"i\"\nwidth=1\nheight=1\ncolor=\"rgb\"\n[output]\nname=\"o\"\n",
        )
        .expect("parses");
        assert!(
            m.validate()
                .expect_err("must fail")
                .to_string()
                .contains("expected \"detector\"")
        );
    }
}

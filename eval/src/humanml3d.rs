//! The user's HumanML3D folder as the evaluation loader (`Text2MotionDatasetV2`) reads it:
//! `{split}.txt` (one clip id per line), `texts/{id}.txt` (`caption#tagged tokens#from#to` per
//! line) and `new_joint_vecs/{id}.npy` (`[T, 263]` features). A clip of fewer than 40 or 200
//! and more frames is left out; a text line with a sub-range (`from`/`to` in seconds, not both
//! 0) becomes an example of its own over frames `[int(from·20), int(to·20))`, left out when that
//! is under 40 or 200 and more frames; the other lines are the clip's own captions.
//!
//! Unlike the original, which skips a clip whose files it cannot read, a missing or malformed
//! file is an error naming it: an evaluation over fewer clips than the split names is not the
//! published protocol. Paths never leave the folder (ids with `..` or `/` are refused).

use std::path::Path;

use crate::weights::npy_f32;
use crate::{Error, FEATURES};

/// Shortest clip or sub-range kept (`min_motion_len` for t2m).
pub(crate) const MIN_LEN: usize = 40;
/// Clips and sub-ranges of this many frames or more are left out.
pub(crate) const MAX_LEN: usize = 200;
/// Frames per second of HumanML3D's features.
pub const FPS: f64 = 20.0;
const MAX_TEXT_BYTES: u64 = 1 << 20;
const MAX_SPLIT_BYTES: u64 = 16 << 20;
const MAX_NPY_BYTES: u64 = 64 << 20;

/// One line of `texts/{id}.txt`.
#[derive(Debug, Clone, PartialEq)]
pub struct TextLine {
    /// Its 0-based line number in the file.
    pub line: usize,
    /// The caption.
    pub caption: String,
    /// The tagged tokens (`word/TAG`).
    pub tokens: Vec<String>,
    /// Start of its sub-range in seconds (0 with `to` 0: the whole clip).
    pub from: f64,
    /// End of its sub-range in seconds.
    pub to: f64,
}

/// An example of the loader: a clip (or a sub-range of one) and its captions.
#[derive(Debug, Clone)]
pub struct Example {
    /// The clip id.
    pub id: String,
    /// The text line of a sub-range example; `None` for the whole clip.
    pub line: Option<usize>,
    /// The clip's `[T, 263]` features, row-major, unnormalised, shared by every example of the
    /// clip: a caption's sub-range costs no copy of them.
    pub clip: std::sync::Arc<[f32]>,
    /// This example's frames of `clip`.
    pub frames: std::ops::Range<usize>,
    /// Frames.
    pub len: usize,
    /// Its captions (one for a sub-range example).
    pub texts: Vec<TextLine>,
}

impl Example {
    /// Its `[len, 263]` features: its frames of the clip.
    pub fn features(&self) -> &[f32] {
        &self.clip[self.frames.start * FEATURES..self.frames.end * FEATURES]
    }

    /// `<id>` for a whole clip, `<id>#<line>` for a sub-range example: how `--motions` files and
    /// `--embeddings` keys name it.
    pub fn name(&self) -> String {
        match self.line {
            None => self.id.clone(),
            Some(l) => format!("{}#{l}", self.id),
        }
    }
}

/// What the loader's rules left out, by reason.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct Left {
    /// Clips under 40 or at least 200 frames.
    pub clips_out_of_range: usize,
    /// Sub-range lines under 40 or at least 200 frames.
    pub ranges_out_of_range: usize,
    /// Clips all of whose lines are sub-ranges (only those become examples).
    pub clips_without_whole_captions: usize,
}

/// `path` as the functions here take a folder: its real path (links resolved), which must be a
/// folder; what the reads are confined to.
pub fn folder(path: &Path, what: &str) -> Result<std::path::PathBuf, Error> {
    let real = path.canonicalize().map_err(|e| Error::Read {
        path: path.to_path_buf(),
        detail: format!("{what}: {e}"),
        io: e.kind() != std::io::ErrorKind::NotFound,
    })?;
    if !real.is_dir() {
        return Err(Error::invalid(path, format!("{what} is not a folder")));
    }
    Ok(real)
}

fn read(root: &Path, rel: &str, what: &str, max: u64) -> Result<Vec<u8>, Error> {
    dataset::paths::read_inside(root, rel, what, max).map_err(|p| Error::Read {
        path: root.join(rel),
        detail: p.detail().to_string(),
        io: false,
    })
}

fn checked_id(root: &Path, split: &Path, id: &str) -> Result<(), Error> {
    if id.is_empty() || id.contains('/') || id.contains('\\') || id == "." || id == ".." {
        return Err(Error::invalid(
            split,
            format!("`{id}` is not a clip id (in {})", root.display()),
        ));
    }
    Ok(())
}

/// The clip ids of `{split}.txt` (blank lines ignored); `root` from [`folder`], as for every
/// function here.
pub fn split_ids(root: &Path, split: &str) -> Result<Vec<String>, Error> {
    let rel = format!("{split}.txt");
    let path = root.join(&rel);
    let bytes = read(root, &rel, "HumanML3D folder", MAX_SPLIT_BYTES)?;
    let text = String::from_utf8(bytes).map_err(|_| Error::invalid(&path, "not UTF-8"))?;
    let ids: Vec<String> = text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .map(str::to_string)
        .collect();
    let mut seen = std::collections::HashMap::new();
    for (n, id) in ids.iter().enumerate() {
        checked_id(root, &path, id)?;
        if let Some(first) = seen.insert(id.as_str(), n) {
            // HumanML3D's splits name each clip once; a repeat would be evaluated twice.
            return Err(Error::invalid(
                &path,
                format!(
                    "names clip {id} twice (clips {} and {} of the split)",
                    first + 1,
                    n + 1
                ),
            ));
        }
    }
    if ids.is_empty() {
        return Err(Error::invalid(&path, "names no clip"));
    }
    Ok(ids)
}

/// The lines of `texts/{id}.txt`.
pub fn texts(root: &Path, id: &str) -> Result<Vec<TextLine>, Error> {
    let rel = format!("texts/{id}.txt");
    let path = root.join(&rel);
    let bytes = read(root, &rel, "HumanML3D folder", MAX_TEXT_BYTES)?;
    let text = String::from_utf8(bytes).map_err(|_| Error::invalid(&path, "not UTF-8"))?;
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let bad = |d: &str| Error::invalid(&path, format!("line {}: {d}", n + 1));
        let f: Vec<&str> = line.split('#').collect();
        if f.len() < 4 {
            return Err(bad("not `caption#tokens#from#to`"));
        }
        let tag = |s: &str| -> Result<f64, Error> {
            let v: f64 = s
                .trim()
                .parse()
                .map_err(|_| bad(&format!("`{s}` is not a number")))?;
            Ok(if v.is_nan() { 0.0 } else { v })
        };
        out.push(TextLine {
            line: n,
            caption: f[0].to_string(),
            tokens: f[1].split(' ').map(str::to_string).collect(),
            from: tag(f[2])?,
            to: tag(f[3])?,
        });
    }
    if out.is_empty() {
        return Err(Error::invalid(&path, "holds no caption"));
    }
    Ok(out)
}

/// `[T, 263]` features of an `.npy` (f32 or f64), as (frames, values).
pub fn features_of(path: &Path, bytes: &[u8]) -> Result<(usize, Vec<f32>), Error> {
    let (shape, v) = npy_f32(path, bytes)?;
    match shape[..] {
        [t, FEATURES] => Ok((t, v)),
        _ => Err(Error::invalid(
            path,
            format!("shape {shape:?}, expected [frames, {FEATURES}]"),
        )),
    }
}

/// `new_joint_vecs/{id}.npy`.
pub fn features(root: &Path, id: &str) -> Result<(usize, Vec<f32>), Error> {
    let rel = format!("new_joint_vecs/{id}.npy");
    let bytes = read(root, &rel, "HumanML3D folder", MAX_NPY_BYTES)?;
    features_of(&root.join(rel), &bytes)
}

/// `Text2MotionDatasetV2`'s examples of the clips `ids`, in the order it builds them, and what
/// its rules left out.
pub fn examples(root: &Path, ids: &[String]) -> Result<(Vec<Example>, Left), Error> {
    let mut out = Vec::new();
    let mut left = Left::default();
    let in_range = |n: usize| (MIN_LEN..MAX_LEN).contains(&n);
    for id in ids {
        let (len, feats) = features(root, id)?;
        let feats: std::sync::Arc<[f32]> = feats.into();
        let lines = texts(root, id)?;
        if !in_range(len) {
            left.clips_out_of_range += 1;
            continue;
        }
        let mut whole = Vec::new();
        for t in lines {
            if t.from == 0.0 && t.to == 0.0 {
                whole.push(t);
                continue;
            }
            // Python's slice of motion[int(from·20) : int(to·20)], clamped to the clip.
            let clamp = |s: f64| ((s * FPS).trunc().max(0.0) as usize).min(len);
            let (a, b) = (clamp(t.from), clamp(t.to));
            let n = b.saturating_sub(a);
            if !in_range(n) {
                left.ranges_out_of_range += 1;
                continue;
            }
            out.push(Example {
                id: id.clone(),
                line: Some(t.line),
                clip: feats.clone(),
                frames: a..b,
                len: n,
                texts: vec![t],
            });
        }
        if whole.is_empty() {
            left.clips_without_whole_captions += 1;
        } else {
            out.push(Example {
                id: id.clone(),
                line: None,
                clip: feats,
                frames: 0..len,
                len,
                texts: whole,
            });
        }
    }
    Ok((out, left))
}

/// A motion file another model wrote: 263-d features, or 22 joint positions per frame in
/// HumanML3D's frame (y up), as MDM, MoMask and T2M-GPT save them.
#[derive(Debug, Clone)]
pub enum Given {
    /// `[T, 263]` unnormalised features.
    Features(Vec<f32>),
    /// `[T, 22, 3]` joint positions.
    Joints(Vec<crate::features::Frame>),
}

/// Reads a `.npy` of `[T, 263]` features or `[T, 22, 3]` joints (f32 or f64).
pub fn given(path: &Path, bytes: &[u8]) -> Result<Given, Error> {
    let (shape, v) = npy_f32(path, bytes)?;
    match shape[..] {
        [_, FEATURES] => Ok(Given::Features(v)),
        [_, crate::features::JOINTS, 3] => Ok(Given::Joints(
            v.chunks_exact(crate::features::JOINTS * 3)
                .map(|c| {
                    std::array::from_fn(|j| [c[j * 3], c[j * 3 + 1], c[j * 3 + 2]].map(f64::from))
                })
                .collect(),
        )),
        _ => Err(Error::invalid(
            path,
            format!(
                "shape {shape:?}, expected [frames, {FEATURES}] features or [frames, 22, 3] joints"
            ),
        )),
    }
}

/// The target skeleton of the feature conversion: the bone lengths of the first frame of a
/// joints file (`[T, 22, 3]` or `[22, 3]`, e.g. any of HumanML3D's `new_joints/*.npy`, which all
/// carry the target skeleton).
pub fn target_skeleton(path: &Path, bytes: &[u8]) -> Result<crate::features::Frame, Error> {
    let (shape, v) = npy_f32(path, bytes)?;
    let n = crate::features::JOINTS * 3;
    let ok = matches!(shape[..], [_, 22, 3] | [22, 3]) && v.len() >= n;
    if !ok {
        return Err(Error::invalid(
            path,
            format!("shape {shape:?}, expected [frames, 22, 3] joints"),
        ));
    }
    let frame: crate::features::Frame =
        std::array::from_fn(|j| [v[j * 3], v[j * 3 + 1], v[j * 3 + 2]].map(f64::from));
    Ok(crate::features::offsets(&frame))
}

/// `new_joints/{id}.npy`'s target skeleton (see [`target_skeleton`]).
pub fn target_of(root: &Path, id: &str) -> Result<crate::features::Frame, Error> {
    let rel = format!("new_joints/{id}.npy");
    let bytes = read(root, &rel, "HumanML3D folder", MAX_NPY_BYTES)?;
    target_skeleton(&root.join(rel), &bytes)
}

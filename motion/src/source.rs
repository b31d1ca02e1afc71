//! Reading one motion source into SMPL frames: a GTA-Human sequence converted to `.npz` (AMASS's
//! own files are [`crate::amass`]'s) (`global_orient` [n, 3], `body_pose` [n, 69], `transl` [n, 3],
//! `betas` [n, 10]) by `scripts/gta_to_npz.py`.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::Path;

use dataset::npz::NpyArray;
use pose::JOINTS;
use pose::frame::SmplFrame;

/// The most bytes one source file may hold uncompressed (an AMASS file is tens of MB).
pub(crate) const MAX_SOURCE_BYTES: u64 = 1 << 30;

/// A motion as its source stores it.
#[derive(Debug, Clone, PartialEq)]
pub struct Source {
    /// Frames per second of `frames`.
    pub fps: f64,
    /// The frames.
    pub frames: Vec<SmplFrame>,
    /// The first 10 shape coefficients.
    pub betas: [f32; 10],
    /// `male`, `female`, `neutral` (decoded whether stored as str or bytes), if recorded.
    pub gender: Option<String>,
}

pub(crate) fn need<'a>(
    a: &'a BTreeMap<String, NpyArray>,
    keys: &[&'a str],
) -> Result<(&'a str, &'a NpyArray), String> {
    keys.iter()
        .find_map(|k| a.get(*k).map(|v| (*k, v)))
        .ok_or_else(|| format!("no array `{}`", keys.join("` or `")))
}

pub(crate) fn matrix<'a>(
    a: &'a NpyArray,
    name: &str,
    min_cols: usize,
) -> Result<(usize, usize, std::borrow::Cow<'a, [f64]>), String> {
    let v = a
        .to_f64()
        .ok_or_else(|| format!("`{name}` is not numeric"))?;
    match a.shape.as_slice() {
        [t, c] if *c >= min_cols => Ok((*t, *c, v)),
        s => Err(format!(
            "`{name}` has shape {s:?}, expected [frames, ≥{min_cols}]"
        )),
    }
}

pub(crate) fn first10(v: &[f64]) -> Result<[f32; 10], String> {
    if v.len() < 10 {
        return Err(format!(
            "`betas` has {} values, expected at least 10",
            v.len()
        ));
    }
    Ok(std::array::from_fn(|k| v[k] as f32))
}

pub(crate) fn check_finite(frames: &[SmplFrame]) -> Result<(), String> {
    for (i, f) in frames.iter().enumerate() {
        let all = f.root.iter().chain(f.body.iter().flatten()).chain(&f.trans);
        if all.clone().any(|v| !v.is_finite()) {
            return Err(format!("frame {i} holds NaN or infinity"));
        }
    }
    Ok(())
}

/// Reads a GTA-Human sequence converted to `.npz`, opened as `file`; `fps` is its capture rate (not recorded in
/// the files).
pub(crate) fn read_gta(file: File, path: &Path, fps: f64) -> Result<Source, String> {
    let a = dataset::npz::read_file(file, path, MAX_SOURCE_BYTES)
        .map_err(|e| dataset::error_chain(&e))?;
    let (_, go) = need(&a, &["global_orient"])?;
    let (t, gc, go) = matrix(go, "global_orient", 3)?;
    let (_, bp) = need(&a, &["body_pose"])?;
    let (bt, bc, bp) = matrix(bp, "body_pose", 3 * (JOINTS - 1))?;
    let (_, tr) = need(&a, &["transl"])?;
    let (tt, tc, tr) = matrix(tr, "transl", 3)?;
    if bt != t || tt != t {
        return Err(format!(
            "`global_orient` has {t} frames, `body_pose` {bt}, `transl` {tt}"
        ));
    }
    let (_, betas) = need(&a, &["betas"])?;
    let betas = first10(&betas.to_f64().ok_or("`betas` is not numeric")?)?;
    let frames: Vec<SmplFrame> = (0..t)
        .map(|i| SmplFrame {
            root: [go[i * gc], go[i * gc + 1], go[i * gc + 2]],
            body: std::array::from_fn(|j| {
                let b = &bp[i * bc + 3 * j..i * bc + 3 * j + 3];
                [b[0], b[1], b[2]]
            }),
            trans: [tr[i * tc], tr[i * tc + 1], tr[i * tc + 2]],
        })
        .collect();
    check_finite(&frames)?;
    Ok(Source {
        fps,
        frames,
        betas,
        gender: None,
    })
}

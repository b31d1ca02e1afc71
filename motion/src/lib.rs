//! Stage 2's data: `tpp motion import` turns the public downloads — AMASS `.npz` files,
//! HumanML3D's `index.csv`, texts and splits, and optionally GTA-Human sequences — into motion
//! shards in the training frame ([`pose::frame`]), each text clip doubled by its mirror image.
//!
//! [`run_import`] reads as its stages: read `index.csv` → for each row, in parallel chunks, load
//! its AMASS source, select the clip exactly as HumanML3D does ([`humanml3d`]), convert the
//! frames to the training frame, cut one example per caption range ([`text`]), normalise each
//! (root at x = z = 0, facing +z), and add its mirror (HumanML3D's `M` text when shipped, else
//! whole-word left ↔ right) → GTA-Human sequences, resampled to 20 fps, without captions →
//! shards in index order, `rejected.parquet`, `manifest.json` last.
//!
//! Bad input never stops an import: every `index.csv` row becomes examples or a recorded
//! [`Reason`]. This crate draws no progress bar (a callback reports progress), reads no
//! images and knows nothing of training.

pub mod humanml3d;
pub mod resample;
pub mod source;
pub mod text;

use std::path::{Path, PathBuf};
use std::time::Instant;

use dataset::motion::{MotionRecord, MotionReject, encode_motion_rejected, encode_motion_shard};
use dataset::{FileInfo, MotionManifest};
use pose::Pose;
use pose::frame::{Frame, mirror, normalize_motion, smpl_to_pose};
use rayon::prelude::*;
use sha2::{Digest, Sha256};

use humanml3d::IndexRow;
use text::Caption;

/// Why an `index.csv` row, an example or a text line did not become (part of) an example.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Reason {
    /// The `index.csv` record cannot be read.
    BadIndexRow,
    /// The source has no SMPL parameters (HumanAct12 ships joint positions only).
    NoSmpl,
    /// The AMASS file (or its dataset folder) is not in `--amass`.
    MissingSource,
    /// The source file cannot be read, lacks an array, or holds NaN.
    UnreadableSource,
    /// The source runs at under 20 fps (HumanML3D's stride would be 0).
    LowFrameRate,
    /// `start_frame:end_frame` lies outside the trimmed, down-sampled clip.
    BadFrameRange,
    /// `source_path` or `new_name` names a file outside its folder: absolute, `..` out of it,
    /// or a symbolic link that leads out (nothing outside the input folders is read).
    BadPath,
    /// No `texts/<name>.txt`.
    MissingText,
    /// The text file cannot be used: not UTF-8, larger than 1 MiB, not a regular file, or a
    /// read error.
    BadText,
    /// A text line that is not `caption#tokens#start#end` (the other lines are used).
    BadTextLine,
    /// No usable caption line.
    NoCaption,
    /// Fewer frames than the minimum (40 at 20 fps).
    TooShort,
    /// At least the maximum of frames (200 at 20 fps).
    TooLong,
}

impl Reason {
    /// Every reason, in a fixed order.
    pub const ALL: [Reason; 13] = [
        Reason::BadIndexRow,
        Reason::NoSmpl,
        Reason::BadPath,
        Reason::MissingSource,
        Reason::UnreadableSource,
        Reason::LowFrameRate,
        Reason::BadFrameRange,
        Reason::MissingText,
        Reason::BadText,
        Reason::BadTextLine,
        Reason::NoCaption,
        Reason::TooShort,
        Reason::TooLong,
    ];

    /// The code written to `rejected.parquet` and the manifest.
    pub fn as_str(self) -> &'static str {
        match self {
            Reason::BadIndexRow => "bad_index_row",
            Reason::NoSmpl => "no_smpl",
            Reason::MissingSource => "missing_source",
            Reason::UnreadableSource => "unreadable_source",
            Reason::LowFrameRate => "low_frame_rate",
            Reason::BadFrameRange => "bad_frame_range",
            Reason::BadPath => "bad_path",
            Reason::MissingText => "missing_text",
            Reason::BadText => "bad_text",
            Reason::BadTextLine => "bad_text_line",
            Reason::NoCaption => "no_caption",
            Reason::TooShort => "too_short",
            Reason::TooLong => "too_long",
        }
    }
}

/// Errors that stop an import (bad rows never do).
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A problem the user can fix: a missing folder, a bad setting, an output folder in use.
    #[error("{0}")]
    User(String),
    /// A file-system operation failed.
    #[error("failed to {op} {path}")]
    Io {
        /// What was being done.
        op: &'static str,
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// Writing a shard or a manifest failed.
    #[error(transparent)]
    Dataset(#[from] dataset::Error),
}

impl Error {
    /// Whether the user can fix it (exit code 1), rather than a failure while running.
    pub fn is_user(&self) -> bool {
        match self {
            Error::User(_) => true,
            Error::Io { .. } => false,
            Error::Dataset(e) => e.is_bad_input(),
        }
    }
}

type Result<T, E = Error> = std::result::Result<T, E>;

fn io<'a>(op: &'static str, path: &'a Path) -> impl FnOnce(std::io::Error) -> Error + 'a {
    move |source| Error::Io {
        op,
        path: path.to_path_buf(),
        source,
    }
}

/// What an import needs. Defaults are the named constants.
#[derive(Debug, Clone)]
pub struct ImportConfig {
    /// The AMASS root (one folder per dataset: `KIT/`, `CMU/`, ...; SMPL+H G files).
    pub amass: PathBuf,
    /// The HumanML3D folder (`index.csv`, `texts/`, `train.txt`, `val.txt`, `test.txt`).
    pub humanml3d: PathBuf,
    /// GTA-Human sequences converted to `.npz` (`scripts/gta_to_npz.py`), if any.
    pub gta: Option<PathBuf>,
    /// GTA-Human's capture rate (not documented by its authors).
    pub gta_fps: f64,
    /// The output folder.
    pub out: PathBuf,
    /// Examples per shard.
    pub shard_rows: usize,
    /// zstd level.
    pub zstd_level: i32,
}

impl ImportConfig {
    /// Default examples per shard.
    pub const SHARD_ROWS: usize = 1000;
    /// Default zstd level.
    pub const ZSTD_LEVEL: i32 = 3;
    /// Default GTA-Human rate: the rate its own visualiser plays sequences at (the capture
    /// rate is not documented).
    pub const GTA_FPS: f64 = 15.0;
    /// `index.csv` rows processed at once (bounds memory: a few hundred examples).
    pub const CHUNK: usize = 64;

    fn validate(&self) -> Result<()> {
        if !(self.gta_fps.is_finite() && self.gta_fps > 0.0 && self.gta_fps <= 1000.0) {
            return Err(Error::User(format!(
                "--gta-fps {} must be a frame rate in (0, 1000]",
                self.gta_fps
            )));
        }
        if self.shard_rows == 0 {
            return Err(Error::User("--shard-rows must be at least 1".into()));
        }
        if !(1..=22).contains(&self.zstd_level) {
            return Err(Error::User(format!(
                "--zstd-level {} must be in 1..=22",
                self.zstd_level
            )));
        }
        for (flag, dir) in [
            ("--amass", Some(&self.amass)),
            ("--humanml3d", Some(&self.humanml3d)),
            ("--gta", self.gta.as_ref()),
        ] {
            if let Some(d) = dir
                && !d.is_dir()
            {
                return Err(Error::User(format!(
                    "{flag} {} is not a folder",
                    d.display()
                )));
            }
        }
        if !self.humanml3d.join("index.csv").is_file() {
            return Err(Error::User(format!(
                "--humanml3d {} has no index.csv (it is in the HumanML3D repository)",
                self.humanml3d.display()
            )));
        }
        Ok(())
    }
}

/// How far an import is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Progress {
    /// Sources done (`index.csv` rows, then GTA-Human files).
    pub done: u64,
    /// Sources in all.
    pub total: u64,
    /// Examples written so far.
    pub examples: u64,
}

/// What an import did (`--json` on stdout, and the manifest's `counts`).
pub use dataset::MotionCounts as Counts;

/// The summary of an import.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Summary {
    /// The output folder.
    pub out: PathBuf,
    /// The counts.
    pub counts: Counts,
    /// Shards written.
    pub shards: usize,
    /// Wall time, seconds.
    pub elapsed_s: f64,
    /// Peak resident memory, MiB (Linux; 0 where unknown).
    pub peak_rss_mib: f64,
}

/// What one source gave.
#[derive(Default)]
struct Outcome {
    examples: Vec<MotionRecord>,
    rejects: Vec<(Reason, MotionReject)>,
    /// Whether the row counts as imported.
    imported: bool,
}

/// A source file's problem, naming the file once.
fn with_path(file: &Path, e: String) -> String {
    let name = file.display().to_string();
    if e.contains(&name) {
        e
    } else {
        format!("{name}: {e}")
    }
}

fn reject(
    row: &IndexRow,
    key: &str,
    reason: Reason,
    detail: impl Into<String>,
) -> (Reason, MotionReject) {
    (
        reason,
        MotionReject {
            row: row.row as i64,
            key: key.to_string(),
            source: row.source_path.clone(),
            reason: reason.as_str().to_string(),
            detail: detail.into(),
        },
    )
}

/// The captions of one example: (key suffix, frame range in the clip, lines).
struct Group<'a> {
    range: Option<String>,
    from: usize,
    to: usize,
    lines: Vec<&'a Caption>,
}

/// Groups caption lines by range: the whole clip first, then each sub-range in order of first
/// appearance (HumanML3D's loader: `motion[int(f*20):int(t*20)]`, a separate example).
fn groups(lines: &[Caption], clip: usize) -> Vec<Group<'_>> {
    let mut out: Vec<Group<'_>> = Vec::new();
    for c in lines {
        let (range, from, to) = if c.whole() {
            (None, 0, clip)
        } else {
            let f = (c.start * humanml3d::FPS) as usize;
            let t = ((c.end * humanml3d::FPS) as usize).min(clip);
            (Some(c.range.clone()), f.min(clip), t)
        };
        match out.iter_mut().find(|g| g.range == range) {
            Some(g) => g.lines.push(c),
            None => out.push(Group {
                range,
                from,
                to,
                lines: vec![c],
            }),
        }
    }
    out.sort_by_key(|g| g.range.is_some());
    out
}

/// Builds the examples of one clip (already in the training frame) from its caption lines.
#[allow(clippy::too_many_arguments)]
fn examples_of(
    row: &IndexRow,
    clip: &[Pose],
    lines: &[Caption],
    mirrored: bool,
    split: &str,
    fps: f32,
    betas: [f32; 10],
    out: &mut Outcome,
) {
    let base = if mirrored {
        format!("M{}", row.name)
    } else {
        row.name.clone()
    };
    for g in groups(lines, clip.len()) {
        let key = match &g.range {
            None => base.clone(),
            Some(r) => format!("{base}@{r}"),
        };
        let n = g.to.saturating_sub(g.from);
        if n < humanml3d::MIN_FRAMES {
            out.rejects.push(reject(
                row,
                &key,
                Reason::TooShort,
                format!("{n} frames, fewer than {}", humanml3d::MIN_FRAMES),
            ));
            continue;
        }
        if n >= humanml3d::MAX_FRAMES {
            out.rejects.push(reject(
                row,
                &key,
                Reason::TooLong,
                format!("{n} frames, at least {}", humanml3d::MAX_FRAMES),
            ));
            continue;
        }
        let mut frames = clip[g.from..g.to].to_vec();
        normalize_motion(&mut frames);
        if mirrored {
            frames = frames.iter().map(mirror).collect();
        }
        out.examples.push(MotionRecord {
            key,
            split: split.to_string(),
            source: row.amass_file(),
            start_frame: (row.start as usize + g.from) as i32,
            end_frame: (row.start as usize + g.to) as i32,
            mirrored,
            fps,
            pose: frames,
            betas,
            captions: g.lines.iter().map(|c| c.caption.clone()).collect(),
            tokens: g.lines.iter().map(|c| c.tokens.clone()).collect(),
        });
        out.imported = true;
    }
}

/// The input folders, canonical: every file an import reads lies inside one of them
/// (`dataset::paths`: no absolute path, no `..` out, no symbolic link out, regular files only,
/// FIFOs never waited on).
struct Roots {
    amass: PathBuf,
    humanml3d: PathBuf,
    /// `humanml3d/texts`.
    texts: PathBuf,
    gta: Option<PathBuf>,
}

/// How messages name the folders.
const AMASS: &str = "--amass folder";
const TEXTS: &str = "HumanML3D texts folder";
const GTA: &str = "--gta folder";

impl Roots {
    fn of(cfg: &ImportConfig) -> Result<Self> {
        let canon = |p: &Path| p.canonicalize().map_err(io("resolve", p));
        let humanml3d = canon(&cfg.humanml3d)?;
        Ok(Self {
            amass: canon(&cfg.amass)?,
            texts: humanml3d.join("texts"),
            humanml3d,
            gta: cfg.gta.as_deref().map(canon).transpose()?,
        })
    }
}

/// Reads `texts/<name>.txt` of the HumanML3D folder, recording its bad lines; a file that
/// cannot be used is `Unusable` with its path in the detail (not UTF-8 included).
fn captions_of(
    row: &IndexRow,
    roots: &Roots,
    name: &str,
    out: &mut Outcome,
) -> std::result::Result<Vec<Caption>, dataset::paths::PathProblem> {
    use dataset::paths::{PathProblem, read_inside};
    let rel = format!("{name}.txt");
    let path = roots.texts.join(&rel);
    let unusable = |why: String| PathProblem::Unusable(format!("{}: {why}", path.display()));
    let bytes =
        read_inside(&roots.texts, &rel, TEXTS, humanml3d::MAX_TEXT_BYTES).map_err(|p| match p {
            PathProblem::Unusable(why) => unusable(why),
            other => other,
        })?;
    let text = String::from_utf8(bytes).map_err(|e| unusable(format!("not UTF-8 ({e})")))?;
    let (good, bad) = text::parse(&text);
    for b in bad {
        let key = format!(
            "{}#{}",
            path.file_stem()
                .map(|s| s.to_string_lossy())
                .unwrap_or_default(),
            b.line
        );
        out.rejects.push(reject(
            row,
            &key,
            Reason::BadTextLine,
            format!("{} line {}: {}", path.display(), b.line, b.detail),
        ));
    }
    Ok(good)
}

/// Everything one `index.csv` row gives.
fn import_row(
    cfg: &ImportConfig,
    roots: &Roots,
    splits: &std::collections::HashMap<String, &'static str>,
    row: &IndexRow,
) -> Outcome {
    use dataset::paths::{PathProblem, open_checked, resolve};
    let mut out = Outcome::default();
    let name = row.name.clone();
    if row.dataset() == "humanact12" || row.end < 0 {
        out.rejects.push(reject(
            row,
            &name,
            Reason::NoSmpl,
            "HumanAct12 ships joint positions only (no SMPL parameters)",
        ));
        return out;
    }
    let shown = cfg.amass.join(row.amass_file());
    let opened = resolve(&roots.amass, &row.amass_file(), AMASS)
        .and_then(|file| open_checked(&roots.amass, &file, AMASS).map(|f| (f, file)));
    let read = match opened {
        Ok((f, file)) => source::read_amass(f, &file).map_err(|e| with_path(&shown, e)),
        Err(PathProblem::Invalid(why)) => {
            let detail = format!("source_path {}: {why}", row.source_path);
            out.rejects
                .push(reject(row, &name, Reason::BadPath, detail));
            return out;
        }
        Err(PathProblem::Absent) => {
            let dataset = cfg.amass.join(row.dataset());
            let detail = if dataset.is_dir() {
                format!("no file {}", shown.display())
            } else {
                format!("no dataset folder {} in --amass", dataset.display())
            };
            out.rejects
                .push(reject(row, &name, Reason::MissingSource, detail));
            return out;
        }
        Err(PathProblem::Unusable(why)) => Err(with_path(&shown, why)),
    };
    let src = match read {
        Ok(s) => s,
        Err(e) => {
            out.rejects
                .push(reject(row, &name, Reason::UnreadableSource, e));
            return out;
        }
    };
    let stride = humanml3d::stride(src.fps);
    if stride == 0 {
        out.rejects.push(reject(
            row,
            &name,
            Reason::LowFrameRate,
            format!("{} fps, under {}", src.fps, humanml3d::FPS),
        ));
        return out;
    }
    let down: Vec<_> = src.frames.iter().step_by(stride).collect();
    let trim = humanml3d::head_trim(&row.source_path);
    let len = down.len().saturating_sub(trim);
    if row.start < 0 || row.end as usize > len || row.start >= row.end {
        out.rejects.push(reject(
            row,
            &name,
            Reason::BadFrameRange,
            format!(
                "frames {}:{} of a clip of {len} (after taking every {stride}th of {} frames at {} fps and trimming {trim})",
                row.start,
                row.end,
                src.frames.len(),
                src.fps
            ),
        ));
        return out;
    }
    let clip: Vec<Pose> = down[trim + row.start as usize..trim + row.end as usize]
        .iter()
        .map(|f| smpl_to_pose(f, Frame::AmassZUp))
        .collect();
    let fps = (src.fps / stride as f64) as f32;
    let texts = cfg.humanml3d.join("texts");
    let lines = match captions_of(row, roots, &name, &mut out) {
        Ok(lines) => lines,
        Err(PathProblem::Absent) => {
            out.rejects.push(reject(
                row,
                &name,
                Reason::MissingText,
                format!("no {}", texts.join(format!("{name}.txt")).display()),
            ));
            return out;
        }
        Err(PathProblem::Invalid(why)) => {
            out.rejects.push(reject(
                row,
                &name,
                Reason::BadPath,
                format!("new_name {name}: {why}"),
            ));
            return out;
        }
        Err(PathProblem::Unusable(why)) => {
            out.rejects.push(reject(row, &name, Reason::BadText, why));
            return out;
        }
    };
    if lines.is_empty() {
        out.rejects.push(reject(
            row,
            &name,
            Reason::NoCaption,
            "no usable caption line",
        ));
        return out;
    }
    let split = |id: &str| splits.get(id).copied().unwrap_or("").to_string();
    examples_of(
        row,
        &clip,
        &lines,
        false,
        &split(&name),
        fps,
        src.betas,
        &mut out,
    );
    let mname = format!("M{name}");
    let mlines = match captions_of(row, roots, &mname, &mut out) {
        Ok(l) if !l.is_empty() => l,
        _ => lines.iter().map(text::mirror).collect(),
    };
    let msplit = splits
        .get(mname.as_str())
        .map(|s| s.to_string())
        .unwrap_or_else(|| split(&name));
    examples_of(row, &clip, &mlines, true, &msplit, fps, src.betas, &mut out);
    out
}

/// One GTA-Human file: resampled to 20 fps, in the training frame, no captions.
fn import_gta(cfg: &ImportConfig, root: &Path, file: &Path) -> Outcome {
    let mut out = Outcome::default();
    let rel = file
        .strip_prefix(root)
        .unwrap_or(file)
        .to_string_lossy()
        .into_owned();
    // Row 0: not an `index.csv` row.
    let pseudo = IndexRow {
        row: 0,
        source_path: format!("gta/{rel}"),
        start: 0,
        end: 0,
        name: format!("gta/{}", rel.strip_suffix(".npz").unwrap_or(&rel)),
    };
    let read = dataset::paths::open_checked(root, file, GTA)
        .map_err(|p| p.detail().to_string())
        .and_then(|f| source::read_gta(f, file, cfg.gta_fps));
    let src = match read {
        Ok(s) => s,
        Err(e) => {
            out.rejects.push(reject(
                &pseudo,
                &pseudo.name,
                Reason::UnreadableSource,
                with_path(file, e),
            ));
            return out;
        }
    };
    let frames = resample::resample(&src.frames, src.fps, humanml3d::FPS);
    if frames.len() < humanml3d::MIN_FRAMES {
        out.rejects.push(reject(
            &pseudo,
            &pseudo.name,
            Reason::TooShort,
            format!(
                "{} frames at 20 fps, fewer than {}",
                frames.len(),
                humanml3d::MIN_FRAMES
            ),
        ));
        return out;
    }
    let mut pose: Vec<Pose> = frames
        .iter()
        .map(|f| smpl_to_pose(f, Frame::Camera))
        .collect();
    normalize_motion(&mut pose);
    out.examples.push(MotionRecord {
        key: pseudo.name.clone(),
        split: "train".into(),
        source: pseudo.source_path.clone(),
        start_frame: 0,
        end_frame: pose.len() as i32,
        mirrored: false,
        fps: humanml3d::FPS as f32,
        pose,
        betas: src.betas,
        captions: vec![],
        tokens: vec![],
    });
    out.imported = true;
    out
}

/// `.npz` files under `dir`, sorted.
fn npz_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).map_err(io("list", &d))? {
            let e = e.map_err(io("list", &d))?;
            let p = e.path();
            // The entry's own type: a link to a folder is not followed (a loop cannot hang the
            // walk), a link to a file is opened inside the folder or refused by name.
            let kind = e.file_type().map_err(io("list", &d))?;
            if kind.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x == "npz") {
                out.push(p);
            }
        }
    }
    out.sort();
    Ok(out)
}

/// The file that marks an import in progress in its `--out` and holds its lock: created when
/// the folder is claimed, removed after the manifest is written. An `--out` holding it without
/// a lock is an import that was killed; the next one starts it over.
pub const IMPORT_MARKER: &str = ".tpp-import";
/// Test hook: `TPP_FAULT_IMPORT_AFTER_SHARDS=N` aborts an import after its N-th shard, as a
/// kill would.
pub const FAULT_ENV: &str = "TPP_FAULT_IMPORT_AFTER_SHARDS";

/// The held import lock (on [`IMPORT_MARKER`]); released on drop or when the process ends.
#[derive(Debug)]
pub struct ImportLock {
    _file: std::fs::File,
}

/// Removes `rel` in `out` and its `.tmp`, if there.
fn remove_own(out: &Path, rel: &str) -> Result<()> {
    for p in [out.join(rel), out.join(format!("{rel}.tmp"))] {
        if let Err(e) = std::fs::remove_file(&p)
            && e.kind() != std::io::ErrorKind::NotFound
        {
            return Err(io("remove", &p)(e));
        }
    }
    Ok(())
}

/// Claims `out` for an import and takes its lock: a new or empty folder, an earlier import's
/// (whose listed files go), or an import that was killed (whose files, named as an import
/// names them, go). Anything else is refused before a file is written; a file of another name
/// is never deleted, and one named like a shard that no import of this folder wrote is refused.
fn claim(out: &Path) -> Result<ImportLock> {
    let names: Vec<String> = match std::fs::read_dir(out) {
        Ok(entries) => entries
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect(),
        Err(_) => {
            std::fs::create_dir_all(out).map_err(io("create", out))?;
            Vec::new()
        }
    };
    let killed = names.iter().any(|n| n == IMPORT_MARKER);
    let manifest = match (names.is_empty(), killed) {
        (true, _) => None,
        (false, true) => MotionManifest::read(out).ok(),
        (false, false) => Some(MotionManifest::read(out).map_err(|_| {
            Error::User(format!(
                "--out {} is not empty and is not a tpp motion import; use a new or empty folder",
                out.display()
            ))
        })?),
    };
    let lock = lock(out)?;
    let own_in_shards = || -> Vec<String> {
        std::fs::read_dir(out.join("shards"))
            .map(|entries| {
                entries
                    .flatten()
                    .map(|e| format!("shards/{}", e.file_name().to_string_lossy()))
                    .filter(|rel| {
                        MotionManifest::is_own_file(rel.strip_suffix(".tmp").unwrap_or(rel))
                    })
                    .collect()
            })
            .unwrap_or_default()
    };
    if killed {
        // Every file named as an import names them was written by the killed import: the
        // folder was claimed (empty, or an import's with its files removed) before it wrote.
        for rel in own_in_shards() {
            remove_own(out, rel.strip_suffix(".tmp").unwrap_or(&rel))?;
        }
        remove_own(out, "rejected.parquet")?;
        remove_own(out, "manifest.json")?;
        return Ok(lock);
    }
    let Some(m) = manifest else {
        return Ok(lock);
    };
    // A file named like a shard this import may write, that the earlier import does not list,
    // is someone else's: refused, never overwritten.
    let listed: std::collections::HashSet<&str> = m
        .shards
        .iter()
        .chain(std::iter::once(&m.rejected))
        .map(|f| f.path.as_str())
        .collect();
    for rel in own_in_shards() {
        if !rel.ends_with(".tmp") && !listed.contains(rel.as_str()) {
            drop(lock);
            let _ = std::fs::remove_file(out.join(IMPORT_MARKER));
            return Err(Error::User(format!(
                "--out {}: {rel} is not one of the files its manifest lists, and an import \
                 would write over it; move it away or use a new folder",
                out.display()
            )));
        }
    }
    // Only what the earlier import lists and an import names so (never a path out of the
    // folder, whatever the manifest says), then its manifest.
    for rel in listed {
        if MotionManifest::is_own_file(rel) {
            remove_own(out, rel)?;
        }
    }
    remove_own(out, "manifest.json")?;
    Ok(lock)
}

/// Creates (or opens) `out`'s [`IMPORT_MARKER`] and locks it, or says another import holds it.
fn lock(out: &Path) -> Result<ImportLock> {
    use std::os::unix::fs::OpenOptionsExt;
    let path = out.join(IMPORT_MARKER);
    let file = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .custom_flags(libc::O_NOFOLLOW | libc::O_CLOEXEC)
        .open(&path)
        .map_err(io("create", &path))?;
    match file.try_lock() {
        Ok(()) => Ok(ImportLock { _file: file }),
        Err(std::fs::TryLockError::WouldBlock) => Err(Error::User(format!(
            "another tpp motion import is writing to {} (it holds {}); wait for it to finish or \
             stop it",
            out.display(),
            path.display()
        ))),
        Err(std::fs::TryLockError::Error(e)) => Err(io("lock", &path)(e)),
    }
}

/// Writes examples into shards of `shard_rows`.
struct Shards<'a> {
    out: &'a Path,
    cfg: &'a ImportConfig,
    metadata: Vec<(String, String)>,
    buf: Vec<MotionRecord>,
    written: Vec<FileInfo>,
}

impl Shards<'_> {
    fn push(&mut self, r: MotionRecord) -> Result<()> {
        self.buf.push(r);
        if self.buf.len() >= self.cfg.shard_rows {
            self.flush()?;
        }
        Ok(())
    }

    fn flush(&mut self) -> Result<()> {
        if self.buf.is_empty() {
            return Ok(());
        }
        let rel = MotionManifest::shard_name(self.written.len());
        let bytes = encode_motion_shard(&self.buf, self.cfg.zstd_level, &self.metadata)?;
        let path = self.out.join(&rel);
        dataset::write_atomically(&path, &bytes)?;
        self.written
            .push(FileInfo::of(rel, self.buf.len() as u64, &bytes));
        self.buf.clear();
        if std::env::var(FAULT_ENV).is_ok_and(|n| n == self.written.len().to_string()) {
            std::process::abort();
        }
        Ok(())
    }
}

/// Runs an import, reporting progress after every chunk of sources.
pub fn run_import(cfg: &ImportConfig, on_progress: &dyn Fn(&Progress)) -> Result<Summary> {
    let started = Instant::now();
    cfg.validate()?;
    let index_path = cfg.humanml3d.join("index.csv");
    let roots = Roots::of(cfg)?;
    let index_bytes = dataset::paths::read_inside(
        &roots.humanml3d,
        "index.csv",
        "--humanml3d folder",
        humanml3d::MAX_INDEX_BYTES,
    )
    .map_err(|p| Error::User(format!("{}: {}", index_path.display(), p.detail())))?;
    let index = humanml3d::read_index(&index_bytes, &index_path).map_err(Error::User)?;
    let splits = humanml3d::read_splits(&roots.humanml3d).map_err(Error::User)?;
    let gta_files = match &roots.gta {
        Some(d) => npz_files(d)?,
        None => Vec::new(),
    };
    let _lock = claim(&cfg.out)?;
    std::fs::create_dir_all(cfg.out.join("shards"))
        .map_err(io("create", &cfg.out.join("shards")))?;
    let index_sha256 = dataset::hex(&Sha256::digest(&index_bytes));
    let provenance = serde_json::json!({
        "index_sha256": index_sha256,
        "frame": Frame::Training.name(),
    });
    let mut shards = Shards {
        out: &cfg.out,
        cfg,
        metadata: vec![("tpp.motion_import".into(), provenance.to_string())],
        buf: Vec::new(),
        written: Vec::new(),
    };
    let mut counts = Counts {
        index_rows: index.len() as u64,
        ..Counts::default()
    };
    let mut rejected: Vec<MotionReject> = Vec::new();
    let total = (index.len() + gta_files.len()) as u64;
    let mut done = 0u64;
    let mut fps_of_frames = 0f64;
    let mut take = |o: Outcome,
                    from_index: bool,
                    counts: &mut Counts,
                    shards: &mut Shards<'_>,
                    rejected: &mut Vec<MotionReject>|
     -> Result<()> {
        if from_index {
            if o.imported {
                counts.rows_imported += 1;
            } else {
                counts.rows_rejected += 1;
            }
        } else {
            counts.gta_files += 1;
        }
        for (reason, r) in o.rejects {
            *counts
                .rejected_by_reason
                .entry(reason.as_str().to_string())
                .or_default() += 1;
            rejected.push(r);
        }
        for e in o.examples {
            counts.examples += 1;
            counts.mirrored += u64::from(e.mirrored);
            counts.unconditional += u64::from(e.captions.is_empty());
            let split = if e.split.is_empty() {
                "none"
            } else {
                e.split.as_str()
            };
            *counts.by_split.entry(split.to_string()).or_default() += 1;
            counts.frames += e.pose.len() as u64;
            fps_of_frames += e.pose.len() as f64 / e.fps as f64;
            shards.push(e)?;
        }
        Ok(())
    };
    for chunk in index.chunks(ImportConfig::CHUNK) {
        let outcomes: Vec<Outcome> = chunk
            .par_iter()
            .map(|r| match r {
                Ok(row) => import_row(cfg, &roots, &splits, row),
                Err((n, why)) => {
                    let row = IndexRow {
                        row: *n,
                        source_path: String::new(),
                        start: 0,
                        end: 0,
                        name: format!("row {n}"),
                    };
                    let mut o = Outcome::default();
                    o.rejects
                        .push(reject(&row, &row.name, Reason::BadIndexRow, why.clone()));
                    o
                }
            })
            .collect();
        for o in outcomes {
            take(o, true, &mut counts, &mut shards, &mut rejected)?;
        }
        done += chunk.len() as u64;
        on_progress(&Progress {
            done,
            total,
            examples: counts.examples,
        });
    }
    if let Some(root) = &roots.gta {
        for chunk in gta_files.chunks(ImportConfig::CHUNK) {
            let outcomes: Vec<Outcome> =
                chunk.par_iter().map(|f| import_gta(cfg, root, f)).collect();
            for o in outcomes {
                take(o, false, &mut counts, &mut shards, &mut rejected)?;
            }
            done += chunk.len() as u64;
            on_progress(&Progress {
                done,
                total,
                examples: counts.examples,
            });
        }
    }
    shards.flush()?;
    counts.hours = fps_of_frames / 3600.0;
    let rej_bytes = encode_motion_rejected(&rejected, cfg.zstd_level, &shards.metadata)?;
    let rej_path = cfg.out.join("rejected.parquet");
    dataset::write_atomically(&rej_path, &rej_bytes)?;
    let rejected_info = FileInfo::of("rejected.parquet".into(), rejected.len() as u64, &rej_bytes);
    let elapsed = started.elapsed().as_secs_f64();
    let peak = dataset::peak_rss_mib();
    let absolute = |p: &Path| std::path::absolute(p).unwrap_or(p.to_path_buf());
    let manifest = MotionManifest {
        format_version: dataset::MOTION_MANIFEST_FORMAT_VERSION,
        kind: dataset::MOTIONS_KIND.into(),
        tool: dataset::ToolInfo {
            name: "tpp".into(),
            version: env!("CARGO_PKG_VERSION").into(),
        },
        frame: Frame::Training.name().into(),
        motion_schema_version: dataset::motion::MOTION_SCHEMA_VERSION,
        inputs: dataset::MotionInputs {
            amass: absolute(&cfg.amass),
            humanml3d: absolute(&cfg.humanml3d),
            index_sha256,
            gta: cfg.gta.as_deref().map(absolute),
        },
        settings: dataset::MotionSettings {
            fps: humanml3d::FPS,
            stride: "int(source fps / 20), as HumanML3D".into(),
            min_frames: humanml3d::MIN_FRAMES,
            max_frames: humanml3d::MAX_FRAMES,
            gta_fps: cfg.gta_fps,
            shard_rows: cfg.shard_rows,
            zstd_level: cfg.zstd_level,
        },
        counts: counts.clone(),
        shards: shards.written.clone(),
        rejected: rejected_info,
        run: dataset::MotionRunStats {
            elapsed_s: elapsed,
            peak_rss_mib: peak,
        },
    };
    manifest.write(&cfg.out)?;
    // Finished: the folder is an import by its manifest now, no longer an unfinished one.
    let marker = cfg.out.join(IMPORT_MARKER);
    std::fs::remove_file(&marker).map_err(io("remove", &marker))?;
    Ok(Summary {
        out: cfg.out.clone(),
        counts,
        shards: shards.written.len(),
        elapsed_s: elapsed,
        peak_rss_mib: peak,
    })
}

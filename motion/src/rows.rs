//! One `index.csv` row (or GTA-Human file) → its examples or the reasons it has none: the
//! source read inside its root, the clip cut as HumanML3D cuts it, one example per caption
//! range and its mirror. Pure per-row work, run in parallel; nothing is written here.

use super::*;

/// What one source gave.
#[derive(Default)]
pub(crate) struct Outcome {
    pub(crate) examples: Vec<MotionRecord>,
    pub(crate) rejects: Vec<(Reason, MotionReject)>,
    /// Whether the row counts as imported.
    pub(crate) imported: bool,
}

/// A source file's problem, naming the file once.
pub(crate) fn with_path(file: &Path, e: String) -> String {
    let name = file.display().to_string();
    if e.contains(&name) {
        e
    } else {
        format!("{name}: {e}")
    }
}

pub(crate) fn reject(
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
pub(crate) struct Group<'a> {
    pub(crate) range: Option<String>,
    pub(crate) from: usize,
    pub(crate) to: usize,
    pub(crate) lines: Vec<&'a Caption>,
}

/// Groups caption lines by range: the whole clip first, then each sub-range in order of first
/// appearance (HumanML3D's loader: `motion[int(f*20):int(t*20)]`, a separate example).
pub(crate) fn groups(lines: &[Caption], clip: usize) -> Vec<Group<'_>> {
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
pub(crate) fn examples_of(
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
pub(crate) struct Roots {
    pub(crate) amass: PathBuf,
    pub(crate) humanml3d: PathBuf,
    /// `humanml3d/texts`.
    pub(crate) texts: PathBuf,
    pub(crate) gta: Option<PathBuf>,
}

/// How messages name the folders.
pub(crate) const AMASS: &str = "--amass folder";
pub(crate) const TEXTS: &str = "HumanML3D texts folder";
pub(crate) const GTA: &str = "--gta folder";

impl Roots {
    pub(crate) fn of(cfg: &ImportConfig) -> Result<Self> {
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
pub(crate) fn captions_of(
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

/// Why a row gives no example: its reason code and the detail for `rejected.parquet`.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct RowRejected {
    pub(crate) reason: Reason,
    pub(crate) detail: String,
}

fn rejected(reason: Reason, detail: impl Into<String>) -> RowRejected {
    RowRejected {
        reason,
        detail: detail.into(),
    }
}

/// Everything one `index.csv` row gives: its examples, or the reason it has none, and the
/// lines and ranges rejected on the way.
pub(crate) fn import_row(
    cfg: &ImportConfig,
    roots: &Roots,
    splits: &std::collections::HashMap<String, &'static str>,
    row: &IndexRow,
) -> Outcome {
    let mut out = Outcome::default();
    if let Err(r) = try_import_row(cfg, roots, splits, row, &mut out) {
        out.rejects.push(reject(row, &row.name, r.reason, r.detail));
    }
    out
}

/// [`import_row`]'s work: `Err` for the reason the row gives nothing (its examples and the
/// rejected lines or ranges already in `out` stay there).
pub(crate) fn try_import_row(
    cfg: &ImportConfig,
    roots: &Roots,
    splits: &std::collections::HashMap<String, &'static str>,
    row: &IndexRow,
    out: &mut Outcome,
) -> std::result::Result<(), RowRejected> {
    let name = row.name.clone();
    if row.dataset() == "humanact12" {
        return Err(rejected(
            Reason::NoSmpl,
            "HumanAct12 ships joint positions only (no SMPL parameters)",
        ));
    }
    if row.start < 0 || row.end < 0 {
        // Only HumanAct12's rows carry -1; elsewhere it is a broken row, not a missing body.
        return Err(rejected(
            Reason::BadFrameRange,
            format!("frames {}:{}: a negative frame", row.start, row.end),
        ));
    }
    let src = read_source(cfg, roots, row)?;
    let (clip, fps) = cut_clip(&src, row)?;
    let lines = row_captions(cfg, roots, row, &name, out)?;
    let split = |id: &str| splits.get(id).copied().unwrap_or("").to_string();
    examples_of(
        row,
        &clip,
        &lines,
        false,
        &split(&name),
        fps,
        src.betas,
        out,
    );
    let mname = format!("M{name}");
    let mlines = match captions_of(row, roots, &mname, out) {
        Ok(l) if !l.is_empty() => l,
        _ => lines.iter().map(text::mirror).collect(),
    };
    let msplit = splits
        .get(mname.as_str())
        .map(|s| s.to_string())
        .unwrap_or_else(|| split(&name));
    examples_of(row, &clip, &mlines, true, &msplit, fps, src.betas, out);
    Ok(())
}

/// The row's AMASS file, read inside `--amass`.
fn read_source(
    cfg: &ImportConfig,
    roots: &Roots,
    row: &IndexRow,
) -> std::result::Result<source::Source, RowRejected> {
    use dataset::paths::{PathProblem, open_checked, resolve};
    let shown = cfg.amass.join(row.amass_file());
    let opened = resolve(&roots.amass, &row.amass_file(), AMASS)
        .and_then(|file| open_checked(&roots.amass, &file, AMASS).map(|f| (f, file)));
    let read = match opened {
        Ok((f, file)) => amass::read(f, &file).map_err(|e| with_path(&shown, e)),
        Err(PathProblem::Invalid(why)) => {
            return Err(rejected(
                Reason::BadPath,
                format!("source_path {}: {why}", row.source_path),
            ));
        }
        Err(PathProblem::Absent) => {
            let dataset = cfg.amass.join(row.dataset());
            let detail = if dataset.is_dir() {
                format!("no file {}", shown.display())
            } else {
                format!("no dataset folder {} in --amass", dataset.display())
            };
            return Err(rejected(Reason::MissingSource, detail));
        }
        Err(PathProblem::Unusable(why)) => Err(with_path(&shown, why)),
    };
    read.map_err(|e| rejected(Reason::UnreadableSource, e))
}

/// The row's frames as HumanML3D cuts them (every `stride`th frame to 20 fps, the dataset's
/// head trim, `start..end`), in the training frame, and their frame rate.
fn cut_clip(
    src: &source::Source,
    row: &IndexRow,
) -> std::result::Result<(Vec<Pose>, f32), RowRejected> {
    let stride = humanml3d::stride(src.fps);
    if stride == 0 {
        return Err(rejected(
            Reason::LowFrameRate,
            // 1e300 is written "1e300", where `{}` writes 301 digits.
            format!("{} fps, under {}", dataset::number(src.fps), humanml3d::FPS),
        ));
    }
    let down: Vec<_> = src.frames.iter().step_by(stride).collect();
    let trim = humanml3d::head_trim(&row.source_path);
    let len = down.len().saturating_sub(trim);
    if row.start < 0 || row.end as usize > len || row.start >= row.end {
        return Err(rejected(
            Reason::BadFrameRange,
            format!(
                "frames {}:{} of a clip of {len} (after taking every {stride}th of {} frames at {} fps and trimming {trim})",
                row.start,
                row.end,
                src.frames.len(),
                dataset::number(src.fps)
            ),
        ));
    }
    let clip = down[trim + row.start as usize..trim + row.end as usize]
        .iter()
        .map(|f| smpl_to_pose(f, Frame::AmassZUp))
        .collect();
    Ok((clip, (src.fps / stride as f64) as f32))
}

/// The caption lines of `texts/<name>.txt`, at least one.
fn row_captions(
    cfg: &ImportConfig,
    roots: &Roots,
    row: &IndexRow,
    name: &str,
    out: &mut Outcome,
) -> std::result::Result<Vec<Caption>, RowRejected> {
    use dataset::paths::PathProblem;
    let lines = captions_of(row, roots, name, out).map_err(|p| match p {
        PathProblem::Absent => rejected(
            Reason::MissingText,
            format!(
                "no {}",
                cfg.humanml3d
                    .join("texts")
                    .join(format!("{name}.txt"))
                    .display()
            ),
        ),
        PathProblem::Invalid(why) => rejected(Reason::BadPath, format!("new_name {name}: {why}")),
        PathProblem::Unusable(why) => rejected(Reason::BadText, why),
    })?;
    if lines.is_empty() {
        return Err(rejected(Reason::NoCaption, "no usable caption line"));
    }
    Ok(lines)
}

/// One GTA-Human file: resampled to 20 fps, in the training frame, no captions.
pub(crate) fn import_gta(cfg: &ImportConfig, root: &Path, file: &Path) -> Outcome {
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
pub(crate) fn npz_files(dir: &Path) -> Result<Vec<PathBuf>> {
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

#[cfg(test)]
mod tests {
    use super::*;
    use dataset::npz::{Array, npz};

    /// An AMASS + HumanML3D tree with one SMPL+H file of `frames` frames at `fps`
    /// (`KIT/1/walk_poses.npz`) and, when `caption` is given, `texts/000000.txt`.
    fn tree(fps: f64, frames: usize, caption: Option<&str>) -> (tempfile::TempDir, ImportConfig) {
        let dir = tempfile::tempdir().expect("tmp");
        let amass = dir.path().join("amass");
        let h = dir.path().join("humanml3d");
        std::fs::create_dir_all(amass.join("KIT/1")).expect("mkdir");
        std::fs::create_dir_all(h.join("texts")).expect("mkdir");
        let poses = vec![0f64; frames * 156];
        let bytes = npz(&[
            (
                "poses",
                Array::F64 {
                    shape: &[frames, 156],
                    data: &poses,
                },
            ),
            (
                "trans",
                Array::F64 {
                    shape: &[frames, 3],
                    data: &vec![0f64; frames * 3],
                },
            ),
            (
                "betas",
                Array::F64 {
                    shape: &[16],
                    data: &[0f64; 16],
                },
            ),
            (
                "mocap_framerate",
                Array::F64 {
                    shape: &[],
                    data: &[fps],
                },
            ),
            (
                "gender",
                Array::Str {
                    data: &["neutral".to_string()],
                    scalar: true,
                },
            ),
        ]);
        std::fs::write(amass.join("KIT/1/walk_poses.npz"), bytes).expect("write");
        if let Some(c) = caption {
            std::fs::write(h.join("texts/000000.txt"), c).expect("write");
        }
        let cfg = ImportConfig {
            amass,
            humanml3d: h,
            gta: None,
            gta_fps: ImportConfig::GTA_FPS,
            out: dir.path().join("out"),
            shard_rows: ImportConfig::SHARD_ROWS,
            zstd_level: ImportConfig::ZSTD_LEVEL,
        };
        (dir, cfg)
    }

    fn row(source: &str, start: i64, end: i64) -> IndexRow {
        IndexRow {
            row: 1,
            source_path: source.into(),
            start,
            end,
            name: "000000".into(),
        }
    }

    const WALK: &str = "a person walks.#a/DET person/NOUN walk/VERB#0.0#0.0\n";

    fn run(cfg: &ImportConfig, r: &IndexRow) -> (std::result::Result<(), RowRejected>, Outcome) {
        let roots = Roots::of(cfg).expect("roots");
        let mut out = Outcome::default();
        let res = try_import_row(cfg, &roots, &Default::default(), r, &mut out);
        (res, out)
    }

    #[test]
    fn a_good_row_gives_its_clip_and_its_mirror() {
        // 240 frames at 60 fps → 80 at 20 fps; KIT has no head trim.
        let (_d, cfg) = tree(60.0, 240, Some(WALK));
        let (res, out) = run(&cfg, &row("./pose_data/KIT/1/walk_poses.npy", 10, 60));
        assert_eq!(res, Ok(()));
        let keys: Vec<&str> = out.examples.iter().map(|e| e.key.as_str()).collect();
        assert_eq!(keys, ["000000", "M000000"]);
        assert_eq!(out.examples[0].pose.len(), 50);
        assert_eq!(
            (out.examples[0].start_frame, out.examples[0].end_frame),
            (10, 60)
        );
        assert_eq!(out.examples[0].fps, 20.0);
        assert!(out.imported && out.rejects.is_empty());
    }

    #[test]
    fn each_reason_a_row_gives_nothing_is_its_own() {
        let (_d, cfg) = tree(60.0, 240, Some(WALK));
        let src = "./pose_data/KIT/1/walk_poses.npy";
        let cases = [
            (
                row("./pose_data/humanact12/P1.npy", 0, 10),
                Reason::NoSmpl,
                "HumanAct12",
            ),
            (
                row("./pose_data/KIT/../../x.npy", 0, 10),
                Reason::BadPath,
                "source_path",
            ),
            (
                row("./pose_data/KIT/2/none_poses.npy", 0, 10),
                Reason::MissingSource,
                "no file",
            ),
            (
                row("./pose_data/CMU/1/none_poses.npy", 0, 10),
                Reason::MissingSource,
                "no dataset folder",
            ),
            (row(src, 0, 81), Reason::BadFrameRange, "of a clip of 80"),
            (row(src, 20, 20), Reason::BadFrameRange, "frames 20:20"),
            (row(src, 0, -1), Reason::BadFrameRange, "a negative frame"),
        ];
        for (r, want, detail) in cases {
            let (res, out) = run(&cfg, &r);
            let got = res.expect_err(&r.source_path);
            assert_eq!(got.reason, want, "{}: {}", r.source_path, got.detail);
            assert!(
                got.detail.contains(detail),
                "{}: {}",
                r.source_path,
                got.detail
            );
            assert!(out.examples.is_empty());
        }
        let (_d, slow) = tree(10.0, 240, Some(WALK));
        let (res, _) = run(&slow, &row(src, 0, 10));
        assert_eq!(res.expect_err("10 fps").reason, Reason::LowFrameRate);
        // Extreme rates are written as numbers a reader can take in, not 300 digits.
        for (fps, shown) in [(1e300, "1e300 fps"), (1e-300, "1e-300 fps")] {
            let (_d, odd) = tree(fps, 240, Some(WALK));
            let got = run(&odd, &row(src, 0, 10)).0.expect_err("odd fps");
            assert!(
                got.detail.contains(shown) && got.detail.len() < 200,
                "{}",
                got.detail
            );
        }
        let (_d, mute) = tree(60.0, 240, None);
        let (res, _) = run(&mute, &row(src, 0, 50));
        assert_eq!(res.expect_err("no text").reason, Reason::MissingText);
        let (_d, bad) = tree(60.0, 240, Some("no hashes here\n"));
        let (res, out) = run(&bad, &row(src, 0, 50));
        assert_eq!(res.expect_err("no caption").reason, Reason::NoCaption);
        assert_eq!(
            out.rejects[0].0,
            Reason::BadTextLine,
            "the bad line is recorded too"
        );
    }

    #[test]
    fn import_row_records_the_reason_under_the_rows_name() {
        let (_d, cfg) = tree(60.0, 240, None);
        let roots = Roots::of(&cfg).expect("roots");
        let out = import_row(
            &cfg,
            &roots,
            &Default::default(),
            &row("./pose_data/KIT/1/walk_poses.npy", 0, 50),
        );
        assert_eq!(out.rejects.len(), 1);
        let (reason, rec) = &out.rejects[0];
        assert_eq!(*reason, Reason::MissingText);
        assert_eq!((rec.key.as_str(), rec.row), ("000000", 1));
        assert_eq!(rec.reason, "missing_text");
    }
}

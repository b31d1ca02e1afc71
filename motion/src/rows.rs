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

/// Everything one `index.csv` row gives.
pub(crate) fn import_row(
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

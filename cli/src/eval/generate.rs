//! `--run`: a stage-2 run's motions for the test set, generated once per caption at its
//! example's length (one frame more, as T frames give T − 1 feature rows; at most the model's
//! `max_frames`), or at 197 frames under `--protocol maa`, converted to features and kept in `--generated`, so that an interrupted or
//! repeated evaluation with the same settings generates only what is missing. The motions of
//! one batch are denoised together with a seed of their own, and batches are cut from a fixed
//! order of all the motions, so a resumed generation writes the same files as an unbroken one.
//! MultiModality's motions (`--mm-texts` captions × `--mm-repeats`) are generated the same way.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use eval::humanml3d::Example;
use serde::{Deserialize, Serialize};
use train::motion::MotionRun;
use train::sampling::SampleConfig;

use crate::exit::UserError;

/// `--generated/settings.json`: what the files there were made with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Generation {
    /// The run folder.
    pub run: PathBuf,
    /// sha256 of its EMA weights (as its checkpoint records them).
    pub ema_sha256: Option<String>,
    /// Sampling settings (`num` is 1).
    pub sample: SampleConfig,
    /// The most frames a motion is generated with (the model's `max_frames`).
    pub max_frames: usize,
    /// MultiModality: captions and motions per caption.
    pub mm_texts: usize,
    /// Motions per MultiModality caption.
    pub mm_repeats: usize,
    /// The protocol, which sets the frames (folders from before it was recorded are `mdm`'s).
    #[serde(default)]
    pub protocol: eval::protocol::Protocol,
}

/// One motion to generate.
#[derive(Debug, Clone)]
struct Unit {
    key: String,
    prompt: String,
    frames: usize,
}

/// The file of a generated motion.
fn file(dir: &Path, key: &str) -> PathBuf {
    dir.join(format!("{key}.npy"))
}

/// Every caption of every example, then MultiModality's: `(main, mm)` keys in the order the
/// evaluation reads them.
fn units(examples: &[Example], g: &Generation, seed: u64) -> (Vec<Vec<Unit>>, Vec<Vec<Unit>>) {
    let frames = |e: &Example| g.protocol.frames(e.len).min(g.max_frames);
    let main: Vec<Vec<Unit>> = examples
        .iter()
        .map(|e| {
            e.texts
                .iter()
                .map(|t| Unit {
                    key: format!("{}#{}", e.id, t.line),
                    prompt: t.caption.clone(),
                    frames: frames(e),
                })
                .collect()
        })
        .collect();
    let mut rng = dataset::rng::Rng(seed ^ 0x6d6d);
    let picks = eval::metrics::choose(examples.len(), g.mm_texts, &mut |n| rng.below(n));
    let mm = picks
        .into_iter()
        .map(|i| {
            let e = &examples[i];
            let t = &e.texts[rng.below(e.texts.len())];
            (0..g.mm_repeats)
                .map(|r| Unit {
                    key: format!("{}#{}@{r}", e.id, t.line),
                    prompt: t.caption.clone(),
                    frames: frames(e),
                })
                .collect()
        })
        .collect();
    (main, mm)
}

/// `--generated`: a new or empty folder, or one this generation wrote (its `settings.json`
/// equal to `g`); anything else is refused before a motion is generated. The folder is locked
/// for the evaluation (`.tpp-lock`): a second one generating into it is refused.
fn claim(dir: &Path, g: &Generation) -> Result<dataset::own::OwnFolder> {
    if std::fs::metadata(dir).is_ok_and(|m| !m.is_dir()) {
        return Err(UserError(format!(
            "--generated {} is not a folder (a file, FIFO or device); give a new or empty folder",
            dir.display()
        ))
        .into());
    }
    let settings = dir.join("settings.json");
    dataset::own::expect_kind(&settings, false)?;
    if settings.is_file() {
        let own = dataset::own::OwnFolder::claim(dir, LOCK, "tpp eval motion")?;
        let old: Generation = dataset::read_own_json(&settings, "generation settings")?;
        if &old != g {
            return Err(UserError(format!(
                "--generated {} holds motions made with other settings ({}); give another \
                 folder, or the same --run, --protocol, --guidance, --steps, --sampler, --seed, \
                 --mm-texts and --mm-repeats",
                dir.display(),
                settings.display()
            ))
            .into());
        }
        return Ok(own);
    }
    match std::fs::read_dir(dir) {
        Ok(mut entries) => {
            if entries.next().is_some() {
                return Err(UserError(format!(
                    "--generated {} holds other files (and no settings.json): tpp only writes \
                     into a new or empty folder, or one it generated into",
                    dir.display()
                ))
                .into());
            }
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        Err(e) => return Err(e).with_context(|| format!("reading {}", dir.display())),
    }
    let own = dataset::own::OwnFolder::claim(dir, LOCK, "tpp eval motion")?;
    dataset::write_json(&settings, g, "generation settings")?;
    Ok(own)
}

/// The lock an evaluation holds on its `--generated` folder.
const LOCK: &str = ".tpp-lock";

/// Generates what is missing; returns the features per example and caption, and the
/// MultiModality groups.
#[allow(clippy::type_complexity)]
pub(super) fn generate(
    run: &MotionRun,
    dir: &Path,
    g: &Generation,
    examples: &[Example],
    target: &eval::features::Frame,
    device: &burn::prelude::Device,
    quiet: bool,
) -> Result<(Vec<Vec<Vec<f32>>>, Vec<Vec<Vec<f32>>>)> {
    let _own = claim(dir, g)?;
    let (main, mm) = units(examples, g, g.sample.seed);
    let mut all: Vec<&Unit> = main.iter().chain(&mm).flatten().collect();
    all.sort_by(|a, b| (a.frames, &a.key).cmp(&(b.frames, &b.key)));
    let mut chunks: Vec<Vec<&Unit>> = Vec::new();
    for u in all {
        match chunks.last_mut() {
            Some(c) if c[0].frames == u.frames && c.len() < MotionRun::BATCH => c.push(u),
            _ => chunks.push(vec![u]),
        }
    }
    let todo: Vec<(usize, &Vec<&Unit>)> = chunks
        .iter()
        .enumerate()
        .filter(|(_, c)| c.iter().any(|u| !file(dir, &u.key).is_file()))
        .collect();
    let total: usize = todo.iter().map(|(_, c)| c.len()).sum();
    let pb = crate::progress::bar(
        !quiet && total > 0,
        total as u64,
        "{elapsed_precise} [{bar:40}] {pos}/{len} motions generated, ETA {eta}",
    );
    for (i, c) in todo {
        let prompts: Vec<&str> = c.iter().map(|u| u.prompt.as_str()).collect();
        let cfg = SampleConfig {
            seed: g
                .sample
                .seed
                .wrapping_add((i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)),
            ..g.sample.clone()
        };
        let motions = run.sample(&prompts, c[0].frames, &cfg, device)?;
        for (u, m) in c.iter().zip(motions) {
            let joints = eval::smpl::joints(&m, run.frame())
                .map_err(|d| anyhow::anyhow!("generated motion {}: {d}", u.key))?;
            let f = eval::features::features(&joints, target, eval::features::FEET_THRESHOLD)
                .map_err(|d| anyhow::anyhow!("generated motion {}: {d}", u.key))?;
            let rows = f.rows.len() / eval::FEATURES;
            let bytes = dataset::npz::npy(&dataset::npz::Array::F32 {
                shape: &[rows, eval::FEATURES],
                data: &f.rows,
            });
            let p = file(dir, &u.key);
            dataset::write_atomically(&p, &bytes)
                .with_context(|| format!("writing {}", p.display()))?;
            pb.inc(1);
        }
    }
    pb.finish_and_clear();
    let load = |u: &Unit| -> Result<Vec<f32>> {
        let p = file(dir, &u.key);
        // tpp's own file in its own folder: a link out of it is refused, not followed.
        let bytes = dataset::read_own(&p, 64 << 20)?;
        Ok(eval::humanml3d::features_of(&p, &bytes)?.1)
    };
    let read = |groups: &[Vec<Unit>]| -> Result<Vec<Vec<Vec<f32>>>> {
        groups
            .iter()
            .map(|g| g.iter().map(load).collect())
            .collect()
    };
    Ok((read(&main)?, read(&mm)?))
}

#[cfg(test)]
mod tests {
    use super::*;
    use eval::humanml3d::TextLine;
    use eval::protocol::Protocol;

    fn example(id: &str, len: usize, captions: usize) -> Example {
        Example {
            id: id.into(),
            line: None,
            clip: Vec::new().into(),
            frames: 0..0,
            len,
            texts: (0..captions)
                .map(|line| TextLine {
                    line,
                    caption: format!("caption {line}"),
                    tokens: Vec::new(),
                    from: 0.0,
                    to: 0.0,
                })
                .collect(),
        }
    }

    #[test]
    fn motions_are_generated_per_caption_at_the_protocols_length() {
        let examples = [example("000001", 60, 2), example("000002", 150, 1)];
        let mut g = Generation {
            run: "run".into(),
            ema_sha256: None,
            sample: SampleConfig::default(),
            max_frames: 100,
            mm_texts: 1,
            mm_repeats: 2,
            protocol: Protocol::Mdm,
        };
        let (main, mm) = units(&examples, &g, 0);
        let keys: Vec<&str> = main.iter().flatten().map(|u| u.key.as_str()).collect();
        assert_eq!(keys, ["000001#0", "000001#1", "000002#0"]);
        let frames: Vec<usize> = main.iter().flatten().map(|u| u.frames).collect();
        assert_eq!(
            frames,
            [61, 61, 100],
            "one frame more than the rows, at most max_frames"
        );
        assert_eq!(mm.len(), 1);
        assert_eq!(mm[0].len(), 2);
        g.protocol = Protocol::Maa;
        g.max_frames = 1024;
        let (main, mm) = units(&examples, &g, 0);
        assert!(
            main.iter().chain(&mm).flatten().all(|u| u.frames == 197),
            "maa: every motion 197 frames, 196 rows"
        );
    }
}

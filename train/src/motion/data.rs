//! Stage 2's data: motion shards read into [`MotionRow`]s (rows that cannot train skipped with
//! their reason), the scan before a run (validation split by clip, the normalisation), windows
//! (their ground translation as position or velocity, [`GroundTranslation`]) and the batches of
//! padded windows. Reads shards; writes nothing and knows no model.

use std::path::{Path, PathBuf};

use pose::frame::Frame;
use pose::{POSE_DIM, Pose, TRANSLATION};
use serde::{Deserialize, Serialize};

use crate::data::{Normalization, ShardRows, ShardStream, SkippedRow};
use crate::error::TrainError;
use crate::motion::trainer::MotionTrainConfig;
use crate::rng::Rng;
use crate::run::config::{TrainConfig, salt};
use crate::text::TextEncoder;

/// What stage 2 trains on.
#[derive(Debug, Clone, Serialize)]
pub struct MotionData {
    /// Text-conditional motion shards (`tpp motion import`).
    pub shards: Vec<PathBuf>,
    /// Unconditional motion shards (e.g. GTA-Human), possibly none.
    pub unconditional: Vec<PathBuf>,
}

/// A motion example as training uses it.
#[derive(Debug, Clone)]
pub struct MotionRow {
    /// The example's key.
    pub key: String,
    /// The clip it comes from ([`crate::validation::clip_of`]): the validation split holds
    /// out whole clips, their mirror images and sub-ranges with them.
    pub clip: String,
    /// The captions that have tokens (none: the null text).
    pub captions: Vec<String>,
    /// The frames, in the run's frame.
    pub frames: Vec<Pose>,
}

fn read_with(
    path: &Path,
    enc: &TextEncoder,
    frame: Frame,
    conditional: bool,
) -> Result<ShardRows<MotionRow>, TrainError> {
    let records = dataset::motion::read_motion_rows(path).map_err(|e| TrainError::Data {
        path: path.to_path_buf(),
        detail: e.to_string(),
    })?;
    let (mut rows, mut skipped) = (Vec::with_capacity(records.len()), Vec::new());
    for (i, r) in records.into_iter().enumerate() {
        // A row that does not fit the schema (a frame of the wrong length, a null) is left out.
        let r = match r {
            Ok(r) => r,
            Err(p) => {
                skipped.push(SkippedRow {
                    shard: path.to_path_buf(),
                    row: i,
                    key: p.key,
                    reason: "malformed_row".into(),
                });
                continue;
            }
        };
        let mut skip = |reason: &str| {
            skipped.push(SkippedRow {
                shard: path.to_path_buf(),
                row: i,
                key: r.key.clone(),
                reason: reason.into(),
            })
        };
        if r.pose.is_empty() {
            skip("empty_motion");
            continue;
        }
        if r.pose.iter().flatten().any(|v| !v.is_finite()) {
            skip("non_finite_pose");
            continue;
        }
        if r.pose.iter().any(|p| pose::pose_problem(p).is_some()) {
            skip("implausible_pose");
            continue;
        }
        let captions: Vec<String> = if conditional && !r.captions.is_empty() {
            let refs: Vec<&str> = r.captions.iter().map(String::as_str).collect();
            let counts = enc.content_tokens(&refs)?;
            let kept: Vec<String> = r
                .captions
                .iter()
                .zip(counts)
                .filter(|(_, n)| *n > 0)
                .map(|(c, _)| c.clone())
                .collect();
            if kept.is_empty() {
                skip("caption_without_tokens");
                continue;
            }
            kept
        } else {
            Vec::new()
        };
        let frames = r
            .pose
            .iter()
            .map(|p| pose::frame::convert(p, Frame::Training, frame))
            .collect();
        let clip = crate::validation::clip_of(&r.key, r.mirrored).to_string();
        rows.push(MotionRow {
            key: r.key,
            clip,
            captions,
            frames,
        });
    }
    Ok((rows, skipped))
}

/// The conditional reader: captions without tokens are dropped, an example with captions but
/// none usable is skipped (`caption_without_tokens`); one without any captions trains with the
/// null text.
pub fn read_motions(
    path: &Path,
    enc: &TextEncoder,
    frame: Frame,
) -> Result<ShardRows<MotionRow>, TrainError> {
    read_with(path, enc, frame, true)
}

/// The unconditional reader: captions are ignored.
pub(crate) fn read_unconditional(
    path: &Path,
    enc: &TextEncoder,
    frame: Frame,
) -> Result<ShardRows<MotionRow>, TrainError> {
    read_with(path, enc, frame, false)
}

impl crate::data::Grouped for MotionRow {
    fn group(&self) -> &str {
        &self.clip
    }
}

/// The motion data scanned before a run: the normalisation of the clips training sees, the
/// validation split (by clip) and one held-out example of each of the first held-out clips
/// (smallest hash first; the example of smallest key), at most `examples`.
pub(crate) struct MotionScan {
    pub(crate) norm: Normalization,
    pub(crate) split: crate::validation::Split,
    pub(crate) held_out: Vec<MotionRow>,
}

/// Two passes over the conditional shards: the clips (for the split), then the normalisation
/// without the held-out clips and their examples.
pub(crate) fn scan_motions(
    stage1: &Normalization,
    shards: &[PathBuf],
    enc: &TextEncoder,
    frame: Frame,
    share: f64,
    examples: usize,
    mcfg: &MotionTrainConfig,
) -> Result<MotionScan, TrainError> {
    let mut clips = std::collections::BTreeSet::new();
    for s in shards {
        clips.extend(read_motions(s, enc, frame)?.0.into_iter().map(|r| r.clip));
    }
    let mut select = crate::validation::Selector::<()>::default();
    clips.iter().for_each(|c| select.offer(c, ()));
    let (split, _) = select.finish(share, "clips");
    let held = split.key_set();
    let rank: std::collections::HashMap<&str, usize> = split
        .keys
        .iter()
        .take(examples)
        .enumerate()
        .map(|(i, k)| (k.as_str(), i))
        .collect();
    let mut chosen: Vec<Option<MotionRow>> = vec![None; rank.len()];
    let norm = motion_normalization(stage1, shards, enc, frame, mcfg, |row| {
        if let Some(&i) = rank.get(row.clip.as_str())
            && chosen[i].as_ref().is_none_or(|c| row.key < c.key)
            && !row.captions.is_empty()
        {
            chosen[i] = Some(row.clone());
        }
        held.contains(&row.clip)
    })?;
    Ok(MotionScan {
        norm,
        split,
        held_out: chosen.into_iter().flatten().collect(),
    })
}

/// How a window's ground translation (x and z of the training frame) reaches the network; the
/// height (y) is a position in both. Recorded in `motion.json` (its `config`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GroundTranslation {
    /// Where the root is, from the window's start (runs recorded before this choice was). A
    /// frame's value then depends on where it sits in the window, which the network cannot
    /// see (its temporal positions are relative): on the demo's walks, samples jumped 1.3 m
    /// forward in four frames and then walked on the spot.
    Position,
    /// How far the root moved since the frame before (0 at the window's first frame), in the
    /// training frame: HumanML3D's root linear velocity (which it takes in the root's heading;
    /// here the world's, so that a sampled heading's error does not bend the path). It is the
    /// same at every frame of a steady walk, and sampling sums it back up.
    Velocity,
}

impl GroundTranslation {
    /// What a run recorded before the choice existed used.
    pub(crate) fn recorded_before() -> Self {
        GroundTranslation::Position
    }

    /// A window's frames (ground positions from its start, as [`window`] gives them) as the
    /// network sees them.
    pub(crate) fn encode(self, w: &mut [Pose]) {
        if self == GroundTranslation::Velocity {
            for f in (1..w.len()).rev() {
                for k in [TRANSLATION.start, TRANSLATION.start + 2] {
                    w[f][k] -= w[f - 1][k];
                }
            }
        }
    }

    /// The inverse of [`GroundTranslation::encode`]: a sampled motion's ground positions, its
    /// first frame above the origin as every window's is (the sampled step there, which
    /// training always saw as 0, is the sampler's error).
    pub(crate) fn decode(self, m: &mut [Pose]) {
        if self == GroundTranslation::Velocity {
            if let Some(first) = m.first_mut() {
                first[TRANSLATION.start] = 0.0;
                first[TRANSLATION.start + 2] = 0.0;
            }
            for f in 1..m.len() {
                for k in [TRANSLATION.start, TRANSLATION.start + 2] {
                    m[f][k] += m[f - 1][k];
                }
            }
        }
    }
}

/// Frames `start..start + len` of a motion, moved over the ground so that the window starts
/// above the origin (x = z = 0 of the training frame; the height is kept), as HumanML3D's
/// clips do: where a window was cut from a long walk says nothing about its text, and absolute
/// positions metres along would swamp the translation channels.
pub(crate) fn window(frames: &[Pose], start: usize, len: usize) -> Vec<Pose> {
    let (x, z) = (TRANSLATION.start, TRANSLATION.start + 2);
    let Some(first) = frames.get(start).filter(|_| len > 0) else {
        return Vec::new();
    };
    let (x0, z0) = (first[x], first[z]);
    frames[start..start + len]
        .iter()
        .map(|p| {
            let mut p = *p;
            p[x] -= x0;
            p[z] -= z0;
            p
        })
        .collect()
}

/// [`window`], as the network sees it under `ground`.
pub(crate) fn encoded_window(
    frames: &[Pose],
    start: usize,
    len: usize,
    ground: GroundTranslation,
) -> Vec<Pose> {
    let mut w = window(frames, start, len);
    ground.encode(&mut w);
    w
}

/// The stage-1 normalisation adapted to the motions: the translation channels' mean and std
/// taken over every frame of the motions; each rotation channel keeps the stage-1 mean, and its
/// std widens to the motions' RMS distance from that mean where that is larger, so that a
/// channel the stage-1 poses barely varied, or where they sat elsewhere (a small or synthetic
/// pose set), does not blow the motions' values up: they stay within a few units. A channel
/// constant in the motions is constant in the samples, at its value (their mean; a joint the
/// data never moves is not left to the model to reproduce: on the demo's motions, whose 99
/// unmoving channels it was not, samples of "a person walks" scattered 18–21° per joint
/// between frames at 300 steps, 11–13° with the rule). Rows the reader skips are left out, and
/// so are the clips `held_out` names (the validation set).
fn motion_normalization(
    stage1: &Normalization,
    shards: &[PathBuf],
    enc: &TextEncoder,
    frame: Frame,
    mcfg: &MotionTrainConfig,
    mut held_out: impl FnMut(&MotionRow) -> bool,
) -> Result<Normalization, TrainError> {
    let (mut sum, mut sq, mut n) = (vec![0f64; POSE_DIM], vec![0f64; POSE_DIM], 0f64);
    for s in shards {
        for row in read_motions(s, enc, frame)?.0 {
            if held_out(&row) {
                continue;
            }
            // Windows as training draws them (translation from each window's start, encoded), at up
            // to eight evenly spaced starts per clip.
            let len = row.frames.len().min(mcfg.frames.max(1));
            let last = row.frames.len() - len;
            let starts = (last + 1).min(8);
            for i in 0..starts {
                let start = if starts == 1 {
                    0
                } else {
                    i * last / (starts - 1)
                };
                for p in encoded_window(&row.frames, start, len, mcfg.ground) {
                    for (k, &v) in p.iter().enumerate() {
                        sum[k] += v as f64;
                        sq[k] += v as f64 * v as f64;
                    }
                    n += 1.0;
                }
            }
        }
    }
    if n == 0.0 {
        return Err(TrainError::Data {
            path: shards.first().cloned().unwrap_or_default(),
            detail: "the motion shards hold no trainable example (see skipped_rows.jsonl)".into(),
        });
    }
    Ok(adapt(stage1, &sum, &sq, n, frame))
}

/// [`motion_normalization`] from the motions' per-channel sums and sums of squares over `n`
/// frames.
fn adapt(stage1: &Normalization, sum: &[f64], sq: &[f64], n: f64, frame: Frame) -> Normalization {
    let mut norm = stage1.clone();
    // Constant in the motions, not in stage 1's poses: decided again here.
    norm.constant.clear();
    for k in 0..POSE_DIM {
        let mean = sum[k] / n;
        let sd = (sq[k] / n - mean * mean).max(0.0).sqrt();
        if TRANSLATION.contains(&k) {
            norm.mean[k] = mean as f32;
            norm.std[k] = if sd < 1e-6 { 1.0 } else { sd as f32 };
            if sd < 1e-6 {
                norm.constant.push(k);
            }
        } else if sd < 1e-6 {
            // The same in every frame of every motion (a joint the data never moves): that
            // value, exactly, in every sample. The std stays stage 1's.
            norm.mean[k] = mean as f32;
            norm.constant.push(k);
        } else {
            // The motions' RMS distance from the stage-1 mean: their own spread and how far
            // their mean sits from stage 1's.
            let shift = mean - norm.mean[k] as f64;
            let rms = (sd * sd + shift * shift).sqrt();
            if rms > norm.std[k] as f64 {
                norm.std[k] = rms as f32;
            }
        }
    }
    norm.frame = frame.name().into();
    norm
}

/// A batch of normalised motion windows, padded to the longest.
pub(crate) struct MotionBatch {
    /// `[B·F·135]`, padded frames 0.
    pub(crate) x: Vec<f32>,
    /// Real frames per motion.
    pub(crate) lengths: Vec<usize>,
    /// F.
    pub(crate) frames: usize,
    /// One caption per motion ("" = the null text).
    pub(crate) captions: Vec<String>,
}

/// The data side of a run: the streams and the generator of every data choice (which set, which
/// window, which caption, whether it is dropped). Not checkpointed: a resumed run replays it
/// from the seed, as it does the streams.
pub(crate) struct Draw {
    pub(crate) cond: ShardStream<MotionRow>,
    pub(crate) uncond: Option<ShardStream<MotionRow>>,
    pub(crate) rng: Rng,
}

impl Draw {
    /// The streams of a run over `data` (the conditional one without the clips `split` holds
    /// out) and the generator of its choices, each seeded from the run's seed.
    pub(crate) fn new(
        data: &MotionData,
        cfg: &TrainConfig,
        frame: Frame,
        split: &crate::validation::Split,
    ) -> Self {
        let stream = |shards: &[PathBuf], salt: u64, read| {
            ShardStream::with_reader(
                shards.to_vec(),
                cfg.shuffle_buffer,
                Rng(cfg.seed ^ salt),
                frame,
                read,
            )
        };
        Draw {
            cond: stream(&data.shards, salt::MOTION_STREAM, read_motions)
                .holding_out(std::sync::Arc::new(split.key_set())),
            uncond: (!data.unconditional.is_empty()).then(|| {
                stream(
                    &data.unconditional,
                    salt::UNCONDITIONAL_STREAM,
                    read_unconditional,
                )
            }),
            rng: Rng(cfg.seed ^ salt::MOTION_DRAW),
        }
    }

    /// The rows both streams skipped since the last call.
    pub(crate) fn take_skipped(&mut self) -> Vec<SkippedRow> {
        let mut skipped = std::mem::take(&mut self.cond.skipped);
        if let Some(u) = &mut self.uncond {
            skipped.append(&mut u.skipped);
        }
        skipped
    }

    /// Draws and drops the first `steps` batches (a resumed run's), forgetting the rows they
    /// skipped: the run that drew them first recorded those.
    pub(crate) fn replay(
        &mut self,
        steps: usize,
        enc: &TextEncoder,
        norm: &Normalization,
        cfg: &TrainConfig,
        mcfg: &MotionTrainConfig,
    ) -> Result<(), TrainError> {
        for _ in 0..steps {
            self.batch(enc, norm, cfg, mcfg)?;
        }
        self.cond.skipped.clear();
        if let Some(u) = &mut self.uncond {
            u.skipped.clear();
        }
        Ok(())
    }

    pub(crate) fn batch(
        &mut self,
        enc: &TextEncoder,
        norm: &Normalization,
        cfg: &TrainConfig,
        mcfg: &MotionTrainConfig,
    ) -> Result<MotionBatch, TrainError> {
        let mut windows: Vec<Vec<Pose>> = Vec::with_capacity(cfg.batch_size);
        let mut captions = Vec::with_capacity(cfg.batch_size);
        for _ in 0..cfg.batch_size {
            let take_uncond =
                self.uncond.is_some() && self.rng.uniform() < mcfg.unconditional_share;
            let row = match (&mut self.uncond, take_uncond) {
                (Some(u), true) => u.next_row(enc)?,
                _ => self.cond.next_row(enc)?,
            };
            let caption = if row.captions.is_empty() {
                String::new()
            } else {
                let c = row.captions[self.rng.below(row.captions.len())].clone();
                if self.rng.uniform() < cfg.cond_drop {
                    String::new()
                } else {
                    c
                }
            };
            let n = row.frames.len();
            let len = n.min(mcfg.frames);
            let start = self.rng.below(n - len + 1);
            windows.push(encoded_window(&row.frames, start, len, mcfg.ground));
            captions.push(caption);
        }
        let frames = windows.iter().map(Vec::len).max().unwrap_or(1);
        let mut x = vec![0f32; cfg.batch_size * frames * POSE_DIM];
        for (b, w) in windows.iter().enumerate() {
            for (f, p) in w.iter().enumerate() {
                let at = (b * frames + f) * POSE_DIM;
                x[at..at + POSE_DIM].copy_from_slice(&norm.apply(p));
            }
        }
        Ok(MotionBatch {
            x,
            lengths: windows.iter().map(Vec::len).collect(),
            frames,
            captions,
        })
    }
}

impl MotionBatch {
    /// The motions `part` of the batch (a rank's share), padded as the whole batch is.
    pub(crate) fn share(self, part: std::ops::Range<usize>) -> MotionBatch {
        let per = self.frames * POSE_DIM;
        MotionBatch {
            x: self.x[part.start * per..part.end * per].to_vec(),
            lengths: self.lengths[part.clone()].to_vec(),
            frames: self.frames,
            captions: self.captions[part].to_vec(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_window_starts_above_the_origin_and_keeps_its_height_and_rotations() {
        let frames: Vec<Pose> = (0..5)
            .map(|i| {
                let mut p = pose::skeleton::rest_pose();
                p[7] = 0.1 * i as f32;
                p[TRANSLATION].copy_from_slice(&[
                    2.0 + i as f32,
                    0.9 + 0.01 * i as f32,
                    -3.0 - 0.5 * i as f32,
                ]);
                p
            })
            .collect();
        let w = window(&frames, 2, 3);
        assert_eq!(w.len(), 3);
        for (k, p) in w.iter().enumerate() {
            let src = &frames[2 + k];
            assert_eq!(&p[..TRANSLATION.start], &src[..TRANSLATION.start]);
            let t = &p[TRANSLATION];
            assert!((t[0] - k as f32).abs() < 1e-6, "{t:?}");
            assert_eq!(t[1], src[TRANSLATION.start + 1]);
            assert!((t[2] + 0.5 * k as f32).abs() < 1e-6, "{t:?}");
        }
        assert!(window(&frames, 0, 0).is_empty());
        assert!(window(&[], 0, 0).is_empty());
    }

    #[test]
    fn the_ground_velocity_is_each_frames_step_and_decodes_to_the_positions() {
        let frames: Vec<Pose> = [(0.0, 0.0), (0.5, 1.0), (0.5, 3.0), (-1.0, 3.5)]
            .iter()
            .map(|&(x, z)| {
                let mut p = pose::skeleton::rest_pose();
                p[TRANSLATION].copy_from_slice(&[x, 0.9, z]);
                p
            })
            .collect();
        // Steps by hand: x 0, 0.5, 0, -1.5; z 0, 1, 2, 0.5; the height is kept.
        let mut v = frames.clone();
        GroundTranslation::Velocity.encode(&mut v);
        let got: Vec<[f32; 3]> = v
            .iter()
            .map(|p| {
                [
                    p[TRANSLATION.start],
                    p[TRANSLATION.start + 1],
                    p[TRANSLATION.start + 2],
                ]
            })
            .collect();
        assert_eq!(
            got,
            [
                [0.0, 0.9, 0.0],
                [0.5, 0.9, 1.0],
                [0.0, 0.9, 2.0],
                [-1.5, 0.9, 0.5]
            ]
        );
        for (a, b) in v.iter().zip(&frames) {
            assert_eq!(&a[..TRANSLATION.start], &b[..TRANSLATION.start]);
        }
        GroundTranslation::Velocity.decode(&mut v);
        assert_eq!(v, frames);
        // A sampled first step (training only ever saw 0 there) is not carried into the path.
        GroundTranslation::Velocity.encode(&mut v);
        v[0][TRANSLATION.start] = -0.2;
        v[0][TRANSLATION.start + 2] = 0.3;
        GroundTranslation::Velocity.decode(&mut v);
        assert_eq!(v, frames);
        let mut p = frames.clone();
        GroundTranslation::Position.encode(&mut p);
        assert_eq!(p, frames);
        GroundTranslation::Position.decode(&mut p);
        assert_eq!(p, frames);
        // Encoded windows: from the window's start, then stepped.
        let w = encoded_window(&frames, 1, 3, GroundTranslation::Velocity);
        assert_eq!(w[0][TRANSLATION.start + 2], 0.0);
        assert_eq!(w[1][TRANSLATION.start + 2], 2.0);
        assert_eq!(w[2][TRANSLATION.start], -1.5);
    }

    #[test]
    fn a_channel_the_motions_never_move_is_their_value_in_every_sample() {
        let frame = Frame::Training;
        let mut stage1 = Normalization {
            mean: vec![0.5; POSE_DIM],
            std: vec![0.2; POSE_DIM],
            constant: vec![7],
            frame: frame.name().into(),
        };
        stage1.mean[3] = 0.1;
        // Two frames: channel 3 constant at 0.9, channel 4 at 0.4 and 0.6 (its mean 0.5 is
        // stage 1's, rms 0.1 < 0.2: the std stays), channel 5 at 1.4 and 1.6 (rms from 0.5
        // is √(0.1² + 1²): widened), the rest at stage 1's mean.
        let frames: [[f64; 3]; 2] = [[0.9, 0.4, 1.4], [0.9, 0.6, 1.6]];
        let (mut sum, mut sq) = (vec![0.0; POSE_DIM], vec![0.0; POSE_DIM]);
        for f in &frames {
            for (k, v) in
                (0..POSE_DIM).map(|k| (k, if (3..6).contains(&k) { f[k - 3] } else { 0.5 }))
            {
                sum[k] += v;
                sq[k] += v * v;
            }
        }
        let norm = adapt(&stage1, &sum, &sq, 2.0, frame);
        assert!(
            (norm.mean[3] - 0.9).abs() < 1e-6 && norm.std[3] == 0.2,
            "{} {}",
            norm.mean[3],
            norm.std[3]
        );
        assert!(norm.constant.contains(&3));
        assert_eq!((norm.mean[4], norm.std[4]), (0.5, 0.2));
        assert!(
            (norm.std[5] as f64 - 1.01f64.sqrt()).abs() < 1e-5,
            "{}",
            norm.std[5]
        );
        assert!(!norm.constant.contains(&4) && !norm.constant.contains(&5));
        // Stage 1's constant channel 7 is constant in these motions too (at stage 1's mean).
        assert!(norm.constant.contains(&7));
        // Whatever a sample holds there, it comes out as the motions' value.
        let mut x = vec![3.0f32; POSE_DIM];
        x[4] = 1.0;
        let out = norm.invert(&x);
        assert!((out[3] - 0.9).abs() < 1e-6, "{}", out[3]);
        assert!((out[4] - 0.7).abs() < 1e-6, "{}", out[4]);
    }
}

//! Stage 2 end to end on CPU, on generated motions whose caption decides them ("waves the left
//! hand", "walks forward", "raises both arms"): a short stage-1 run on their frames, then the
//! motion U-Net built on its weights computes exactly stage 1 on every frame; fine-tuned on the
//! motions (with an unconditional set beside them) with the shipped defaults, its loss on a
//! fixed evaluation batch falls, its own validation retrieves held-out clips by their captions
//! (R@1 ≥ 0.9, within twice the angle between real clips of one caption) and most guided
//! samples are nearest their own prompt's motion; a stopped run resumed from
//! its checkpoint ends bit-identical to an unbroken one; bad input is refused before anything
//! is written.

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

mod common;

use burn::prelude::*;
use burn::tensor::TensorData;
use dataset::motion::MotionRecord;
use pose::Pose;
use pose::rotation::{axis_angle_to_matrix, matrix_to_6d};
use pose::skeleton::rest_pose;
use train::motion::MotionRun;
use train::motion::model::{FrameMask, MotionUNet, MotionUNetConfig};
use train::motion::{MotionData, MotionTrainConfig, train_motion};
use train::pose::PoseUNetConfig;
use train::pose::train;
use train::run::{StepLog, TrainConfig, TrainSummary};
use train::sampling::{SampleConfig, Sampler};

/// The backend's random generator is process-wide: tests that seed it take turns.
static SEEDED: std::sync::Mutex<()> = std::sync::Mutex::new(());

const FRAMES: usize = 24;
/// Clips of each prompt's motion.
const CLIPS: usize = 48;
const PROMPTS: [&str; 3] = ["waves the left hand", "walks forward", "raises both arms"];

fn minilm() -> PathBuf {
    train::text::installed_minilm().expect("scripts/setup.sh installs all-MiniLM-L6-v2")
}

/// The rest pose with joints rotated (axis-angle per joint), at `trans`.
fn posed(rot: &[(usize, [f32; 3])], trans: [f32; 3]) -> Pose {
    let mut p = rest_pose();
    for (j, aa) in rot {
        p[6 * j..6 * j + 6].copy_from_slice(&matrix_to_6d(&axis_angle_to_matrix(*aa)));
    }
    p[132..135].copy_from_slice(&trans);
    p
}

/// Motion `k` of [`PROMPTS`] (and 3: a squat, for the unconditional set), 20 fps, y up,
/// facing +z, starting at x = z = 0.
fn motion(k: usize) -> Vec<Pose> {
    varied(k, 0)
}

/// Clip `v` of motion `k`: clip 0 is [`motion`]; the others start at another phase, move by up
/// to 15 % more or less, and hold every body joint 5° apart.
fn varied(k: usize, v: usize) -> Vec<Pose> {
    let mut rng = train::rng::Rng(1000 + v as u64);
    let (phase, scale) = if v == 0 {
        (0.0, 1.0)
    } else {
        (
            rng.uniform() as f32 * 0.5,
            0.85 + 0.3 * rng.uniform() as f32,
        )
    };
    // Like people, no two clips hold a joint the same way: each body joint of clip v > 0 is
    // turned by 5° about a random axis for the whole clip (no channel is constant).
    let five = 5f32.to_radians();
    let joints: [pose::rotation::Mat3; 22] = std::array::from_fn(|_| {
        let a = [rng.normal(), rng.normal(), rng.normal()];
        let n = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
        let angle = if v == 0 { 0.0 } else { five };
        axis_angle_to_matrix(a.map(|x| x / n * angle))
    });
    (0..FRAMES)
        .map(|f| {
            let t = f as f32 / 20.0 + phase;
            let u = f as f32 / (FRAMES - 1) as f32;
            let w = 2.0 * std::f32::consts::PI * t;
            match k {
                0 => posed(
                    &[
                        (16, [0.0, 0.0, -1.3 * scale]),
                        (18, [0.0, 1.2 * scale * (1.5 * w).sin(), 0.0]),
                    ],
                    [0.0, 0.9, 0.0],
                ),
                1 => posed(
                    &[
                        (1, [0.6 * scale * w.sin(), 0.0, 0.0]),
                        (2, [-0.6 * scale * w.sin(), 0.0, 0.0]),
                        (4, [0.4 * scale * (1.0 + w.cos()), 0.0, 0.0]),
                        (5, [0.4 * scale * (1.0 - w.cos()), 0.0, 0.0]),
                    ],
                    [0.0, 0.9, 1.3 * scale * (t - phase)],
                ),
                2 => posed(
                    &[
                        (16, [0.0, 0.0, 1.3 * scale * u]),
                        (17, [0.0, 0.0, -1.3 * scale * u]),
                    ],
                    [0.0, 0.9, 0.0],
                ),
                _ => posed(
                    &[(4, [1.4 * u, 0.0, 0.0]), (5, [1.4 * u, 0.0, 0.0])],
                    [0.0, 0.9 - 0.4 * u, 0.0],
                ),
            }
        })
        .map(|p| offset(p, &joints))
        .collect()
}

/// `p` with each body joint turned by its rotation in `joints` (identities: unchanged).
fn offset(mut p: Pose, joints: &[pose::rotation::Mat3; 22]) -> Pose {
    for (j, n) in joints.iter().enumerate().skip(1) {
        let d: [f32; 6] = p[6 * j..6 * j + 6].try_into().expect("6");
        let m = pose::rotation::sixd_to_matrix(&d).expect("a rotation");
        let r: pose::rotation::Mat3 = std::array::from_fn(|a| {
            std::array::from_fn(|b| (0..3).map(|c| m[a][c] * n[c][b]).sum())
        });
        p[6 * j..6 * j + 6].copy_from_slice(&matrix_to_6d(&r));
    }
    p
}

fn record(key: String, frames: Vec<Pose>, captions: Vec<String>) -> MotionRecord {
    MotionRecord {
        key,
        split: "train".into(),
        source: "generated".into(),
        start_frame: 0,
        end_frame: frames.len() as i32,
        mirrored: false,
        fps: 20.0,
        betas: [0.0; 10],
        tokens: captions.iter().map(|_| String::new()).collect(),
        captions,
        pose: frames,
    }
}

fn write_motions(path: &Path, rows: &[MotionRecord]) -> PathBuf {
    let bytes = dataset::motion::encode_motion_shard(rows, 1, &[]).expect("encode");
    std::fs::write(path, bytes).expect("write shard");
    path.to_path_buf()
}

/// The generated data: the conditional shard (10 of each prompt's motion; "waves" also
/// captioned "a person waves with the left hand", so that one caption is drawn of several),
/// an unconditional shard of squats, and stage 1's pose shards (every frame, its caption).
struct Data {
    _dir: tempfile::TempDir,
    root: PathBuf,
    motions: PathBuf,
    unconditional: PathBuf,
    stage1: PathBuf,
    pose_shard: PathBuf,
}

fn data() -> &'static Data {
    static DATA: OnceLock<Data> = OnceLock::new();
    DATA.get_or_init(|| {
        let dir = tempfile::tempdir().expect("tmp");
        let root = dir.path().to_path_buf();
        // 48 clips of each: enough to hold out 64 for validation.
        let rows: Vec<MotionRecord> = (0..3 * CLIPS)
            .map(|i| {
                let k = i % 3;
                let mut caps = vec![PROMPTS[k].to_string()];
                if k == 0 {
                    caps.push("a person waves with the left hand".into());
                }
                record(format!("m{i}"), varied(k, i / 3), caps)
            })
            .collect();
        let motions = write_motions(&root.join("motions.parquet"), &rows);
        let squats: Vec<MotionRecord> = (0..6)
            .map(|i| record(format!("gta{i}"), motion(3), vec![]))
            .collect();
        let unconditional = write_motions(&root.join("gta.parquet"), &squats);
        let poses = (0..3 * FRAMES * 4).map(|i| {
            let k = i % 3;
            (
                PROMPTS[k].to_string(),
                varied(k, i % CLIPS)[(i / 3) % FRAMES],
            )
        });
        // In the training frame, as the motions are (unmarked shards are the camera frame).
        let frame = vec![(
            dataset::FRAME_KEY.to_string(),
            pose::frame::Frame::Training.name().to_string(),
        )];
        let shards = common::shards_with(&root.join("poses"), poses, 100, frame);
        let pose_shard = shards[0].clone();
        let stage1 = root.join("stage1");
        // The shipped defaults: only the length and the batch are set.
        let cfg = TrainConfig {
            steps: 300,
            batch_size: 32,
            ..TrainConfig::default()
        };
        let _turn = SEEDED.lock().unwrap_or_else(|e| e.into_inner());
        train(
            shards,
            &stage1,
            &small(),
            &cfg,
            &minilm(),
            train::run::Job {
                device: &Device::flex().autodiff(),
                world: &train::collective::World::single(),
                threads: common::threads(),
                on_log: &mut |_| ControlFlow::Continue(()),
            },
        )
        .expect("stage 1 trains");
        Data {
            _dir: dir,
            root,
            motions,
            unconditional,
            stage1,
            pose_shard,
        }
    })
}

fn small() -> PoseUNetConfig {
    PoseUNetConfig::new(vec![64, 128])
        .with_input_skip(Some(true))
        .with_blocks_per_level(1)
        .with_heads(4)
        .with_groups(2)
        .with_text_dim(384)
}

/// The shipped defaults, only the length and the batch set.
fn stage2_cfg(steps: usize) -> TrainConfig {
    TrainConfig {
        steps,
        batch_size: 16,
        ..TrainConfig::default()
    }
}

fn motion_cfg() -> MotionTrainConfig {
    MotionTrainConfig {
        frames: FRAMES,
        unconditional_share: 0.25,
        ..MotionTrainConfig::default()
    }
}

fn stage2(
    run: &Path,
    cfg: &TrainConfig,
    stop_at: Option<usize>,
) -> Result<(TrainSummary, Vec<StepLog>), train::TrainError> {
    let d = data();
    let mut logs = Vec::new();
    let s = train_motion(
        &MotionData {
            shards: vec![d.motions.clone()],
            unconditional: vec![d.unconditional.clone()],
        },
        &d.stage1,
        run,
        cfg,
        &motion_cfg(),
        None,
        train::run::Job {
            device: &Device::flex().autodiff(),
            world: &train::collective::World::single(),
            threads: common::threads(),
            on_log: &mut |l| {
                logs.push(l.clone());
                if stop_at.is_some_and(|s| l.step >= s) {
                    ControlFlow::Break(())
                } else {
                    ControlFlow::Continue(())
                }
            },
        },
    )?;
    Ok((s, logs))
}

/// The hybrid loss of a motion model on a fixed batch: [`PROMPTS`]' motions, each at steps
/// 100, 300, 500, 700 and 900 with fixed noise, normalised as `run` is; the run's EMA when
/// `trained`, else the model it started from (the stage-1 EMA with fresh temporal layers).
fn eval_loss(stage1: &Path, run: &Path, trained: bool) -> f64 {
    let device = Device::flex();
    let spatial_cfg: PoseUNetConfig =
        serde_json::from_str(&std::fs::read_to_string(stage1.join("config.json")).expect("config"))
            .expect("json");
    let spatial = train::params::load(
        spatial_cfg.init(&device).expect("valid"),
        &stage1.join("ema.safetensors"),
        None,
        &device,
    )
    .expect("stage-1 weights");
    let net = MotionUNet::new(spatial, &MotionUNetConfig::of(spatial_cfg), &device).expect("valid");
    let net = if trained {
        train::params::load(net, &run.join("ema.safetensors"), None, &device).expect("weights")
    } else {
        net
    };
    let norm: train::data::Normalization = serde_json::from_str(
        &std::fs::read_to_string(run.join("normalization.json")).expect("norm"),
    )
    .expect("json");
    let steps = [100usize, 300, 500, 700, 900];
    let (b, f) = (3 * steps.len(), FRAMES);
    let mut x = Vec::with_capacity(b * f * 135);
    let mut prompts = Vec::new();
    let mut t = Vec::new();
    // The run's ground translation, as training sees it: each frame's step (by hand here).
    let motion_json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("motion.json")).expect("motion"))
            .expect("json");
    let velocity = motion_json["config"]["ground"] == "velocity";
    for (k, p) in PROMPTS.iter().enumerate() {
        for &s in &steps {
            let m = motion(k);
            for (i, frame) in m.iter().enumerate() {
                let mut frame = *frame;
                if velocity && i > 0 {
                    for c in [132, 134] {
                        frame[c] -= m[i - 1][c];
                    }
                }
                x.extend_from_slice(&norm.apply(&frame));
            }
            prompts.push(*p);
            t.push(s);
        }
    }
    let mut rng = train::rng::Rng(99);
    let noise: Vec<f32> = (0..b * f * 135).map(|_| rng.normal()).collect();
    let x0 = Tensor::<2>::from_data(TensorData::new(x, [b * f, 135]), &device);
    let noise = Tensor::<2>::from_data(TensorData::new(noise, [b * f, 135]), &device);
    let t_rows: Vec<usize> = t.iter().flat_map(|&s| [s; FRAMES]).collect();
    let schedule = train::diffusion::Schedule::cosine(1000);
    let xt = schedule.q_sample(x0.clone(), &t_rows, noise.clone());
    let enc = train::text::TextEncoder::load(&minilm(), &device).expect("encoder");
    let text = enc.encode(&prompts, false, &device).expect("encodes");
    let ctx = net.text_context(text.tokens, text.mask);
    let out = net.forward(
        xt.clone(),
        &FrameMask::new(&vec![f; b], f, &device),
        &t,
        &ctx,
        text.pooled,
    );
    let terms = train::diffusion::hybrid_loss(&schedule, out, x0, xt, noise, &t_rows, 1.0);
    terms.loss.into_scalar::<f32>() as f64
}

fn mean_frame_dist(a: &[Pose], b: &[Pose]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| {
            x.iter()
                .zip(y)
                .map(|(p, q)| (p - q) * (p - q))
                .sum::<f32>()
                .sqrt()
        })
        .sum::<f32>()
        / a.len() as f32
}

#[test]
fn on_real_stage_1_weights_the_motion_model_starts_as_stage_1_on_every_frame() {
    let d = data();
    let device = Device::flex();
    let spatial = train::params::load(
        small().init(&device).expect("valid"),
        &d.stage1.join("ema.safetensors"),
        None,
        &device,
    )
    .expect("stage-1 weights");
    let net =
        MotionUNet::new(spatial.clone(), &MotionUNetConfig::of(small()), &device).expect("valid");
    let enc = train::text::TextEncoder::load(&minilm(), &device).expect("encoder");
    let text = enc.encode(&PROMPTS[..2], false, &device).expect("encodes");
    let (b, f) = (2, FRAMES);
    let x = Tensor::<2>::random(
        [b * f, 135],
        burn::tensor::Distribution::Normal(0.0, 1.0),
        &device,
    );
    let ctx = net.text_context(text.tokens.clone(), text.mask.clone());
    let got = net.forward(
        x.clone(),
        &FrameMask::new(&[f, f], f, &device),
        &[40, 700],
        &ctx,
        text.pooled.clone(),
    );
    let idx: Vec<i64> = (0..b * f).map(|i| (i / f) as i64).collect();
    let idx = Tensor::<1, Int>::from_data(TensorData::new(idx, [b * f]), &device);
    let t: Vec<usize> = (0..b * f).map(|i| if i < f { 40 } else { 700 }).collect();
    let want = spatial.forward_with(x, &t, &ctx.select(&idx), text.pooled.select(0, idx));
    let scale = want.clone().abs().max().into_scalar::<f32>();
    let diff = (got - want).abs().max().into_scalar::<f32>();
    assert!(scale > 1e-2, "stage 1's output is trivial ({scale})");
    assert!(
        diff < 1e-5,
        "differs from stage 1 by {diff} (values up to {scale})"
    );
}

#[test]
fn captions_that_decide_motions_are_learned() {
    let d = data();
    let run = d.root.join("learn");
    let (summary, logs) = {
        let _turn = SEEDED.lock().unwrap_or_else(|e| e.into_inner());
        stage2(&run, &stage2_cfg(300), None).expect("trains")
    };
    let (first, last) = (
        summary.first_loss.expect("logged"),
        summary.last_loss.expect("logged"),
    );
    assert!(last < first, "loss {first} → {last}: {logs:?}");
    // The loss on a fixed evaluation batch (every prompt's motion at five noise levels, fixed
    // noise): the stage-1 start against the fine-tuned EMA.
    let (start, end) = (
        eval_loss(&d.stage1, &run, false),
        eval_loss(&d.stage1, &run, true),
    );
    eprintln!("evaluation loss: {start:.4} at the start, {end:.4} after fine-tuning");
    // Measured: 0.911 → 0.299 (without the input skip, 1.013 → 0.608). Fixed noise and steps:
    // any fall is the training's.
    assert!(end < 0.9 * start, "evaluation loss {start} → {end}");
    assert_eq!((summary.skipped, summary.rows_skipped), (0, 0));
    // The run's own validation: 64 held-out clips, their motions sampled at their length.
    assert_eq!(summary.held_out, 64);
    let v = summary.validation.as_ref().expect("validated");
    let r = v.retrieval.as_ref().expect("retrieval");
    eprintln!("stage-2 validation at step 300: {v:?}");
    assert_eq!((r.captions, r.gallery), (64, 32));
    // How close real motions of one caption are to each other: each held-out clip against
    // the next clip of its motion (another phase, amplitude and joint offsets). A model that
    // samples the data's distribution lands about there.
    let data: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("data.json")).expect("data.json"))
            .expect("json");
    let mut real: Vec<f32> = data["validation"]["keys"]
        .as_array()
        .expect("keys")
        .iter()
        .map(|k| {
            let i: usize = k.as_str().expect("key")[1..].parse().expect("m<i>");
            let (k, v) = (i % 3, i / 3);
            let other = 1 + v % (CLIPS - 1);
            train::validation::motion_angle(&varied(k, v), &varied(k, other)).to_degrees()
        })
        .collect();
    real.sort_by(|a, b| a.total_cmp(b));
    let real = real[real.len() / 2];
    eprintln!(
        "real clips of one caption: median {real:.1}° apart; samples {:.1}° from their own",
        r.median_angle_deg
    );
    // Measured: 11.7° against 7.3° between real clips (13.1° without the input skip). With the
    // EMA at 0.999 from step 0 the evaluation loss above barely moves (1.013 → 0.981) and this
    // test fails there.
    assert!(r.r1 >= 0.9, "R@1 {r:?}");
    assert!(
        r.median_angle_deg <= 2.0 * real as f64,
        "median angle {r:?}, real clips {real}°"
    );
    // How far frames move: the held-out clips' own figure, recomputed here from the keys.
    let fs = v
        .frame_step
        .as_ref()
        .expect("stage 2 reports the frame step");
    let mut steps: Vec<f64> = data["validation"]["keys"]
        .as_array()
        .expect("keys")
        .iter()
        .take(r.captions)
        .map(|k| {
            let i: usize = k.as_str().expect("key")[1..].parse().expect("m<i>");
            let clip = varied(i % 3, i / 3);
            let m = &clip[..clip.len().min(FRAMES)];
            (train::validation::frame_step(m) as f64).to_degrees()
        })
        .collect();
    steps.sort_by(f64::total_cmp);
    let m = steps.len();
    let real_step = if m % 2 == 1 {
        steps[m / 2]
    } else {
        (steps[m / 2 - 1] + steps[m / 2]) / 2.0
    };
    eprintln!(
        "frames move {:.1}° per frame in the samples, {:.1}° in the held-out clips",
        fs.samples_deg, fs.real_deg
    );
    assert!(
        (fs.real_deg - real_step).abs() < 1e-3,
        "{fs:?} vs {real_step}"
    );
    // Measured: samples 4.5° per frame against 1.0°. Without the input skip they moved 10.4°,
    // the frames independent of each other (docs/motion.md, "A fifth look").
    assert!(
        fs.samples_deg.is_finite() && fs.samples_deg <= 6.0 * fs.real_deg,
        "{fs:?}"
    );
    let device = Device::flex();
    let r = MotionRun::load(&run, None, &device).expect("loads");
    let sc = SampleConfig {
        guidance: 3.0,
        steps: 25,
        seed: 3,
        num: 3,
        sampler: Sampler::Ddim,
    };
    let samples = r.sample(&PROMPTS, FRAMES, &sc, &device).expect("samples");
    assert_eq!(samples.len(), 9);
    let targets: Vec<Vec<Pose>> = (0..3).map(motion).collect();
    let mut right = 0;
    let mut report = Vec::new();
    for (i, s) in samples.iter().enumerate() {
        assert_eq!(s.len(), FRAMES);
        let dist: Vec<f32> = targets.iter().map(|t| mean_frame_dist(s, t)).collect();
        let nearest = (0..3)
            .min_by(|a, b| dist[*a].total_cmp(&dist[*b]))
            .expect("3");
        right += usize::from(nearest == i / 3);
        report.push((PROMPTS[i / 3], dist));
    }
    // "Most": at least 7 of 9, by the mean per-frame L2 distance over the 135 channels.
    assert!(right >= 7, "{right}/9 nearest their own prompt: {report:?}");
    // The walks go forward: the clip's 1.3 m/s, about 1.5 m over the window, and every frame a
    // step ahead (the ground velocity; with ground positions a window's distance is where its
    // frame sits, which the network cannot see).
    let z = pose::TRANSLATION.start + 2;
    let clip = motion(1);
    let real = clip[FRAMES - 1][z] - clip[0][z];
    for s in &samples[3..6] {
        let travel = s[FRAMES - 1][z] - s[0][z];
        let ahead = s.windows(2).filter(|w| w[1][z] > w[0][z]).count();
        let path: Vec<f32> = s.iter().map(|p| p[z]).collect();
        eprintln!(
            "walk sample: {travel:.2} m (the clip {real:.2} m), {ahead}/{} steps ahead: {path:.2?}",
            FRAMES - 1
        );
        assert!(
            travel > 0.5 * real && travel < 3.0 * real && ahead >= FRAMES - 4,
            "a walk sample moves {travel} m ({ahead} steps ahead) against the clip's {real} m: {path:?}"
        );
    }
}

#[test]
fn a_stopped_motion_run_resumed_from_its_checkpoint_ends_bit_identical() {
    let d = data();
    let _turn = SEEDED.lock().unwrap_or_else(|e| e.into_inner());
    let cfg = TrainConfig {
        checkpoint_every: 1000,
        log_every: 5,
        eval_every: Some(20),
        ..stage2_cfg(40)
    };
    let whole = d.root.join("whole");
    stage2(&whole, &cfg, None).expect("trains");
    let parts = d.root.join("parts");
    let (s, _) = stage2(&parts, &cfg, Some(25)).expect("trains");
    assert_eq!(s.steps, 25, "stopped at the metrics line of step 25");
    let (s, _) = stage2(&parts, &cfg, None).expect("resumes");
    assert_eq!((s.resumed_at, s.steps), (25, 40));
    for f in ["model.safetensors", "ema.safetensors"] {
        assert_eq!(
            std::fs::read(whole.join(f)).expect("read"),
            std::fs::read(parts.join(f)).expect("read"),
            "{f} differs"
        );
    }
    // A stage-2 run is not resumed as a stage-1 run.
    let e = train(
        vec![d.pose_shard.clone()],
        &whole,
        &small(),
        &TrainConfig {
            steps: 2,
            batch_size: 4,
            ..TrainConfig::default()
        },
        &minilm(),
        train::run::Job {
            device: &Device::flex().autodiff(),
            world: &train::collective::World::single(),
            threads: common::threads(),
            on_log: &mut |_| ControlFlow::Continue(()),
        },
    )
    .map(|_| ())
    .expect_err("refused")
    .to_string();
    assert!(e.contains("is a stage-2 (motion) run"), "{e}");
}

#[test]
fn bad_input_is_refused_before_anything_is_written() {
    let d = data();
    let run = d.root.join("never");
    let go = |data: MotionData, init: &Path, mcfg: MotionTrainConfig| {
        train_motion(
            &data,
            init,
            &run,
            &stage2_cfg(5),
            &mcfg,
            None,
            train::run::Job {
                device: &Device::flex().autodiff(),
                world: &train::collective::World::single(),
                threads: common::threads(),
                on_log: &mut |_| ControlFlow::Continue(()),
            },
        )
        .map(|_| ())
        .expect_err("refused")
        .to_string()
    };
    let motions = || MotionData {
        shards: vec![d.motions.clone()],
        unconditional: vec![],
    };
    let pose_shard = d.pose_shard.clone();
    let e = go(
        MotionData {
            shards: vec![pose_shard.clone()],
            unconditional: vec![],
        },
        &d.stage1,
        motion_cfg(),
    );
    assert!(
        e.contains("not a motion shard") && e.contains(&pose_shard.display().to_string()),
        "{e}"
    );
    let e = go(motions(), &d.root.join("nowhere"), motion_cfg());
    assert!(e.contains("no such run folder"), "{e}");
    let incomplete = d.root.join("incomplete");
    std::fs::create_dir_all(&incomplete).expect("mkdir");
    std::fs::copy(d.stage1.join("config.json"), incomplete.join("config.json")).expect("copy");
    let e = go(motions(), &incomplete, motion_cfg());
    assert!(e.contains("not a complete stage-1 run"), "{e}");
    let e = go(
        motions(),
        &d.stage1,
        MotionTrainConfig {
            frames: 0,
            ..motion_cfg()
        },
    );
    assert!(e.contains("frames = 0"), "{e}");
    let e = go(
        motions(),
        &d.stage1,
        MotionTrainConfig {
            frames: 5000,
            ..motion_cfg()
        },
    );
    assert!(e.contains("frames = 5000"), "{e}");
    assert!(!run.exists(), "a refused run wrote {}", run.display());
    // A stage-1 run folder as --out is not resumed as a motion run, nor the other way round.
    let e = train_motion(
        &motions(),
        &d.stage1,
        &d.stage1,
        &stage2_cfg(5),
        &motion_cfg(),
        None,
        train::run::Job {
            device: &Device::flex().autodiff(),
            world: &train::collective::World::single(),
            threads: common::threads(),
            on_log: &mut |_| ControlFlow::Continue(()),
        },
    )
    .map(|_| ())
    .expect_err("refused")
    .to_string();
    assert!(e.contains("is a stage-1 run"), "{e}");
}

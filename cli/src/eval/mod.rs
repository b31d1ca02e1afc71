//! `tpp eval motion`: the HumanML3D test set through the T2M evaluator (the `eval` crate), for
//! motions another model made (`--motions`) or the real ones (`--reference`): reads the inputs,
//! checks them all before the first embedding, draws the progress bar, prints the table.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use eval::humanml3d::{self, Left};
use eval::protocol::{self, Inputs, Protocol, Row, Settings};

use crate::exit::UserError;

mod generate;
mod motions;

/// `tpp eval …`.
#[derive(Subcommand, Debug)]
pub enum EvalCommand {
    /// R-precision, FID, MM-Dist and Diversity on HumanML3D's test set, as the papers report them.
    #[command(after_help = "Examples:
  # The \"Real motion\" row: the check to run first (the literature gives R-precision top 3
  # 0.797, FID 0.002, Diversity 9.50):
  tpp eval motion --evaluator eval-t2m --humanml3d HumanML3D --reference
  # Another model's motions, one 263-d feature .npy per test example:
  tpp eval motion --evaluator eval-t2m --humanml3d HumanML3D --motions mdm-features \\
      --name MDM --out report.md

The evaluator folder comes from scripts/t2m_to_safetensors.py (the text-to-motion weights and
GloVe files, which you bring); --humanml3d is your HumanML3D folder (test.txt, texts/,
new_joint_vecs/). Protocol: MDM's by default (the examples at their own lengths, batches of
32); --protocol maa is Make-An-Animation's (every motion 196 rows, the real ones converted
from the split's SMPL motions, --truth-motions, as the samples are).")]
    Motion(EvalMotionArgs),
}

/// `tpp eval motion`.
#[derive(Args, Debug)]
#[command(group = clap::ArgGroup::new("what").required(true).args(["motions", "reference", "run"]))]
pub struct EvalMotionArgs {
    /// The evaluator folder scripts/t2m_to_safetensors.py wrote.
    #[arg(long)]
    evaluator: PathBuf,
    /// Your HumanML3D folder: {split}.txt, texts/, new_joint_vecs/.
    #[arg(long)]
    humanml3d: PathBuf,
    /// A folder of motions to evaluate: one `<name>.npy` per test example (`<id>` for a clip,
    /// `<id>#<line>` for a caption with a sub-range) of unnormalised 263-d features [T, 263],
    /// or of joint positions [T, 22, 3] in HumanML3D's frame (y up), converted as HumanML3D's
    /// process_file does (T frames give T - 1 rows); the first (T // 4)·4 rows (at most 196)
    /// are read.
    #[arg(long)]
    motions: Option<PathBuf>,
    /// The skeleton joint positions are converted with: a joints .npy ([T, 22, 3] or [22, 3])
    /// whose first frame gives the bone lengths (default: new_joints/ of --humanml3d, whose
    /// every file carries HumanML3D's target skeleton).
    #[arg(long)]
    target_skeleton: Option<PathBuf>,
    /// Evaluate the real test motions only (the "Real motion" row).
    #[arg(long)]
    reference: bool,
    /// A `tpp train motion` run: generates a motion for every caption of the split at its
    /// example's length (at most the model's max_frames), into --generated, and evaluates them.
    #[arg(long, requires = "generated")]
    run: Option<PathBuf>,
    /// With --run: the folder generated motions are kept in (263-d features, one
    /// `<id>#<line>.npy` per caption, and settings.json); a re-run with the same settings
    /// generates only what is missing.
    #[arg(long, requires = "run")]
    generated: Option<PathBuf>,
    /// With --run: classifier-free guidance scale.
    #[arg(long, default_value_t = 3.0)]
    guidance: f64,
    /// With --run: denoising steps.
    #[arg(long, default_value_t = 50)]
    steps: usize,
    /// With --run: ddpm (learned variances) or ddim.
    #[arg(long, value_enum, default_value = "ddpm")]
    sampler: crate::sample::SamplerArg,
    /// With --run: captions MultiModality generates several motions for (the papers use 100;
    /// 0 skips MultiModality).
    #[arg(long, default_value_t = 100)]
    mm_texts: usize,
    /// With --run: motions per MultiModality caption (the papers use 30).
    #[arg(long, default_value_t = 30)]
    mm_repeats: usize,
    /// The row's name in the table (default: the --motions or --run folder's name).
    #[arg(long)]
    name: Option<String>,
    /// The split file ({split}.txt) of --humanml3d.
    #[arg(long, default_value = "test")]
    split: String,
    /// Replications; each metric is their mean ± 1.96·σ/√n.
    #[arg(long, default_value_t = protocol::DEFAULT_REPLICATIONS)]
    replications: usize,
    /// Seed of the first replication and of --run's generation (the same seed gives the same
    /// numbers).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Loader batch: R-precision ranks each text among this many motions (the papers use 32).
    #[arg(long, default_value_t = protocol::DEFAULT_BATCH_SIZE)]
    batch_size: usize,
    /// Pairs drawn for Diversity (the papers use 300).
    #[arg(long, default_value_t = protocol::DEFAULT_DIVERSITY_PAIRS)]
    diversity_pairs: usize,
    /// Also write every (motion, caption) pair's embeddings, without the random crop: keys
    /// `key` ("<id>#<line>"), `text` [N,512], `motion` [N,512].
    #[arg(long)]
    embeddings: Option<PathBuf>,
    /// Also write the report as Markdown (settings, then the table).
    #[arg(long)]
    out: Option<PathBuf>,
    /// mdm: each example at its own length, the real motions HumanML3D's features under the
    /// loader's random crop (MDM's, MoMask's, T2M-GPT's protocol); maa: Make-An-Animation's,
    /// every motion 196 feature rows (197 frames generated), the real ones converted from
    /// --truth-motions as the samples are, neither cropped.
    #[arg(long, value_enum, default_value = "mdm")]
    protocol: ProtocolArg,
    /// With --protocol maa: the split's SMPL motions, a `tpp motion import` folder or motion
    /// shards (keys are HumanML3D names, `<id>@<from>-<to>` for a caption's sub-range).
    #[arg(long)]
    truth_motions: Option<PathBuf>,
    /// Replace --out or --embeddings if it exists (else it is refused: it may not be tpp's).
    #[arg(long)]
    overwrite: bool,
    #[command(flatten)]
    device: crate::device::DeviceFlag,
    #[command(flatten)]
    report: crate::args::Report,
}

/// `--protocol`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum ProtocolArg {
    Mdm,
    Maa,
}

impl From<ProtocolArg> for Protocol {
    fn from(p: ProtocolArg) -> Self {
        match p {
            ProtocolArg::Mdm => Protocol::Mdm,
            ProtocolArg::Maa => Protocol::Maa,
        }
    }
}

/// What `--json` prints and `--out` records.
#[derive(Debug, serde::Serialize)]
struct EvalReport {
    tpp_version: &'static str,
    protocol: Protocol,
    evaluator: PathBuf,
    evaluator_sha256: String,
    humanml3d: PathBuf,
    split: String,
    motions: Option<PathBuf>,
    run: Option<PathBuf>,
    generation: Option<generate::Generation>,
    settings: Settings,
    examples: usize,
    left_out: Left,
    seconds: f64,
    rows: Vec<Row>,
}

/// `--generated` is a folder of its own: not an input and not inside one.
fn outside_inputs(dir: &Path, ins: &[(&str, &Path)]) -> Result<()> {
    let real = |p: &Path| p.canonicalize().ok();
    let folder = std::path::absolute(dir).unwrap_or_else(|_| dir.to_path_buf());
    let resolved = real(&folder).or_else(|| {
        let parent = folder.parent()?;
        Some(real(parent)?.join(folder.file_name()?))
    });
    let Some(g) = resolved else {
        return Err(UserError(format!(
            "--generated {}: its folder does not exist",
            dir.display()
        ))
        .into());
    };
    for (what, p) in ins {
        if let Some(i) = real(p)
            && (g.starts_with(&i) || i.starts_with(&g))
        {
            return Err(UserError(format!(
                "--generated {} overlaps {what} ({}): generated motions go in a folder of their own",
                dir.display(),
                p.display()
            ))
            .into());
        }
    }
    Ok(())
}

fn markdown_report(r: &EvalReport) -> String {
    format!(
        "# HumanML3D evaluation\n\n\
         - protocol: {}\n\
         - evaluator: `{}` (sha256 {})\n\
         - HumanML3D: `{}`, split `{}`: {} examples ({} clips out of range, {} sub-ranges out of range)\n\
         - replications {}, seed {}, batch {}, diversity pairs {}\n\
         - {}\n         - tpp {}; {:.1} s\n\n{}",
        r.settings.protocol.describe(),
        r.evaluator.display(),
        r.evaluator_sha256,
        r.humanml3d.display(),
        r.split,
        r.examples,
        r.left_out.clips_out_of_range,
        r.left_out.ranges_out_of_range,
        r.settings.replications,
        r.settings.seed,
        r.settings.batch_size,
        r.settings.diversity_pairs,
        match &r.generation {
            Some(g) => format!(
                "generated by `{}` (EMA sha256 {}): one motion per caption ({}), {:?} with {} steps, guidance {}, seed {}; MultiModality {} captions × {}",
                g.run.display(),
                g.ema_sha256.as_deref().unwrap_or("not recorded"),
                match g.protocol {
                    Protocol::Mdm => "at its example's length",
                    Protocol::Maa => "197 frames",
                },
                g.sample.sampler,
                g.sample.steps,
                g.sample.guidance,
                g.sample.seed,
                g.mm_texts,
                g.mm_repeats
            ),
            None => match &r.motions {
                Some(m) => format!("motions from `{}`", m.display()),
                None => "the real motions only".into(),
            },
        },
        r.tpp_version,
        r.seconds,
        protocol::markdown(&r.rows)
    )
}

/// The request checked before anything is loaded: outputs apart from the inputs, the run
/// folder, the settings.
fn check_request(a: &EvalMotionArgs) -> Result<Settings> {
    let outs: Vec<(&str, &Path)> = [("--embeddings", &a.embeddings), ("--out", &a.out)]
        .into_iter()
        .filter_map(|(flag, p)| p.as_deref().map(|p| (flag, p)))
        .collect();
    let mut ins: Vec<(&str, &Path)> = vec![
        ("the evaluator folder", &a.evaluator),
        ("the HumanML3D folder", &a.humanml3d),
    ];
    if let Some(m) = &a.motions {
        ins.push(("the --motions folder", m));
    }
    if let Some(t) = &a.target_skeleton {
        ins.push(("the --target-skeleton file", t));
    }
    match (a.protocol, &a.truth_motions) {
        (ProtocolArg::Maa, None) => {
            return Err(UserError(
                "--protocol maa converts the real motions from the split's SMPL motions: give \
                 --truth-motions (a `tpp motion import` folder of HumanML3D)"
                    .into(),
            )
            .into());
        }
        (ProtocolArg::Mdm, Some(_)) => {
            return Err(UserError(
                "--truth-motions is read by --protocol maa only (mdm evaluates HumanML3D's \
                 own features)"
                    .into(),
            )
            .into());
        }
        (_, Some(t)) => ins.push(("the --truth-motions data", t)),
        _ => {}
    }
    if let Some(r) = &a.run {
        ins.push(("the run folder", r));
        crate::sample::check_run(
            r,
            "tpp train motion --data MOTIONS --init STAGE1_RUN --out RUN",
        )?;
    }
    if let Some(g) = &a.generated {
        outside_inputs(g, &ins)?;
        // The report and embeddings stay out of the generated folder, which holds only motions.
        ins.push(("the --generated folder", g));
    }
    crate::outputs::check(
        &outs,
        &ins,
        crate::outputs::Existing::from_flag(a.overwrite),
    )?;
    if a.replications == 0 || a.batch_size < 2 || a.diversity_pairs == 0 {
        return Err(UserError(
            "--replications and --diversity-pairs must be at least 1, --batch-size at least 2"
                .into(),
        )
        .into());
    }
    Ok(Settings {
        protocol: a.protocol.into(),
        replications: a.replications,
        seed: a.seed,
        batch_size: a.batch_size,
        diversity_pairs: a.diversity_pairs,
    })
}

/// Features per example and caption (one per example for `--motions`).
type PerExample = Vec<Vec<Vec<f32>>>;

/// What is evaluated besides the real motions: `--motions` read, or `--run` generated.
#[derive(Default)]
struct Evaluated {
    motions: Option<PerExample>,
    multimodality: Option<PerExample>,
    generation: Option<generate::Generation>,
}

fn evaluated(
    a: &EvalMotionArgs,
    root: &Path,
    examples: &[eval::humanml3d::Example],
    (device, threads): (&burn::prelude::Device, usize),
) -> Result<Evaluated> {
    match (&a.motions, &a.run, &a.generated) {
        (Some(d), _, _) => {
            let dir = humanml3d::folder(d, "--motions")?;
            let m =
                motions::read_motions(&dir, examples, &mut || motions::target(a, root, examples))?;
            let rows = eval::MAX_MOTION_LEN * eval::FEATURES;
            let short = match a.protocol {
                ProtocolArg::Maa => m.iter().filter(|v| v.len() < rows).count(),
                ProtocolArg::Mdm => 0,
            };
            if short > 0 && !a.report.quiet {
                eprintln!(
                    "tpp: warning: {short} of {} motions in {} are shorter than 196 rows; \
                     --protocol maa compares motions of 196 rows (197 frames)",
                    m.len(),
                    dir.display()
                );
            }
            Ok(Evaluated {
                motions: Some(m.into_iter().map(|v| vec![v]).collect()),
                ..Evaluated::default()
            })
        }
        (None, Some(run_dir), Some(dir)) => {
            let run = train::motion::MotionRun::load(run_dir, None, device)?.with_threads(threads);
            let g = generate::Generation {
                run: std::path::absolute(run_dir).unwrap_or_else(|_| run_dir.clone()),
                ema_sha256: train::run::files::recorded_ema_sha256(run_dir)?,
                sample: train::sampling::SampleConfig {
                    guidance: a.guidance,
                    steps: a.steps,
                    seed: a.seed,
                    num: 1,
                    sampler: a.sampler.into(),
                },
                max_frames: run.max_frames(),
                protocol: a.protocol.into(),
                mm_texts: a.mm_texts.min(examples.len()),
                mm_repeats: if a.mm_texts == 0 { 0 } else { a.mm_repeats },
            };
            g.sample.validate(1)?;
            if g.protocol == Protocol::Maa && g.max_frames < eval::maa::FRAMES {
                return Err(UserError(format!(
                    "--protocol maa generates {} frames; the run's model takes at most {} \
                     (its max_frames)",
                    eval::maa::FRAMES,
                    g.max_frames
                ))
                .into());
            }
            let target = motions::target(a, root, examples)?;
            let (m, mm) =
                generate::generate(&run, dir, &g, examples, &target, device, a.report.quiet)?;
            Ok(Evaluated {
                motions: Some(m),
                multimodality: Some(mm).filter(|g| !g.is_empty()),
                generation: Some(g),
            })
        }
        _ => Ok(Evaluated::default()),
    }
}

/// Writes `--out` and prints the table or, with `--json`, the report.
fn emit(a: &EvalMotionArgs, report: &EvalReport) -> Result<()> {
    if let Some(p) = &a.out {
        dataset::write_atomically(p, markdown_report(report).as_bytes())
            .with_context(|| format!("writing {}", p.display()))?;
    }
    if a.report.json {
        println!("{}", serde_json::to_string_pretty(report)?);
    } else {
        print!("{}", protocol::markdown(&report.rows));
    }
    Ok(())
}

/// `tpp eval motion`.
pub fn eval_motion(a: &EvalMotionArgs) -> Result<()> {
    let settings = check_request(a)?;
    let opened = crate::device::open(&a.device, a.report.quiet)?;
    let device = opened.device.clone();
    let ev = eval::weights::Evaluator::load(&a.evaluator, &device)
        .with_context(|| format!("loading the evaluator {}", a.evaluator.display()))?;
    let root = &humanml3d::folder(&a.humanml3d, "--humanml3d")?;
    let ids = humanml3d::split_ids(root, &a.split)?;
    let (mut examples, left) = humanml3d::examples(root, &ids)?;
    if let Some(t) = &a.truth_motions {
        motions::truth_motions(a, t, root, &mut examples, a.report.quiet)?;
    }
    let sentences = protocol::sentences(&ev, &examples, &root.join("texts"))?;
    let given = evaluated(a, root, &examples, (&device, opened.threads))?;
    let name = a.name.clone().unwrap_or_else(|| {
        a.motions
            .as_deref()
            .or(a.run.as_deref())
            .and_then(|m| m.file_name())
            .map_or("motions".into(), |n| n.to_string_lossy().into_owned())
    });
    let inputs = Inputs {
        examples: &examples,
        sentences: &sentences,
        evaluated: given.motions.as_deref().map(|m| protocol::Evaluated {
            name: name.as_str(),
            motions: m,
            multimodality: given.multimodality.as_deref(),
        }),
    };
    if !a.report.quiet {
        eprintln!(
            "tpp: {} examples of {} clips in {}/{}.txt, evaluator {} on {}",
            examples.len(),
            ids.len(),
            root.display(),
            a.split,
            &ev.sha256[..12],
            opened.name
        );
    }
    let clock = Instant::now();
    if let Some(p) = &a.embeddings {
        write_embeddings(p, &protocol::pairs(&ev, &inputs, settings.batch_size)?)?;
    }
    let total = (inputs.batches_per_replication(&settings) * settings.replications) as u64;
    let pb = crate::progress::bar(
        !a.report.quiet,
        total,
        "{elapsed_precise} [{bar:40}] {pos}/{len} batches, ETA {eta}",
    );
    let rows = protocol::evaluate(&ev, &inputs, &settings, &mut || pb.inc(1))?;
    pb.finish_and_clear();
    emit(
        a,
        &EvalReport {
            tpp_version: env!("CARGO_PKG_VERSION"),
            protocol: settings.protocol,
            evaluator: std::path::absolute(&a.evaluator).unwrap_or_else(|_| a.evaluator.clone()),
            evaluator_sha256: ev.sha256.clone(),
            humanml3d: root.clone(),
            split: a.split.clone(),
            motions: a.motions.clone(),
            run: a.run.clone(),
            generation: given.generation.clone(),
            settings,
            examples: examples.len(),
            left_out: left,
            seconds: clock.elapsed().as_secs_f64(),
            rows,
        },
    )
}

fn write_embeddings(path: &Path, pairs: &[protocol::Pair]) -> Result<()> {
    use dataset::npz::Array;
    let keys: Vec<String> = pairs.iter().map(|p| p.key.clone()).collect();
    let text: Vec<f32> = pairs.iter().flat_map(|p| p.text).collect();
    let motion: Vec<f32> = pairs.iter().flat_map(|p| p.motion).collect();
    let shape = [pairs.len(), eval::EMBEDDING];
    let bytes = dataset::npz::npz(&[
        (
            "key",
            Array::Str {
                data: &keys,
                scalar: false,
            },
        ),
        (
            "text",
            Array::F32 {
                shape: &shape,
                data: &text,
            },
        ),
        (
            "motion",
            Array::F32 {
                shape: &shape,
                data: &motion,
            },
        ),
    ]);
    dataset::write_atomically(path, &bytes).with_context(|| format!("writing {}", path.display()))
}

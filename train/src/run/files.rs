//! The files of a run folder that are not weights: the checkpoint (written after its step
//! folder), the metrics log (cut back to the checkpoint on resume), the text encoder record,
//! the skipped-rows log, and the JSON reader/writer they share.

use std::collections::HashSet;
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::data::SkippedRow;
use crate::error::{TrainError, io};
use crate::params;
use crate::rng::Rng;
use crate::run::driver::StepLog;
use crate::text::TextEncoder;
use crate::validation::Split;

/// Where a run stands; `checkpoint.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct Checkpoint {
    /// Steps done.
    pub step: usize,
    /// The generator after that step.
    pub rng: Rng,
    /// Steps skipped for a non-finite loss.
    pub skipped: usize,
    /// The folder (relative to the run) holding this step's weights, EMA and optimiser state.
    pub dir: PathBuf,
    /// Processes that trained up to this step (1 for checkpoints written before the field).
    #[serde(default = "one")]
    pub world_size: usize,
    /// sha256 of this step's weights (the run's top-level copies are the same bytes); absent
    /// in runs written before the field, whose weights are then loaded unchecked.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sha256: Option<WeightsSha256>,
}

impl Checkpoint {
    /// The digest recorded for the step's `optimizer.bin`, if any.
    pub(crate) fn optimizer_sha256(&self) -> Option<&str> {
        self.sha256.as_ref()?.optimizer.as_deref()
    }
}

/// The digests of a checkpoint's weight files and optimiser state.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub(crate) struct WeightsSha256 {
    /// `model.safetensors`.
    pub model: String,
    /// `ema.safetensors`.
    pub ema: String,
    /// `optimizer.bin`; absent in runs written before the field, whose state is then loaded
    /// unchecked.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub optimizer: Option<String>,
}

/// The digest `checkpoint.json` in `run` records for the EMA weights (what sampling and `--init`
/// load), for [`params::load`]; `None` for a run written before digests were.
pub fn recorded_ema_sha256(run: &Path) -> Result<Option<String>, TrainError> {
    Ok(read_checkpoint(run)?.sha256.map(|s| s.ema))
}

/// `run`'s `checkpoint.json`, read as tpp wrote it (a link there is refused) and checked: its
/// `dir` is the step's own folder, `checkpoints/step-NNNNNNNN`, never a path out of the run.
pub(crate) fn read_checkpoint(run: &Path) -> Result<Checkpoint, TrainError> {
    let path = run.join(CHECKPOINT);
    let ck: Checkpoint = dataset::read_own_json(&path, "checkpoint")?;
    let own = step_dir(ck.step);
    if ck.dir != own {
        return Err(TrainError::Config(format!(
            "{}: `dir` is {}, but a checkpoint of step {} is in {} (tpp reads no other folder)",
            path.display(),
            ck.dir.display(),
            ck.step,
            own.display()
        )));
    }
    Ok(ck)
}

/// The folder of step `step`'s checkpoint, relative to the run.
pub(crate) fn step_dir(step: usize) -> PathBuf {
    Path::new(CHECKPOINTS).join(format!("step-{step:08}"))
}

/// The model and EMA weights of checkpoint `ck` of `run`, loaded into copies of `net` and
/// checked against the digests `ck` records.
pub(crate) fn load_checkpoint_weights<M: burn::module::Module>(
    net: M,
    run: &Path,
    ck: &Checkpoint,
    device: &burn::prelude::Device,
) -> Result<(M, M), TrainError> {
    let dir = run.join(&ck.dir);
    let sha = ck.sha256.as_ref();
    let model = params::load(
        net.clone(),
        &dir.join(MODEL),
        sha.map(|s| s.model.as_str()),
        device,
    )?;
    let ema = params::load(net, &dir.join(EMA), sha.map(|s| s.ema.as_str()), device)?;
    Ok((model, ema))
}

fn one() -> usize {
    1
}

/// Writes the checkpoint of step `ck.step`: its own folder first, then `checkpoint.json`
/// pointing at it, then the older folders go and the run's top-level copies are refreshed. A
/// kill at any point leaves a `checkpoint.json` whose folder is complete.
/// Where the run stands ([`Checkpoint`]).
pub const CHECKPOINT: &str = "checkpoint.json";
/// The folder of step folders.
pub(crate) const CHECKPOINTS: &str = "checkpoints";
/// The model's config.
pub const CONFIG: &str = "config.json";
/// The data and the validation split ([`DataRecord`]).
pub const DATA: &str = "data.json";
/// The EMA weights (what sampling loads).
pub const EMA: &str = "ema.safetensors";
/// The loss and validation curves.
pub const LOSS_PNG: &str = "loss.png";
/// One JSON line per logged step.
pub const METRICS: &str = "metrics.jsonl";
/// The raw weights.
pub(crate) const MODEL: &str = "model.safetensors";
/// A stage-2 run's record (its presence makes a run stage 2).
pub const MOTION: &str = "motion.json";
/// The pose normalisation.
pub(crate) const NORMALIZATION: &str = "normalization.json";
/// A step folder's optimiser state.
pub(crate) const OPTIMIZER: &str = "optimizer.bin";
/// The rows training left out, with their reasons.
pub(crate) const SKIPPED_ROWS: &str = "skipped_rows.jsonl";
/// The text encoder the run trained with ([`TextEncoderRecord`]).
pub(crate) const TEXT_ENCODER: &str = "text_encoder.json";
/// The lock a training run holds on its folder (an OS file lock: released when it dies).
pub(crate) const LOCK: &str = ".tpp-lock";
/// The largest `metrics.jsonl` a resume reads back (a line every step of a 2M-step run).
pub const MAX_METRICS_BYTES: u64 = 1 << 30;
/// The training settings.
pub const TRAIN: &str = "train.json";

/// Every name a run folder's top level may hold: what the trainers and `tpp train` write.
pub(crate) const RUN_FILES: &[&str] = &[
    CHECKPOINT,
    CHECKPOINTS,
    CONFIG,
    DATA,
    EMA,
    LOCK,
    LOSS_PNG,
    METRICS,
    MODEL,
    MOTION,
    NORMALIZATION,
    SKIPPED_ROWS,
    TEXT_ENCODER,
    TRAIN,
];

/// Whether `name` is a checkpoint folder's (`step-NNNNNNNN`).
fn is_step_folder(name: &str) -> bool {
    name.strip_prefix("step-")
        .is_some_and(|n| n.len() == 8 && n.bytes().all(|b| b.is_ascii_digit()))
}

/// Claims `run` for a run: a new or empty folder (made here), or one that holds only a run's
/// files ([`RUN_FILES`], their `.tmp`s, `checkpoints/step-NNNNNNNN`), which the caller then
/// resumes or, without a checkpoint, starts over. A folder with anything else in it is
/// refused, naming what is there, before anything is written: a run never writes over or
/// deletes a file it did not write. Each of the run's names must hold what the run puts there
/// (a link, FIFO or device is refused, not followed); the folder is locked for the run (a
/// second `tpp train` into it is refused) and resolved once: the run writes to the returned
/// folder's path, checked to be the same folder at every checkpoint.
pub(crate) fn claim_run(run: &Path) -> Result<dataset::own::OwnFolder, TrainError> {
    if let Some(why) = dataset::not_a_folder(run) {
        return Err(TrainError::Config(why));
    }
    check_contents(run)?;
    let own = dataset::own::OwnFolder::claim(run, LOCK, "tpp train")?;
    let real = own.path();
    for name in RUN_FILES.iter().filter(|&&n| n != LOCK) {
        dataset::own::expect_kind(&real.join(name), *name == CHECKPOINTS)?;
    }
    if let Ok(steps) = std::fs::read_dir(real.join(CHECKPOINTS)) {
        for e in steps.flatten() {
            dataset::own::expect_kind(&e.path(), true)?;
        }
    }
    Ok(own)
}

/// [`claim_run`]'s check that `run` holds only a run's names (made, empty, when missing).
fn check_contents(run: &Path) -> Result<(), TrainError> {
    let entries = match std::fs::read_dir(run) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return std::fs::create_dir_all(run).map_err(io("create", run));
        }
        Err(e) => return Err(io("list", run)(e)),
    };
    let mut foreign = Vec::new();
    for e in entries {
        let name = e.map_err(io("list", run))?.file_name();
        let name = name.to_string_lossy();
        let base = name.strip_suffix(".tmp").unwrap_or(&name);
        if !RUN_FILES.contains(&base) {
            foreign.push(name.into_owned());
        }
    }
    let checkpoints = run.join(CHECKPOINTS);
    // Listed only as a folder: a link there is refused by `claim_run`, never listed through.
    if std::fs::symlink_metadata(&checkpoints).is_ok_and(|m| m.is_dir())
        && let Ok(steps) = std::fs::read_dir(&checkpoints)
    {
        for e in steps.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if !is_step_folder(&name) {
                foreign.push(format!("checkpoints/{name}"));
            }
        }
    }
    if foreign.is_empty() {
        return Ok(());
    }
    foreign.sort();
    let shown: Vec<&str> = foreign.iter().take(5).map(String::as_str).collect();
    Err(TrainError::Config(format!(
        "--out {} holds files a tpp run does not write ({}{}): a run folder is new, empty, or \
         a tpp run's; use another --out",
        run.display(),
        shown.join(", "),
        if foreign.len() > shown.len() {
            format!(" and {} more", foreign.len() - shown.len())
        } else {
            String::new()
        }
    )))
}

pub(crate) fn write_checkpoint<M: burn::module::Module>(
    run: &dataset::own::OwnFolder,
    ck: &Checkpoint,
    model: &M,
    ema: &M,
    save_optimizer: impl FnOnce(&Path) -> Result<(), TrainError>,
) -> Result<(), TrainError> {
    // Nothing is written through a run folder that was moved or swapped since it was claimed.
    run.check_same()?;
    let all = dataset::own::subfolder(run.path(), CHECKPOINTS)?;
    let run = run.path();
    let dir = run.join(&ck.dir);
    if std::fs::symlink_metadata(&dir).is_ok() {
        // Its own step folder, or a link there (removed, never followed).
        std::fs::remove_dir_all(&dir)
            .or_else(|_| std::fs::remove_file(&dir))
            .map_err(io("remove", &dir))?;
    }
    std::fs::create_dir(&dir).map_err(io("create", &dir))?;
    let model = params::save(model, &dir.join(MODEL))?;
    let ema = params::save(ema, &dir.join(EMA))?;
    let opt_path = dir.join(OPTIMIZER);
    save_optimizer(&opt_path)?;
    let optimizer = Some(dataset::hash_file(&opt_path)?.1);
    let ck = Checkpoint {
        sha256: Some(WeightsSha256 {
            model,
            ema,
            optimizer,
        }),
        ..ck.clone()
    };
    dataset::write_json(&run.join(CHECKPOINT), &ck, "checkpoint")?;
    // Older checkpoint folders go; nothing else under checkpoints/ is the run's to delete, and
    // a link at a step folder's name goes as a link (its target is not touched).
    for e in std::fs::read_dir(&all).map_err(io("list", &all))?.flatten() {
        if e.path() != dir && is_step_folder(&e.file_name().to_string_lossy()) {
            let is_dir = e.file_type().is_ok_and(|t| t.is_dir());
            let gone = if is_dir {
                std::fs::remove_dir_all(e.path())
            } else {
                std::fs::remove_file(e.path())
            };
            gone.map_err(io("remove", &e.path()))?;
        }
    }
    for f in [MODEL, EMA] {
        let bytes = std::fs::read(dir.join(f)).map_err(io("read", &dir.join(f)))?;
        dataset::write_atomically(&run.join(f), &bytes)?;
    }
    Ok(())
}

/// Keeps the metrics lines of steps up to `step` (a resumed run logs the later ones again).
pub(crate) fn truncate_metrics(path: &Path, step: usize) -> Result<(), TrainError> {
    let Some(text) = read_own_text(path, MAX_METRICS_BYTES)? else {
        return Ok(());
    };
    let kept: String = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<StepLog>(l)
                .map(|log| log.step <= step)
                .unwrap_or(false)
        })
        .map(|l| format!("{l}\n"))
        .collect();
    Ok(dataset::write_atomically(path, kept.as_bytes())?)
}

/// Which text encoder a run was trained with; `text_encoder.json`. Sampling finds the encoder
/// by it, and a resumed run or a sampler given another encoder folder is refused.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub(crate) struct TextEncoderRecord {
    /// The folder (as given to training; may differ on another node).
    pub dir: PathBuf,
    /// `bert` or `t5`.
    pub family: String,
    /// Token embedding width.
    pub width: usize,
    /// sha256 of `config.json`.
    pub config_sha256: String,
    /// sha256 of `tokenizer.json`.
    pub tokenizer_sha256: String,
}

impl TextEncoderRecord {
    /// The record of the encoder `enc` loaded from `dir`.
    pub fn of(dir: &Path, enc: &TextEncoder) -> Result<Self, TrainError> {
        let hash =
            |f: &str| -> Result<String, TrainError> { Ok(dataset::hash_file(&dir.join(f))?.1) };
        Ok(Self {
            dir: std::path::absolute(dir).unwrap_or_else(|_| dir.to_path_buf()),
            family: enc.family().into(),
            width: enc.width(),
            config_sha256: hash(CONFIG)?,
            tokenizer_sha256: hash("tokenizer.json")?,
        })
    }

    /// Refuses an encoder other than the recorded one (the folder may have moved).
    pub fn check(&self, other: &TextEncoderRecord, run: &Path) -> Result<(), TrainError> {
        let same = (
            &self.family,
            self.width,
            &self.config_sha256,
            &self.tokenizer_sha256,
        ) == (
            &other.family,
            other.width,
            &other.config_sha256,
            &other.tokenizer_sha256,
        );
        if same {
            return Ok(());
        }
        Err(TrainError::Config(format!(
            "{} was trained with the {} text encoder in {} (width {}, config.json sha256 {}); {} holds another ({} width {}, config.json sha256 {})",
            run.display(),
            self.family,
            self.dir.display(),
            self.width,
            &self.config_sha256[..12.min(self.config_sha256.len())],
            other.dir.display(),
            other.family,
            other.width,
            &other.config_sha256[..12.min(other.config_sha256.len())],
        )))
    }
}

/// `skipped_rows.jsonl`: each left-out row once, across epochs and resumed runs.
pub(crate) struct SkippedLog {
    path: PathBuf,
    seen: HashSet<(PathBuf, usize)>,
    /// `None` on the ranks of a data-parallel run other than 0 (rank 0 records the rows).
    file: Option<std::fs::File>,
}

impl SkippedLog {
    pub(crate) fn open(path: &Path) -> Result<Self, TrainError> {
        let mut seen = HashSet::new();
        if let Some(file) = dataset::own::open_read(path)? {
            use std::io::BufRead;
            // Line by line: memory goes with the rows recorded, not the file. A line cut short
            // by a kill is dropped; the row is recorded again when next read.
            for line in std::io::BufReader::new(file).split(b'\n') {
                let line = line.map_err(io("read", path))?;
                if let Ok(r) = serde_json::from_slice::<SkippedRow>(&line) {
                    seen.insert((r.shard, r.row));
                }
            }
        }
        let file = dataset::own::append(path)?;
        Ok(Self {
            path: path.to_path_buf(),
            seen,
            file: Some(file),
        })
    }

    /// A log that counts rows but writes nothing (ranks other than 0).
    pub(crate) fn counting(path: &Path) -> Self {
        Self {
            path: path.to_path_buf(),
            seen: HashSet::new(),
            file: None,
        }
    }

    /// [`SkippedLog::open`] on rank 0, [`SkippedLog::counting`] elsewhere.
    pub(crate) fn for_rank(
        path: &Path,
        world: &crate::collective::World,
    ) -> Result<Self, TrainError> {
        if world.is_root() {
            Self::open(path)
        } else {
            Ok(Self::counting(path))
        }
    }

    /// Distinct rows recorded so far.
    pub(crate) fn len(&self) -> usize {
        self.seen.len()
    }

    pub(crate) fn record(&mut self, rows: Vec<SkippedRow>) -> Result<(), TrainError> {
        for r in rows {
            if self.seen.insert((r.shard.clone(), r.row))
                && let Some(file) = &mut self.file
            {
                let line = serde_json::to_string(&r).map_err(|source| TrainError::Serialize {
                    path: self.path.clone(),
                    source,
                })?;
                writeln!(file, "{line}").map_err(io("append to", &self.path))?;
            }
        }
        Ok(())
    }
}

/// The text of a log tpp wrote in its run (`metrics.jsonl`, `skipped_rows.jsonl`), `None` when
/// it is not there yet: read as tpp's own file (a link, FIFO or device is refused), within
/// `max_bytes`; invalid UTF-8 (a line cut by a kill) is replaced, not fatal.
fn read_own_text(path: &Path, max_bytes: u64) -> Result<Option<String>, TrainError> {
    match dataset::read_own(path, max_bytes) {
        Ok(bytes) => Ok(Some(String::from_utf8_lossy(&bytes).into_owned())),
        Err(dataset::Error::Io { source, .. }) if source.kind() == std::io::ErrorKind::NotFound => {
            Ok(None)
        }
        Err(e) => Err(e.into()),
    }
}

/// Whether `dir` is a stage-2 run (it has `motion.json`).
pub(crate) fn is_motion_run(dir: &Path) -> bool {
    dir.join(MOTION).is_file()
}

/// A run file, written atomically (`dataset`'s JSON writer).
pub(crate) fn write_json<T: Serialize>(path: &Path, v: &T) -> Result<(), TrainError> {
    Ok(dataset::write_json(path, v, "run file")?)
}

/// A run file, read (`dataset`'s JSON reader; the error names the file).
pub(crate) fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, TrainError> {
    Ok(dataset::read_json(path, "run file")?)
}

/// One file a run trains on; a line of `data.json`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub(crate) struct DataFile {
    /// The file, as given (absolute).
    pub path: PathBuf,
    /// Its size.
    pub bytes: u64,
    /// Its sha256 when the run started.
    pub sha256: String,
}

/// Exactly which files a run trains on, and which of their rows it holds out; `data.json`,
/// written when the run starts. A resumed run must be given the same set (paths and sizes:
/// hashing every shard again at each resume would cost minutes at paper scale), or it is
/// refused with the difference named.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct DataRecord {
    /// The files, in the order training reads them.
    pub files: Vec<DataFile>,
    /// The validation split (absent in runs recorded before validation sets existed, which
    /// train on every row).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub validation: Option<Split>,
}

impl DataRecord {
    fn sizes(shards: &[PathBuf]) -> Result<Vec<(PathBuf, u64)>, TrainError> {
        shards
            .iter()
            .map(|p| {
                let abs = std::path::absolute(p).unwrap_or_else(|_| p.clone());
                let len = std::fs::metadata(p).map_err(io("read", p))?.len();
                Ok((abs, len))
            })
            .collect()
    }

    /// Writes `data.json` of a run that starts now (replacing one a failed start left).
    pub(crate) fn write(run: &Path, shards: &[PathBuf], split: &Split) -> Result<(), TrainError> {
        let files = Self::sizes(shards)?
            .into_iter()
            .map(|(p, bytes)| {
                Ok(DataFile {
                    sha256: dataset::hash_file(&p)?.1,
                    path: p,
                    bytes,
                })
            })
            .collect::<Result<_, TrainError>>()?;
        let record = DataRecord {
            files,
            validation: Some(split.clone()),
        };
        write_json(&run.join(DATA), &record)
    }

    /// Checks a resumed run's files against its `data.json` (a run from before `data.json`
    /// existed gets one now) and returns its validation split ([`Split::before_validation`]
    /// for a run recorded without one).
    pub(crate) fn check(run: &Path, shards: &[PathBuf]) -> Result<Split, TrainError> {
        let path = run.join(DATA);
        if !path.exists() {
            let split = Split::before_validation();
            Self::write(run, shards, &split)?;
            return Ok(split);
        }
        let now = Self::sizes(shards)?;
        let was: DataRecord = read_json(&path)?;
        let split = was
            .validation
            .clone()
            .unwrap_or_else(Split::before_validation);
        let before: HashSet<(&Path, u64)> = was
            .files
            .iter()
            .map(|f| (f.path.as_path(), f.bytes))
            .collect();
        let after: HashSet<(&Path, u64)> = now.iter().map(|(p, b)| (p.as_path(), *b)).collect();
        if before == after {
            return Ok(split);
        }
        let list = |v: Vec<&(&Path, u64)>| {
            let mut names: Vec<String> = v
                .iter()
                .map(|(p, b)| format!("{} ({b} B)", p.display()))
                .collect();
            names.sort();
            let more = names.len().saturating_sub(5);
            names.truncate(5);
            if more > 0 {
                names.push(format!("and {more} more"));
            }
            names.join(", ")
        };
        let gone = list(before.difference(&after).collect());
        let new = list(after.difference(&before).collect());
        Err(TrainError::Config(format!(
            "{} was trained on another set of files (see its data.json): {}{}; resume it with the same data, or use another --out",
            run.display(),
            if gone.is_empty() {
                String::new()
            } else {
                format!("no longer given or changed: {gone}")
            },
            if new.is_empty() {
                String::new()
            } else {
                format!(
                    "{}new or changed: {new}",
                    if gone.is_empty() { "" } else { "; " }
                )
            },
        )))
    }
}

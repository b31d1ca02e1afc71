//! What an import is asked to do ([`ImportConfig`], defaults as named constants) and what it
//! reports: progress while it runs, a summary at the end. No file is read here.

use super::*;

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
    pub(crate) const CHUNK: usize = 64;

    pub(crate) fn validate(&self) -> Result<()> {
        if !(self.gta_fps.is_finite() && self.gta_fps > 0.0 && self.gta_fps <= 1000.0) {
            return Err(Error::User(format!(
                "--gta-fps {} must be a frame rate in (0, 1000]",
                dataset::number(self.gta_fps)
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
        let index = self.humanml3d.join("index.csv");
        match std::fs::metadata(&index) {
            Ok(m) if m.is_file() => {}
            Ok(_) => {
                return Err(Error::User(format!(
                    "{} is not a regular file (a folder, FIFO or device); give the index.csv of \
                     the HumanML3D repository",
                    index.display()
                )));
            }
            Err(_) => {
                return Err(Error::User(format!(
                    "--humanml3d {} has no index.csv (it is in the HumanML3D repository)",
                    self.humanml3d.display()
                )));
            }
        }
        // The output never lands among the inputs, nor holds one (links and `..` resolved).
        let out = dataset::paths::as_created(&self.out);
        for (flag, dir) in [
            ("--amass", Some(&self.amass)),
            ("--humanml3d", Some(&self.humanml3d)),
            ("--gta", self.gta.as_ref()),
        ] {
            if let Some(d) = dir
                && let Ok(real) = d.canonicalize()
                && (out.starts_with(&real) || real.starts_with(&out))
            {
                return Err(Error::User(format!(
                    "--out {} and {flag} {} overlap: an import never writes among its inputs; \
                     choose an output folder outside it (and not above it)",
                    self.out.display(),
                    d.display()
                )));
            }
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

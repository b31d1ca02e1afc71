//! Where the rows go: shards, rejected segments, and a checkpoint after each shard.

use std::path::Path;

use dataset::{Counts, FileInfo, PoseRecord, RejectRecord, RejectWriter, ShardWriter};

use super::BuildConfig;
use crate::state::{self, STATE_DIR, State};
use crate::{Error, Result};

/// The writing end of a build. Rows arrive in CSV order.
pub(super) struct Sink<'a> {
    /// The output folder.
    pub out: &'a Path,
    /// The build's fingerprint (as stored in checkpoints).
    pub fingerprint: &'a serde_json::Value,
    /// zstd level of the rejected segments.
    pub zstd_level: i32,
    /// Key-value metadata of every file written.
    pub metadata: &'a [(String, String)],
    /// The shard writer.
    pub shards: ShardWriter,
    /// Rejected rows not yet in a segment.
    pub rejected: Vec<RejectRecord>,
    /// Rejected-row segments written.
    pub segments: Vec<FileInfo>,
    /// Counts so far.
    pub counts: Counts,
    /// The first CSV record not yet written.
    pub next_record: u64,
}

impl Sink<'_> {
    /// Writes an accepted row (CSV record `record`).
    pub fn accept(&mut self, rec: PoseRecord, record: u64) -> Result<()> {
        self.counts.rows_read += 1;
        self.counts.accepted += 1;
        self.next_record = record + 1;
        if self.shards.push(rec)?.is_some() {
            self.checkpoint(false)?;
        }
        Ok(())
    }

    /// Records a rejected row.
    pub fn reject(&mut self, r: RejectRecord) -> Result<()> {
        self.counts.rows_read += 1;
        self.counts.rejected += 1;
        *self
            .counts
            .rejected_by_reason
            .entry(r.reason.as_str().to_string())
            .or_default() += 1;
        self.next_record = r.row as u64 + 1;
        self.rejected.push(r);
        if self.rejected.len() >= BuildConfig::REJECT_SEGMENT_ROWS {
            self.checkpoint(false)?;
        }
        Ok(())
    }

    /// Counts a record of another part.
    pub fn other_part(&mut self, record: u64) {
        self.counts.rows_in_other_parts += 1;
        self.next_record = record + 1;
    }

    /// Writes the pending rejected rows as a segment, then the checkpoint.
    fn checkpoint(&mut self, done: bool) -> Result<()> {
        if !self.rejected.is_empty() {
            let rel = format!("{STATE_DIR}/rejected-{:05}.parquet", self.segments.len());
            let mut w =
                RejectWriter::create(&self.out.join(&rel), &rel, self.zstd_level, self.metadata)?;
            for r in self.rejected.drain(..) {
                w.push(r)?;
            }
            self.segments.push(w.finish()?);
        }
        state::write_state(
            self.out,
            &State {
                version: state::STATE_VERSION,
                fingerprint: self.fingerprint.clone(),
                next_record: self.next_record,
                shards: self.shards.written().to_vec(),
                rejected_segments: self.segments.clone(),
                counts: self.counts.clone(),
                done,
            },
        )
    }

    /// Writes the last shard and segment and a final checkpoint.
    pub fn finish(mut self) -> Result<State> {
        self.shards.flush_pending()?;
        self.checkpoint(true)?;
        state::read_state(self.out)?
            .ok_or_else(|| Error::Internal("the final checkpoint vanished".into()))
    }
}

/// Merges the rejected segments into `rejected.parquet`, re-batched so that the bytes do not
/// depend on where checkpoints fell.
pub(super) fn merge_rejected(
    out: &Path,
    segments: &[FileInfo],
    level: i32,
    metadata: &[(String, String)],
) -> Result<FileInfo> {
    let mut w = RejectWriter::new(out, level, metadata)?;
    for p in segments {
        for r in dataset::read_rejected(&out.join(&p.path))? {
            w.push(r)?;
        }
    }
    Ok(w.finish()?)
}

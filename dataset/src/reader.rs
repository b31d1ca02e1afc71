//! Readers for shards and rejected rows, checking the schema first.

use std::fs::File;
use std::path::Path;

use arrow::array::{Array, AsArray, RecordBatch};
use arrow::datatypes::{Float32Type, Int32Type, Int64Type};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

use crate::Error;
use crate::schema::{PoseRecord, Reason, RejectRecord, rejected_schema, shard_schema};

/// Opens a Parquet file whose leading columns must be `want`'s (names and types), and reads it.
pub(crate) fn open(
    path: &Path,
    want: &arrow::datatypes::Schema,
) -> Result<Vec<RecordBatch>, Error> {
    let file = File::open(path).map_err(|source| Error::Io {
        op: "open",
        path: path.to_path_buf(),
        source,
    })?;
    let pq = |source| Error::Parquet {
        op: "read",
        path: path.to_path_buf(),
        source,
    };
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(pq)?;
    let got = builder.schema();
    for (i, w) in want.fields().iter().enumerate() {
        match got.fields().get(i) {
            Some(g) if g.name() == w.name() && g.data_type() == w.data_type() => {}
            Some(g) => {
                return Err(Error::Invalid {
                    path: path.to_path_buf(),
                    detail: format!(
                        "column {i} is `{}` {}, expected `{}` {}",
                        g.name(),
                        g.data_type(),
                        w.name(),
                        w.data_type()
                    ),
                });
            }
            None => {
                return Err(Error::Invalid {
                    path: path.to_path_buf(),
                    detail: format!("missing column `{}`", w.name()),
                });
            }
        }
    }
    let reader = builder.build().map_err(pq)?;
    reader
        .collect::<Result<Vec<_>, _>>()
        .map_err(|source| Error::Arrow {
            path: path.to_path_buf(),
            source,
        })
}

fn fixed<const N: usize>(col: &dyn Array, row: usize) -> [f32; N] {
    let list = col.as_fixed_size_list();
    let values = list.value(row);
    let v = values.as_primitive::<Float32Type>();
    std::array::from_fn(|i| v.value(i))
}

/// Reads every row of a shard.
pub fn read_shard(path: &Path) -> Result<Vec<PoseRecord>, Error> {
    let mut out = Vec::new();
    for b in open(path, &shard_schema())? {
        let s = |i: usize| b.column(i).as_string::<i32>();
        for r in 0..b.num_rows() {
            out.push(PoseRecord {
                key: s(0).value(r).to_string(),
                caption: s(1).value(r).to_string(),
                image: s(2).value(r).to_string(),
                pose: fixed(b.column(3), r),
                betas: fixed(b.column(4), r),
                camera: fixed(b.column(5), r),
                bbox: fixed(b.column(6), r),
                keypoints: fixed(b.column(7), r),
                det_score: b.column(8).as_primitive::<Float32Type>().value(r),
                width: b.column(9).as_primitive::<Int32Type>().value(r),
                height: b.column(10).as_primitive::<Int32Type>().value(r),
            });
        }
    }
    Ok(out)
}

/// Reads every row of a rejected-rows file.
pub fn read_rejected(path: &Path) -> Result<Vec<RejectRecord>, Error> {
    let mut out = Vec::new();
    for b in open(path, &rejected_schema())? {
        let s = |i: usize| b.column(i).as_string::<i32>();
        for r in 0..b.num_rows() {
            let code = s(4).value(r);
            let reason = Reason::parse(code).ok_or_else(|| Error::Invalid {
                path: path.to_path_buf(),
                detail: format!("row {r}: unknown reason code `{code}`"),
            })?;
            out.push(RejectRecord {
                row: b.column(0).as_primitive::<Int64Type>().value(r),
                key: s(1).value(r).to_string(),
                image: s(2).value(r).to_string(),
                caption: s(3).value(r).to_string(),
                reason,
                detail: s(5).value(r).to_string(),
            });
        }
    }
    Ok(out)
}

/// The key-value metadata key that names the body frame of a pose shard's poses.
pub const FRAME_KEY: &str = "tpp.frame";

/// The body frame of a pose shard's poses: its `tpp.frame` metadata, or the regressor's camera
/// frame when it has none (every pose shard tpp has written comes from the regressor).
pub fn shard_frame(path: &Path) -> Result<pose::frame::Frame, Error> {
    use parquet::file::reader::FileReader;
    let f = File::open(path).map_err(|source| Error::Io {
        op: "open",
        path: path.to_path_buf(),
        source,
    })?;
    let r =
        parquet::file::reader::SerializedFileReader::new(f).map_err(|source| Error::Parquet {
            op: "read",
            path: path.to_path_buf(),
            source,
        })?;
    let name = r
        .metadata()
        .file_metadata()
        .key_value_metadata()
        .and_then(|kv| {
            kv.iter()
                .find(|k| k.key == FRAME_KEY)
                .and_then(|k| k.value.clone())
        });
    match name {
        None => Ok(pose::frame::Frame::Camera),
        Some(n) => pose::frame::Frame::parse(&n).ok_or_else(|| Error::Invalid {
            path: path.to_path_buf(),
            detail: format!("metadata {FRAME_KEY} is `{n}`, not a body frame tpp knows"),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{RejectWriter, ShardConfig, ShardWriter};

    fn rec(i: usize) -> PoseRecord {
        PoseRecord {
            key: format!("k{i}"),
            caption: format!("caption, \"{i}\"\nline two — ünïcode"),
            image: format!("img/{i}.jpg"),
            pose: std::array::from_fn(|j| (i * 1000 + j) as f32),
            betas: [i as f32; 10],
            camera: [1.0, 2.0, 3.0],
            bbox: [0.0, 1.0, 2.0, 3.0],
            keypoints: std::array::from_fn(|j| j as f32 * 0.5),
            det_score: 0.75,
            width: 640,
            height: 480,
        }
    }

    #[test]
    fn shards_round_trip_and_cut_at_the_row_limit() {
        let dir = tempfile::tempdir().expect("tmp");
        let mut w = ShardWriter::new(
            dir.path(),
            ShardConfig {
                rows_per_shard: 3,
                zstd_level: 3,
            },
            vec![],
        )
        .expect("w");
        for i in 0..7 {
            w.push(rec(i)).expect("push");
        }
        let infos = w.finish().expect("finish");
        assert_eq!(
            infos.iter().map(|i| i.rows).collect::<Vec<_>>(),
            vec![3, 3, 1]
        );
        assert_eq!(infos[2].path, "shards/shard-00002.parquet");
        let mut all = Vec::new();
        for info in &infos {
            all.extend(read_shard(&dir.path().join(&info.path)).expect("read"));
        }
        assert_eq!(all, (0..7).map(rec).collect::<Vec<_>>());
        assert!(!dir.path().join("shards/shard-00000.parquet.tmp").exists());
    }

    #[test]
    fn same_rows_give_the_same_bytes() {
        let a = crate::encode_shard(&[rec(1), rec(2)], 3, &[("k".into(), "v".into())]).expect("a");
        let b = crate::encode_shard(&[rec(1), rec(2)], 3, &[("k".into(), "v".into())]).expect("b");
        assert_eq!(a, b);
    }

    #[test]
    fn rejected_rows_round_trip() {
        let dir = tempfile::tempdir().expect("tmp");
        let mut w = RejectWriter::new(dir.path(), 3, &[]).expect("w");
        let r = RejectRecord {
            row: 4,
            key: "a".into(),
            image: "../x.jpg".into(),
            caption: "c".into(),
            reason: Reason::InvalidPath,
            detail: "escapes".into(),
        };
        for _ in 0..10_000 {
            w.push(r.clone()).expect("push");
        }
        let info = w.finish().expect("finish");
        assert_eq!(info.rows, 10_000);
        let back = read_rejected(&dir.path().join("rejected.parquet")).expect("read");
        assert_eq!(back.len(), 10_000);
        assert_eq!(back[9_999], r);
    }

    #[test]
    fn a_foreign_schema_is_refused_with_the_column_named() {
        let dir = tempfile::tempdir().expect("tmp");
        let mut w = RejectWriter::new(dir.path(), 3, &[]).expect("w");
        w.push(RejectRecord {
            row: 1,
            key: "a".into(),
            image: "b".into(),
            caption: "c".into(),
            reason: Reason::NoPerson,
            detail: String::new(),
        })
        .expect("push");
        w.finish().expect("finish");
        let err = read_shard(&dir.path().join("rejected.parquet"))
            .expect_err("must fail")
            .to_string();
        assert!(err.contains("column 0 is `row`"), "{err}");
    }
}

//! Motion shards (stage 2's data): one row per motion example — a sequence of pose frames in
//! the training frame with its captions — and the rejected-examples file of a motion import.
//! Written with the pose shards' conventions (zstd, the schema in the key-value metadata,
//! deterministic bytes, atomic writes); read back with the schema checked first.

use std::path::Path;
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, AsArray, BooleanArray, FixedSizeListArray, Float32Array, Int32Array,
    Int64Array, ListArray, RecordBatch, StringArray,
};
use arrow::buffer::OffsetBuffer;
use arrow::datatypes::{DataType, Field, Float32Type, Int32Type, Int64Type, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use pose::{POSE_DIM, Pose};

use crate::Error;

/// Version of the motion shard schema.
pub const MOTION_SCHEMA_VERSION: u32 = 1;

/// `(column, type, meaning)` of every motion shard column, in order.
pub const MOTION_COLUMNS: &[(&str, &str, &str)] = &[
    (
        "key",
        "utf8",
        "unique example key (HumanML3D name; M prefix when mirrored; @start-end for a caption's sub-range)",
    ),
    (
        "split",
        "utf8",
        "train, val, test, or empty when the split files do not list it",
    ),
    (
        "source",
        "utf8",
        "the source file, relative to its dataset root (e.g. KIT/3/kick_high_left02_poses.npz)",
    ),
    (
        "start_frame",
        "int32",
        "first frame taken, in the source after down-sampling and head trim",
    ),
    (
        "end_frame",
        "int32",
        "one past the last frame taken, same counting",
    ),
    (
        "mirrored",
        "bool",
        "left and right swapped (pose and captions)",
    ),
    (
        "fps",
        "float32",
        "frames per second of `pose` (source rate / integer stride)",
    ),
    ("frames", "int32", "number of frames"),
    (
        "pose",
        "list<fixed_size_list<float32>[135]>",
        "one 135-float frame per time step, in the training frame (y up; first frame's root at x = z = 0, facing +z): \
         6D root, SMPL body joints 1-21 (6D), translation",
    ),
    (
        "betas",
        "fixed_size_list<float32>[10]",
        "SMPL shape coefficients (first 10)",
    ),
    (
        "captions",
        "list<utf8>",
        "captions (empty: an unconditional example)",
    ),
    (
        "tokens",
        "list<utf8>",
        "HumanML3D's word/POS tokens of each caption, aligned with `captions`",
    ),
];

/// One motion example.
#[derive(Debug, Clone, PartialEq)]
pub struct MotionRecord {
    /// Unique key.
    pub key: String,
    /// `train`, `val`, `test` or empty.
    pub split: String,
    /// Source file, relative to its dataset root.
    pub source: String,
    /// First frame taken.
    pub start_frame: i32,
    /// One past the last frame taken.
    pub end_frame: i32,
    /// Left and right swapped.
    pub mirrored: bool,
    /// Frames per second.
    pub fps: f32,
    /// The frames, in the training frame.
    pub pose: Vec<Pose>,
    /// SMPL shape.
    pub betas: [f32; 10],
    /// Captions.
    pub captions: Vec<String>,
    /// Tokens of each caption.
    pub tokens: Vec<String>,
}

/// One import row or example that did not become a motion example.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MotionReject {
    /// The `index.csv` record (1-based; 0 when the problem is not a row's).
    pub row: i64,
    /// The example's or row's name.
    pub key: String,
    /// The source file as `index.csv` names it.
    pub source: String,
    /// The reason code.
    pub reason: String,
    /// What is wrong.
    pub detail: String,
}

fn item() -> Arc<Field> {
    Arc::new(Field::new("item", DataType::Float32, false))
}

fn frame_type() -> DataType {
    DataType::FixedSizeList(item(), POSE_DIM as i32)
}

fn strings() -> DataType {
    DataType::List(Arc::new(Field::new("item", DataType::Utf8, false)))
}

/// The Arrow schema of a motion shard.
pub fn motion_schema() -> Schema {
    Schema::new(vec![
        Field::new("key", DataType::Utf8, false),
        Field::new("split", DataType::Utf8, false),
        Field::new("source", DataType::Utf8, false),
        Field::new("start_frame", DataType::Int32, false),
        Field::new("end_frame", DataType::Int32, false),
        Field::new("mirrored", DataType::Boolean, false),
        Field::new("fps", DataType::Float32, false),
        Field::new("frames", DataType::Int32, false),
        Field::new(
            "pose",
            DataType::List(Arc::new(Field::new("item", frame_type(), false))),
            false,
        ),
        Field::new("betas", DataType::FixedSizeList(item(), 10), false),
        Field::new("captions", strings(), false),
        Field::new("tokens", strings(), false),
    ])
}

/// The Arrow schema of a motion import's `rejected.parquet`.
pub fn motion_rejected_schema() -> Schema {
    Schema::new(vec![
        Field::new("row", DataType::Int64, false),
        Field::new("key", DataType::Utf8, false),
        Field::new("source", DataType::Utf8, false),
        Field::new("reason", DataType::Utf8, false),
        Field::new("detail", DataType::Utf8, false),
    ])
}

/// The human-readable schema stored under `tpp.motion_schema` in every motion shard.
pub fn motion_schema_doc() -> String {
    let cols: Vec<serde_json::Value> = MOTION_COLUMNS
        .iter()
        .map(|(n, t, m)| serde_json::json!({"name": n, "type": t, "meaning": m}))
        .collect();
    serde_json::json!({"version": MOTION_SCHEMA_VERSION, "frame": pose::frame::Frame::Training.name(), "columns": cols})
        .to_string()
}

fn offsets(lens: impl Iterator<Item = usize>) -> OffsetBuffer<i32> {
    OffsetBuffer::from_lengths(lens)
}

fn string_lists(rows: &[Vec<String>]) -> Result<ArrayRef, arrow::error::ArrowError> {
    let values = StringArray::from_iter_values(rows.iter().flatten());
    Ok(Arc::new(ListArray::try_new(
        Arc::new(Field::new("item", DataType::Utf8, false)),
        offsets(rows.iter().map(Vec::len)),
        Arc::new(values),
        None,
    )?))
}

fn motion_batch(rows: &[MotionRecord]) -> Result<RecordBatch, arrow::error::ArrowError> {
    let s = |f: fn(&MotionRecord) -> &str| {
        Arc::new(StringArray::from_iter_values(rows.iter().map(f))) as ArrayRef
    };
    let i = |f: fn(&MotionRecord) -> i32| {
        Arc::new(Int32Array::from_iter_values(rows.iter().map(f))) as ArrayRef
    };
    let flat: Vec<f32> = rows
        .iter()
        .flat_map(|r| r.pose.iter().flatten())
        .copied()
        .collect();
    let frames = FixedSizeListArray::try_new(
        item(),
        POSE_DIM as i32,
        Arc::new(Float32Array::from(flat)),
        None,
    )?;
    let pose = ListArray::try_new(
        Arc::new(Field::new("item", frame_type(), false)),
        offsets(rows.iter().map(|r| r.pose.len())),
        Arc::new(frames),
        None,
    )?;
    let betas: Vec<f32> = rows.iter().flat_map(|r| r.betas).collect();
    let betas = FixedSizeListArray::try_new(item(), 10, Arc::new(Float32Array::from(betas)), None)?;
    let captions: Vec<Vec<String>> = rows.iter().map(|r| r.captions.clone()).collect();
    let tokens: Vec<Vec<String>> = rows.iter().map(|r| r.tokens.clone()).collect();
    let columns: Vec<ArrayRef> = vec![
        s(|r| &r.key),
        s(|r| &r.split),
        s(|r| &r.source),
        i(|r| r.start_frame),
        i(|r| r.end_frame),
        Arc::new(BooleanArray::from_iter(
            rows.iter().map(|r| Some(r.mirrored)),
        )),
        Arc::new(Float32Array::from_iter_values(rows.iter().map(|r| r.fps))),
        i(|r| r.pose.len() as i32),
        Arc::new(pose),
        Arc::new(betas),
        string_lists(&captions)?,
        string_lists(&tokens)?,
    ];
    RecordBatch::try_new(Arc::new(motion_schema()), columns)
}

fn encode(
    batch: RecordBatch,
    level: i32,
    schema_kv: Vec<KeyValue>,
    metadata: &[(String, String)],
) -> Result<Vec<u8>, Error> {
    let path = std::path::PathBuf::from("<motion shard>");
    let pq = |op| {
        let path = path.clone();
        move |source| Error::Parquet { op, path, source }
    };
    let mut kv = schema_kv;
    kv.extend(
        metadata
            .iter()
            .map(|(k, v)| KeyValue::new(k.clone(), v.clone())),
    );
    let props = WriterProperties::builder()
        .set_compression(Compression::ZSTD(
            ZstdLevel::try_new(level).map_err(pq("configure"))?,
        ))
        .set_key_value_metadata(Some(kv))
        .build();
    let mut buf = Vec::new();
    let mut w = ArrowWriter::try_new(&mut buf, batch.schema(), Some(props)).map_err(pq("start"))?;
    w.write(&batch).map_err(pq("encode"))?;
    w.close().map_err(pq("finish"))?;
    Ok(buf)
}

/// Encodes motion examples as one complete Parquet shard in memory.
pub fn encode_motion_shard(
    rows: &[MotionRecord],
    level: i32,
    metadata: &[(String, String)],
) -> Result<Vec<u8>, Error> {
    let batch = motion_batch(rows).map_err(|source| Error::Arrow {
        path: "<motion shard>".into(),
        source,
    })?;
    let kv = vec![
        KeyValue::new(
            "tpp.motion_schema_version".to_string(),
            MOTION_SCHEMA_VERSION.to_string(),
        ),
        KeyValue::new("tpp.motion_schema".to_string(), motion_schema_doc()),
    ];
    encode(batch, level, kv, metadata)
}

/// Encodes a motion import's rejected rows.
pub fn encode_motion_rejected(
    rows: &[MotionReject],
    level: i32,
    metadata: &[(String, String)],
) -> Result<Vec<u8>, Error> {
    let s = |f: fn(&MotionReject) -> &str| {
        Arc::new(StringArray::from_iter_values(rows.iter().map(f))) as ArrayRef
    };
    let columns: Vec<ArrayRef> = vec![
        Arc::new(Int64Array::from_iter_values(rows.iter().map(|r| r.row))),
        s(|r| &r.key),
        s(|r| &r.source),
        s(|r| &r.reason),
        s(|r| &r.detail),
    ];
    let batch =
        RecordBatch::try_new(Arc::new(motion_rejected_schema()), columns).map_err(|source| {
            Error::Arrow {
                path: "<motion rejected>".into(),
                source,
            }
        })?;
    let kv = vec![KeyValue::new(
        "tpp.motion_rejected_version".to_string(),
        MOTION_SCHEMA_VERSION.to_string(),
    )];
    encode(batch, level, kv, metadata)
}

fn strings_of(list: &ListArray, i: usize) -> Vec<String> {
    let v = list.value(i);
    let v = v.as_string::<i32>();
    (0..v.len()).map(|k| v.value(k).to_string()).collect()
}

/// Reads every example of a motion shard (the schema is checked first).
pub fn read_motion_shard(path: &Path) -> Result<Vec<MotionRecord>, Error> {
    let mut out = Vec::new();
    for b in crate::reader::open(path, Some(&motion_schema()))? {
        let str_col = |i: usize| b.column(i).as_string::<i32>().clone();
        let (key, split, source) = (str_col(0), str_col(1), str_col(2));
        let start = b.column(3).as_primitive::<Int32Type>().clone();
        let end = b.column(4).as_primitive::<Int32Type>().clone();
        let mirrored = b.column(5).as_boolean().clone();
        let fps = b.column(6).as_primitive::<Float32Type>().clone();
        let frames = b.column(7).as_primitive::<Int32Type>().clone();
        let pose = b.column(8).as_list::<i32>().clone();
        let betas = b.column(9).as_fixed_size_list().clone();
        let captions = b.column(10).as_list::<i32>().clone();
        let tokens = b.column(11).as_list::<i32>().clone();
        for r in 0..b.num_rows() {
            let seq = pose.value(r);
            let seq = seq.as_fixed_size_list();
            let vals = seq.values().as_primitive::<Float32Type>();
            let mut frames_of = Vec::with_capacity(seq.len());
            for f in 0..seq.len() {
                let off = seq.value_offset_at(f);
                let mut p = [0f32; POSE_DIM];
                p.copy_from_slice(&vals.values()[off..off + POSE_DIM]);
                frames_of.push(p);
            }
            if frames_of.len() != frames.value(r) as usize {
                return Err(Error::Invalid {
                    path: path.to_path_buf(),
                    detail: format!(
                        "row {r} (key {}): frames says {}, pose holds {}",
                        key.value(r),
                        frames.value(r),
                        frames_of.len()
                    ),
                });
            }
            let bv = betas.value(r);
            let bv = bv.as_primitive::<Float32Type>();
            let mut b10 = [0f32; 10];
            b10.copy_from_slice(&bv.values()[..10]);
            out.push(MotionRecord {
                key: key.value(r).to_string(),
                split: split.value(r).to_string(),
                source: source.value(r).to_string(),
                start_frame: start.value(r),
                end_frame: end.value(r),
                mirrored: mirrored.value(r),
                fps: fps.value(r),
                pose: frames_of,
                betas: b10,
                captions: strings_of(&captions, r),
                tokens: strings_of(&tokens, r),
            });
        }
    }
    Ok(out)
}

/// Reads a motion import's rejected rows.
pub fn read_motion_rejected(path: &Path) -> Result<Vec<MotionReject>, Error> {
    let mut out = Vec::new();
    for b in crate::reader::open(path, Some(&motion_rejected_schema()))? {
        let row = b.column(0).as_primitive::<Int64Type>().clone();
        let s = |i: usize| b.column(i).as_string::<i32>().clone();
        let (key, source, reason, detail) = (s(1), s(2), s(3), s(4));
        for r in 0..b.num_rows() {
            out.push(MotionReject {
                row: row.value(r),
                key: key.value(r).to_string(),
                source: source.value(r).to_string(),
                reason: reason.value(r).to_string(),
                detail: detail.value(r).to_string(),
            });
        }
    }
    Ok(out)
}

/// Whether a Parquet file is a motion shard (by its schema metadata), without reading rows.
pub fn is_motion_shard(path: &Path) -> bool {
    let Ok(f) = std::fs::File::open(path) else {
        return false;
    };
    parquet::file::reader::SerializedFileReader::new(f).is_ok_and(|r| {
        use parquet::file::reader::FileReader;
        r.metadata()
            .file_metadata()
            .key_value_metadata()
            .is_some_and(|kv| kv.iter().any(|k| k.key == "tpp.motion_schema_version"))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn example(key: &str, n: usize) -> MotionRecord {
        MotionRecord {
            key: key.into(),
            split: "train".into(),
            source: "KIT/3/x_poses.npz".into(),
            start_frame: 0,
            end_frame: n as i32,
            mirrored: false,
            fps: 20.0,
            pose: (0..n)
                .map(|f| std::array::from_fn(|k| (f * 1000 + k) as f32))
                .collect(),
            betas: std::array::from_fn(|k| k as f32),
            captions: vec!["a person walks".into(), "someone walks".into()],
            tokens: vec![
                "a/DET person/NOUN walk/VERB".into(),
                "someone/PRON walk/VERB".into(),
            ],
        }
    }

    #[test]
    fn motion_shards_round_trip_with_the_same_bytes_every_time() {
        let dir = tempfile::tempdir().expect("tmp");
        let mut b = example("b", 3);
        b.captions.clear();
        b.tokens.clear();
        b.mirrored = true;
        let rows = vec![example("a", 5), b];
        let bytes = encode_motion_shard(&rows, 3, &[]).expect("encode");
        assert_eq!(bytes, encode_motion_shard(&rows, 3, &[]).expect("again"));
        let p = dir.path().join("m.parquet");
        std::fs::write(&p, &bytes).expect("write");
        assert_eq!(read_motion_shard(&p).expect("read"), rows);
        assert!(is_motion_shard(&p));
        let rej = vec![MotionReject {
            row: 7,
            key: "000007".into(),
            source: "./pose_data/humanact12/x.npy".into(),
            reason: "no_smpl".into(),
            detail: "HumanAct12 ships joint positions only".into(),
        }];
        let q = dir.path().join("r.parquet");
        std::fs::write(&q, encode_motion_rejected(&rej, 3, &[]).expect("encode")).expect("write");
        assert_eq!(read_motion_rejected(&q).expect("read"), rej);
        assert!(!is_motion_shard(&q));
    }
}

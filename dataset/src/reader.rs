//! Readers for shards and rejected rows, checking the schema first.

use std::fs::File;
use std::path::Path;

use arrow::array::{Array, AsArray, RecordBatch};
use arrow::datatypes::{Float32Type, Int32Type, Int64Type};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

use crate::Error;
use crate::schema::{POSE_DIM, PoseRecord, Reason, RejectRecord, rejected_schema};

/// Most bytes the columns tpp reads of one row group may declare, decoded (a shard tpp writes
/// declares about 1 KiB a row: 100,000 rows are ~100 MiB). A file whose footer declares more is
/// refused before anything is decoded.
pub const MAX_ROW_GROUP_BYTES: u64 = 1 << 30;

/// The longest caption a shard row may hold, in bytes (what `tpp build` stores at most); a
/// longer one is a row problem, not a row.
pub const MAX_CAPTION_BYTES: usize = 16 << 10;

thread_local! {
    /// Whether this thread is inside [`guarded`].
    static GUARDED: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Runs `read` on the Parquet file `path`, turning a panic of the Parquet reader (it asserts on
/// some crafted footers, e.g. a negative column offset) into an error naming the file, so that
/// no file makes a command exit 101. Every Parquet read of tpp goes through here.
pub fn guarded<T, E: From<Error>>(
    path: &Path,
    read: impl FnOnce() -> Result<T, E>,
) -> Result<T, E> {
    // A caught panic is reported as the error below, not also as a panic message: the process's
    // hook (installed once) stays silent for panics inside `guarded` on this thread only.
    static QUIET: std::sync::Once = std::sync::Once::new();
    QUIET.call_once(|| {
        let default = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if !GUARDED.with(|g| g.get()) {
                default(info)
            }
        }));
    });
    let outer = GUARDED.with(|g| g.replace(true));
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(read));
    GUARDED.with(|g| g.set(outer));
    result.unwrap_or_else(|panic| {
        let why = panic
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| panic.downcast_ref::<String>().cloned())
            .unwrap_or_default();
        Err(Error::Invalid {
            path: path.to_path_buf(),
            detail: format!("a damaged Parquet file: the Parquet reader failed on it ({why})"),
        }
        .into())
    })
}

/// Reads a Parquet file batch by batch, handing each to `each`: only the root columns named by
/// `columns` (all with `None`; the ones the file lacks are left for `each` to name), each row
/// group's declared size of those columns checked against `cap` ([`MAX_ROW_GROUP_BYTES`]) first, so that
/// a column tpp ignores costs nothing and memory is one batch, not the file. With `want`, the
/// file's leading columns must be `want`'s (names and types), checked before any row is read.
pub(crate) fn for_each_batch(
    path: &Path,
    want: Option<&arrow::datatypes::Schema>,
    columns: Option<&[&str]>,
    cap: u64,
    mut each: impl FnMut(&RecordBatch) -> Result<(), Error>,
) -> Result<(), Error> {
    guarded(path, || batches(path, want, columns, cap, &mut each))
}

fn batches(
    path: &Path,
    want: Option<&arrow::datatypes::Schema>,
    columns: Option<&[&str]>,
    cap: u64,
    each: &mut dyn FnMut(&RecordBatch) -> Result<(), Error>,
) -> Result<(), Error> {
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
    let invalid = |detail: String| Error::Invalid {
        path: path.to_path_buf(),
        detail,
    };
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(pq)?;
    let got = builder.schema().clone();
    for (i, w) in want.iter().flat_map(|w| w.fields().iter()).enumerate() {
        match got.fields().get(i) {
            Some(g) if g.name() == w.name() && g.data_type() == w.data_type() => {}
            Some(g) => {
                return Err(invalid(format!(
                    "column {i} is `{}` {}, expected `{}` {}",
                    g.name(),
                    g.data_type(),
                    w.name(),
                    w.data_type()
                )));
            }
            None => return Err(invalid(format!("missing column `{}`", w.name()))),
        }
    }
    let roots: Vec<usize> = match columns {
        None => (0..got.fields().len()).collect(),
        Some(names) => (0..got.fields().len())
            .filter(|&i| names.contains(&got.field(i).name().as_str()))
            .collect(),
    };
    let descr = builder.parquet_schema().clone();
    for (g, rg) in builder.metadata().row_groups().iter().enumerate() {
        let declared: u64 = (0..rg.num_columns())
            .filter(|&c| roots.contains(&descr.get_column_root_idx(c)))
            .map(|c| rg.column(c).uncompressed_size().max(0) as u64)
            .sum();
        if declared > cap {
            return Err(invalid(format!(
                "row group {g} declares {declared} bytes of the columns tpp reads, over the \
                 {cap}-byte cap (rewrite it with smaller row groups)"
            )));
        }
    }
    let mask = parquet::arrow::ProjectionMask::roots(&descr, roots);
    let reader = builder.with_projection(mask).build().map_err(pq)?;
    for batch in reader {
        let batch = batch.map_err(|source| Error::Arrow {
            path: path.to_path_buf(),
            source,
        })?;
        each(&batch)?;
    }
    Ok(())
}

/// A shard row that cannot be read: its 0-based row, its key (when readable) and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RowProblem {
    /// 0-based row in the file.
    pub row: usize,
    /// The row's key, or empty.
    pub key: String,
    /// What is wrong, naming the column.
    pub detail: String,
}

/// One column of a pose shard, as whatever Arrow type the writer chose.
enum Col<'a> {
    Str(Box<dyn Fn(usize) -> Option<String> + 'a>),
    Float(Box<dyn Fn(usize) -> Option<f32> + 'a>),
    Int(Box<dyn Fn(usize) -> Option<i32> + 'a>),
    List(Box<dyn Fn(usize) -> Result<Vec<f32>, String> + 'a>),
}

pub(crate) fn floats(a: &dyn Array) -> Result<Vec<f32>, String> {
    use arrow::datatypes::{DataType, Float64Type};
    if a.null_count() > 0 {
        return Err("holds a null".into());
    }
    match a.data_type() {
        DataType::Float32 => Ok(a.as_primitive::<Float32Type>().values().to_vec()),
        // Accepted and narrowed (pandas and DuckDB write doubles).
        DataType::Float64 => Ok(a
            .as_primitive::<Float64Type>()
            .values()
            .iter()
            .map(|&v| v as f32)
            .collect()),
        t => Err(format!("holds {t}, not floats")),
    }
}

/// A list column from its row accessor (`None` for a null row).
fn list<'a>(row: impl Fn(usize) -> Option<arrow::array::ArrayRef> + 'a) -> Col<'a> {
    Col::List(Box::new(move |r| match row(r) {
        Some(v) => floats(v.as_ref()),
        None => Err("is null".into()),
    }))
}

/// The reader of column `name` of batch `b`, by meaning: strings of any width, floats of
/// 32 or 64 bits, integers, and lists (fixed-size, 32- or 64-bit offsets) of floats with any
/// inner field name and nullability.
fn column<'a>(b: &'a RecordBatch, name: &str, want: &str) -> Result<Col<'a>, String> {
    use arrow::datatypes::{DataType, Float64Type, Int16Type};
    let a = b
        .column_by_name(name)
        .ok_or_else(|| format!("no column `{name}`"))?
        .as_ref();
    let col = match (want, a.data_type()) {
        ("str", DataType::Utf8) => {
            let v = a.as_string::<i32>();
            Col::Str(Box::new(move |r| {
                v.is_valid(r).then(|| v.value(r).to_string())
            }))
        }
        ("str", DataType::LargeUtf8) => {
            let v = a.as_string::<i64>();
            Col::Str(Box::new(move |r| {
                v.is_valid(r).then(|| v.value(r).to_string())
            }))
        }
        ("str", DataType::Utf8View) => {
            let v = a.as_string_view();
            Col::Str(Box::new(move |r| {
                v.is_valid(r).then(|| v.value(r).to_string())
            }))
        }
        ("float", DataType::Float32) => {
            let v = a.as_primitive::<Float32Type>();
            Col::Float(Box::new(move |r| v.is_valid(r).then(|| v.value(r))))
        }
        ("float", DataType::Float64) => {
            let v = a.as_primitive::<Float64Type>();
            Col::Float(Box::new(move |r| v.is_valid(r).then(|| v.value(r) as f32)))
        }
        ("int", DataType::Int32) => {
            let v = a.as_primitive::<Int32Type>();
            Col::Int(Box::new(move |r| v.is_valid(r).then(|| v.value(r))))
        }
        ("int", DataType::Int64) => {
            let v = a.as_primitive::<Int64Type>();
            Col::Int(Box::new(move |r| {
                v.is_valid(r)
                    .then(|| i32::try_from(v.value(r)).ok())
                    .flatten()
            }))
        }
        ("int", DataType::Int16) => {
            let v = a.as_primitive::<Int16Type>();
            Col::Int(Box::new(move |r| {
                v.is_valid(r).then(|| i32::from(v.value(r)))
            }))
        }
        ("list", DataType::FixedSizeList(..)) => {
            let v = a.as_fixed_size_list();
            list(move |r| (!v.is_null(r)).then(|| v.value(r)))
        }
        ("list", DataType::List(_)) => {
            let v = a.as_list::<i32>();
            list(move |r| (!v.is_null(r)).then(|| v.value(r)))
        }
        ("list", DataType::LargeList(_)) => {
            let v = a.as_list::<i64>();
            list(move |r| (!v.is_null(r)).then(|| v.value(r)))
        }
        (_, t) => return Err(format!("column `{name}` is {t}, expected {want}")),
    };
    Ok(col)
}

/// Reads every row of a pose shard by meaning (see [`column`]): the documented columns by name,
/// in any order, extra columns ignored, tpp's metadata not required. A row of the wrong length
/// or with a null is an `Err` in its place, naming the column.
pub fn read_shard_rows(path: &Path) -> Result<Vec<Result<PoseRecord, RowProblem>>, Error> {
    let invalid = |detail: String| Error::Invalid {
        path: path.to_path_buf(),
        detail,
    };
    let mut out = Vec::new();
    for_each_batch(path, None, Some(&SHARD_COLUMNS), MAX_ROW_GROUP_BYTES, |b| {
        let get = |name, want| column(b, name, want).map_err(invalid);
        let (key, caption, image) = (
            get("key", "str")?,
            get("caption", "str")?,
            get("image", "str")?,
        );
        let lists = [
            ("pose", POSE_DIM),
            ("betas", 10),
            ("camera", 3),
            ("bbox", 4),
            ("keypoints", 51),
        ];
        let lists: Vec<(&str, usize, Col<'_>)> = lists
            .iter()
            .map(|&(n, len)| get(n, "list").map(|c| (n, len, c)))
            .collect::<Result<_, _>>()?;
        let (score, width, height) = (
            get("det_score", "float")?,
            get("width", "int")?,
            get("height", "int")?,
        );
        let base = out.len();
        for r in 0..b.num_rows() {
            out.push(row_of(
                r,
                base + r,
                &key,
                &caption,
                &image,
                &lists,
                &score,
                &width,
                &height,
            ));
        }
        Ok(())
    })?;
    Ok(out)
}

/// The columns of a pose shard that tpp reads (any others are not decoded).
const SHARD_COLUMNS: [&str; 11] = [
    "key",
    "caption",
    "image",
    "pose",
    "betas",
    "camera",
    "bbox",
    "keypoints",
    "det_score",
    "width",
    "height",
];

#[allow(clippy::too_many_arguments)]
fn row_of(
    r: usize,
    row: usize,
    key: &Col<'_>,
    caption: &Col<'_>,
    image: &Col<'_>,
    lists: &[(&str, usize, Col<'_>)],
    score: &Col<'_>,
    width: &Col<'_>,
    height: &Col<'_>,
) -> Result<PoseRecord, RowProblem> {
    let k = match key {
        Col::Str(f) => f(r),
        _ => None,
    };
    let fail = |detail: String| RowProblem {
        row,
        key: k.clone().unwrap_or_default(),
        detail,
    };
    let text = |c: &Col<'_>, name: &str| match c {
        Col::Str(f) => f(r).ok_or_else(|| fail(format!("`{name}` is null"))),
        _ => Err(fail(format!("`{name}` is not a string"))),
    };
    let key = text(key, "key")?;
    let (caption, image) = (text(caption, "caption")?, text(image, "image")?);
    if caption.len() > MAX_CAPTION_BYTES {
        return Err(fail(format!(
            "`caption` is {} bytes, over the {MAX_CAPTION_BYTES}-byte cap",
            caption.len()
        )));
    }
    let mut got: Vec<Vec<f32>> = Vec::with_capacity(lists.len());
    for (name, len, c) in lists {
        let v = match c {
            Col::List(f) => f(r).map_err(|e| fail(format!("`{name}` {e}")))?,
            _ => return Err(fail(format!("`{name}` is not a list"))),
        };
        if v.len() != *len {
            return Err(fail(format!(
                "`{name}` has {} values, expected {len}",
                v.len()
            )));
        }
        got.push(v);
    }
    let arr = |i: usize| got[i].clone();
    let det_score = match score {
        Col::Float(f) => f(r).ok_or_else(|| fail("`det_score` is null".into()))?,
        _ => return Err(fail("`det_score` is not a float".into())),
    };
    let int = |c: &Col<'_>, name: &str| match c {
        Col::Int(f) => f(r).ok_or_else(|| fail(format!("`{name}` is null or out of range"))),
        _ => Err(fail(format!("`{name}` is not an integer"))),
    };
    Ok(PoseRecord {
        key,
        caption,
        image,
        pose: arr(0).try_into().map_err(|_| fail("pose".into()))?,
        betas: arr(1).try_into().map_err(|_| fail("betas".into()))?,
        camera: arr(2).try_into().map_err(|_| fail("camera".into()))?,
        bbox: arr(3).try_into().map_err(|_| fail("bbox".into()))?,
        keypoints: arr(4).try_into().map_err(|_| fail("keypoints".into()))?,
        det_score,
        width: int(width, "width")?,
        height: int(height, "height")?,
    })
}

/// Every row of `rows` (read from `path`), or the first that cannot be read as an error naming
/// it: the strict readers over the by-meaning ones.
pub(crate) fn all_rows<T>(path: &Path, rows: Vec<Result<T, RowProblem>>) -> Result<Vec<T>, Error> {
    rows.into_iter()
        .map(|r| {
            r.map_err(|p| Error::Invalid {
                path: path.to_path_buf(),
                detail: format!("row {} (key {}): {}", p.row, p.key, p.detail),
            })
        })
        .collect()
}

/// Reads every row of a shard; the first row that cannot be read is an error naming it.
pub fn read_shard(path: &Path) -> Result<Vec<PoseRecord>, Error> {
    all_rows(path, read_shard_rows(path)?)
}

/// Reads every row of a rejected-rows file.
pub fn read_rejected(path: &Path) -> Result<Vec<RejectRecord>, Error> {
    let mut out = Vec::new();
    let schema = rejected_schema();
    let names: Vec<&str> = schema.fields().iter().map(|f| f.name().as_str()).collect();
    for_each_batch(
        path,
        Some(&schema),
        Some(&names),
        MAX_ROW_GROUP_BYTES,
        |b| {
            let s = |i: usize| b.column(i).as_string::<i32>();
            for r in 0..b.num_rows() {
                let code = s(4).value(r);
                let reason = Reason::parse(code).ok_or_else(|| Error::Invalid {
                    path: path.to_path_buf(),
                    detail: format!("row {}: unknown reason code `{code}`", out.len()),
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
            Ok(())
        },
    )?;
    Ok(out)
}

/// The key-value metadata key that names the body frame of a pose shard's poses.
pub const FRAME_KEY: &str = "tpp.frame";

/// The body frame of a pose shard's poses: its `tpp.frame` metadata, or the regressor's camera
/// frame when it has none (every pose shard tpp has written comes from the regressor).
pub fn shard_frame(path: &Path) -> Result<pose::frame::Frame, Error> {
    guarded(path, || frame_of(path))
}

fn frame_of(path: &Path) -> Result<pose::frame::Frame, Error> {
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

    /// A shard of `rows` with one more string column, `name`, holding `value` and the row's
    /// number in every row (distinct, so that no dictionary shrinks them).
    fn with_extra_column(path: &Path, rows: &[PoseRecord], name: &str, value: &str) {
        use arrow::array::{ArrayRef, StringArray};
        use arrow::datatypes::{DataType, Field, Schema};
        let b = crate::writer::shard_batch(rows).expect("batch");
        let mut fields: Vec<Field> = b.schema().fields().iter().map(|f| (**f).clone()).collect();
        fields.push(Field::new(name, DataType::Utf8, false));
        let mut cols: Vec<ArrayRef> = b.columns().to_vec();
        let values: Vec<String> = (0..rows.len()).map(|i| format!("{value}{i}")).collect();
        cols.push(std::sync::Arc::new(StringArray::from(values)));
        let b = RecordBatch::try_new(std::sync::Arc::new(Schema::new(fields)), cols).expect("b");
        let mut w = parquet::arrow::ArrowWriter::try_new(
            File::create(path).expect("create"),
            b.schema(),
            None,
        )
        .expect("writer");
        w.write(&b).expect("write");
        w.close().expect("close");
    }

    #[test]
    fn a_column_tpp_ignores_is_neither_decoded_nor_counted_against_the_cap() {
        let dir = tempfile::tempdir().expect("tmp");
        let path = dir.path().join("extra.parquet");
        let rows: Vec<PoseRecord> = (0..3).map(rec).collect();
        // 3 × 64 KiB declared by the extra column, a few KiB by the shard's own columns.
        with_extra_column(&path, &rows, "junk", &"x".repeat(64 << 10));
        let cap = 100_000;
        let mut seen = Vec::new();
        for_each_batch(&path, None, Some(&SHARD_COLUMNS), cap, |b| {
            seen.push(b.num_columns());
            Ok(())
        })
        .expect("the shard's columns fit the cap");
        assert_eq!(seen, vec![SHARD_COLUMNS.len()], "junk was not decoded");
        let e = for_each_batch(&path, None, None, cap, |_| Ok(())).expect_err("over the cap");
        let msg = e.to_string();
        assert!(
            msg.contains("extra.parquet") && msg.contains("row group 0 declares"),
            "{msg}"
        );
        assert_eq!(read_shard(&path).expect("read"), rows);
    }

    /// A small fuzz harness over Parquet footers: random mutations of a valid shard, most of
    /// them in its footer (the Thrift metadata before the closing `PAR1`), read as pose and as
    /// motion shards, are errors or rows, never a panic. Deterministic, bounded.
    #[test]
    fn no_parquet_footer_makes_the_readers_panic() {
        let dir = tempfile::tempdir().expect("tmp");
        let path = dir.path().join("f.parquet");
        let rows: Vec<PoseRecord> = (0..3).map(rec).collect();
        let valid = crate::encode_shard(&rows, 3, &[("tpp.frame".into(), "camera".into())])
            .expect("encode");
        let footer = u32::from_le_bytes(
            valid[valid.len() - 8..valid.len() - 4]
                .try_into()
                .expect("4"),
        ) as usize
            + 8;
        let mut next = crate::xorshift(0x2545_f491_4f6c_dd1du64);
        for _ in 0..1500 {
            let mut b = valid.clone();
            for _ in 0..(next() % 3 + 1) {
                let i = match next() % 4 {
                    0 => next() as usize % b.len(),
                    _ => b.len() - 1 - next() as usize % footer.min(b.len()),
                };
                b[i] = match next() % 3 {
                    0 => next() as u8,
                    1 => 0xff,
                    _ => 0,
                };
            }
            std::fs::write(&path, &b).expect("write");
            let _ = read_shard_rows(&path);
            let _ = crate::motion::read_motion_rows(&path);
            let _ = shard_frame(&path);
        }
    }

    #[test]
    fn a_caption_over_the_cap_is_a_row_problem_naming_it() {
        let dir = tempfile::tempdir().expect("tmp");
        let path = dir.path().join("long.parquet");
        let mut rows: Vec<PoseRecord> = (0..3).map(rec).collect();
        rows[1].caption = "c".repeat(MAX_CAPTION_BYTES + 1);
        std::fs::write(&path, crate::encode_shard(&rows, 3, &[]).expect("encode")).expect("write");
        let got = read_shard_rows(&path).expect("read");
        assert_eq!(got[0].as_ref().expect("row 0"), &rows[0]);
        let p = got[1].as_ref().expect_err("row 1");
        assert_eq!((p.row, p.key.as_str()), (1, "k1"));
        assert!(
            p.detail.contains("`caption` is 16385 bytes"),
            "{}",
            p.detail
        );
        assert_eq!(got[2].as_ref().expect("row 2"), &rows[2]);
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
        assert!(err.contains("no column `pose`"), "{err}");
    }
}

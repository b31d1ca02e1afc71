//! HumanML3D's clip selection, reproduced exactly (its `raw_pose_processing.ipynb`): the
//! integer down-sampling stride `int(fps / 20)`, the per-dataset head trims, then
//! `[start_frame:end_frame]` of `index.csv`; its splits; its loader's length limits.

use std::collections::HashMap;
use std::path::Path;

/// The frame rate `index.csv`'s frame numbers are at.
pub const FPS: f64 = 20.0;
/// HumanML3D's loader keeps clips of at least this many frames...
pub(crate) const MIN_FRAMES: usize = 40;
/// ...and fewer than this.
pub const MAX_FRAMES: usize = 200;

/// One `index.csv` row.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct IndexRow {
    /// 1-based record number.
    pub row: u64,
    /// `source_path` as written (`./pose_data/KIT/3/x_poses.npy`).
    pub source_path: String,
    /// `start_frame`.
    pub start: i64,
    /// `end_frame`.
    pub end: i64,
    /// `new_name` without `.npy` (`000000`).
    pub name: String,
}

impl IndexRow {
    /// The dataset folder (`KIT`), the first component after `pose_data/`.
    pub fn dataset(&self) -> &str {
        self.relative().split('/').next().unwrap_or("")
    }

    /// The path below `pose_data/` (`KIT/3/x_poses.npy`).
    pub fn relative(&self) -> &str {
        let s = self.source_path.trim_start_matches("./");
        s.strip_prefix("pose_data/").unwrap_or(s)
    }

    /// The AMASS file it was made from, relative to the AMASS root (`KIT/3/x_poses.npz`).
    pub(crate) fn amass_file(&self) -> String {
        let r = self.relative();
        format!("{}.npz", r.strip_suffix(".npy").unwrap_or(r))
    }
}

/// An `index.csv` record: a row, or its number and why it cannot be read.
pub(crate) type IndexRecord = Result<IndexRow, (u64, String)>;

/// The largest `index.csv` read (HumanML3D's is 1.5 MB).
pub(crate) const MAX_INDEX_BYTES: u64 = 64 << 20;
/// The largest split file read (`train.txt` is 160 KB).
pub const MAX_SPLIT_BYTES: u64 = 16 << 20;
/// The longest `source_path` or `new_name` taken (Linux's `PATH_MAX`).
pub(crate) const MAX_FIELD_BYTES: usize = 4096;
/// The largest caption file read (HumanML3D's are under 2 KB).
pub const MAX_TEXT_BYTES: u64 = 1 << 20;

/// Parses `index.csv` (`source_path,start_frame,end_frame,new_name`), read as `bytes` from
/// `path`. A row that cannot be read is returned as `Err((row, why))`, in its place.
pub(crate) fn read_index(bytes: &[u8], path: &Path) -> Result<Vec<IndexRecord>, String> {
    let mut r = csv::ReaderBuilder::new().flexible(true).from_reader(bytes);
    let header = r
        .headers()
        .map_err(|e| format!("{}: cannot read the header: {e}", path.display()))?
        .clone();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| h.trim() == name)
            .ok_or_else(|| format!("{}: no column `{name}` in the header", path.display()))
    };
    let (src, start, end, name) = (
        col("source_path")?,
        col("start_frame")?,
        col("end_frame")?,
        col("new_name")?,
    );
    let mut out = Vec::new();
    let mut names = HashMap::new();
    for (i, rec) in r.records().enumerate() {
        let row = i as u64 + 1;
        let rec = match rec {
            Ok(rec) => rec,
            Err(e) => {
                out.push(Err((row, format!("malformed CSV record: {e}"))));
                continue;
            }
        };
        let field = |k: usize| rec.get(k).map(str::trim);
        let parse = |k: usize| field(k).and_then(|v| v.parse::<i64>().ok());
        // A path or name this long is no file's: refused before it reaches a message or a
        // rejected row (which it would otherwise be copied into).
        let long = [src, name]
            .into_iter()
            .find_map(|k| Some((k, field(k)?.len())).filter(|&(_, n)| n > MAX_FIELD_BYTES));
        if let Some((k, n)) = long {
            out.push(Err((
                row,
                format!(
                    "field {} holds {n} bytes, more than the {MAX_FIELD_BYTES} a path or name may",
                    k + 1
                ),
            )));
            continue;
        }
        match (field(src), parse(start), parse(end), field(name)) {
            (Some(s), Some(a), Some(b), Some(n)) if !s.is_empty() && !n.is_empty() => {
                let name = n.strip_suffix(".npy").unwrap_or(n).to_string();
                match name_problem(&name, &names) {
                    Some(why) => out.push(Err((row, why))),
                    None => {
                        names.insert(name.clone(), row);
                        out.push(Ok(IndexRow {
                            row,
                            source_path: s.to_string(),
                            start: a,
                            end: b,
                            name,
                        }))
                    }
                }
            }
            _ => out.push(Err((
                row,
                "needs source_path, integer start_frame and end_frame, and new_name".into(),
            ))),
        }
    }
    Ok(out)
}

/// Why `new_name` cannot name examples: keys are `<name>`, `M<name>` (the mirror), either
/// with `@<from>-<to>`, and `gta/<file>`, so these rules make every key unique by
/// construction (`names`: the names of the rows before, with their row).
fn name_problem(name: &str, names: &HashMap<String, u64>) -> Option<String> {
    if let Some(first) = names.get(name) {
        return Some(format!(
            "new_name {name} is also row {first}'s: keys must be unique"
        ));
    }
    if name.starts_with('M') {
        return Some(format!(
            "new_name {name} starts with M, which names the mirrored examples"
        ));
    }
    if name.starts_with("gta/") || name.contains(['@', '#']) {
        return Some(format!(
            "new_name {name} holds `@` or `#` or starts with gta/, which keys use for clips, text lines and GTA-Human"
        ));
    }
    None
}

/// HumanML3D's down-sampling stride for a source rate: `int(fps / 20)` (59.99 → 2: its
/// documented quirk, kept so that `index.csv`'s frame numbers line up).
pub fn stride(fps: f64) -> usize {
    (fps / FPS).floor().max(0.0) as usize
}

/// Frames HumanML3D drops from the head of a source (after down-sampling), by dataset.
pub(crate) fn head_trim(source_path: &str) -> usize {
    let f = FPS as usize;
    if source_path.contains("Eyes_Japan_Dataset") || source_path.contains("MPI_HDM05") {
        3 * f
    } else if source_path.contains("TotalCapture") || source_path.contains("MPI_Limits") {
        f
    } else if source_path.contains("Transitions_mocap") {
        f / 2
    } else {
        0
    }
}

/// The split each name is in (`train.txt`, `val.txt`, `test.txt` of the HumanML3D folder
/// `dir`, canonical); missing files are empty. Read inside `dir` (no link out, regular files,
/// at most [`MAX_SPLIT_BYTES`] each).
pub(crate) fn read_splits(dir: &Path) -> Result<HashMap<String, &'static str>, String> {
    use dataset::paths::{PathProblem, read_inside};
    let mut out = HashMap::new();
    for split in ["train", "val", "test"] {
        let name = format!("{split}.txt");
        let p = dir.join(&name);
        let bytes = match read_inside(dir, &name, "--humanml3d folder", MAX_SPLIT_BYTES) {
            Ok(b) => b,
            Err(PathProblem::Absent) => continue,
            Err(e) => return Err(format!("{}: {}", p.display(), e.detail())),
        };
        let text =
            String::from_utf8(bytes).map_err(|e| format!("{}: not UTF-8 ({e})", p.display()))?;
        for id in text.lines().map(str::trim).filter(|l| !l.is_empty()) {
            out.insert(id.to_string(), split);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strides_are_humanml3d_s_integer_rule() {
        let got: Vec<usize> = [60.0, 100.0, 120.0, 250.0, 59.99, 120.00004577636719]
            .iter()
            .map(|&f| stride(f))
            .collect();
        assert_eq!(got, vec![3, 5, 6, 12, 2, 6]);
    }

    #[test]
    fn head_trims_by_dataset() {
        assert_eq!(head_trim("./pose_data/Eyes_Japan_Dataset/x/y.npy"), 60);
        assert_eq!(head_trim("./pose_data/MPI_HDM05/x.npy"), 60);
        assert_eq!(head_trim("./pose_data/TotalCapture/x.npy"), 20);
        assert_eq!(head_trim("./pose_data/MPI_Limits/x.npy"), 20);
        assert_eq!(head_trim("./pose_data/Transitions_mocap/x.npy"), 10);
        assert_eq!(head_trim("./pose_data/KIT/3/x.npy"), 0);
    }

    #[test]
    fn index_rows_and_their_files() {
        let dir = tempfile::tempdir().expect("tmp");
        let p = dir.path().join("index.csv");
        std::fs::write(
            &p,
            "source_path,start_frame,end_frame,new_name\n\
             ./pose_data/KIT/3/kick_high_left02_poses.npy,0,117,000000.npy\n\
             ./pose_data/humanact12/humanact12/P11.npy,0,-1,000001.npy\n\
             ./pose_data/KIT/x.npy,zero,10,000002.npy\n\
             ./pose_data/KIT/y.npy,0,10,000000.npy\n\
             ./pose_data/KIT/y.npy,0,10,M000003.npy\n\
             ./pose_data/KIT/y.npy,0,10,000004@0-10.npy\n\
             ./pose_data/KIT/y.npy,0,10,gta/seq.npy\n",
        )
        .expect("write");
        let mut bytes = std::fs::read(&p).expect("read");
        bytes.extend(format!("./pose_data/KIT/y.npy,0,10,{}\n", "7".repeat(5000)).as_bytes());
        std::fs::write(&p, bytes).expect("write");
        let rows = read_index(&std::fs::read(&p).expect("read"), &p).expect("index");
        let r = rows[0].as_ref().expect("row");
        assert_eq!((r.row, r.dataset(), r.name.as_str()), (1, "KIT", "000000"));
        assert_eq!(r.amass_file(), "KIT/3/kick_high_left02_poses.npz");
        assert_eq!(rows[1].as_ref().expect("row").dataset(), "humanact12");
        assert_eq!(rows[2].as_ref().expect_err("bad").0, 3);
        // Names that would give a key another row's examples have: refused by row.
        let why = |i: usize| rows[i].as_ref().expect_err("refused").1.clone();
        assert!(why(3).contains("also row 1's"), "{}", why(3));
        assert!(why(4).contains("starts with M"), "{}", why(4));
        assert!(why(5).contains("`@`"), "{}", why(5));
        assert!(why(6).contains("gta/"), "{}", why(6));
        assert!(
            why(7).contains("field 4 holds 5000 bytes") && why(7).len() < 200,
            "{}",
            why(7)
        );
    }
}

//! Streaming the captions CSV: one record at a time, columns found by header name, every
//! record turned into either a [`Row`] or a reason it is not one. The file is never loaded whole.

use std::fs::File;
use std::io::Read;
use std::path::Path;

/// Names of the columns to read.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Columns {
    /// Image path column.
    pub image: String,
    /// Caption column.
    pub caption: String,
    /// Key column; when `None`, a column named `key` is used if present, else the image value.
    pub key: Option<String>,
}

impl Default for Columns {
    fn default() -> Self {
        Self {
            image: "image".into(),
            caption: "caption".into(),
            key: None,
        }
    }
}

/// One CSV record.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Row {
    /// 1-based record number (the header is record 0).
    pub record: u64,
    /// The sample key.
    pub key: String,
    /// The image path as written.
    pub image: String,
    /// The caption, byte-exact.
    pub caption: String,
}

/// A record that could not be read as a row: its number, what could be salvaged, why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BadRow {
    /// 1-based record number.
    pub record: u64,
    /// Key, image and caption as far as they could be read (lossy UTF-8).
    pub key: String,
    /// Image value, lossy.
    pub image: String,
    /// Caption value, lossy.
    pub caption: String,
    /// What is wrong.
    pub detail: String,
}

/// A streaming reader over the captions file.
pub struct Captions {
    /// The file, for errors.
    path: std::path::PathBuf,
    reader: csv::Reader<Box<dyn Read + Send>>,
    image: usize,
    caption: usize,
    key: Option<usize>,
    record: u64,
    buf: csv::ByteRecord,
}

impl std::fmt::Debug for Captions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Captions")
            .field("record", &self.record)
            .finish()
    }
}

/// The CSV dialect of captions files: a header row, ragged records allowed (and reported).
pub fn csv_builder() -> csv::ReaderBuilder {
    let mut b = csv::ReaderBuilder::new();
    b.flexible(true).has_headers(true);
    b
}

impl Captions {
    /// Opens `path` and finds the columns in its header.
    pub fn open(path: &Path, cols: &Columns) -> Result<Self, String> {
        let file = File::open(path)
            .map_err(|e| format!("cannot open captions file {}: {e}", path.display()))?;
        let mut c =
            Self::from_reader(file, cols).map_err(|e| format!("{}: {e}", path.display()))?;
        c.path = path.to_path_buf();
        Ok(c)
    }

    /// Reads from any reader (for tests).
    pub fn from_reader<R: Read + Send + 'static>(r: R, cols: &Columns) -> Result<Self, String> {
        let mut reader = csv_builder().from_reader(Box::new(r) as Box<dyn Read + Send>);
        let header = reader
            .byte_headers()
            .map_err(|e| format!("cannot read the header row: {e}"))?
            .clone();
        let names: Vec<String> = header
            .iter()
            .map(|h| {
                String::from_utf8_lossy(h)
                    .trim_start_matches('\u{feff}')
                    .trim()
                    .to_string()
            })
            .collect();
        let find = |name: &str| names.iter().position(|n| n == name);
        let need = |name: &str, flag: &str| {
            find(name).ok_or_else(|| {
                format!("no column `{name}` in the header {names:?} (rename with {flag})")
            })
        };
        let image = need(&cols.image, "--image-column")?;
        let caption = need(&cols.caption, "--caption-column")?;
        let key = match &cols.key {
            Some(k) => Some(need(k, "--key-column")?),
            None => find("key"),
        };
        Ok(Self {
            path: "<reader>".into(),
            reader,
            image,
            caption,
            key,
            record: 0,
            buf: csv::ByteRecord::new(),
        })
    }

    /// The next record, `None` at the end. An I/O error is fatal (`Err`); a malformed record is a
    /// [`BadRow`], never silently skipped.
    pub fn next_row(&mut self) -> crate::Result<Option<Result<Row, BadRow>>> {
        match self.reader.read_byte_record(&mut self.buf) {
            Ok(false) => Ok(None),
            Ok(true) => {
                self.record += 1;
                Ok(Some(self.convert()))
            }
            Err(e) => match e.kind() {
                csv::ErrorKind::Io(_) => Err(crate::Error::Captions {
                    path: self.path.clone(),
                    record: self.record + 1,
                    source: e,
                }),
                _ => {
                    self.record += 1;
                    Ok(Some(Err(BadRow {
                        record: self.record,
                        key: String::new(),
                        image: String::new(),
                        caption: String::new(),
                        detail: format!("malformed CSV record: {e}"),
                    })))
                }
            },
        }
    }

    fn convert(&self) -> Result<Row, BadRow> {
        let get = |i: usize| self.buf.get(i);
        let lossy = |i: Option<usize>| {
            i.and_then(get)
                .map(|b| String::from_utf8_lossy(b).into_owned())
        };
        let bad = |detail: String| BadRow {
            record: self.record,
            key: lossy(self.key.or(Some(self.image))).unwrap_or_default(),
            image: lossy(Some(self.image)).unwrap_or_default(),
            caption: lossy(Some(self.caption)).unwrap_or_default(),
            detail,
        };
        let text = |i: usize, what: &str| -> Result<String, BadRow> {
            let b = get(i).ok_or_else(|| {
                bad(format!(
                    "record has {} fields, no {what} column",
                    self.buf.len()
                ))
            })?;
            String::from_utf8(b.to_vec()).map_err(|_| bad(format!("the {what} is not valid UTF-8")))
        };
        let image = text(self.image, "image")?;
        let caption = text(self.caption, "caption")?;
        let key = match self.key {
            Some(k) => text(k, "key")?,
            None => image.clone(),
        };
        if key.is_empty() {
            return Err(bad("the key is empty".into()));
        }
        Ok(Row {
            record: self.record,
            key,
            image,
            caption,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows(csv: &[u8], cols: &Columns) -> Vec<Result<Row, BadRow>> {
        let mut c =
            Captions::from_reader(std::io::Cursor::new(csv.to_vec()), cols).expect("header");
        let mut out = vec![];
        while let Some(r) = c.next_row().expect("io") {
            out.push(r);
        }
        out
    }

    #[test]
    fn quoted_fields_bom_and_extra_columns() {
        let csv = "\u{feff}url,image,caption\nx,a.jpg,\"one, \"\"two\"\"\nthree\"\ny,b.png,héllo\n";
        let got = rows(csv.as_bytes(), &Columns::default());
        let a = got[0].as_ref().expect("row");
        assert_eq!(
            (a.record, a.key.as_str(), a.caption.as_str()),
            (1, "a.jpg", "one, \"two\"\nthree")
        );
        assert_eq!(got[1].as_ref().expect("row").caption, "héllo");
    }

    #[test]
    fn key_column_is_used_when_present_or_named() {
        let csv = b"key,image,caption\nk1,a.jpg,c\n";
        assert_eq!(
            rows(csv, &Columns::default())[0].as_ref().expect("row").key,
            "k1"
        );
        let csv = b"id,path,text\n7,a.jpg,c\n";
        let cols = Columns {
            image: "path".into(),
            caption: "text".into(),
            key: Some("id".into()),
        };
        let r = rows(csv, &cols)[0].clone().expect("row");
        assert_eq!(
            (r.key.as_str(), r.image.as_str(), r.caption.as_str()),
            ("7", "a.jpg", "c")
        );
    }

    #[test]
    fn short_and_non_utf8_records_are_bad_rows_not_errors() {
        let mut csv = b"image,caption\nonly-image\n".to_vec();
        csv.extend_from_slice(b"b.jpg,\xff\xfe\nc.jpg,fine\n");
        let got = rows(&csv, &Columns::default());
        assert_eq!(got.len(), 3);
        let e = got[0].as_ref().expect_err("must fail");
        assert!(e.detail.contains("no caption column"), "{e:?}");
        let e = got[1].as_ref().expect_err("must fail");
        assert_eq!((e.record, e.image.as_str()), (2, "b.jpg"));
        assert!(e.detail.contains("UTF-8"));
        assert!(got[2].is_ok());
    }

    #[test]
    fn a_missing_column_names_the_header_and_the_flag() {
        let e = Captions::from_reader(
            std::io::Cursor::new(b"img,caption\n".to_vec()),
            &Columns::default(),
        )
        .expect_err("must fail");
        assert!(e.contains("`image`") && e.contains("--image-column"), "{e}");
    }
}

//! NumPy `.npz` files. Writing, by hand: an uncompressed zip archive (stored entries with
//! CRC-32) of `.npy` version 1.0 arrays, which `numpy.load` reads without `allow_pickle`; only
//! what `tpp sample` writes (little-endian float32, float64 and int64 arrays, fixed-width unicode
//! strings). Reading ([`read`]): any `np.savez` or `np.savez_compressed` file (stored or
//! deflated entries, zip64 included, through the `zip` crate) of numeric, bool and
//! fixed-width string arrays, as AMASS and GTA-Human ship them; object (pickled) arrays are
//! never unpickled, only reported.

use std::path::Path;

/// One array of an `.npz` file.
#[derive(Debug, Clone, Copy)]
pub enum Array<'a> {
    /// `<f4`, row-major.
    F32 {
        /// Shape.
        shape: &'a [usize],
        /// Values.
        data: &'a [f32],
    },
    /// `<f8`, row-major.
    F64 {
        /// Shape.
        shape: &'a [usize],
        /// Values.
        data: &'a [f64],
    },
    /// `<i8`, row-major.
    I64 {
        /// Shape.
        shape: &'a [usize],
        /// Values.
        data: &'a [i64],
    },
    /// `<U{n}` (UTF-32, padded to the longest string); a 1-D array, or 0-D for one string.
    Str {
        /// The strings.
        data: &'a [String],
        /// A 0-D array (`data` must hold one string).
        scalar: bool,
    },
}

fn shape_text(shape: &[usize]) -> String {
    match shape {
        [] => "()".into(),
        [n] => format!("({n},)"),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(usize::to_string)
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

/// The bytes of one `.npy` file.
pub fn npy(a: &Array) -> Vec<u8> {
    let (descr, shape, body): (String, String, Vec<u8>) = match a {
        Array::F32 { shape, data } => (
            "<f4".into(),
            shape_text(shape),
            data.iter().flat_map(|v| v.to_le_bytes()).collect(),
        ),
        Array::F64 { shape, data } => (
            "<f8".into(),
            shape_text(shape),
            data.iter().flat_map(|v| v.to_le_bytes()).collect(),
        ),
        Array::I64 { shape, data } => (
            "<i8".into(),
            shape_text(shape),
            data.iter().flat_map(|v| v.to_le_bytes()).collect(),
        ),
        Array::Str { data, scalar } => {
            let n = data
                .iter()
                .map(|s| s.chars().count())
                .max()
                .unwrap_or(0)
                .max(1);
            let mut body = Vec::with_capacity(data.len() * n * 4);
            for s in data.iter() {
                let mut k = 0;
                for c in s.chars() {
                    body.extend_from_slice(&(c as u32).to_le_bytes());
                    k += 1;
                }
                body.resize(body.len() + 4 * (n - k), 0);
            }
            let shape = if *scalar {
                "()".into()
            } else {
                shape_text(&[data.len()])
            };
            (format!("<U{n}"), shape, body)
        }
    };
    let mut header = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}");
    // Magic (6) + version (2) + length (2) + header, padded with spaces to a multiple of 64,
    // ending in a newline.
    let total = (10 + header.len() + 1).div_ceil(64) * 64;
    while 10 + header.len() + 1 < total {
        header.push(' ');
    }
    header.push('\n');
    let mut out = Vec::with_capacity(total + body.len());
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(&body);
    out
}

/// The bytes of an `.npz` archive of `arrays` (entries named `NAME.npy`).
pub fn npz(arrays: &[(&str, Array)]) -> Vec<u8> {
    // 1980-01-01 00:00, the zip epoch: the bytes depend on the arrays only.
    const TIME: u16 = 0;
    const DATE: u16 = (1 << 5) | 1;
    let mut out = Vec::new();
    let mut central = Vec::new();
    for (name, a) in arrays {
        let data = npy(a);
        let name = format!("{name}.npy");
        let crc = crc32fast::hash(&data);
        let offset = out.len() as u32;
        let size = data.len() as u32;
        let common = |buf: &mut Vec<u8>| {
            buf.extend_from_slice(&20u16.to_le_bytes()); // version needed: 2.0
            buf.extend_from_slice(&0u16.to_le_bytes()); // flags
            buf.extend_from_slice(&0u16.to_le_bytes()); // stored
            buf.extend_from_slice(&TIME.to_le_bytes());
            buf.extend_from_slice(&DATE.to_le_bytes());
            buf.extend_from_slice(&crc.to_le_bytes());
            buf.extend_from_slice(&size.to_le_bytes());
            buf.extend_from_slice(&size.to_le_bytes());
            buf.extend_from_slice(&(name.len() as u16).to_le_bytes());
            buf.extend_from_slice(&0u16.to_le_bytes()); // extra field length
        };
        out.extend_from_slice(&0x0403_4b50u32.to_le_bytes());
        common(&mut out);
        out.extend_from_slice(name.as_bytes());
        out.extend_from_slice(&data);

        central.extend_from_slice(&0x0201_4b50u32.to_le_bytes());
        central.extend_from_slice(&20u16.to_le_bytes()); // made by
        common(&mut central);
        central.extend_from_slice(&0u16.to_le_bytes()); // comment length
        central.extend_from_slice(&0u16.to_le_bytes()); // disk
        central.extend_from_slice(&0u16.to_le_bytes()); // internal attributes
        central.extend_from_slice(&0u32.to_le_bytes()); // external attributes
        central.extend_from_slice(&offset.to_le_bytes());
        central.extend_from_slice(name.as_bytes());
    }
    let cd_offset = out.len() as u32;
    let cd_size = central.len() as u32;
    out.extend_from_slice(&central);
    out.extend_from_slice(&0x0605_4b50u32.to_le_bytes());
    out.extend_from_slice(&0u16.to_le_bytes()); // this disk
    out.extend_from_slice(&0u16.to_le_bytes()); // disk with the directory
    out.extend_from_slice(&(arrays.len() as u16).to_le_bytes());
    out.extend_from_slice(&(arrays.len() as u16).to_le_bytes());
    out.extend_from_slice(&cd_size.to_le_bytes());
    out.extend_from_slice(&cd_offset.to_le_bytes());
    out.extend_from_slice(&0u16.to_le_bytes()); // comment length
    out
}

/// Writes an `.npz` file atomically (`dataset`'s temporary file + fsync + rename).
pub fn write(path: &Path, arrays: &[(&str, Array)]) -> std::io::Result<()> {
    let bytes = npz(arrays);
    if bytes.len() > u32::MAX as usize {
        return Err(std::io::Error::other(
            "an .npz over 4 GiB needs zip64, which this writer lacks",
        ));
    }
    crate::write_atomically(path, &bytes).map_err(std::io::Error::other)
}

/// The values of an array read from an `.npy`, row-major.
#[derive(Debug, Clone, PartialEq)]
pub enum Values {
    /// `f8`.
    F64(Vec<f64>),
    /// `f4`.
    F32(Vec<f32>),
    /// Any signed or unsigned integer, widened.
    I64(Vec<i64>),
    /// `b1`.
    Bool(Vec<bool>),
    /// `U{n}` (UTF-32) or `S{n}` (bytes, read as UTF-8), trailing NULs removed.
    Str(Vec<String>),
    /// A dtype this reader does not decode (e.g. `|O`, pickled objects): its `descr`.
    Unsupported(String),
}

impl Values {
    /// Makes room for `n` elements in all (the decoded size is checked before).
    fn reserve(&mut self, n: usize) {
        match self {
            Values::F64(v) => v.reserve(n),
            Values::F32(v) => v.reserve(n),
            Values::I64(v) => v.reserve(n),
            Values::Bool(v) => v.reserve(n),
            Values::Str(v) => v.reserve(n),
            Values::Unsupported(_) => {}
        }
    }

    /// Appends `more`, decoded as `self` was (the same dtype).
    fn extend(&mut self, more: Values) {
        match (self, more) {
            (Values::F64(v), Values::F64(m)) => v.extend(m),
            (Values::F32(v), Values::F32(m)) => v.extend(m),
            (Values::I64(v), Values::I64(m)) => v.extend(m),
            (Values::Bool(v), Values::Bool(m)) => v.extend(m),
            (Values::Str(v), Values::Str(m)) => v.extend(m),
            _ => {}
        }
    }
}

/// One array of an `.npz` file.
#[derive(Debug, Clone, PartialEq)]
pub struct NpyArray {
    /// Its shape (empty for a 0-d array).
    pub shape: Vec<usize>,
    /// Its values.
    pub values: Values,
}

impl NpyArray {
    /// The values as f64 (floats and integers), or `None`: borrowed when they are f64
    /// already (AMASS's `poses` are), so reading a file does not hold its largest array twice.
    pub fn to_f64(&self) -> Option<std::borrow::Cow<'_, [f64]>> {
        use std::borrow::Cow;
        match &self.values {
            Values::F64(v) => Some(Cow::Borrowed(v)),
            Values::F32(v) => Some(Cow::Owned(v.iter().map(|&x| x as f64).collect())),
            Values::I64(v) => Some(Cow::Owned(v.iter().map(|&x| x as f64).collect())),
            Values::Bool(v) => Some(Cow::Owned(
                v.iter().map(|&x| f64::from(u8::from(x))).collect(),
            )),
            _ => None,
        }
    }

    /// The single string of a 0-d (or one-element) string array, `str` and `bytes` alike.
    pub fn to_str(&self) -> Option<&str> {
        match &self.values {
            Values::Str(v) if v.len() == 1 => Some(&v[0]),
            _ => None,
        }
    }

    /// Elements (the product of the shape).
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    /// Whether it has no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Why an `.npz` could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    /// The file could not be opened or read.
    #[error("cannot read {path}")]
    Io {
        /// The file.
        path: std::path::PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// Not a zip archive, or a damaged one.
    #[error("{path} is not a readable .npz (zip) archive")]
    Zip {
        /// The file.
        path: std::path::PathBuf,
        /// The cause.
        #[source]
        source: zip::result::ZipError,
    },
    /// An entry is not a valid `.npy`.
    #[error("{path}: array `{name}`: {detail}")]
    Npy {
        /// The file.
        path: std::path::PathBuf,
        /// The array.
        name: String,
        /// What is wrong.
        detail: String,
    },
}

/// Reads every array of the `.npz` at `path`; their decoded values may take at most
/// `max_bytes` together (see [`read_npy_within`]), and reading one costs only its values and
/// a chunk of [`CHUNK_BYTES`] more.
pub fn read(
    path: &Path,
    max_bytes: u64,
) -> Result<std::collections::BTreeMap<String, NpyArray>, ReadError> {
    let file = std::fs::File::open(path).map_err(|source| ReadError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    read_file(file, path, max_bytes)
}

/// [`read`] of an opened `file` (e.g. from [`crate::paths::open_checked`]); `path` names it in
/// errors.
pub fn read_file(
    file: std::fs::File,
    path: &Path,
    max_bytes: u64,
) -> Result<std::collections::BTreeMap<String, NpyArray>, ReadError> {
    if !file.metadata().is_ok_and(|m| m.is_file()) {
        return Err(ReadError::Io {
            path: path.to_path_buf(),
            source: std::io::Error::other("not a regular file"),
        });
    }
    let zip_err = |source| ReadError::Zip {
        path: path.to_path_buf(),
        source,
    };
    let mut zip = zip::ZipArchive::new(std::io::BufReader::new(file)).map_err(zip_err)?;
    let mut out = std::collections::BTreeMap::new();
    let mut budget = max_bytes;
    for i in 0..zip.len() {
        let mut entry = zip.by_index(i).map_err(zip_err)?;
        let name = entry.name().trim_end_matches(".npy").to_string();
        let bad = |detail: String| ReadError::Npy {
            path: path.to_path_buf(),
            name: name.clone(),
            detail,
        };
        // Streamed: the header first, then the data a chunk at a time straight into the
        // decoded values, so an array is never held twice (inflated and decoded).
        let (array, decoded) = read_npy_within(&mut entry, budget).map_err(bad)?;
        budget -= decoded;
        out.insert(name.clone(), array);
    }
    Ok(out)
}

/// The value of `'key': ` in an `.npy` header dict.
fn header_field<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let at = header.find(&format!("'{key}'"))? + key.len() + 2;
    let rest = header[at..].trim_start().strip_prefix(':')?.trim_start();
    let end = if rest.starts_with('(') {
        rest.find(')')? + 1
    } else if let Some(q) = rest.strip_prefix('\'') {
        q.find('\'')? + 2
    } else {
        rest.find([',', '}']).unwrap_or(rest.len())
    };
    Some(rest[..end].trim())
}

/// Parses one `.npy` (versions 1–3).
pub fn parse_npy(b: &[u8]) -> Result<NpyArray, String> {
    parse_npy_within(b, u64::MAX).map(|(a, _)| a)
}

/// The most elements a string array may have to be decoded (tpp reads only 0-d strings, such
/// as AMASS's `gender`); a longer one is [`Values::Unsupported`], so that a file of a billion
/// one-byte strings cannot ask for a billion `String`s.
pub(crate) const MAX_STRINGS: usize = 4096;

/// [`parse_npy`], refusing an array whose decoded values would take more than `budget` bytes;
/// also returns what they take.
pub(crate) fn parse_npy_within(b: &[u8], budget: u64) -> Result<(NpyArray, u64), String> {
    read_npy_within(&mut &b[..], budget)
}

/// The bytes of data read (and decoded) at a time.
pub const CHUNK_BYTES: usize = 1 << 20;
/// The longest `.npy` header read (numpy writes well under 1 KiB).
pub const MAX_NPY_HEADER_BYTES: usize = 64 << 10;

/// Reads one `.npy` from `r`, refusing an array whose decoded values would take more than
/// `budget` bytes (integers are widened to i64: a `u1` array takes 8 bytes an element); also
/// returns what they take. The header is checked before any data is read; the data is read
/// [`CHUNK_BYTES`] at a time into the values, so memory is the values and one chunk.
pub(crate) fn read_npy_within(
    r: &mut dyn std::io::Read,
    budget: u64,
) -> Result<(NpyArray, u64), String> {
    let dict = read_header_bytes(r)?;
    let (descr, shape, n) = parse_header(&dict)?;
    let t = Dtype::parse(descr)?;
    let (kind, width, item) = (t.kind, t.width, t.item);
    let need = n.checked_mul(item).ok_or("array too large")?;
    let strings = matches!(kind, 'U' | 'S');
    if !matches!(kind, 'f' | 'i' | 'u' | 'b' | 'U' | 'S') || (strings && n > MAX_STRINGS) {
        let why = match strings {
            true => format!("{descr}, {n} strings (more than {MAX_STRINGS}: not decoded)"),
            false => descr.to_string(),
        };
        let values = Values::Unsupported(why);
        return Ok((NpyArray { shape, values }, 0));
    }
    let per = match (kind, width) {
        ('f', w) => w as u64,
        ('b', _) => 1,
        ('U' | 'S', _) => (std::mem::size_of::<String>() + item) as u64,
        _ => 8,
    };
    let decoded = (n as u64).saturating_mul(per);
    if decoded > budget {
        return Err(format!(
            "{n} elements of {descr} take {decoded} bytes decoded, more than the {budget} left \
             of what an .npz may take here"
        ));
    }
    let mut values = decode(&[], t, descr);
    values.reserve(n);
    let step = (CHUNK_BYTES / item).max(1) * item;
    let mut chunk = vec![0u8; step.min(need)];
    let mut got = 0;
    while got < need {
        let len = step.min(need - got);
        let filled = read_full(r, &mut chunk[..len]);
        if filled < len {
            return Err(format!(
                "{} data bytes, the header needs {need}",
                got + filled
            ));
        }
        values.extend(decode(&chunk[..len], t, descr));
        got += len;
    }
    Ok((NpyArray { shape, values }, decoded))
}

/// The header dict of an `.npy` (after its magic, version and length, checked here), read
/// from `r`: at most [`MAX_NPY_HEADER_BYTES`].
fn read_header_bytes(r: &mut dyn std::io::Read) -> Result<Vec<u8>, String> {
    let mut head = vec![0u8; 10];
    if read_full(r, &mut head) < 10 || !head.starts_with(b"\x93NUMPY") {
        return Err("not an .npy (no \\x93NUMPY magic)".into());
    }
    let len = match head[6] {
        1 => u16::from_le_bytes([head[8], head[9]]) as usize,
        2 | 3 => {
            head.resize(12, 0);
            if read_full(r, &mut head[10..]) < 2 {
                return Err("truncated or non-text header".into());
            }
            u32::from_le_bytes([head[8], head[9], head[10], head[11]]) as usize
        }
        v => return Err(format!("unknown .npy version {v}")),
    };
    if len > MAX_NPY_HEADER_BYTES {
        return Err(format!(
            "a header of {len} bytes, more than the {MAX_NPY_HEADER_BYTES} read"
        ));
    }
    let mut dict = vec![0u8; len];
    if read_full(r, &mut dict) < len {
        return Err("truncated or non-text header".into());
    }
    Ok(dict)
}

/// Reads into `buf` until it is full or `r` ends (or fails); returns the bytes read.
fn read_full(r: &mut dyn std::io::Read, buf: &mut [u8]) -> usize {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..]) {
            Ok(0) | Err(_) => break,
            Ok(k) => n += k,
        }
    }
    n
}

/// An `.npy` header: its dtype string, shape and element count.
type Header<'a> = (&'a str, Vec<usize>, usize);

/// The header dict of an `.npy` (from [`read_header_bytes`]).
fn parse_header(dict: &[u8]) -> Result<Header<'_>, String> {
    let header = std::str::from_utf8(dict).map_err(|_| "truncated or non-text header")?;
    let descr = header_field(header, "descr")
        .and_then(|d| d.strip_prefix('\'')?.strip_suffix('\''))
        .ok_or_else(|| format!("no descr in header {header}"))?;
    if header_field(header, "fortran_order") == Some("True") {
        return Err("Fortran-ordered arrays are not read".into());
    }
    let shape_text = header_field(header, "shape").ok_or("no shape in header")?;
    let shape: Vec<usize> = shape_text
        .trim_matches(|c| c == '(' || c == ')')
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<usize>()
                .map_err(|_| format!("bad shape {shape_text}"))
        })
        .collect::<Result<_, _>>()?;
    // Checked: a crafted shape must not wrap to a small count.
    let n = shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or_else(|| format!("shape {shape_text} has more elements than memory can address"))?;
    Ok((descr, shape, n))
}

/// A numpy dtype as `.npy` headers write it (`<f8`, `|u1`, `<U7`).
#[derive(Clone, Copy)]
struct Dtype {
    /// Big-endian (`>`).
    big: bool,
    /// `f`, `i`, `u`, `b`, `U`, `S`, ...
    kind: char,
    /// The number after the kind: bytes, or characters for `U`.
    width: usize,
    /// Bytes per element.
    item: usize,
}

impl Dtype {
    fn parse(descr: &str) -> Result<Self, String> {
        let (order, kind, width) = {
            let mut c = descr.chars();
            let order = c.next().ok_or("empty descr")?;
            let kind = c.next().ok_or("short descr")?;
            let width: usize = c.as_str().parse().map_err(|_| format!("dtype {descr}"))?;
            (order, kind, width)
        };
        let big = order == '>';
        if width == 0 {
            return Err(format!("dtype {descr} has zero-width items"));
        }
        let item = if kind == 'U' {
            width
                .checked_mul(4)
                .ok_or_else(|| format!("dtype {descr} is too wide"))?
        } else {
            width
        };
        Ok(Self {
            big,
            kind,
            width,
            item,
        })
    }
}

/// The elements of `data` (exactly `n × item` bytes) as `t` says.
fn decode(data: &[u8], t: Dtype, descr: &str) -> Values {
    let Dtype {
        big,
        kind,
        width,
        item,
    } = t;
    let chunks = || data.chunks_exact(item);
    macro_rules! nums {
        ($t:ty, $w:expr) => {
            chunks()
                .map(|c| {
                    let a: [u8; $w] = c.try_into().unwrap_or([0; $w]);
                    if big {
                        <$t>::from_be_bytes(a)
                    } else {
                        <$t>::from_le_bytes(a)
                    }
                })
                .collect::<Vec<$t>>()
        };
    }
    match (kind, width) {
        ('f', 8) => Values::F64(nums!(f64, 8)),
        ('f', 4) => Values::F32(nums!(f32, 4)),
        ('i', 8) => Values::I64(nums!(i64, 8)),
        ('i', 4) => Values::I64(nums!(i32, 4).into_iter().map(i64::from).collect()),
        ('i', 2) => Values::I64(nums!(i16, 2).into_iter().map(i64::from).collect()),
        ('i', 1) => Values::I64(data.iter().map(|&x| i64::from(x as i8)).collect()),
        ('u', 8) => Values::I64(nums!(u64, 8).into_iter().map(|x| x as i64).collect()),
        ('u', 4) => Values::I64(nums!(u32, 4).into_iter().map(i64::from).collect()),
        ('u', 2) => Values::I64(nums!(u16, 2).into_iter().map(i64::from).collect()),
        ('u', 1) => Values::I64(data.iter().map(|&x| i64::from(x)).collect()),
        ('b', 1) => Values::Bool(data.iter().map(|&x| x != 0).collect()),
        ('U', _) => Values::Str(
            chunks()
                .map(|c| {
                    c.chunks_exact(4)
                        .map(|u| {
                            let a = [u[0], u[1], u[2], u[3]];
                            if big {
                                u32::from_be_bytes(a)
                            } else {
                                u32::from_le_bytes(a)
                            }
                        })
                        .take_while(|&u| u != 0)
                        .filter_map(char::from_u32)
                        .collect()
                })
                .collect(),
        ),
        ('S', _) => Values::Str(
            chunks()
                .map(|c| {
                    let end = c.iter().position(|&x| x == 0).unwrap_or(c.len());
                    String::from_utf8_lossy(&c[..end]).into_owned()
                })
                .collect(),
        ),
        _ => Values::Unsupported(descr.to_string()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small fuzz harness over the `.npy` header: crafted headers (degenerate dtypes,
    /// overflowing shapes, truncations) and many random mutations of a valid file are errors
    /// or arrays, never a panic. Deterministic (a fixed generator), bounded (a few thousand
    /// cases, milliseconds).
    #[test]
    fn no_npy_header_makes_the_reader_panic() {
        let npy_with = |header: &str, body: &[u8]| {
            let mut h = header.to_string();
            while !(10 + h.len() + 1).is_multiple_of(64) {
                h.push(' ');
            }
            h.push('\n');
            let mut b = b"\x93NUMPY\x01\x00".to_vec();
            b.extend((h.len() as u16).to_le_bytes());
            b.extend(h.as_bytes());
            b.extend(body);
            b
        };
        let crafted = [
            "{'descr': '<f0', 'fortran_order': False, 'shape': (3,), }",
            "{'descr': '|S0', 'fortran_order': False, 'shape': (3,), }",
            "{'descr': '<U0', 'fortran_order': False, 'shape': (3,), }",
            "{'descr': '<U9223372036854775807', 'fortran_order': False, 'shape': (3,), }",
            "{'descr': '<f8', 'fortran_order': False, 'shape': (4294967296, 4294967296, 16), }",
            "{'descr': '<f8', 'fortran_order': False, 'shape': (18446744073709551615,), }",
            "{'descr': '<f8', 'fortran_order': False, 'shape': (-1,), }",
            "{'descr': '', 'fortran_order': False, 'shape': (1,), }",
            "{'descr': '<', 'fortran_order': False, 'shape': (1,), }",
            "{'descr': '<f8', 'fortran_order': False, 'shape': (2, 3), }",
        ];
        for h in crafted {
            let _ = parse_npy(&npy_with(h, &[0u8; 16]));
        }
        for h in &crafted[..5] {
            assert!(parse_npy(&npy_with(h, &[0u8; 16])).is_err(), "{h}");
        }
        let valid = npy_with(
            "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 2), }",
            &[0u8; 16],
        );
        assert!(parse_npy(&valid).is_ok());
        let mut next = crate::xorshift(0x2545_f491_4f6c_dd1du64);
        for _ in 0..5000 {
            let mut b = valid.clone();
            for _ in 0..(next() % 4 + 1) {
                let i = (next() as usize) % b.len();
                b[i] = match next() % 4 {
                    0 => next() as u8,
                    1 => b"0123456789(),'<>|fiuUSb "[(next() % 24) as usize],
                    2 => 0xff,
                    _ => 0,
                };
            }
            if next().is_multiple_of(5) {
                b.truncate((next() as usize) % b.len());
            }
            let _ = parse_npy(&b);
        }
    }

    /// The same over whole archives: random mutations of a valid `.npz`, most of them in its
    /// zip directory (the end of the file), are errors or arrays, never a panic.
    #[test]
    fn no_npz_archive_makes_the_reader_panic() {
        let dir = tempfile::tempdir().expect("tmp");
        let path = dir.path().join("a.npz");
        let poses = [0.5f64; 12];
        let gender = ["neutral".to_string()];
        let arrays = [
            (
                "poses",
                Array::F64 {
                    shape: &[3, 4],
                    data: &poses,
                },
            ),
            (
                "gender",
                Array::Str {
                    data: &gender,
                    scalar: true,
                },
            ),
        ];
        write(&path, &arrays).expect("write");
        let valid = std::fs::read(&path).expect("read");
        assert_eq!(read(&path, 1 << 20).expect("valid").len(), 2);
        let mut next = crate::xorshift(0x9e37_79b9_7f4a_7c15u64);
        for _ in 0..2000 {
            let mut b = valid.clone();
            for _ in 0..(next() % 4 + 1) {
                // Three in four in the last 200 bytes: the central directory and its end.
                let i = match next() % 4 {
                    0 => next() as usize % b.len(),
                    _ => b.len() - 1 - next() as usize % 200.min(b.len()),
                };
                b[i] = match next() % 3 {
                    0 => next() as u8,
                    1 => 0xff,
                    _ => 0,
                };
            }
            if next().is_multiple_of(7) {
                b.truncate(next() as usize % b.len());
            }
            std::fs::write(&path, &b).expect("write");
            let _ = read(&path, 1 << 20);
        }
    }

    /// An `.npy` of `n` elements of `descr` (all zero bytes), shape `(n,)`.
    fn zeros(descr: &str, n: usize, item: usize) -> Vec<u8> {
        let mut header =
            format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': ({n},), }}");
        while (10 + header.len() + 1) % 64 != 0 {
            header.push(' ');
        }
        header.push('\n');
        let mut b = b"\x93NUMPY\x01\x00".to_vec();
        b.extend_from_slice(&(header.len() as u16).to_le_bytes());
        b.extend_from_slice(header.as_bytes());
        b.resize(b.len() + n * item, 0);
        b
    }

    #[test]
    fn decoded_values_count_against_the_budget_and_long_string_arrays_are_not_decoded() {
        // A u1 array is widened to i64: 8 bytes an element, counted before decoding.
        let b = zeros("|u1", 1000, 1);
        assert!(
            parse_npy_within(&b, 7999)
                .expect_err("over")
                .contains("8000 bytes decoded")
        );
        let (a, used) = parse_npy_within(&b, 8000).expect("fits");
        assert_eq!((a.len(), used), (1000, 8000));
        // A billion-string file would ask for a billion Strings: past MAX_STRINGS, none.
        let b = zeros("|S1", MAX_STRINGS + 1, 1);
        let (a, used) = parse_npy_within(&b, u64::MAX).expect("read");
        assert_eq!(used, 0);
        assert!(
            matches!(&a.values, Values::Unsupported(d) if d.contains("not decoded")),
            "{:?}",
            a.values
        );
        let (a, _) = parse_npy_within(&zeros("|S1", MAX_STRINGS, 1), u64::MAX).expect("read");
        assert!(matches!(a.values, Values::Str(ref v) if v.len() == MAX_STRINGS));
        // Across an archive: two arrays that fit one by one but not together.
        let dir = tempfile::tempdir().expect("tmp");
        let path = dir.path().join("two.npz");
        let data = vec![0f64; 1000];
        let a = Array::F64 {
            shape: &[1000],
            data: &data,
        };
        write(&path, &[("a", a), ("b", a)]).expect("write");
        // Streamed, an array costs only its 8,000 decoded bytes (never its inflated bytes
        // too); a's values stay while b is read.
        let peak = 8000 + 8000;
        let e = read(&path, peak - 1).expect_err("over");
        assert!(e.to_string().contains("array `b`"), "{e}");
        assert_eq!(read(&path, peak).expect("fits").len(), 2);
    }

    #[test]
    fn arrays_larger_than_a_chunk_are_read_whole_and_in_order_and_truncations_are_named() {
        // Several chunks of distinct f64 values, the last one short.
        let n = CHUNK_BYTES * 7 / 16 + 3;
        let f: Vec<f64> = (0..n).map(|i| i as f64 * 0.5 - 7.0).collect();
        let arr = Array::F64 {
            shape: &[n],
            data: &f,
        };
        let (a, used) = parse_npy_within(&npy(&arr), u64::MAX).expect("read");
        assert_eq!((&a.values, used), (&Values::F64(f.clone()), 8 * n as u64));
        let mut b = npy(&arr);
        b.truncate(b.len() - 9);
        let e = parse_npy_within(&b, u64::MAX).expect_err("short");
        assert!(e.contains(&format!("the header needs {}", 8 * n)), "{e}");
    }

    #[test]
    fn what_the_writer_writes_the_reader_reads() {
        let dir = tempfile::tempdir().expect("tmp");
        let p = dir.path().join("a.npz");
        write(
            &p,
            &[
                (
                    "x",
                    Array::F32 {
                        shape: &[2, 2],
                        data: &[1.0, 2.0, 3.0, 4.5],
                    },
                ),
                (
                    "n",
                    Array::I64 {
                        shape: &[3],
                        data: &[-1, 0, 7],
                    },
                ),
                (
                    "s",
                    Array::Str {
                        data: &["héllo".into()],
                        scalar: true,
                    },
                ),
            ],
        )
        .expect("write");
        let got = read(&p, 1 << 20).expect("read");
        assert_eq!(got["x"].shape, vec![2, 2]);
        assert_eq!(got["x"].values, Values::F32(vec![1.0, 2.0, 3.0, 4.5]));
        assert_eq!(got["n"].values, Values::I64(vec![-1, 0, 7]));
        assert_eq!(got["s"].shape, Vec::<usize>::new());
        assert_eq!(got["s"].to_str(), Some("héllo"));
        let e = read(&p, 10).expect_err("over the cap");
        assert!(e.to_string().contains("more than"), "{e}");
    }

    #[test]
    fn npy_headers_are_padded_to_64_bytes_and_end_in_a_newline() {
        let a = npy(&Array::F32 {
            shape: &[2, 3],
            data: &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
        });
        let len = u16::from_le_bytes([a[8], a[9]]) as usize;
        assert_eq!((10 + len) % 64, 0);
        assert_eq!(a[10 + len - 1], b'\n');
        let header = std::str::from_utf8(&a[10..10 + len]).expect("ascii");
        assert!(header.contains("'shape': (2, 3)"), "{header}");
        assert_eq!(&a[10 + len..10 + len + 4], &1.0f32.to_le_bytes());
        assert_eq!(a.len(), 10 + len + 24);
    }

    #[test]
    fn strings_are_utf32_padded_to_the_longest() {
        let a = npy(&Array::Str {
            data: &["é".into(), "ab".into()],
            scalar: false,
        });
        let len = u16::from_le_bytes([a[8], a[9]]) as usize;
        let header = std::str::from_utf8(&a[10..10 + len]).expect("ascii");
        assert!(
            header.contains("'<U2'") && header.contains("(2,)"),
            "{header}"
        );
        let body = &a[10 + len..];
        assert_eq!(body.len(), 16);
        assert_eq!(&body[0..4], &0xE9u32.to_le_bytes());
        assert_eq!(&body[4..8], &[0, 0, 0, 0]);
        assert_eq!(&body[8..12], &(b'a' as u32).to_le_bytes());
    }
}

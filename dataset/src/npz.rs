//! NumPy `.npz` files, written by hand: an uncompressed zip archive (stored entries with CRC-32)
//! of `.npy` version 1.0 arrays, which `numpy.load` reads without `allow_pickle`. Only what
//! `tpp sample` writes: little-endian float32 and int64 arrays and fixed-width unicode strings.
//! Nothing is read back here; the tests read the files with numpy.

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

#[cfg(test)]
mod tests {
    use super::*;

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

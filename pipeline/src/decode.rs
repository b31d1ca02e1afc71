//! Reading and decoding one image, with the pixel limit held three times: by the header size
//! (before any pixel is decoded), by OpenCV's own cap (which its decoder checks on the size it
//! is about to allocate, whatever our header reader saw), and on the decoded image. The bytes
//! read are bounded too, by what an image of the header's size can need. Decoding is OpenCV's
//! (it applies EXIF orientation), to 8-bit BGR.
//!
//! OpenCV reads its cap from `OPENCV_IO_MAX_IMAGE_PIXELS` once, when the library loads: the
//! `tpp` binary sets it for itself (see `cli`); a program using this crate sets it in its
//! environment, or relies on the check of the decoded size alone.

use std::io::Read;
use std::path::Path;

use opencv::core::Mat;
use opencv::imgcodecs;
use opencv::prelude::*;

/// Why an image did not decode.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DecodeProblem {
    /// Unreadable, empty, corrupt, truncated, or not an image.
    Undecodable(String),
    /// More pixels than allowed (by the header, the decoder, or the decoded image), or more
    /// bytes than an image of its size can hold.
    TooLarge(String),
}

/// The environment variable OpenCV reads its pixel cap from, when it loads.
pub const OPENCV_PIXELS_ENV: &str = "OPENCV_IO_MAX_IMAGE_PIXELS";
/// OpenCV's cap when the variable is not set.
pub const OPENCV_DEFAULT_PIXELS: u64 = 1 << 30;
/// Bytes per pixel of the widest uncompressed layout decoded (16-bit RGBA).
pub const BYTES_PER_PIXEL: u64 = 8;
/// Bytes a file may hold beyond its pixels (EXIF, ICC profiles, thumbnails).
pub const METADATA_BYTES: u64 = 16 << 20;
/// Bytes read before the header is parsed.
const HEADER_BYTES: u64 = 4 << 20;

/// The pixel cap OpenCV applies in this process (from the environment it started with).
pub fn opencv_pixel_cap() -> u64 {
    std::env::var(OPENCV_PIXELS_ENV)
        .ok()
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or(OPENCV_DEFAULT_PIXELS)
}

/// The most bytes an image of `pixels` (at most `max_pixels`) may take on disk.
pub fn max_file_bytes(pixels: u64, max_pixels: u64) -> u64 {
    pixels
        .min(max_pixels)
        .saturating_mul(BYTES_PER_PIXEL)
        .saturating_add(METADATA_BYTES)
}

/// Opens and decodes `path` (no path rules: see [`crate::paths::open_checked`] for those).
pub fn decode(path: &Path, max_pixels: u64) -> Result<Mat, DecodeProblem> {
    let file = std::fs::File::open(path)
        .map_err(|e| DecodeProblem::Undecodable(format!("cannot open: {e}")))?;
    decode_reader(file, max_pixels)
}

/// Reads an image from `r`, never more bytes than its header's size allows, and decodes it.
pub fn decode_reader(r: impl Read, max_pixels: u64) -> Result<Mat, DecodeProblem> {
    decode_bytes(&read_bounded(r, max_pixels)?, max_pixels)
}

/// The width and height a file's header declares (as stored: before EXIF orientation).
pub fn header_size(bytes: &[u8]) -> Result<(u64, u64), DecodeProblem> {
    if let Some(wh) = bmp_size(bytes) {
        return Ok(wh);
    }
    let size = imagesize::blob_size(bytes)
        .map_err(|e| DecodeProblem::Undecodable(format!("not a recognised image header: {e}")))?;
    Ok((size.width as u64, size.height as u64))
}

/// A BMP's size from its info header: a negative height means rows stored top-down.
fn bmp_size(b: &[u8]) -> Option<(u64, u64)> {
    if !b.starts_with(b"BM") || b.len() < 26 {
        return None;
    }
    let u32_at = |i: usize| u32::from_le_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]);
    if u32_at(14) == 12 {
        // OS/2 BITMAPCOREHEADER: unsigned 16-bit sizes.
        let u16_at = |i: usize| u16::from_le_bytes([b[i], b[i + 1]]) as u64;
        return Some((u16_at(18), u16_at(20)));
    }
    let w = i32::from_le_bytes(b[18..22].try_into().ok()?);
    let h = i32::from_le_bytes(b[22..26].try_into().ok()?);
    Some((w.unsigned_abs() as u64, h.unsigned_abs() as u64))
}

fn too_large(what: &str, w: u64, h: u64, max_pixels: u64) -> DecodeProblem {
    DecodeProblem::TooLarge(format!(
        "{what} {w}x{h} = {:.1} MP, limit {:.1} MP",
        (w * h) as f64 / 1e6,
        max_pixels as f64 / 1e6
    ))
}

/// Reads an image's bytes from `r`, never more than its header's size allows (decode them
/// with [`decode_bytes`] or [`decode_bytes_reduced`]).
pub fn read_bounded(mut r: impl Read, max_pixels: u64) -> Result<Vec<u8>, DecodeProblem> {
    let cannot = |e: std::io::Error| DecodeProblem::Undecodable(format!("cannot read: {e}"));
    let mut bytes = Vec::new();
    r.by_ref()
        .take(HEADER_BYTES)
        .read_to_end(&mut bytes)
        .map_err(cannot)?;
    if bytes.len() as u64 == HEADER_BYTES {
        let (w, h) = header_size(&bytes)?;
        let cap = max_file_bytes(w * h, max_pixels);
        r.take(cap + 1 - HEADER_BYTES.min(cap))
            .read_to_end(&mut bytes)
            .map_err(cannot)?;
    }
    Ok(bytes)
}

/// [`decode_reader`] on bytes already read.
pub fn decode_bytes(bytes: &[u8], max_pixels: u64) -> Result<Mat, DecodeProblem> {
    decode_bytes_reduced(bytes, max_pixels, 1)
}

/// [`decode_bytes`] at `1 / reduction` of the size (1, 2, 4 or 8), in libjpeg's DCT for a
/// JPEG (`IMREAD_REDUCED_COLOR_*`). Every check is the same as for a full decode, on the full
/// size the header declares.
pub fn decode_bytes_reduced(
    bytes: &[u8],
    max_pixels: u64,
    reduction: u32,
) -> Result<Mat, DecodeProblem> {
    let flag = match reduction {
        1 => imgcodecs::IMREAD_COLOR,
        2 => imgcodecs::IMREAD_REDUCED_COLOR_2,
        4 => imgcodecs::IMREAD_REDUCED_COLOR_4,
        8 => imgcodecs::IMREAD_REDUCED_COLOR_8,
        other => {
            return Err(DecodeProblem::Undecodable(format!(
                "no decode at 1/{other} (1, 2, 4 or 8)"
            )));
        }
    };
    if bytes.is_empty() {
        return Err(DecodeProblem::Undecodable("empty file".into()));
    }
    let (w, h) = header_size(bytes)?;
    if w * h == 0 {
        return Err(DecodeProblem::Undecodable(
            "header declares a zero-sized image".into(),
        ));
    }
    if w * h > max_pixels {
        return Err(too_large("header declares", w, h, max_pixels));
    }
    let cap = max_file_bytes(w * h, max_pixels);
    if bytes.len() as u64 > cap {
        return Err(DecodeProblem::TooLarge(format!(
            "file holds more than {cap} bytes, more than a {w}x{h} image needs"
        )));
    }
    if is_jpeg(bytes) && !has_jpeg_end(bytes) {
        // libjpeg fills a truncated scan with grey and calls it a success.
        return Err(DecodeProblem::Undecodable(
            "truncated JPEG (no end-of-image marker)".into(),
        ));
    }
    let buf = Mat::from_slice(bytes)
        .map_err(|e| DecodeProblem::Undecodable(format!("OpenCV: {}", e.message)))?;
    let mat = imgcodecs::imdecode(&buf, flag).map_err(|e| {
        if e.message.contains("CV_IO_MAX_IMAGE") {
            // OpenCV's own cap, on the size its decoder read: the header reader was fooled.
            DecodeProblem::TooLarge(format!(
                "the decoder found more than {:.1} MP (the header reader saw {w}x{h})",
                opencv_pixel_cap().min(max_pixels) as f64 / 1e6
            ))
        } else {
            DecodeProblem::Undecodable(format!("OpenCV: {}", e.message))
        }
    })?;
    if mat.empty() {
        return Err(DecodeProblem::Undecodable(
            "OpenCV could not decode it (corrupt or unsupported)".into(),
        ));
    }
    let (dw, dh) = (mat.cols() as u64, mat.rows() as u64);
    if dw * dh > max_pixels {
        return Err(too_large("decoded to", dw, dh, max_pixels));
    }
    Ok(mat)
}

/// Whether `b` starts like a JPEG (the only format decoded reduced).
pub fn is_jpeg(b: &[u8]) -> bool {
    b.starts_with(&[0xFF, 0xD8])
}

/// An EOI marker near the end (some writers append padding after it).
fn has_jpeg_end(b: &[u8]) -> bool {
    let tail = &b[b.len().saturating_sub(1024)..];
    tail.windows(2).any(|w| w == [0xFF, 0xD9])
}

#[cfg(test)]
mod tests {
    use super::*;
    use opencv::core::{self as cv, Vector};

    fn encode(ext: &str, mat: &Mat) -> Vec<u8> {
        let mut buf = Vector::<u8>::new();
        imgcodecs::imencode(ext, mat, &mut buf, &Vector::new()).expect("encode");
        buf.to_vec()
    }

    fn red(w: i32, h: i32, typ: i32, value: f64) -> Mat {
        Mat::new_rows_cols_with_default(h, w, typ, cv::Scalar::new(0.0, 0.0, value, value))
            .expect("mat")
    }

    #[test]
    fn every_format_decodes_to_8bit_bgr() {
        for ext in [".jpg", ".png", ".webp", ".bmp", ".tiff"] {
            let m =
                decode_bytes(&encode(ext, &red(40, 30, cv::CV_8UC3, 255.0)), 1 << 30).expect(ext);
            assert_eq!(
                (m.cols(), m.rows(), m.typ()),
                (40, 30, cv::CV_8UC3),
                "{ext}"
            );
            let px: cv::Vec3b = *m.at_2d(10, 10).expect("px");
            assert!(px.0[2] > 240 && px.0[0] < 15, "{ext}: {px:?}");
        }
        // 16-bit PNG and PNG with alpha.
        let m = decode_bytes(
            &encode(".png", &red(20, 10, cv::CV_16UC3, 65535.0)),
            1 << 30,
        )
        .expect("16-bit");
        assert_eq!(m.typ(), cv::CV_8UC3);
        assert_eq!(m.at_2d::<cv::Vec3b>(5, 5).expect("px").0, [0, 0, 255]);
        let m = decode_bytes(&encode(".png", &red(20, 10, cv::CV_8UC4, 255.0)), 1 << 30)
            .expect("alpha");
        assert_eq!(m.typ(), cv::CV_8UC3);
    }

    #[test]
    fn size_is_checked_from_the_header() {
        let png = encode(".png", &red(100, 100, cv::CV_8UC3, 255.0));
        match decode_bytes(&png, 9_999) {
            Err(DecodeProblem::TooLarge(d)) => assert!(d.contains("100x100"), "{d}"),
            other => panic!("{other:?}"),
        }
        assert!(decode_bytes(&png, 10_000).is_ok());
    }

    #[test]
    fn garbage_empty_and_truncated_files_are_undecodable() {
        assert!(matches!(
            decode_bytes(b"", 1 << 30),
            Err(DecodeProblem::Undecodable(_))
        ));
        assert!(matches!(
            decode_bytes(b"hello, this is text", 1 << 30),
            Err(DecodeProblem::Undecodable(_))
        ));
        let jpg = encode(".jpg", &red(200, 200, cv::CV_8UC3, 255.0));
        assert!(matches!(
            decode_bytes(&jpg[..jpg.len() / 2], 1 << 30),
            Err(DecodeProblem::Undecodable(_))
        ));
        let png = encode(".png", &red(200, 200, cv::CV_8UC3, 255.0));
        assert!(matches!(
            decode_bytes(&png[..png.len() / 2], 1 << 30),
            Err(DecodeProblem::Undecodable(_))
        ));
    }

    #[test]
    fn a_top_down_bmp_has_its_true_size() {
        let mut bmp = encode(".bmp", &red(40, 30, cv::CV_8UC3, 255.0));
        let h = i32::from_le_bytes(bmp[22..26].try_into().expect("4 bytes"));
        bmp[22..26].copy_from_slice(&(-h).to_le_bytes());
        let m = decode_bytes(&bmp, 10_000).expect("top-down BMP");
        assert_eq!((m.cols(), m.rows()), (40, 30));
    }

    #[test]
    fn bytes_past_what_the_header_needs_are_not_read() {
        let mut png = encode(".png", &red(10, 10, cv::CV_8UC3, 255.0));
        assert!(decode_bytes(&png, 1 << 30).is_ok());
        png.resize(png.len() + METADATA_BYTES as usize + 1000, 0);
        let len = png.len() as u64;
        match decode_bytes(&png, 1 << 30) {
            Err(DecodeProblem::TooLarge(d)) => assert!(d.contains("10x10"), "{d}"),
            other => panic!("{other:?}"),
        }
        // From a reader, the bytes past the cap are never pulled in.
        struct Counting<R>(R, u64);
        impl<R: Read> Read for Counting<R> {
            fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
                let n = self.0.read(buf)?;
                self.1 += n as u64;
                Ok(n)
            }
        }
        let endless = std::io::Cursor::new(png).chain(std::io::repeat(0));
        let mut r = Counting(endless, 0);
        assert!(matches!(
            decode_reader(&mut r, 1 << 30),
            Err(DecodeProblem::TooLarge(_))
        ));
        assert!(
            r.1 <= max_file_bytes(100, 1 << 30) + 1 && r.1 < len + (8 << 20),
            "{}",
            r.1
        );
    }
}

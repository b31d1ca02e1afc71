//! Reading and decoding one image: header size check before any pixel is decoded, then OpenCV
//! (which applies EXIF orientation), to 8-bit BGR.

use std::path::Path;

use opencv::core::{Mat, Vector};
use opencv::imgcodecs;
use opencv::prelude::*;

/// Why an image did not decode.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DecodeProblem {
    /// Unreadable, empty, corrupt, truncated, or not an image.
    Undecodable(String),
    /// The header declares more pixels than allowed.
    TooLarge(String),
}

/// Reads and decodes `path`, refusing images over `max_pixels` from their header alone.
pub fn decode(path: &Path, max_pixels: u64) -> Result<Mat, DecodeProblem> {
    let bytes =
        std::fs::read(path).map_err(|e| DecodeProblem::Undecodable(format!("cannot read: {e}")))?;
    decode_bytes(&bytes, max_pixels)
}

/// [`decode`] on bytes already read.
pub fn decode_bytes(bytes: &[u8], max_pixels: u64) -> Result<Mat, DecodeProblem> {
    if bytes.is_empty() {
        return Err(DecodeProblem::Undecodable("empty file".into()));
    }
    let size = imagesize::blob_size(bytes)
        .map_err(|e| DecodeProblem::Undecodable(format!("not a recognised image header: {e}")))?;
    let pixels = size.width as u64 * size.height as u64;
    if pixels == 0 {
        return Err(DecodeProblem::Undecodable(
            "header declares a zero-sized image".into(),
        ));
    }
    if pixels > max_pixels {
        return Err(DecodeProblem::TooLarge(format!(
            "header declares {}x{} = {:.1} MP, limit {:.1} MP",
            size.width,
            size.height,
            pixels as f64 / 1e6,
            max_pixels as f64 / 1e6
        )));
    }
    if is_jpeg(bytes) && !has_jpeg_end(bytes) {
        // libjpeg fills a truncated scan with grey and calls it a success.
        return Err(DecodeProblem::Undecodable(
            "truncated JPEG (no end-of-image marker)".into(),
        ));
    }
    let buf = Vector::<u8>::from_slice(bytes);
    let mat = imgcodecs::imdecode(&buf, imgcodecs::IMREAD_COLOR)
        .map_err(|e| DecodeProblem::Undecodable(format!("OpenCV: {}", e.message)))?;
    if mat.empty() {
        return Err(DecodeProblem::Undecodable(
            "OpenCV could not decode it (corrupt or unsupported)".into(),
        ));
    }
    Ok(mat)
}

fn is_jpeg(b: &[u8]) -> bool {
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
    use opencv::core::{self as cv};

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
}

//! The photo-like frames the build benchmarks decode and detect on (shared by
//! `build_throughput` and `ort_tuning`; not a benchmark itself).

use opencv::core::{self as cv, Mat};
use opencv::imgproc;

/// A photo-like 1280×960 frame: smooth colour noise, a gradient, and (mostly) one red person.
pub fn frame(i: usize) -> Mat {
    let (w, h) = (1280, 960);
    let mut noise =
        Mat::new_rows_cols_with_default(h / 8, w / 8, cv::CV_8UC3, cv::Scalar::all(0.0))
            .expect("mat");
    cv::set_rng_seed(i as i32 + 1).expect("seed");
    cv::randu(
        &mut noise,
        &cv::Scalar::all(40.0),
        &cv::Scalar::new(150.0, 200.0, 140.0, 0.0),
    )
    .expect("randu");
    let mut img = Mat::default();
    imgproc::resize(
        &noise,
        &mut img,
        cv::Size::new(w, h),
        0.0,
        0.0,
        imgproc::INTER_CUBIC,
    )
    .expect("resize");
    let mut fine =
        Mat::new_rows_cols_with_default(h, w, cv::CV_8UC3, cv::Scalar::all(0.0)).expect("mat");
    cv::randu(&mut fine, &cv::Scalar::all(0.0), &cv::Scalar::all(24.0)).expect("randu");
    let mut sum = Mat::default();
    cv::add(&img, &fine, &mut sum, &cv::no_array(), -1).expect("add");
    let people = match i % 10 {
        0 => 0,
        1 => 2,
        _ => 1,
    };
    for p in 0..people {
        let x = 150 + (i * 37 % 500) as i32 + 560 * p;
        let y = 120 + (i * 53 % 300) as i32;
        let (pw, ph) = (140 + (i % 5) as i32 * 20, 360 + (i % 7) as i32 * 30);
        let rect = cv::Rect::new(x.min(w - pw - 1), y.min(h - ph - 1), pw, ph);
        imgproc::rectangle(
            &mut sum,
            rect,
            cv::Scalar::new(30.0, 10.0, 230.0, 0.0),
            -1,
            imgproc::LINE_8,
            0,
        )
        .expect("draw");
    }
    sum
}

//! OpenCV's own pixel cap, made the command's limit. OpenCV's decoders check the size they are
//! about to allocate against `OPENCV_IO_MAX_IMAGE_PIXELS`, which the library reads once, when it
//! loads — before `main`. So `tpp` re-executes itself once (same process id, same arguments)
//! with the variable set, when the cap it started with is above the limit of the command.
//! This module does not decode anything.

use std::os::unix::process::CommandExt;

use pipeline::decode::{OPENCV_PIXELS_ENV, opencv_pixel_cap};

/// Set in the re-executed process, so that it never re-executes again.
const REEXEC_ENV: &str = "TPP_OPENCV_CAP_SET";

/// Makes OpenCV's cap at most `pixels`, re-executing this process if needed. If the exec
/// fails, carries on: the decoded size is still checked, after decoding.
pub fn ensure_cap(pixels: u64) {
    if pixels == 0 || opencv_pixel_cap() <= pixels || std::env::var_os(REEXEC_ENV).is_some() {
        return;
    }
    let Ok(exe) = std::env::current_exe() else {
        return;
    };
    let mut args = std::env::args_os();
    let arg0 = args.next().unwrap_or_else(|| exe.clone().into_os_string());
    let err = std::process::Command::new(&exe)
        .arg0(arg0)
        .args(args)
        .env(OPENCV_PIXELS_ENV, pixels.to_string())
        .env(REEXEC_ENV, "1")
        .exec();
    eprintln!(
        "tpp: warning: could not re-execute {} to set OpenCV's pixel cap ({err}); the decoded size is checked after decoding",
        exe.display()
    );
}

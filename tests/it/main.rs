//! The end-to-end tests, one binary with a module per area (as ripgrep's `tests/`): each test
//! runs the real `tpp` binary on fixtures it makes in a fresh temporary folder. One binary links
//! burn, OpenCV and ONNX Runtime once instead of once per area; run one area with
//! `cargo test -p cli --test it -- motion::`.

mod common;

mod e2e;
mod eval;
#[cfg(feature = "gpu")]
mod gpu;
mod help;
mod inspect;
mod interop;
mod models;
mod motion;
mod mpi;
mod reliability;
mod resume;
mod slurm;
mod train_cli;
mod train_motion;

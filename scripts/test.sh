#!/usr/bin/env bash
# Installs what is missing (scripts/setup.sh), checks the crate boundaries (scripts/check-boundaries.sh),
# then runs every test: unit tests of each crate and the end-to-end tests in tests/ (which run
# the `tpp` binary and the Python oracle, and start a one-node Slurm), with the GPU backend built
# in (`cli/gpu`), so that tests/it/gpu.rs trains, samples and evaluates on Mesa's lavapipe (a
# Vulkan device on the CPU) beside the CPU backend. Then it type-checks the two builds the tests
# do not run: the default one (no GPU backend) and `--features vulkan` (cubecl's SPIR-V
# compiler, which crashes lavapipe; see train/Cargo.toml).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
bash scripts/check-boundaries.sh
# Mesa's Vulkan loader warns on every process without a runtime folder.
if [ -z "${XDG_RUNTIME_DIR:-}" ] || [ ! -d "$XDG_RUNTIME_DIR" ]; then
  export XDG_RUNTIME_DIR="$root/target/xdg-runtime"
  mkdir -p "$XDG_RUNTIME_DIR" && chmod 700 "$XDG_RUNTIME_DIR"
fi
# Autotune on lavapipe measures a CPU: the minimal level (one candidate per kernel family) keeps
# the GPU tests from spending their minutes tuning.
export CUBECL_AUTOTUNE_LEVEL="${CUBECL_AUTOTUNE_LEVEL:-minimal}"
cargo test --workspace --locked --features cli/gpu "$@"
# burn's `cuda` feature cannot be checked here: its build script downloads an LLVM bundle
# (../shared/DEPENDENCIES.md, docs/training.md), which this machine may not.
cargo check --locked -p cli
cargo check --locked -p cli --features vulkan

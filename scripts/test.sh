#!/usr/bin/env bash
# Installs what is missing (scripts/setup.sh), checks the crate boundaries (scripts/check-boundaries.sh),
# then runs every test: unit tests of each crate and
# the end-to-end tests in tests/ (which run the `tpp` binary and the Python oracle, and start a
# one-node Slurm), then type-checks the GPU (wgpu) build.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
bash scripts/check-boundaries.sh
cargo test --workspace --locked "$@"
# The GPU build must not rot: `--features wgpu` type-checks here (burn's wgpu backend builds
# offline; about 3 minutes on 2 cores). burn's `cuda` feature cannot: its build script
# downloads an LLVM bundle (../shared/DEPENDENCIES.md), which this machine may not.
cargo check --locked -p cli --features wgpu

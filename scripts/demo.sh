#!/usr/bin/env bash
# Installs what is missing (scripts/setup.sh), builds `tpp` in release mode and runs `tpp build`
# on the bundled example (example/images + example/captions.csv) into example/out.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
cargo build --release --locked -p pipeline --bin tpp
./target/release/tpp build --images example/images --captions example/captions.csv --out example/out --overwrite "$@"
echo "demo: shards in example/out/shards, rejected rows in example/out/rejected.parquet, manifest in example/out/manifest.json" >&2

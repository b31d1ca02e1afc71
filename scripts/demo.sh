#!/usr/bin/env bash
# Installs what is missing (scripts/setup.sh), builds `tpp` in release mode, runs `tpp build`
# on the bundled example (example/images + example/captions.csv) into example/out, then trains
# the tiny stage-1 model on it for a few hundred steps (example/run) and samples poses from it
# (example/samples.npz, example/samples.png). Sixteen images teach the model little: this shows
# the commands and files, not a useful model.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
cargo build --release --locked -p cli --bin tpp
./target/release/tpp build --images example/images --captions example/captions.csv --out example/out \
    --detector manifests/demo/detector.toml --lifter manifests/demo/lifter.toml --overwrite "$@"
echo "demo: shards in example/out/shards, rejected rows in example/out/rejected.parquet, manifest in example/out/manifest.json" >&2
rm -rf example/run
./target/release/tpp train pose --data example/out --out example/run --preset tiny --steps 300 --batch-size 16
./target/release/tpp sample pose --run example/run --prompt "a person raises both arms" \
    --prompt "a person sits on the floor" --num 4 --out example/samples.npz --png example/samples.png
echo "demo: training run in example/run (loss curve example/run/loss.png), samples in example/samples.npz and example/samples.png" >&2

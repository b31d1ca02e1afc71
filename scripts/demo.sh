#!/usr/bin/env bash
# Installs what is missing (scripts/setup.sh), builds `tpp` in release mode, runs `tpp build`
# on the bundled example (example/images + example/captions.csv) into example/out, then trains
# the tiny stage-1 model on it for a few hundred steps (example/run) and samples poses from it
# (example/samples.npz, example/samples.png); then stage 2: generated motion data in the AMASS +
# HumanML3D + GTA-Human layouts (AMASS may not be redistributed) imported into motion shards
# (example/motions), a tiny stage-2 run from that stage-1 run (example/run2), and a sampled
# motion (example/motion.npz, .bvh, .gif, .png). Sixteen images and a few generated clips teach
# the models little: this shows the commands and files, not useful models.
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
rm -rf example/motion-src example/motions example/run2
.cache/venv/bin/python scripts/make_motion_fixture.py example/motion-src
.cache/venv/bin/python scripts/gta_to_npz.py example/motion-src/gta/annotations example/motion-src/gta/npz
./target/release/tpp motion import --amass example/motion-src/amass --humanml3d example/motion-src/humanml3d \
    --gta example/motion-src/gta/npz --out example/motions
./target/release/tpp train motion --data example/motions --init example/run --out example/run2 \
    --frames 64 --steps 100 --batch-size 8
./target/release/tpp sample motion --run example/run2 --prompt "a person walks" --frames 80 \
    --out example/motion.npz --bvh example/motion.bvh --gif example/motion.gif --png example/motion.png
echo "demo: motion data in example/motions, stage-2 run in example/run2, a sampled motion in example/motion.{npz,bvh,gif,png}" >&2

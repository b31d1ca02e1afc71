#!/usr/bin/env bash
# Installs what is missing (scripts/setup.sh), builds `tpp` in release mode, runs `tpp build`
# on the bundled example (example/images + example/captions.csv: 160 drawn people in eight
# kinds of pose, and the cases the filter rejects) into example/out, trains the tiny stage-1
# model on it for 300 steps (example/run: it holds out 64 rows and validates on them) and
# samples poses from it (example/samples.npz, example/samples.png). Then stage 2: generated
# motion data in the AMASS + HumanML3D layouts (scripts/make_demo_motions.py: eight kinds of
# captioned motion; AMASS itself may not be redistributed) imported into motion shards
# (example/motions), a tiny stage-2 run of 1,000 steps from that stage-1 run (example/run2:
# 187 s on 2 cores; at 300 the figure shuffles in place, at 1,000 it walks), and a sampled
# motion (example/motion.npz, .bvh, .gif, .png). The models are synthetic and the data drawn:
# this shows the commands, the files and that training learns what the captions say, not a
# useful model of people.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
cargo build --release --locked -p cli --bin tpp
tpp=./target/release/tpp
$tpp build --images example/images --captions example/captions.csv --out example/out \
    --detector manifests/demo/detector.toml --lifter manifests/demo/lifter.toml --overwrite "$@"
echo "demo: shards in example/out/shards, rejected rows in example/out/rejected.parquet, manifest in example/out/manifest.json" >&2
rm -rf example/run
$tpp train pose --data example/out --out example/run --preset tiny --steps 300 --batch-size 16
$tpp sample pose --run example/run --prompt "a person raises both arms" \
    --prompt "a person sits on the floor" --num 4 --out example/samples.npz --png example/samples.png --overwrite
echo "demo: training run in example/run (loss and validation curves example/run/loss.png), samples in example/samples.npz and example/samples.png" >&2
rm -rf example/motion-src example/motions example/run2
.cache/venv/bin/python scripts/make_demo_motions.py example/motion-src
$tpp motion import --amass example/motion-src/amass --humanml3d example/motion-src/humanml3d \
    --out example/motions
$tpp train motion --data example/motions --init example/run --out example/run2 \
    --frames 24 --steps 1000 --batch-size 8
$tpp sample motion --run example/run2 --prompt "a person walks" --frames 48 \
    --out example/motion.npz --bvh example/motion.bvh --gif example/motion.gif --png example/motion.png \
    --overwrite
echo "demo: motion data in example/motions, stage-2 run in example/run2, a sampled motion in example/motion.{npz,bvh,gif,png}" >&2

#!/usr/bin/env bash
# Regenerates the pictures the README shows, under docs/: a sample sheet and the loss curve of
# the tiny stage-1 model trained on the bundled example (the demo models: synthetic, so the
# poses say little), and a motion filmstrip from the generated AMASS/HumanML3D fixture.
# Needs scripts/setup.sh to have run; builds tpp in release mode.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
cargo build --release --locked -p cli --bin tpp
tpp="$root/target/release/tpp"
py=.cache/venv/bin/python
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
$tpp build --images example/images --captions example/captions.csv --out "$work/out" \
    --detector manifests/demo/detector.toml --lifter manifests/demo/lifter.toml -q
# From inside the work folder, so that the curve's title is the run's name, not a temp path.
(cd "$work" && "$tpp" train pose --data out --out example-run --preset tiny --steps 300 --batch-size 16 -q)
$tpp sample pose --run "$work/example-run" --prompt "a person raises both arms" \
    --prompt "a person sits on the floor" --num 2 --seed 3 --out "$work/s.npz" --png docs/samples.png -q
cp "$work/example-run/loss.png" docs/loss.png
$py scripts/make_motion_fixture.py "$work/motion"
$tpp motion import --amass "$work/motion/amass" --humanml3d "$work/motion/humanml3d" --out "$work/motions" -q
$tpp inspect "$work/motions" --render M000015 --out docs/filmstrip.png
echo "make_docs_pictures: docs/samples.png, docs/loss.png, docs/filmstrip.png" >&2

#!/usr/bin/env bash
# Regenerates the pictures the README shows, under docs/, from the demo (scripts/demo.sh): a
# sample sheet of the tiny stage-1 model trained on the bundled example and its loss and
# validation curves, the filmstrip of the motion the demo's stage-2 run samples for "a person
# walks", one example person rendered by `tpp inspect --render`, and one of the demo's imported
# motion clips (a mirrored walk) as `tpp inspect --render` draws it.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/demo.sh -q
tpp="$root/target/release/tpp"
cp example/samples.png docs/samples.png
cp example/run/loss.png docs/loss.png
cp example/motion.png docs/motion.png
"$tpp" inspect example/out --render arms_up-01.png --out docs/render.png --overwrite
"$tpp" inspect example/motions --render M000000 --out docs/filmstrip.png --overwrite
echo "make_docs_pictures: docs/samples.png, docs/loss.png, docs/motion.png, docs/render.png, docs/filmstrip.png" >&2

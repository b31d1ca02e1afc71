#!/usr/bin/env bash
# What a GPU node gives tpp, in one run, building nothing: `scripts/gpu_check.sh [TPP [WORK]]`
# takes a built tpp (default target/release/tpp, which needs `--features gpu` for anything but
# the CPU) and prints, for the GPU that Vulkan lists (else a CPU Vulkan adapter such as
# lavapipe) and for the CPU, side by side:
#   - the device as tpp names it (adapter, class, driver, burn's runtime), or why it is refused;
#   - stage-1 training samples/s at the presets (batch 256) and stage-2 motions/s (tiny, batch
#     32 motions of 64 frames): the median of the steady steps of a short real run
#     (metrics.jsonl), the first step (kernel compilation, autotune) left out;
#   - a 50-step guided sampling of one pose and one motion: the wall time of the whole command;
#   - the agreement: the same stage-1 run sampled with the same seed on the device and on the
#     CPU, largest difference of the 6D poses;
#   - on a node with nvidia-smi, `tpp build --device cuda` images/s against `--device cpu` on
#     the bundled example's images.
# Data: the bundled example built with the demo models and generated motions
# (scripts/make_demo_motions.py), in WORK (default a fresh temporary folder).
# Environment: GPU_CHECK_STEPS (timed steps, default 4), GPU_CHECK_SIZES (default "tiny base";
# a CPU Vulkan adapter runs "tiny" only unless this is set: it is a CPU).
# Mixed precision is not built in tpp yet: every figure is f32.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
tpp="$(realpath "${1:-$root/target/release/tpp}")"
work="${2:-$(mktemp -d)}"
py="$root/.cache/venv/bin/python"
steps="${GPU_CHECK_STEPS:-4}"
[ -x "$tpp" ] || { echo "gpu_check: no tpp at $tpp (build one: cargo build --release --locked -p cli --features gpu)" >&2; exit 2; }
[ -x "$py" ] || { echo "gpu_check: no $py (run scripts/setup.sh)" >&2; exit 2; }
mkdir -p "$work"
cd "$root"
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-$work/xdg}"
mkdir -p "$XDG_RUNTIME_DIR" && chmod 700 "$XDG_RUNTIME_DIR"

say() { echo "gpu_check: $*" >&2; }
now() { date +%s.%N; }
# a - b, or a / b, with two decimals.
minus() { awk -v a="$1" -v b="$2" 'BEGIN { printf "%.2f", a - b }'; }
# The median samples/s of the steps after the first (stdin: metrics.jsonl).
steady() { "$py" -c 'import sys, json, statistics as s
r = [json.loads(l)["samples_per_s"] for l in sys.stdin if "samples_per_s" in l][1:]
print(f"{s.median(r):.2f}" if r else "n/a")'; }

say "data in $work"
"$tpp" build --images example/images --captions example/captions.csv --out "$work/out" \
  --detector manifests/demo/detector.toml --lifter manifests/demo/lifter.toml --overwrite -q
"$py" scripts/make_demo_motions.py "$work/motion-src" >/dev/null
"$tpp" motion import --amass "$work/motion-src/amass" --humanml3d "$work/motion-src/humanml3d" \
  --out "$work/motions" -q
printf 'eval_every = 100000\neval_captions = 0\nlog_every = 1\ncheckpoint_every = 100000\n' >"$work/quick.toml"

# The devices: the GPU if Vulkan lists one, else a CPU Vulkan adapter; then the CPU. A one-step
# run is the probe (the device is opened before anything is read).
devices=()
for d in gpu vulkan-cpu; do
  rm -rf "$work/probe"
  if why="$("$tpp" train pose --data "$work/out" --out "$work/probe" --steps 1 --batch-size 4 \
    --config "$work/quick.toml" --device "$d" -q 2>&1)"; then
    devices+=("$d")
    break
  fi
  say "--device $d: $(echo "$why" | head -2)"
done
devices+=(cpu)

echo "tpp: $tpp"
echo "CPU: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2- | sed 's/^ //'), $(nproc) cores"
printf '%-12s %-8s %-24s %12s\n' device stage model "steady rate"
for d in "${devices[@]}"; do
  sizes="${GPU_CHECK_SIZES:-tiny base}"
  [ "$d" = vulkan-cpu ] && [ -z "${GPU_CHECK_SIZES:-}" ] && sizes=tiny
  for size in $sizes; do
    run="$work/run-$d-$size"
    rm -rf "$run"
    summary="$("$tpp" train pose --data "$work/out" --out "$run" --preset "$size" \
      --steps $((steps + 1)) --batch-size 256 --config "$work/quick.toml" --device "$d" -q --json)"
    name="$(echo "$summary" | "$py" -c 'import sys, json; print(json.load(sys.stdin)["device"])')"
    printf '%-12s %-8s %-24s %12s samples/s   (%s)\n' "$d" "stage 1" "$size, batch 256" \
      "$(steady <"$run/metrics.jsonl")" "$name"
  done
  run2="$work/run2-$d"
  rm -rf "$run2"
  [ -d "$work/run-$d-tiny" ] || { say "stage 2 starts from the tiny stage-1 run: add tiny to GPU_CHECK_SIZES"; continue; }
  "$tpp" train motion --data "$work/motions" --init "$work/run-$d-tiny" --out "$run2" \
    --frames 64 --steps $((steps + 1)) --batch-size 32 --config "$work/quick.toml" --device "$d" -q --json >/dev/null
  printf '%-12s %-8s %-24s %12s motions/s\n' "$d" "stage 2" "tiny, 32 × 64 frames" "$(steady <"$run2/metrics.jsonl")"
  t0="$(now)"
  "$tpp" sample pose --run "$work/run-$d-tiny" --prompt "a person raises both arms" --num 1 \
    --steps 50 --out "$work/pose-$d.npz" --overwrite --device "$d" -q
  t1="$(now)"
  "$tpp" sample motion --run "$run2" --prompt "a person walks" --frames 64 --steps 50 \
    --out "$work/motion-$d.npz" --overwrite --device "$d" -q
  t2="$(now)"
  printf '%-12s %-8s %-24s %12s s (whole command)\n' "$d" "sample" "1 pose, 50 steps" "$(minus "$t1" "$t0")"
  printf '%-12s %-8s %-24s %12s s (whole command)\n' "$d" "sample" "1 motion × 64, 50 steps" "$(minus "$t2" "$t1")"
done
if [ "${#devices[@]}" -gt 1 ]; then
  for d in "${devices[0]}" cpu; do
    "$tpp" sample pose --run "$work/run-cpu-tiny" --prompt "a person raises both arms" --num 4 \
      --steps 50 --seed 7 --out "$work/agree-$d.npz" --overwrite --device "$d" -q
  done
  "$py" -c 'import sys, numpy as np
a, b = np.load(sys.argv[1])["pose6d"], np.load(sys.argv[2])["pose6d"]
print(f"agreement: the same run and seed sampled on {sys.argv[3]} and the CPU: 6D poses apart by {np.abs(a.astype(np.float64) - b).max():.3g} at most")' \
    "$work/agree-${devices[0]}.npz" "$work/agree-cpu.npz" "${devices[0]}"
else
  echo "agreement: no second device to compare with the CPU"
fi
if command -v nvidia-smi >/dev/null; then
  for d in cuda cpu; do
    t0="$(now)"
    "$tpp" build --images example/images --captions example/captions.csv --out "$work/build-$d" \
      --detector manifests/demo/detector.toml --lifter manifests/demo/lifter.toml --overwrite --device "$d" -q
    t1="$(now)"
    n="$(find example/images -type f | wc -l)"
    printf 'tpp build --device %-5s %8s images/s (%s images, whole command)\n' "$d" \
      "$(awk -v n="$n" -v a="$t1" -v b="$t0" 'BEGIN { printf "%.1f", n / (a - b) }')" "$n"
  done
else
  echo "tpp build --device cuda: no nvidia-smi on this node"
fi

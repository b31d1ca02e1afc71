#!/usr/bin/env bash
# Installs everything tpp needs on a fresh Debian 12 machine (run as root, or with sudo available):
# Debian's OpenCV + clang (for the opencv crate's bindings), TurboJPEG (JPEG decoding), Open MPI (data-parallel training,
# `mpirun -np N tpp train ...`), Slurm and munge (the Slurm test starts a one-node cluster with
# scripts/slurm-local.sh; nothing is started here), and a Python virtual environment in
# .cache/venv with the ONNX Runtime wheel (its shared library is what `tpp` loads), the packages
# the fixture generators and the tests use (onnx, numpy, pyarrow, scipy, pillow, tokenizers;
# torch, 5.7 GB with the CUDA wheels PyPI ships it with, about 35 s: for the test of
# scripts/export_hmr2.py and PyTorch's yardsticks), the all-MiniLM-L6-v2 text encoder
# (weights + tokenizer) that training uses by default, and Mesa's Vulkan drivers with the Vulkan
# loader (lavapipe: a Vulkan device on the CPU, on which the tests run the GPU build's code
# path, `--device vulkan-cpu`).
# Idempotent: a second run checks and returns quickly.
#
# `scripts/setup.sh --gpu` installs ONNX Runtime's GPU build (onnxruntime-gpu, the same version:
# the CUDA execution provider for `tpp build --device cuda`; it needs the NVIDIA driver, CUDA 12
# and cuDNN 9 on the node) in place of the CPU wheel.
set -euo pipefail
gpu=0
[ "${1:-}" = "--gpu" ] && gpu=1
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.cache/venv"

need_apt=()
# slurm-wlm and munge: the Slurm test's single-node cluster (scripts/slurm-local.sh).
# mesa-vulkan-drivers and libvulkan1: lavapipe, for the GPU path's tests (tests/it/gpu.rs).
for pkg in libopencv-dev clang libclang-dev pkg-config libturbojpeg0-dev libopenmpi-dev openmpi-bin \
  slurm-wlm munge mesa-vulkan-drivers libvulkan1; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || need_apt+=("$pkg")
done
if [ "${#need_apt[@]}" -gt 0 ]; then
  echo "setup: installing Debian packages: ${need_apt[*]}" >&2
  sudo_cmd=""
  [ "$(id -u)" -eq 0 ] || sudo_cmd="sudo"
  $sudo_cmd apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq --no-install-recommends "${need_apt[@]}" >/dev/null
fi

if [ ! -x "$venv/bin/python" ]; then
  echo "setup: creating $venv" >&2
  python3 -m venv "$venv"
fi
stamp="$venv/.tpp-requirements"
wanted="$(cat "$root/scripts/requirements.txt" "$root/scripts/requirements-nodeps.txt") gpu=$gpu"
if [ "$wanted" != "$(cat "$stamp" 2>/dev/null)" ]; then
  echo "setup: installing Python packages into $venv" >&2
  # No wheel cache: torch and its CUDA wheels are 5.7 GB unpacked, and a cached copy doubles it.
  pip=("$venv/bin/pip" -q --disable-pip-version-check --no-cache-dir)
  ort_version="$(sed -n 's/^onnxruntime==//p' "$root/scripts/requirements.txt")"
  # One ONNX Runtime at a time: both wheels ship onnxruntime/capi/libonnxruntime.so.
  if [ "$gpu" = 1 ]; then
    "${pip[@]}" uninstall -y onnxruntime >/dev/null 2>&1 || true
    grep -v '^onnxruntime==' "$root/scripts/requirements.txt" | "${pip[@]}" install -r /dev/stdin
    "${pip[@]}" install "onnxruntime-gpu==$ort_version"
  else
    "${pip[@]}" uninstall -y onnxruntime-gpu >/dev/null 2>&1 || true
    "${pip[@]}" install -r "$root/scripts/requirements.txt"
  fi
  "${pip[@]}" install --no-deps -r "$root/scripts/requirements-nodeps.txt"
  printf '%s' "$wanted" > "$stamp"
fi
# The synthetic demo models (a few KB each, deterministic) that the default manifests point at.
"$venv/bin/python" "$root/scripts/make_demo.py" --models "$root/manifests/demo"
echo "setup: ok" >&2

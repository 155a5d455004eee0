#!/usr/bin/env bash
# `jaxattn bench` on this machine's NVIDIA GPU, from a checkout of the repository:
#
#   bash benchmarks/gpu.sh [BENCH OPTIONS...]      e.g. --quick
#
# Sets up CUDA-enabled jax at the version pyproject pins, `make venv GPU=$GPU` (GPU=cuda12 by
# default, cuda13 for a CUDA 13 driver) or with PIP=1 `pip install -e '.[$GPU]'` into python3,
# checks that jax sees the GPU, and writes the bench's $OUT/bench.json and bench.txt (OUT:
# results/bench/gpu-<UTC time> by default).
set -euo pipefail
cd "$(dirname "$0")/.."
GPU=${GPU:-cuda12}
OUT=${OUT:-results/bench/gpu-$(date -u +%Y%m%dT%H%M%SZ)}
command -v nvidia-smi >/dev/null || { echo "gpu.sh: no nvidia-smi: no NVIDIA GPU here" >&2; exit 1; }
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
if [ "${PIP:-0}" = 1 ]; then
  PY=python3
  "$PY" -m pip install --quiet -e ".[$GPU]"
else
  make venv GPU="$GPU"
  PY=.venv/bin/python
fi
"$PY" -c 'import jax; assert jax.default_backend() == "gpu", f"jax sees no GPU: {jax.devices()}"'
"$PY" -m jaxattn.app.cli bench --out "$OUT" "$@"
echo "gpu.sh: wrote $OUT/bench.json"

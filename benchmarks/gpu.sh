#!/usr/bin/env bash
# The full bench on one GPU, in one device call, from the repository root:
#
#   bash benchmarks/gpu.sh      (.whl/ holding the mujoco, mujoco-mjx and brax wheels)
#
# Writes into $OUT (at most 8 files, all under 8 minutes; each step has its own time limit;
# SKIP_BENCH=1, SKIP_PALLAS=1 and SKIP_CMDBUF=1 leave out steps 1, 2 and 4):
#   gpu.txt      nvidia-smi, jax devices, versions, the carried wheels, the host CPU
#   bench.json   capture scaling 1 .. 1,000,000 runs, NumPy and Python baselines on this
#   bench.txt    host's CPU, agreement, paper-scale Fig. 3, a kernel profile at 300 runs
#   bench.log    (its stdout; the cmdbuf step's tail is appended to the call's own output)
#   pallas.json  the Pallas prototype: agreement, 300 .. 1 M runs, paper-scale Fig. 3
#   pallas.log
#   arena.json   arena physics and primitive steps/s at 4,096 and 16,384 worlds
#   arena.log
#   guiding.log, guiding_metrics.json, guiding_estimator.json, guiding_fig8.png
#                with GUIDING_UNTIL (step 0)
# The repository is not installed there: PYTHONPATH carries it and the wheels.
set -u
OUT=${OUT:-/tmp/bench-out}
mkdir -p "$OUT"
START=$(date +%s)
elapsed() { echo $(( $(date +%s) - START )); }
left() { echo $(( $1 - $(elapsed) )); }   # seconds until mark $1
# until MARK CMD...: run CMD with a time limit ending at MARK s, or skip it if under 20 s remain
# (a zero or negative limit would mean none at all to timeout).
until_mark() {
  local t; t=$(left "$1"); shift
  if [ "$t" -lt 20 ]; then echo "== skipped (only $t s left): $*"; return 124; fi
  timeout "$t" "$@"
}

# Never NVLink multicast (KINDS.md); harmless on one GPU.
export NCCL_NVLS_ENABLE=0 TORCH_SYMM_MEM_DISABLE_MULTICAST=1 NVSHMEM_DISABLE_NVLS=1
export XLA_PYTHON_CLIENT_PREALLOCATE=false XLA_PYTHON_CLIENT_MEM_FRACTION=0.92
export PYTHONUNBUFFERED=1
PY=${PY:-python3}   # the GPU image's python3 holds jax with CUDA

# GPU_SH_SMOKE=1: the same steps at toy sizes (checks this script on a CPU machine).
MAIN_ARGS="--repeats 3 --arena 0 --profile 300,20 --agree 60,1000,4"
ARENA_WORLDS=4096,16384
CMDBUF_ARGS="--repeats 3 --runs 300"
if [ "${GPU_SH_SMOKE:-0}" = 1 ]; then
  MAIN_ARGS="--quick --runs 1,30 --single-device-runs 0 --repeats 1 --target-steps 2e4 \
    --fig3 6,40 --agree 6,40,2 --numpy 30 --numpy-trials 4 --python-trials 4 --arena 0 \
    --profile 30,2"
  ARENA_WORLDS=1
  CMDBUF_ARGS="--repeats 1 --runs 30 --target-steps 2e4"
  export PALLAS_SMOKE=1
fi

if ls .whl/*.whl >/dev/null 2>&1; then
  "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
    --target /tmp/site .whl/*.whl 2>&1 | tail -3
fi
export PYTHONPATH=/tmp/site:$PWD

{
  echo "== date: $(date -u +%FT%TZ)"
  echo "== nvidia-smi"; nvidia-smi
  echo "== nvidia-smi -q -d CLOCK,POWER,PERFORMANCE"
  nvidia-smi -q -d CLOCK,POWER,PERFORMANCE | head -80
  echo "== python / jax"
  "$PY" - <<'PY'
import platform, jax, jaxlib, numpy
print("python", platform.python_version(), "jax", jax.__version__, "jaxlib", jaxlib.__version__,
      "numpy", numpy.__version__)
print("devices", jax.devices(), [d.device_kind for d in jax.devices()])
try:
    import mujoco
    from mujoco import mjx  # noqa: F401
    print("mujoco", mujoco.__version__)
except Exception as err:  # reported here; the arena step records its own error
    print("mujoco: not importable:", err)
PY
  echo "== carried wheels"; ls .whl 2>/dev/null
  echo "== host CPU"; grep -m1 "model name" /proc/cpuinfo; nproc; free -g
} >"$OUT/gpu.txt" 2>&1
cat "$OUT/gpu.txt"

# 0. GUIDING_UNTIL=<s>: first, the guiding experiment at paper scale (100 sets, 60 episodes,
#    estimator included) until that mark; its progress lines say how many episodes ran in how
#    long, and its metrics.json the compile, estimator and run times.
if [ -n "${GUIDING_UNTIL:-}" ]; then
  until_mark "$GUIDING_UNTIL" "$PY" -m jaxattn.cli reproduce guiding --out /tmp/guiding \
    --force ${GUIDING_ARGS:-} >"$OUT/guiding.log" 2>&1
  echo "== guiding exit $? at $(elapsed) s"; tr '\r' '\n' <"$OUT/guiding.log" | grep -v warp | tail -8
  cp /tmp/guiding/metrics.json "$OUT/guiding_metrics.json" 2>/dev/null
  cp /tmp/guiding/estimator.json "$OUT/guiding_estimator.json" 2>/dev/null
  cp /tmp/guiding/fig8.png "$OUT/guiding_fig8.png" 2>/dev/null
fi

# 1. The capture bench (no arena): Fig. 3, scaling to 1 M runs, baselines, agreement, profile.
# shellcheck disable=SC2086
if [ "${SKIP_BENCH:-0}" != 1 ]; then
  until_mark "${MARK_BENCH:-240}" "$PY" -m benchmarks.run --out "$OUT" $MAIN_ARGS >"$OUT/bench.log" 2>&1
  echo "== bench exit $? at $(elapsed) s"; tail -45 "$OUT/bench.log"
fi

# 2. The Pallas prototype (benchmarks/pallas_capture.py): a whole chunk of trials as one kernel.
#    Agreement with the trainer first, then 300 .. 1 M runs and the paper-scale Fig. 3.
if [ "${SKIP_PALLAS:-0}" != 1 ]; then
  until_mark "${MARK_PALLAS:-330}" "$PY" -m benchmarks.pallas_capture "$OUT/pallas.json" \
    >"$OUT/pallas.log" 2>&1
  echo "== pallas exit $? at $(elapsed) s"; tail -12 "$OUT/pallas.log"
fi

# 3. The arena (MJX), at most 2 minutes.
MA=${MARK_ARENA:-450}
if [ "$(left "$MA")" -gt 30 ]; then
  until_mark $((MA + 5)) "$PY" -m benchmarks.run --out /tmp/arena --runs 0 --fig3 0,0 \
    --agree 0,0,0 --numpy 0 --python-trials 0 --arena "$ARENA_WORLDS" \
    --arena-timeout "$(( $(left "$MA") < ${ARENA_TIMEOUT:-120} ? $(left "$MA") : ${ARENA_TIMEOUT:-120} ))" \
    >"$OUT/arena.log" 2>&1
  echo "== arena exit $? at $(elapsed) s"; tail -12 "$OUT/arena.log"
  cp /tmp/arena/bench.json "$OUT/arena.json" 2>/dev/null
fi

# 4. If time is left: the trainer with while loops inside CUDA graphs (the default command
#    buffer list plus WHILE and CONDITIONAL), 300 runs only: does launch overhead decide?
if [ "${SKIP_CMDBUF:-0}" != 1 ] && [ "$(left 465)" -gt 25 ]; then
  (
    export XLA_FLAGS="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
    # shellcheck disable=SC2086
    until_mark 470 "$PY" -m benchmarks.run --out /tmp/cmdbuf $CMDBUF_ARGS --fig3 0,0 \
      --agree 0,0,0 --numpy 0 --python-trials 0 --arena 0 >/tmp/cmdbuf.log 2>&1
  )
  echo "== cmdbuf exit $? at $(elapsed) s"; tail -8 /tmp/cmdbuf.log
fi
echo "== gpu.sh done in $(elapsed) s"
ls -la "$OUT"

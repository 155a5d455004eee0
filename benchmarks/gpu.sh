#!/usr/bin/env bash
# Every GPU figure of the project in one device call, from the repository root:
#
#   bash benchmarks/gpu.sh            (.whl/ holding the mujoco, mujoco-mjx and brax wheels)
#
# Steps (each with its own time mark, in seconds from the start; STEPS picks them, in order):
#   bench    python -m benchmarks.run: the capture chunk on both paths (xla, pallas) from 1 to
#            1,000,000 runs, paper-scale Fig. 3 train call per path, the whole
#            `jaxattn reproduce capture` command, xla-vs-pallas same numbers at paper scale,
#            NumPy and Python baselines on this host's CPU, agreement       -> bench.{json,txt}
#   cache    the timeline twice with JAX's persistent compilation cache (JAX_COMPILATION_
#            CACHE_DIR): the first run fills it, the second finds its programs there
#   blocks   python -m benchmarks.kernel: runs per GPU program (4, 16, 32, 128) at 300 and 30,000
#            runs (few runs per program: their tables might stay in the SM's L1 cache), and
#            the kernel's variants (benchmarks.kernel.KERNEL_VARIANTS) at 300 and 30,000 runs
#   depth    jaxattn reproduce depth at paper scale (100 sets x 20,000 trials a cell)
#   timeline python -m benchmarks.timeline: where the whole paper-scale `jaxattn reproduce
#            capture` command's time goes (imports, tracing, compile, run, each file, exit),
#            with the figures drawn by worker processes (the default on >= 8 cores) and in
#            the command's own process; then benchmarks.kernel --compile-split: the chunk's
#            compile, draws apart, -O2/-O1
#   traincall python -m benchmarks.train_call: the paper-scale train call's stages, and its
#            compile taken apart (draws, threefry's GPU kernel lowering, the kernel alone,
#            compiler options, runs per GPU program, XLA's own trace events of the call under
#            jax.profiler: call_profile), each variant in a fresh process
#   choose   python -m benchmarks.choose_kernel --apply: the fused kernel's default draws layout
#            and runs per GPU program by the criterion stated before the call (from the blocks
#            and traincall steps' JSON), written into this copy's jaxattn/chunk_pallas.py so
#            that the steps after it measure the code with that default
#   ptx      the paper-scale kernel compiled once with XLA's dump on (--xla_dump_to): its PTX
#            (and every other program's) in ptx/, to read its instructions with ptxas/nvdisasm
#   guiding  the lines of GPU_GUIDING (default benchmarks/gpu_guiding.lines: the paper-scale
#            guiding command, brax PPO), each a shell command writing into $R/...
# Writes into $OUT: gpu.txt (card, versions), gpu.log (this script's output), bench.txt, and
# results.tgz (every step's JSON, text and figures; no checkpoints).
# GPU_SH_SMOKE=1 runs the same steps at toy sizes (checks this script on a CPU machine).
set -u
OUT=${OUT:-/tmp/gpu-out}
R=${R:-/tmp/gpu-results}
mkdir -p "$OUT" "$R"
START=$(date +%s)
elapsed() { echo $(( $(date +%s) - START )); }
left() { echo $(( $1 - $(elapsed) )); }   # seconds until mark $1
# until_mark MARK CMD...: run CMD with a time limit ending at MARK s, or skip it if under 20 s
# remain (a zero or negative limit would mean none at all to timeout).
until_mark() {
  local t; t=$(left "$1"); shift
  if [ "$t" -lt 20 ]; then echo "== skipped (only $t s left): $*"; return 124; fi
  timeout "$t" "$@"
}
exec > >(tee -a "$OUT/gpu.log") 2>&1

# Never NVLink multicast (KINDS.md); harmless on one GPU.
export NCCL_NVLS_ENABLE=0 TORCH_SYMM_MEM_DISABLE_MULTICAST=1 NVSHMEM_DISABLE_NVLS=1
export XLA_PYTHON_CLIENT_PREALLOCATE=false XLA_PYTHON_CLIENT_MEM_FRACTION=0.92
export PYTHONUNBUFFERED=1
PY=${PY:-python3}   # the GPU image's python3 holds jax with CUDA
STEPS=${STEPS:-bench timeline blocks depth guiding}
TIMELINE_ARGS=""
COMPILE_SPLIT=100,1000
TRAIN_CALL_ARGS=${TRAIN_CALL_ARGS:-}

BENCH_ARGS=${BENCH_ARGS:-"--runs 1,300,30000,999999 --pallas-runs 300,3000,30000,300000,999999 \
  --repeats 3 --fig3 100,20000 --command 100,20000 --same 100,20000 --agree 0,0,0 --numpy 300 \
  --numpy-trials 300 --python-trials 300 --arena 0"}
BLOCK_ARGS=${BLOCK_ARGS:-"--same 0,0 --runs 300,30000 --variant-runs 300,30000 --blocks 4,16,32,128 \
  --block-runs 300,30000 --xla-runs 0 --fig3 0,0"}
DEPTH_ARGS="--sets 100 --trials 20000"
if [ "${GPU_SH_SMOKE:-0}" = 1 ]; then
  BENCH_ARGS="--quick --runs 1,30 --pallas-runs 30 --backends xla,pallas --single-device-runs 0 \
    --repeats 1 --target-steps 2e4 --fig3 4,40 --command 2,20 --same 2,20 --agree 6,40,2 \
    --numpy 30 --numpy-trials 4 --python-trials 4 --arena 0"
  BLOCK_ARGS="--same 0,0 --runs 30 --variant-runs 30 --blocks 3,6 --block-runs 30 --xla-runs 0 \
    --fig3 0,0 --target-steps 2e4 --repeats 1"
  DEPTH_ARGS="--sets 2 --trials 40"
  TIMELINE_ARGS="-- reproduce capture --sets 2 --trials 20"
  COMPILE_SPLIT=2,10
  TRAIN_CALL_ARGS="--sets 2 --trials 40 --chunk 20"
fi

if ls .whl/*.whl >/dev/null 2>&1; then
  "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
    --target /tmp/site .whl/*.whl 2>&1 | tail -3
fi
export PYTHONPATH=/tmp/site:$PWD

{
  echo "== date: $(date -u +%FT%TZ)"
  echo "== nvidia-smi"; nvidia-smi
  echo "== python / jax"
  "$PY" - <<'PY'
import platform, jax, jaxlib, numpy
print("python", platform.python_version(), "jax", jax.__version__, "jaxlib", jaxlib.__version__,
      "numpy", numpy.__version__)
print("devices", jax.devices(), [d.device_kind for d in jax.devices()])
PY
  echo "== carried wheels"; ls .whl 2>/dev/null
  echo "== host CPU"; grep -m1 "model name" /proc/cpuinfo; nproc; free -g
} >"$OUT/gpu.txt" 2>&1
head -30 "$OUT/gpu.txt"

# Every result but checkpoints, in one file (the device tool brings back 8 files at most),
# packed again after each step so that a call cut off by its time limit still brings back the
# steps it finished.
pack() { (cd "$R" && find . \( -name checkpoints -o -name xla-cache -o -name xla-dump -o -name profile \) \
  -prune \
  -o -type f -size -8M -print | tar czf "$OUT/results.tgz" -T -); }

for step in $STEPS; do
  case $step in
    bench)
      # shellcheck disable=SC2086
      until_mark "${MARK_BENCH:-330}" "$PY" -m benchmarks.run --out "$R/bench" $BENCH_ARGS \
        >"$R/bench.log" 2>&1
      echo "== bench exit $? at $(elapsed) s"; tail -40 "$R/bench.log"
      cp "$R/bench/bench.txt" "$OUT/bench.txt" 2>/dev/null ;;
    timeline)
      # TIMELINE_RUNS cold runs one after the other (timeline, timeline_2, ...)
      for i in $(seq "${TIMELINE_RUNS:-1}"); do
        name=timeline$([ "$i" = 1 ] || echo "_$i")
        # shellcheck disable=SC2086
        until_mark "${MARK_TIMELINE:-360}" "$PY" -m benchmarks.timeline --out "$R/$name" \
          $TIMELINE_ARGS >"$R/$name.log" 2>&1
        echo "== $name exit $? at $(elapsed) s"; tail -16 "$R/$name.log"
      done
      # the same with the figures drawn in the command's own process (no figure workers)
      # shellcheck disable=SC2086
      JAXATTN_FIGURE_WORKERS=0 until_mark "${MARK_TIMELINE:-360}" "$PY" -m benchmarks.timeline \
        --out "$R/timeline_serial" $TIMELINE_ARGS >"$R/timeline_serial.log" 2>&1
      echo "== timeline, figures in one process, exit $? at $(elapsed) s"
      tail -16 "$R/timeline_serial.log"
      # where the chunk's compile goes: the draws alone, each path, XLA -O2 and -O1
      # shellcheck disable=SC2086
      until_mark "${MARK_TIMELINE:-360}" "$PY" -m benchmarks.kernel --out "$R/compile" --same 0,0 \
        --runs 0 --xla-runs 0 --fig3 0,0 --compile-split $COMPILE_SPLIT >"$R/compile.log" 2>&1
      echo "== compile split exit $? at $(elapsed) s"; tail -2 "$R/compile.log" | cut -c1-900 ;;
    traincall)
      # shellcheck disable=SC2086
      until_mark "${MARK_TRAINCALL:-300}" "$PY" -m benchmarks.train_call --out "$R/train_call" \
        $TRAIN_CALL_ARGS >"$R/train_call.log" 2>&1
      echo "== train_call exit $? at $(elapsed) s"; cut -c1-300 "$R/train_call.log" | tail -40 ;;
    choose)
      "$PY" -m benchmarks.choose_kernel --results "$R" --apply >"$R/choose.log" 2>&1
      echo "== choose exit $? at $(elapsed) s"; cut -c1-2000 "$R/choose.log"
      grep -n '^BLOCK = \|^DRAWS_LAYOUT = ' jaxattn/chunk_pallas.py ;;
    ptx)
      # shellcheck disable=SC2086
      XLA_FLAGS="${XLA_FLAGS:-} --xla_dump_to=$R/xla-dump" until_mark "${MARK_PTX:-120}" "$PY" \
        -m benchmarks.kernel --out "$R/ptx-kernel" --same 0,0 --runs 300 --xla-runs 0 --fig3 0,0 \
        --repeats 1 ${PTX_ARGS:-} >"$R/ptx.log" 2>&1
      echo "== ptx exit $? at $(elapsed) s"; mkdir -p "$R/ptx"
      find "$R/xla-dump" -name '*.ptx' -exec cp {} "$R/ptx/" \; 2>/dev/null
      ls -la "$R/ptx" | head -20 ;;
    cache)
      # the whole command with JAX's persistent compilation cache: a first run fills it, a
      # second (a new process) finds every program there
      for pass in fill warm; do
        # shellcheck disable=SC2086
        JAX_COMPILATION_CACHE_DIR="$R/xla-cache" JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0 \
          until_mark "${MARK_CACHE:-540}" "$PY" -m benchmarks.timeline --out "$R/cache_$pass" \
          $TIMELINE_ARGS >"$R/cache_$pass.log" 2>&1
        echo "== timeline, compilation cache ($pass), exit $? at $(elapsed) s"
        tail -16 "$R/cache_$pass.log"
      done ;;
    blocks)
      # shellcheck disable=SC2086
      until_mark "${MARK_BLOCKS:-400}" "$PY" -m benchmarks.kernel --out "$R/blocks" $BLOCK_ARGS \
        >"$R/blocks.log" 2>&1
      echo "== blocks exit $? at $(elapsed) s"; tail -6 "$R/blocks.log" | cut -c1-400 ;;
    depth)
      if "$PY" -m jaxattn.cli reproduce depth --help >/dev/null 2>&1; then
        # shellcheck disable=SC2086
        ( time until_mark "${MARK_DEPTH:-480}" "$PY" -m jaxattn.cli reproduce depth \
            --out "$R/depth" --no-progress $DEPTH_ARGS ) >"$R/depth.log" 2>&1
        echo "== depth exit $? at $(elapsed) s"; tail -25 "$R/depth.log"
      else
        echo "== depth: no such command here"
      fi ;;
    guiding)
      # (the smoke run has no toy size of the paper-scale guiding lines: it runs only a
      # GPU_GUIDING that is given)
      [ "${GPU_SH_SMOKE:-0}" = 1 ] || GPU_GUIDING=${GPU_GUIDING:-benchmarks/gpu_guiding.lines}
      GPU_GUIDING=${GPU_GUIDING:-}
      if [ -f "$GPU_GUIDING" ]; then
        while IFS= read -r line; do
          case $line in ''|'#'*) continue ;; esac
          echo "== guiding: $line"
          ( export R; time until_mark "${MARK_GUIDING:-570}" bash -c "$line" ) 2>&1 | tail -15
          echo "== guiding line exit ${PIPESTATUS[0]} at $(elapsed) s"
        done <"$GPU_GUIDING"
      fi ;;
  esac
  pack
done
echo "== gpu.sh done in $(elapsed) s"
ls -la "$OUT"

"""The fused kernel as Triton sees it, on a machine without a GPU: its IR, its compile's stages
and the instructions of its step loop.

    python -m benchmarks.triton_ir --out DIR [--sets 100] [--chunk 1000] [--block 128]
                                   [--draws-layout steps] [--repeats 2]

Lowers the paper-scale fused kernel (:meth:`jaxattn.chunk_pallas.PallasChunk.kernel_fn`) for
CUDA on this machine's CPU, as ``tests/test_kernel.py`` does, and keeps the Triton IR (TTIR)
that Pallas hands to the GPU compiler: the number of its operations and of its memory
operations (Triton's coalescing pass, the longest of its compile, walks a slice of the whole
kernel for each of them). Then, if the ``triton`` package is installed (``pip install
triton==3.9.0``: not a dependency of the project, a 286 MB wheel bundling ptxas and nvdisasm),
it compiles that IR for sm_90 (H100) as the GPU machine's XLA would, with the time of each stage
(TTIR passes, TTGIR, LLVM IR, PTX, cubin; ``--repeats`` compiles, the first pays the package's
own start), and disassembles the cubin: the SASS instructions of the whole kernel and of its
innermost loop (one step of every lane), with the loads and stores in it.

The compiler here is the ``triton`` package's, not the one XLA bundles on the GPU machine, and
this CPU is not the GPU machine's: the times are for comparing kernels side by side on one
machine, never GPU figures. Writes ``DIR/triton_ir.json``, the IR (``kernel.ttir``) and, with
``triton``, ``kernel.ptx`` and ``kernel.sass``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path


def kernel_ttir(sets: int, chunk: int, block: int, draws_layout: str) -> dict:
    """The paper-scale kernel's Triton IR (text) and its trace and lowering times."""
    import jax
    import jax.numpy as jnp

    from jaxattn import chunk_pallas
    from jaxattn import config as C
    from jaxattn import train as T
    from jaxattn.runs import build_capture

    task, layers, tparams, lparams, names = build_capture(C.CaptureExperiment())
    runner = chunk_pallas.PallasChunk(
        task=task, layers=layers, chunk=chunk, block=block, draws_layout=draws_layout
    )
    n_l = len(names)
    lp = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct((sets, 1, n_l) + x.shape[2:], x.dtype), lparams
    )
    keys = jax.eval_shape(lambda: T.set_keys(0, range(sets)))
    tables = tuple(
        jax.ShapeDtypeStruct((sets * n_l, size * layers.n_actions), jnp.float32)
        for size in layers.sizes
    )
    i32 = jax.ShapeDtypeStruct((), jnp.int32)
    drawn = jax.eval_shape(runner.draws_fn, keys, i32, lp, tparams)
    with captured_ttir() as captured:
        t0 = time.perf_counter()
        traced = jax.jit(runner.kernel_fn, donate_argnums=0).trace(tables, drawn, i32, lp, tparams)
        t1 = time.perf_counter()
        traced.lower(lowering_platforms=("cuda",))
        t2 = time.perf_counter()
    return {"ttir": captured[-1], "trace_s": t1 - t0, "lower_s": t2 - t1}


@contextlib.contextmanager
def captured_ttir():
    """A list that collects the Triton IR (text) of every kernel Pallas lowers inside, as Pallas
    hands it to the GPU compiler."""
    from jax._src.pallas.triton import lowering as triton_lowering

    captured = []
    lower_module = triton_lowering.lower_jaxpr_to_triton_module

    def spy(*args, **kwargs):
        result = lower_module(*args, **kwargs)
        captured.append(result.module.operation.get_asm(enable_debug_info=False))
        return result

    triton_lowering.lower_jaxpr_to_triton_module = spy
    try:
        yield captured
    finally:
        triton_lowering.lower_jaxpr_to_triton_module = lower_module


def op_counts(ir: str) -> dict:
    ops = re.findall(r"=\s+([a-z_]+\.[a-z_]+)|^\s*(tt\.store|scf\.yield)", ir, flags=re.M)
    names = [a or b for a, b in ops]
    return {
        "ops": len(names),
        "loads": names.count("tt.load"),
        "stores": names.count("tt.store"),
        "loops": names.count("scf.for"),
    }


def compile_sm90(ttir_path: Path, num_warps: int, repeats: int) -> dict:
    """Compile the TTIR with the ``triton`` package for sm_90, the time of each stage."""
    os.environ.setdefault("TRITON_DEFAULT_FP_FUSION", "1")  # as Triton 3.9 defaults, quietly
    os.environ["TRITON_ALWAYS_COMPILE"] = "1"
    import triton
    from triton._C.libtriton import ir
    from triton.backends.compiler import GPUTarget
    from triton.backends.nvidia import compiler as nv

    target = GPUTarget("cuda", 90, 32)
    backend = nv.CUDABackend(target)
    options = {"num_warps": num_warps, "num_stages": 1}
    # Pallas hands the GPU compiler the TTIR before Triton's own TTIR passes (XLA runs them):
    # run them here once, timed, and compile from their output.
    ctx = ir.context()
    ir.load_dialects(ctx)
    backend.load_dialects(ctx)
    module = ir.parse_mlir_module(str(ttir_path), ctx)
    module.context = ctx
    t0 = time.perf_counter()
    module = nv.CUDABackend.make_ttir(module, {}, backend.parse_options(options), target.arch)
    ttir_s = time.perf_counter() - t0
    canonical = ttir_path.with_name("kernel_ttir_passes.ttir")
    canonical.write_text(str(module))

    stage_times: dict[str, list[float]] = {}
    add_stages = nv.CUDABackend.add_stages

    def timed_stages(self, stages, opts, *rest):
        add_stages(self, stages, opts, *rest)
        for name, fn in list(stages.items()):

            def stage(src, metadata, fn=fn, name=name):
                t = time.perf_counter()
                out = fn(src, metadata)
                stage_times.setdefault(name, []).append(time.perf_counter() - t)
                return out

            stages[name] = stage

    nv.CUDABackend.add_stages = timed_stages
    walls = []
    try:
        for _ in range(repeats):
            t = time.perf_counter()
            kernel = triton.compile(str(canonical), target=target, options=options)
            walls.append(time.perf_counter() - t)
    finally:
        nv.CUDABackend.add_stages = add_stages
    ttir_path.with_name("kernel.ptx").write_text(kernel.asm["ptx"])
    cubin = ttir_path.with_name("kernel.cubin")
    cubin.write_bytes(kernel.asm["cubin"])
    out = {"triton": triton.__version__, "target": "sm_90", "num_warps": num_warps,
           "ttir_passes_s": ttir_s, "compile_s": walls,
           "stages_s": {k: v[-1] for k, v in stage_times.items()}}  # fmt: skip
    nvdisasm = Path(triton.__file__).parent / "backends" / "nvidia" / "bin" / "nvdisasm"
    if nvdisasm.exists():
        sass = subprocess.run([str(nvdisasm), "-c", str(cubin)], capture_output=True, text=True,
                              check=True).stdout  # fmt: skip
        ttir_path.with_name("kernel.sass").write_text(sass)
        out["sass"] = sass_counts(sass)
    return out


def sass_counts(sass: str) -> dict:
    """Instructions of the kernel and of its innermost loop (the shortest backward branch)."""
    instructions, label_addr, pending = [], {}, []  # (address, text); label -> address
    for ln in sass.splitlines():
        if m := re.match(r"^(\.L_x_\d+):", ln):
            pending.append(m.group(1))
        elif m := re.search(r"/\*([0-9a-f]{4,})\*/", ln):
            a = int(m.group(1), 16)
            label_addr.update(dict.fromkeys(pending, a))  # a label's first instruction
            pending = []
            instructions.append((a, ln.split("*/", 1)[1].strip()))
    loops = []
    for a, ins in instructions:
        m = re.search(r"BRA\s+`?\(?(\.L_x_\d+)", ins)
        if m and m.group(1) in label_addr and label_addr[m.group(1)] < a:
            loops.append((label_addr[m.group(1)], a))
    out = {"instructions": len(instructions)}
    if loops:
        start, end = min(loops, key=lambda x: x[1] - x[0])
        body = [ins for a, ins in instructions if start <= a <= end]
        out["step_loop"] = {
            "instructions": len(body),
            "global_loads": sum("LDG" in ln for ln in body),
            "global_stores": sum("STG" in ln for ln in body),
            "load_to_use": load_to_use(body),
        }
    return out


def load_to_use(body: list[str]) -> list[int]:
    """For each global load of a loop body (SASS instructions in order), how many instructions
    later its result is first read, counting on through the back-edge into the next iteration:
    how much of the loop the load's latency can overlap (a load issued a step ahead and first
    read by a copy at the loop's end overlaps only what lies between)."""
    n, out = len(body), []
    for i, ins in enumerate(body):
        m = re.match(r"(@!?U?P\w+\s+)?LDG\S*\s+(R\d+),", ins)
        if not m:
            continue
        reg = re.compile(rf"\b{m.group(2)}\b")
        for d in range(1, n + 1):
            operands = body[(i + d) % n].split(",", 1)
            if len(operands) == 2 and reg.search(operands[1]):
                out.append(d)
                break
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(prog="python -m benchmarks.triton_ir")
    p.add_argument("--out", type=Path, default=Path("results/triton_ir"))
    p.add_argument("--sets", type=int, default=100)
    p.add_argument("--chunk", type=int, default=1000)
    p.add_argument("--block", type=int, default=None)
    p.add_argument("--draws-layout", default=None)
    p.add_argument("--repeats", type=int, default=2)
    args = p.parse_args(argv)
    from jaxattn import chunk_pallas

    block = args.block or chunk_pallas.BLOCK
    layout = args.draws_layout or chunk_pallas.DRAWS_LAYOUT
    args.out.mkdir(parents=True, exist_ok=True)
    lowered = kernel_ttir(args.sets, args.chunk, block, layout)
    ttir = args.out / "kernel.ttir"
    ttir.write_text(lowered["ttir"])
    out = {"sets": args.sets, "chunk": args.chunk, "block": block, "draws_layout": layout,
           "trace_s": lowered["trace_s"], "lower_s": lowered["lower_s"],
           "ttir": op_counts(lowered["ttir"])}  # fmt: skip
    try:
        import triton  # noqa: F401
    except ImportError:
        out["compile"] = "the triton package is not installed (pip install triton==3.9.0)"
    else:
        out["compile"] = compile_sm90(ttir, chunk_pallas.num_warps(block), args.repeats)
        out["ttir_after_passes"] = op_counts(ttir.with_name("kernel_ttir_passes.ttir").read_text())
    (args.out / "triton_ir.json").write_text(json.dumps(out, indent=1))
    print(json.dumps(out), flush=True)
    return out


if __name__ == "__main__":
    main(sys.argv[1:])

"""The fused kernel as Triton sees it, on any machine: the capture kernel
(:meth:`jaxattn.trainer.chunk_pallas.PallasChunk.kernel_fn`) lowered for CUDA (no GPU needed), and
the operations of its Triton IR (TTIR) as Pallas hands it to the GPU compiler.

The kernel is two nested ``scf.for`` loops, the trials and, innermost, the steps of a trial:
the step loop's operations are what every lane runs at every step. Triton's coalescing pass
walks a slice of the whole kernel for each memory operation (``tt.load``, ``tt.store``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import re
import time

from jaxattn.trainer.options import DEFAULT, DRAWS_LAYOUTS, CompileOptions

_OP = re.compile(r"=\s+([a-z_]+\.[a-z_]+)|^\s*(tt\.store|scf\.yield)")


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


def kernel_ttir(sets: int = 100, chunk: int = 1000, options: CompileOptions = DEFAULT) -> dict:
    """The capture kernel of ``sets`` x (3 learners + 2 references) and ``chunk`` trials,
    compiled with ``options``, lowered for CUDA: its TTIR (text), and the seconds of its trace
    and of its lowering."""
    import jax
    import jax.numpy as jnp

    from jaxattn.app import config as C
    from jaxattn.app.runs import build_capture
    from jaxattn.core.draws import set_keys
    from jaxattn.trainer import chunk_pallas

    task, layers, tparams, lparams, names = build_capture(C.CaptureExperiment())
    runner = chunk_pallas.PallasChunk(task=task, layers=layers, chunk=chunk, options=options)
    lp = jax.tree.map(lambda x: jax.ShapeDtypeStruct((sets, 1, len(names)) + x.shape[2:],
                                                     x.dtype), lparams)  # fmt: skip
    tables = tuple(jax.ShapeDtypeStruct((sets * len(names), size * layers.n_actions),
                                        jnp.float32) for size in layers.sizes)  # fmt: skip
    i32 = jax.ShapeDtypeStruct((), jnp.int32)
    keys = jax.eval_shape(lambda: set_keys(0, range(sets)))
    drawn = jax.eval_shape(runner.draws_fn, keys, i32, lp, tparams)
    with captured_ttir() as captured:
        t0 = time.perf_counter()
        traced = jax.jit(runner.kernel_fn, donate_argnums=0).trace(tables, drawn, i32, lp, tparams)
        t1 = time.perf_counter()
        traced.lower(lowering_platforms=("cuda",))
        t2 = time.perf_counter()
    return {"ttir": captured[-1], "trace_s": t1 - t0, "lower_s": t2 - t1}


def op_counts(ir: str) -> dict:
    """Operations of a TTIR text (each ``%x = dialect.op``, and the result-less ``tt.store`` and
    ``scf.yield``): ``ops``, ``loads``, ``stores`` and ``loops`` (``scf.for``) of the whole
    kernel, and ``step_loop``: the ``ops``, ``loads`` and ``stores`` inside the innermost
    ``scf.for`` (nested regions included; its own ``scf.for`` line not)."""
    names, regions, loops = [], [], []  # regions open at a line: a loop's body (names) or None
    for line in ir.splitlines():
        text = line.strip()
        if text.startswith("}"):
            regions.pop()
        m = _OP.search(line)
        name = (m.group(1) or m.group(2)) if m else None
        if name:
            names.append(name)
            for body in regions:
                if body is not None:
                    body.append(name)
        if text.endswith("{"):
            regions.append([] if name == "scf.for" else None)
            if name == "scf.for":
                loops.append((len(regions), regions[-1]))
    innermost = max(loops, key=lambda x: x[0])[1] if loops else []
    return {"ops": len(names), "loads": names.count("tt.load"), "stores": names.count("tt.store"),
            "loops": names.count("scf.for"),
            "step_loop": {"ops": len(innermost), "loads": innermost.count("tt.load"),
                          "stores": innermost.count("tt.store")}}  # fmt: skip


def kernel_ops(sets: int = 100, chunk: int = 1000, options: CompileOptions = DEFAULT) -> dict:
    """:func:`op_counts` of the kernel with ``options`` in each draws layout, with the trace
    and lowering seconds: ``{layout: {...}}``."""
    got = {lay: kernel_ttir(sets, chunk, dataclasses.replace(options, draws_layout=lay))
           for lay in DRAWS_LAYOUTS}  # fmt: skip
    return {lay: {"sets": sets, "chunk": chunk, "block": options.block, "trace_s": k["trace_s"],
                  "lower_s": k["lower_s"], **op_counts(k["ttir"])}
            for lay, k in got.items()}  # fmt: skip

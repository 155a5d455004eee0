"""The fused kernel (``run.backend = pallas``) against the XLA path.

Interpreted on the CPU, the kernel consumes the trainer's own draws and computes the same
numbers: successes and returns trial by trial, and tables bit for bit (the kernel keeps each TD
increment out of FMA contraction, as the XLA path's scatter-add does; see
``chunk_pallas._rounded``). It also lowers for CUDA (Triton) at 300 and 1,000,000 runs.
"""

import contextlib
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_episodic import MAX_STEPS, Chain, N

from jaxattn.app import config as C
from jaxattn.app.cli import main
from jaxattn.app.runs import build_capture, train_capture
from jaxattn.core import learners as L
from jaxattn.core.mesh import StateMesh
from jaxattn.trainer import chunk_pallas
from jaxattn.trainer import train as T
from jaxattn.trainer.options import DRAWS_LAYOUTS, CompileOptions


def _cfg(sets, trials, chunk, **task):
    return C.CaptureExperiment(
        task=C.CaptureConfig(**task),
        run=C.RunConfig(sets=sets, trials=trials, chunk=chunk),
        checkpoint=C.CheckpointConfig(trials=(trials,)),
    )


def _assert_same(a, b):
    assert (a.chunk_backend, b.chunk_backend) == ("xla", "pallas")
    assert a.run_names == b.run_names
    np.testing.assert_array_equal(a.success, b.success)  # trial by trial
    for x, y in zip(a.tables, b.tables, strict=True):
        assert x.shape == y.shape
        assert x.tobytes() == y.tobytes()
    if a.returns is not None:
        np.testing.assert_array_equal(a.returns, b.returns)


def _both(cfg, sweep=None, **kwargs):
    return tuple(
        train_capture(C.set_field(cfg, "run.backend", b), sweep, **kwargs)
        for b in ("xla", "pallas")
    )


def test_kernel_equals_xla_on_a_sigma2_sweep():
    """Both sigma^2 of the paper in one sweep call, a partial last chunk (trials past the end
    learn nothing), references included, returns recorded."""
    a, b = _both(_cfg(3, 60, 25), ("task.sigma2", [0.15, 0.0225]), record_returns=True)
    _assert_same(a, b)
    assert a.success.shape == (2, 3, 5, 60)
    # the check has teeth: learners learned something and the two sigma^2 differ
    assert np.abs(a.tables[1]).max() > 0.05
    assert not np.array_equal(a.success[0], a.success[1])
    # returns are the capture rewards: +1 on success, -1 otherwise
    np.testing.assert_array_equal(a.returns, np.where(a.success, 1.0, -1.0))


def test_kernel_equals_xla_on_a_coarse_mesh(monkeypatch):
    """A coarse mesh keeps a run in the same cell for several steps, so the pending update hits
    the (cell, action) the next decision reads: the in-place correction path. The trainer runs
    the fused chunk as two programs (draws, kernel); as one program, or with the draws laid out
    lane by lane, it is the same. Chunks of 15 trials (the last one partial)."""
    cfg = _cfg(2, 40, 15, dx_cells=3, dy_cells=5, ydot_cells=2)
    a, b = _both(cfg)
    _assert_same(a, b)
    pallas = C.set_field(cfg, "run.backend", "pallas")
    _assert_same(a, train_capture(pallas, options=CompileOptions(two_programs=False)))
    # the draws laid out lane by lane (each lane's steps side by side) give the same numbers
    _assert_same(a, train_capture(pallas, options=CompileOptions(draws_layout="lanes")))
    # all the chunks' draws dispatched while the kernel compiles, or (no bytes for that) each
    # chunk's a chunk ahead: the same again
    sent, dispatch = [], T._TwoPrograms.dispatch

    def spy(self, keys, trial0s, *args):  # the first trials whose draws are sent now
        sent.append([int(t) for t in trial0s if int(t) not in self._ahead])
        dispatch(self, keys, trial0s, *args)

    monkeypatch.setattr(T._TwoPrograms, "dispatch", spy)
    _assert_same(a, train_capture(pallas))
    assert sent == [[0, 15, 30], [], []]  # all at once, while the kernel compiled
    sent.clear()
    _assert_same(a, train_capture(pallas, options=CompileOptions(draws_ahead_bytes=0)))
    assert sent == [[], [15], [30]]  # none at once, then each the chunk before


def test_kernel_equals_xla_with_three_layers_and_a_resume():
    """K = 3 nested layers (dx; dx, dy; dx, dy, ydot), trained 30 trials in one call on the XLA
    path, and on the kernel path in two calls (15 trials, then resumed from the tables; one
    kernel program for both). Chunks of 15 trials."""
    cfg = _cfg(2, 30, 30)
    task, _, tparams, _, _ = build_capture(cfg)
    layers = L.Layers(task.mesh, (1, 2, 3), task.n_actions)
    pre = L.presets(3, [0.08] * 3, [1.0] * 3, 0.1, 1.0, 0.007)
    lparams = jax.tree.map(lambda x: x[None], T.stack_learners(pre))

    def run(backend, trials, tables=None, start=0):
        return T.train(task, layers, tparams, lparams, list(pre), sets=2, trials=trials,
                       tables=tables, start_trial=start, backend=backend, chunk=15)  # fmt: skip

    a = run("xla", 30)
    first = run("pallas", 15)
    rest = run("pallas", 30, tables=first.tables, start=15)
    assert rest.chunk_backend == "pallas"
    np.testing.assert_array_equal(a.success, np.concatenate([first.success, rest.success], -1))
    for x, y in zip(a.tables, rest.tables, strict=True):
        assert x.tobytes() == y.tobytes()
    assert len(a.tables) == 3 and np.abs(a.tables[2]).max() > 0


def test_kernel_equals_xla_on_episodes_that_end_early():
    """The toy chain of test_episodic: early ends, time limits, terminal updates."""
    mesh = StateMesh((-0.5, -1.5), (N + 0.5, 1.5), (N + 1, 3))
    layers = L.Layers(mesh, (1, 2), 3)
    pre = L.presets(2, [0.2, 0.3], [1.0, 1.0], 0.2, 0.9, 0.007)
    lparams = jax.tree.map(lambda x: x[None], T.stack_learners(pre))
    tparams = {"unused": jnp.zeros((1,))}
    a, b = (
        T.train(
            Chain(),
            layers,
            tparams,
            lparams,
            list(pre),
            sets=2,
            trials=50,
            chunk=20,
            backend=backend,
            record_returns=True,
        )  # fmt: skip
        for backend in ("xla", "pallas")
    )
    _assert_same(a, b)
    assert a.success.any() and not a.success.all()
    assert MAX_STEPS > N  # so that episodes may end early or at the time limit


def test_auto_takes_xla_on_a_cpu_and_tasks_without_features_keep_it():
    cfg = _cfg(1, 2, 2)
    assert train_capture(cfg).chunk_backend == "xla"  # auto, off a GPU
    task, layers, *_ = build_capture(cfg)
    assert T.chunk_runner(task, layers, 2, "auto", platform="gpu").__class__.__name__ == (
        "PallasChunk"
    )

    class NoFeatures:
        n_actions, max_steps, references = 3, 4, {}

    assert "features" in chunk_pallas.unsupported(NoFeatures())
    assert T.chunk_runner(NoFeatures(), layers, 2, "auto", platform="gpu").__class__ is (T.XlaChunk)
    with pytest.raises(ValueError, match="run.backend = 'pallas': task NoFeatures"):
        T.chunk_runner(NoFeatures(), layers, 2, "pallas", platform="gpu")


def _export_for_cuda(runs: int, lowering):
    """The fused capture chunk of ``runs`` runs exported for CUDA (StableHLO text, out avals),
    lowered inside the context ``lowering(runner)``."""
    from jax import export

    cfg = C.CaptureExperiment()
    task, layers, tparams, lparams, names = build_capture(cfg)
    runner = chunk_pallas.PallasChunk(task=task, layers=layers, chunk=4)
    per_set = len(names) + len(task.references)
    sets = runs // per_set
    lp = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct((sets, 1, per_set) + x.shape[2:], x.dtype), lparams
    )
    keys = jax.eval_shape(lambda: T.set_keys(0, range(sets)))
    tables = tuple(
        jax.ShapeDtypeStruct((sets * per_set, size * 3), jnp.float32) for size in layers.sizes
    )
    scalar = jax.ShapeDtypeStruct((), jnp.int32)
    check = [export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")]
    with lowering(runner):
        exported = export.export(
            jax.jit(runner.chunk_fn), platforms=["cuda"], disabled_checks=check
        )(tables, keys, scalar, scalar, lp, tparams)
    return exported.mlir_module(), [o.shape for o in exported.out_avals[:2]], tables


@pytest.mark.parametrize("runs", [300, 999_999])
def test_kernel_lowers_for_cuda(runs):
    """The trainer's kernel lowers to Triton IR for CUDA on a machine without a GPU, at 300 runs
    and at a million (whose layer-2 table, 37.8 GB, passes 4 GiB: 64-bit offsets)."""
    text, shapes, tables = _export_for_cuda(runs, T.lowering)
    assert "__gpu$xla.gpu.triton" in text and "num_warps = 4" in text
    assert shapes == [t.shape for t in tables]


def test_kernel_draws_lower_to_the_threefry_kernel_for_cuda():
    """Lowered as the trainer lowers it for a run of paper length, the fused chunk draws its
    random numbers with JAX's threefry GPU kernel (one custom call per hash) instead of XLA
    ops; JAX's own default is the XLA ops (the rounds' shifts among them), which a run of more
    runs x trials than RNG_KERNEL_MAX_RUN_TRIALS keeps; the switch does not outlive the
    lowering."""
    from jax._src import config as jax_config

    def plain(runner):
        return chunk_pallas.rng_kernel_lowering(False)

    def long_run(runner):  # past the runs x trials where the kernel's run time costs more
        limit = runner.options.threefry_kernel_max_run_trials
        return T.lowering(runner, 300, limit // 300 + 1)

    kernel, _, _ = _export_for_cuda(300, T.lowering)
    paper, _, _ = _export_for_cuda(300, lambda runner: T.lowering(runner, 300, 20_000))
    ops, _, _ = _export_for_cuda(300, plain)
    long, _, _ = _export_for_cuda(300, long_run)
    assert "cu_threefry2x32_ffi" in kernel and "cu_threefry2x32_ffi" not in ops
    assert "stablehlo.shift_left" in ops and "stablehlo.shift_left" not in kernel
    for text, like in ((paper, kernel), (long, ops)):
        for op in ("cu_threefry2x32_ffi", "stablehlo.shift_left"):
            assert text.count(op) == like.count(op)
    assert jax_config.threefry_gpu_kernel_lowering.value is False


def test_cli_pallas_backend_writes_the_same_metrics(tmp_path):
    """``--set run.backend=pallas`` on a CPU writes a metrics.json equal to xla's in every field
    but timing, and timing says which backend ran."""
    metrics = {}
    for backend in ("xla", "pallas"):
        out = tmp_path / backend
        argv = ["reproduce", "capture", "--no-progress", "--out", str(out), "--sets", "2",
                "--trials", "30", "--set", f"run.backend={backend}"]  # fmt: skip
        assert main(argv) == 0
        metrics[backend] = json.loads((out / "metrics.json").read_text())
    a, b = metrics["xla"], metrics["pallas"]
    assert a["timing"]["chunk_backend"] == "xla" and b["timing"]["chunk_backend"] == "pallas"
    assert b["timing"]["backend_requested"] == "pallas"
    a.pop("timing"), b.pop("timing")
    assert a == b
    assert "backend" not in a["config"]["run"]


SHARDED = """
import hashlib, json
from jaxattn.app import config as C
from jaxattn.trainer.options import CompileOptions
from jaxattn.app.runs import train_capture
cfg = C.CaptureExperiment(run=C.RunConfig(sets=4, trials=30, chunk=20, backend="{backend}"),
                          checkpoint=C.CheckpointConfig(trials=(30,)))
hashes = {{}}
for layout in {layouts}:
    r = train_capture(cfg, options=CompileOptions(draws_layout=layout))
    hashes[layout] = hashlib.sha256(
        r.success.tobytes() + b"".join(t.tobytes() for t in r.tables)).hexdigest()
print(json.dumps({{"device": r.device, "ran": r.chunk_backend, "hash": hashes}}))
"""


@pytest.mark.timeout(300)
def test_kernel_on_sets_sharded_over_two_devices_equals_xla_on_one():
    """The kernel path with its sets spread over two devices (``shard_map``, as over several
    GPUs; here two CPU devices, the kernel interpreted), its draws in either layout, computes
    the XLA path's numbers on one device, bit for bit."""
    out = {}
    for backend, devices, layouts in (("xla", 1, ("steps",)),
                                      ("pallas", 2, DRAWS_LAYOUTS)):  # fmt: skip
        env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
        code = SHARDED.format(backend=backend, layouts=layouts)
        proc = subprocess.run([sys.executable, "-c", code], env=env,
                              capture_output=True, text=True, check=True, timeout=280)  # fmt: skip
        out[backend] = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["xla"]["device"].startswith("1 x") and out["pallas"]["device"].startswith("2 x")
    assert out["pallas"]["ran"] == "pallas"
    assert set(out["pallas"]["hash"]) == {"steps", "lanes"}
    for layout, h in out["pallas"]["hash"].items():
        assert h == out["xla"]["hash"]["steps"], layout


PRELOAD = """
import sys, threading
PALLAS = "jax._src.pallas.triton.pallas_call_registration"
from jaxattn.trainer import chunk_pallas
from jaxattn.app import cli
cli._start_backend()
for t in threading.enumerate():
    if t.name == "jaxattn-backend":
        t.join(60)
on_cpu = PALLAS in sys.modules
chunk_pallas.preload()
print(on_cpu, PALLAS in sys.modules, "jax.experimental.pallas.triton" in sys.modules)
"""


def test_the_backend_thread_preloads_pallas_only_on_a_gpu():
    """The CLI's backend thread leaves Pallas unimported on a CPU (the command runs the XLA
    path there); :func:`chunk_pallas.preload` imports what the kernel's first trace needs."""
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", PRELOAD], env=env, capture_output=True,
                          text=True, check=True, timeout=120)  # fmt: skip
    assert proc.stdout.split() == ["False", "True", "True"]


def test_precise_sqrt_lowering_swaps_libdevice_for_sqrt_rn_and_back():
    """Under chunk_pallas.precise_sqrt_lowering a float32 square root in a kernel lowered for
    CUDA is Triton's precise_sqrt (PTX sqrt.rn.f32), not libdevice's __nv_sqrtf; outside it
    Pallas' own rule is back. (The GPU bench measures which one equals XLA's square root.)"""
    from jax.experimental import pallas as pl

    from jaxattn.benchmarks.kernel import captured_ttir

    n, block = 256, 128
    x = jax.ShapeDtypeStruct((n,), jnp.float32)

    def lowered_ir(context):
        def kernel(x_ref, o_ref):  # a new kernel each time: JAX caches a function's lowering
            i = pl.program_id(0) * block + jnp.arange(block, dtype=jnp.int32)
            o_ref[i] = jnp.sqrt(x_ref[i])

        call = chunk_pallas._pallas_call(kernel, n // block, x, {}, False, block)
        with captured_ttir() as irs, context() as swapped:
            jax.jit(call).trace(x).lower(lowering_platforms=("cuda",))
        # the context says it swapped the rule (nullcontext yields None)
        assert swapped is (True if context is chunk_pallas.precise_sqrt_lowering else None)
        return irs[-1]

    precise = lowered_ir(chunk_pallas.precise_sqrt_lowering)
    assert "tt.precise_sqrt" in precise and "__nv_sqrtf" not in precise
    default = lowered_ir(contextlib.nullcontext)
    assert "__nv_sqrtf" in default and "tt.precise_sqrt" not in default


@pytest.mark.parametrize("layout", DRAWS_LAYOUTS)
def test_draws_shapes_are_the_draws_programs_shapes(layout):
    """PallasChunk.draws_shapes, from one trial's draw of the task (what the kernel is traced
    with), equals the shapes and dtypes of draws_fn's output: capture alone and with a sweep of
    two sigma2, and the episodic chain task (another task's noise), in both layouts."""

    def check(task, layers, tparams, lparams):
        runner = chunk_pallas.PallasChunk(
            task=task, layers=layers, chunk=7, options=CompileOptions(draws_layout=layout)
        )
        keys = jax.eval_shape(lambda: T.set_keys(0, range(lparams.epsilon.shape[0])))
        want = jax.eval_shape(runner.draws_fn, keys, jnp.int32(0), lparams, tparams)
        assert runner.draws_shapes(lparams, tparams) == want

    for sweep in (None, ("task.sigma2", (0.15, 0.0225))):
        task, layers, tparams, lparams, _ = build_capture(_cfg(3, 10, 5), sweep)
        lp = jax.tree.map(lambda x: np.broadcast_to(x[None], (3,) + x.shape), lparams)
        check(task, layers, tparams, lp)
    mesh = StateMesh((-0.5, -1.5), (N + 0.5, 1.5), (N + 1, 3))
    pre = L.presets(2, [0.2, 0.3], [1.0, 1.0], 0.2, 0.9, 0.007)
    lparams = jax.tree.map(lambda x: np.broadcast_to(x[None, None], (2, 1) + x.shape),
                           T.stack_learners(pre))  # fmt: skip
    check(Chain(), L.Layers(mesh, (1, 2), 3), {"unused": jnp.zeros((1,))}, lparams)


def test_lowering_a_kernel_tries_no_missing_dialect_modules(monkeypatch):
    """With chunk_pallas naming JAX's Triton dialect module where MLIR's bindings look for the
    ``tt`` dialect, lowering a kernel for CUDA makes no failed imports of it (without the name,
    the paper-scale kernel made 1,584, about a third of its lowering on the 2-core CPU)."""
    import importlib._bootstrap as bootstrap

    from jax._src.lib.triton import dialect
    from jax.experimental import pallas as pl

    tried = []
    find_and_load = bootstrap._find_and_load

    def spy(name, import_):
        tried.append(name)
        return find_and_load(name, import_)

    n, block = 256, 128
    x = jax.ShapeDtypeStruct((n,), jnp.float32)

    def kernel(x_ref, o_ref):
        i = pl.program_id(0) * block + jnp.arange(block, dtype=jnp.int32)
        o_ref[i] = jnp.where(x_ref[i] > 0, x_ref[i] * 2.0, x_ref[i])

    call = chunk_pallas._pallas_call(kernel, n // block, x, {}, False, block)
    monkeypatch.setattr(bootstrap, "_find_and_load", spy)
    jax.jit(call).trace(x).lower(lowering_platforms=("cuda",))
    monkeypatch.undo()
    assert not [t for t in tried if t.endswith(".tt")]
    assert sys.modules["jaxlib.mlir.dialects.tt"] is dialect

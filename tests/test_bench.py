"""The benchmark suite: the shape and the numbers of bench.json, the fused kernel's Triton IR
op count, and the baselines' statistical agreement with JAX.

Speed is never asserted here (the machine is shared); what is asserted is that the suite writes
every section with numbers that hold together, and that the NumPy and Python baselines compute
the same thing as the JAX trainer (their success rates agree within stated error), and the Numba
baseline the same as NumPy's, so the ratios of their throughputs compare equal work.
"""

from __future__ import annotations

import ast
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxattn.app.config import CaptureExperiment, RunConfig, set_field
from jaxattn.benchmarks import numpy_baseline as nb
from jaxattn.benchmarks import python_baseline as pb
from jaxattn.trainer.options import DRAWS_LAYOUTS, CompileOptions

try:
    import numba as NUMBA
except ImportError:
    NUMBA = None

ROOT = Path(__file__).resolve().parent.parent
NAMES = ("sarsa1", "sarsa2", "proposed", "reference1", "reference2")
Z_TOLERANCE = 4.0  # |z| below this is agreement (two-sided; 6e-5 false-alarm rate per test)


@pytest.fixture(scope="module")
def bench_json(tmp_path_factory):
    """A tiny run of ``jaxattn bench --quick`` on two CPU devices, in a fresh process."""
    out = tmp_path_factory.mktemp("bench")
    env = dict(os.environ)
    env.update(
        JAX_PLATFORMS="cpu",
        XLA_FLAGS=f"{env.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2",
        PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")])),
    )
    cmd = [
        sys.executable, "-m", "jaxattn.app.cli", "bench", "--quick", "--out", str(out),
        "--runs", "1,30", "--single-device-runs", "30", "--repeats", "2", "--target-steps", "2e4",
        "--pallas-runs", "30", "--pallas-target-steps", "1e4", "--fig3", "6,40",
        "--pallas-fig3", "2,20", "--command", "2,20", "--kernel-ir", "2,4", "--numpy", "30",
        "--numpy-trials", "4", "--python-trials", "4", "--numba", "30", "--numba-trials", "4",
        "--arena", "0", "--option", "block=64",
    ]  # fmt: skip
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads((out / "bench.json").read_text()), p.stdout, out


def test_bench_json_throughput(bench_json):
    data, stdout, out = bench_json
    assert data["schema"] == 2 and data["quick"] is True and data["partial"] is False
    keys = {"machine", "versions", "settings", "options", "capture", "baselines", "ratios",
            "command", "kernel_ir", "arena", "load_before", "load_after", "date"}  # fmt: skip
    assert keys <= set(data)
    assert data["machine"]["backend"] == "cpu" and data["machine"]["devices"] == 2
    assert set(data["versions"]) >= {"jax", "jaxlib", "numpy", "python", "jaxattn"}
    assert data["options"]["block"] == 64 and data["options"]["draws_layout"] == "steps"
    assert data["options"]["cpu_compiler_options"] == [["xla_backend_optimization_level", 1]]

    scaling, single = data["capture"]["scaling"], data["capture"]["single_device"]
    assert [(r["backend"], r["runs"]) for r in scaling] == [("xla", 1), ("xla", 30), ("pallas", 30)]
    assert [r["devices"] for r in scaling] == [1, 2, 2]  # one set cannot be split; 10 sets are
    assert [r["interpreted"] for r in scaling] == [False, False, True]
    assert [(r["backend"], r["runs"], r["devices"]) for r in single] == [("xla", 30, 1)]
    for r in scaling + single:
        assert r["compile_s"] > 0 and r["run_s"] > 0 and len(r["run_s_all"]) == 2
        assert r["run_s"] == pytest.approx(float(np.median(r["run_s_all"])))
        assert r["learner_steps_per_call"] == r["runs"] * r["chunk_trials"] * 25
        assert r["steps_per_s"] == pytest.approx(r["learner_steps_per_call"] / r["run_s"])
        assert r["us_per_dependent_step"] == pytest.approx(
            1e6 * r["run_s"] / (r["chunk_trials"] * 25)
        )
        assert 0.0 <= r["success_rate"] <= 1.0
    # chunks of about --target-steps learner steps (the pallas path's own)
    assert [r["chunk_trials"] for r in scaling] == [800, 27, 13]
    assert scaling[0]["table_bytes"] == 4 * 3 * (525 + 3150)  # one run's two tables

    (npr,) = data["baselines"]["numpy"]
    assert (npr["runs"], npr["sets"], npr["trials"]) == (30, 10, 4)
    assert npr["learner_steps"] == 30 * 4 * 25
    assert npr["steps_per_s"] == pytest.approx(npr["learner_steps"] / npr["run_s"])
    py = data["baselines"]["python"]
    assert py["runs"] == 1 and py["learner_steps"] == 3 * 4 * 25 and py["steps_per_s"] > 0
    ratios = data["ratios"]
    assert ratios["jax_1_run / python_1_run"] == pytest.approx(
        scaling[0]["steps_per_s"] / py["steps_per_s"]
    )
    assert ratios["jax_300_runs / numpy_300_runs"] is None  # 300 runs not timed here
    _check_numba_record(data, scaling, stdout)
    assert data["arena"] == {"skipped": "no worlds asked for"}
    assert (out / "bench.txt").read_text().strip() in stdout
    assert "Capture learner throughput" in stdout and "(interpreted)" in stdout


def _check_numba_record(data, scaling, stdout):
    """Numba's row where numba imports (with its ratio to JAX at 30 runs), else the one field
    that says it is unavailable and how to install it."""
    base, ratios = data["baselines"], data["ratios"]
    if NUMBA is None:
        assert base["numba"] == [] and "jax_30_runs / numba_30_runs" not in ratios
        assert "pip install -e '.[bench]'" in base["numba_unavailable"]
        assert f"Numba: {base['numba_unavailable']}" in stdout
        return
    (row,) = base["numba"]
    assert base["numba_unavailable"] is None
    assert (row["runs"], row["sets"], row["trials"], row["repeats"]) == (30, 10, 4, 2)
    assert row["threads"] == min(NUMBA.config.NUMBA_NUM_THREADS, len(os.sched_getaffinity(0)))
    assert row["learner_steps"] == 30 * 4 * 25 and row["compile_s"] > 0
    assert row["run_s"] == pytest.approx(float(np.median(row["run_s_all"])))
    assert row["steps_per_s"] == pytest.approx(row["learner_steps"] / row["run_s"])
    assert ratios["jax_30_runs / numba_30_runs"] == pytest.approx(
        max(r["steps_per_s"] for r in scaling if r["runs"] == 30) / row["steps_per_s"]
    )
    assert f"Numba, 30 runs, {row['threads']} threads" in stdout


def test_the_bench_records_numba_unavailable_without_it(monkeypatch):
    """Where numba does not import, the record's one field ``numba_unavailable`` says so and
    names the install line; no row and no ratio is made of it."""
    from jaxattn.benchmarks import numba_baseline as cb
    from jaxattn.benchmarks.run import _baselines

    monkeypatch.setitem(sys.modules, "numba", None)  # `import numba` raises ImportError
    assert cb.throughput(1, 2) == {"unavailable": cb.unavailable()}
    result = {
        "capture": {"scaling": [{"runs": 3, "steps_per_s": 1e6}]},
        "baselines": {"numpy": [], "python": {}, "numba": [], "numba_unavailable": None},
    }
    s = {"numpy": (3,), "numpy_trials": 2, "python_trials": 0, "numba": (3,),
         "numba_trials": 2, "repeats": 1}  # fmt: skip
    lines = []
    _baselines(result, s, lines.append)
    why = result["baselines"]["numba_unavailable"]
    assert why.startswith("numba does not import") and why.endswith("pip install -e '.[bench]'")
    assert result["baselines"]["numba"] == [] and f"Numba: {why}" in lines
    assert not any("numba" in k for k in result["ratios"])
    assert result["baselines"]["numpy"][0]["runs"] == 3


def test_bench_json_fig3_command_and_kernel_ir(bench_json):
    data, stdout, _ = bench_json
    fig3 = data["capture"]["fig3"]
    assert [(f["requested"], f["backend"]) for f in fig3] == [("xla", "xla"), ("pallas", "pallas")]
    assert [(f["sets"], f["trials"]) for f in fig3] == [(6, 40), (2, 20)]
    for f in fig3:
        assert (f["learners"], f["references"]) == (3, 2)
        assert f["process_wall_s"] > f["wall_s"] >= f["compile_s"] + f["run_s"] > 0
        assert f["peak_rss_bytes"] >= f["rss_before_train_bytes"] > 0
        assert f["device_peak_bytes"] is None  # CPU: RSS is the memory figure
        assert set(f["final_success"]) == set(NAMES)
        assert all(0.0 <= v <= 1.0 for v in f["final_success"].values())

    cmd = data["command"]
    assert (cmd["sets"], cmd["trials"], cmd["backend"]) == (2, 20, "xla")
    parts = ("import_s", "compile_s", "run_s", "files_s", "exit_s")
    assert all(cmd[k] > 0 for k in parts)
    assert cmd["wall_s"] == pytest.approx(sum(cmd[k] for k in parts), abs=1e-3)
    assert cmd["run_s"] >= cmd["checkpoint_s"] > 0  # snapshots are taken inside the call
    assert f"+ files {cmd['files_s']:.2f} + exit" in stdout

    ir = data["kernel_ir"]
    assert set(ir) == set(DRAWS_LAYOUTS)
    for k in ir.values():
        assert (k["sets"], k["chunk"], k["block"], k["loops"]) == (2, 4, 64, 2)
        assert k["ops"] > 100 and k["trace_s"] > 0 and k["lower_s"] > 0
        assert 0 < k["step_loop"]["ops"] < k["ops"]
        assert 0 < k["step_loop"]["loads"] < k["loads"]
    assert ir["steps"]["loads"] == ir["lanes"]["loads"]
    assert f"step loop {ir['steps']['step_loop']['ops']} ops" in stdout


def test_kernel_triton_ir_counts_the_kernel_and_its_step_loop():
    """The kernel lowered for CUDA here is two loops (trials, steps; no unrolling, which would
    multiply the compile), with as many memory operations in either draws layout; the step
    loop is the innermost ``scf.for``, a part of the kernel."""
    from jaxattn.benchmarks.kernel import kernel_ttir, op_counts

    counts = {
        layout: op_counts(kernel_ttir(2, 4, CompileOptions(draws_layout=layout))["ttir"])
        for layout in DRAWS_LAYOUTS
    }
    steps, lanes = counts["steps"], counts["lanes"]
    assert steps["loops"] == lanes["loops"] == 2 and steps["ops"] > 100
    assert steps["loads"] == lanes["loads"] > 8
    assert steps["stores"] == lanes["stores"] >= 4
    for c in counts.values():
        assert 0 < c["step_loop"]["ops"] < c["ops"]
        assert c["step_loop"]["loads"] == steps["step_loop"]["loads"] > 0
        assert c["step_loop"]["stores"] == steps["step_loop"]["stores"]


def test_op_counts_takes_the_innermost_loop_with_its_nested_regions():
    ir = """module {
  tt.func @k(%arg0: !tt.ptr<f32> {tt.divisibility = 16 : i32}) {
    %0 = arith.constant 0 : i32
    %1 = scf.for %i = %0 to %0 step %0 iter_args(%a = %0) -> (i32)  : i32 {
      %2 = tt.load %arg0 : !tt.ptr<f32>
      %3 = scf.for %j = %0 to %0 step %0 iter_args(%b = %a) -> (i32)  : i32 {
        %4 = tt.load %arg0 : !tt.ptr<f32>
        %5 = scf.if %c -> (i32) {
          %6 = arith.addi %b, %b : i32
          scf.yield %6 : i32
        } else {
          scf.yield %b : i32
        }
        tt.store %arg0, %4 : !tt.ptr<f32>
        scf.yield %5 : i32
      }
      scf.yield %3 : i32
    }
    tt.return
  }
}"""
    from jaxattn.benchmarks.kernel import op_counts

    assert op_counts(ir) == {
        "ops": 12, "loads": 2, "stores": 1, "loops": 2,
        "step_loop": {"ops": 7, "loads": 1, "stores": 1},
    }  # fmt: skip


def test_options_are_compile_options_fields_and_no_benchmark_assigns_to_jaxattn():
    """``--option`` takes CompileOptions fields by their types; and no benchmark assigns to an
    attribute of a jaxattn module (choices are passed as options, never set as globals)."""
    from jaxattn.benchmarks.run import _option_fields

    got = _option_fields(["block=4", "draws_layout=lanes", "prefetch=false", "two_programs=1"])
    assert got == {"block": 4, "draws_layout": "lanes", "prefetch": False, "two_programs": True}
    with pytest.raises(SystemExit, match="the fields are block, draws_layout"):
        _option_fields(["blocks=4"])
    with pytest.raises(SystemExit, match="must be one of steps, lanes"):
        _option_fields(["draws_layout=rows"])
    for path in sorted((ROOT / "benchmarks").glob("*.py")):
        tree = ast.parse(path.read_text())
        names = _jaxattn_names(tree)
        for node in ast.walk(tree):
            if isinstance(node, ast.Assign | ast.AugAssign | ast.AnnAssign):
                targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            elif isinstance(node, ast.Call) and getattr(node.func, "id", None) == "setattr":
                targets = [ast.Attribute(value=node.args[0], attr="?", lineno=node.lineno)]
            else:
                continue
            for t in targets:
                owner = getattr(getattr(t, "value", None), "id", None)
                assert not (isinstance(t, ast.Attribute) and owner in names), (
                    f"{path.name}:{t.lineno} assigns {owner}.{t.attr}"
                )


def _jaxattn_names(tree) -> set[str]:
    """The names a module binds by importing jaxattn's modules or their contents (relative
    imports included: benchmarks is jaxattn.benchmarks)."""
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {(a.asname or a.name).split(".")[0] for a in node.names
                      if a.name.startswith("jaxattn")}  # fmt: skip
        elif isinstance(node, ast.ImportFrom) and (
            node.level or (node.module or "").startswith("jaxattn")
        ):
            names |= {a.asname or a.name for a in node.names}
    return names


# -- statistical agreement of the baselines with JAX ---------------------------------------------


def agreement(jax_s, jax_names, other_s, other_names) -> dict:
    """Per run name and half of the trials: the mean success over sets of JAX and of a
    baseline, the standard error of each (across sets), ``z = diff / sqrt(se_a^2 + se_b^2)``."""
    a_all, b_all = np.asarray(jax_s, np.float64), np.asarray(other_s, np.float64)
    trials, rows = a_all.shape[-1], []
    for window, part in (("first half", slice(0, trials // 2)),
                         ("second half", slice(trials // 2, trials))):  # fmt: skip
        for n in other_names:
            a = a_all[:, jax_names.index(n), part].mean(axis=1)
            b = b_all[:, other_names.index(n), part].mean(axis=1)
            se = math.hypot(*(x.std(ddof=1) / math.sqrt(len(x)) for x in (a, b)))
            z = (b.mean() - a.mean()) / se if se > 0 else (0.0 if a.mean() == b.mean() else 99)
            rows.append({"run": n, "window": window, "baseline": float(b.mean()), "z": float(z)})
    return {"rows": rows, "all_agree": all(abs(r["z"]) < Z_TOLERANCE for r in rows)}


SETS, TRIALS, PY_SETS = 40, 300, 6


@pytest.fixture(scope="module")
def jax_runs():
    from jaxattn.app.runs import train_capture

    cfg = CaptureExperiment(run=RunConfig(sets=SETS, trials=TRIALS, seed=3))
    res = train_capture(set_field(cfg, "checkpoint.trials", (TRIALS,)))
    return np.asarray(res.success[0]), res.run_names


@pytest.fixture(scope="module")
def numpy_runs():
    return nb.run(SETS, TRIALS, seed=4)


def _check(result):
    assert result["rows"], result
    bad = [r for r in result["rows"] if not abs(r["z"]) < Z_TOLERANCE]
    assert not bad, bad


def test_numpy_baseline_agrees_with_jax(jax_runs, numpy_runs):
    js, jn = jax_runs
    assert tuple(jn) == NAMES
    ns, nn, _ = numpy_runs
    assert ns.shape == (SETS, 5, TRIALS) and nn == NAMES
    result = agreement(js, jn, ns, nn)
    _check(result)
    # The references do not learn: at sigma^2 = 0.15 both catch about 14 % of agents (almost
    # equal), and the learners start near 4 % (optimistic, untrained tables).
    rates = {r["run"]: r["baseline"] for r in result["rows"] if r["window"] == "second half"}
    assert 0.11 < rates["reference1"] < 0.18 and 0.11 < rates["reference2"] < 0.18
    assert all(0.01 < rates[n] < 0.1 for n in ("sarsa1", "sarsa2", "proposed"))


def test_python_baseline_agrees_with_jax(jax_runs):
    js, jn = jax_runs
    ps, pn, _ = pb.run(PY_SETS, TRIALS, seed=5)
    assert np.asarray(ps).shape == (PY_SETS, 5, TRIALS) and pn == NAMES
    _check(agreement(js, jn, ps, pn))


def test_numba_baseline_agrees_with_numpy(numpy_runs):
    """The compiled loop computes what NumPy's does: every run name and both halves of the
    trials agree (|z| < 4 across sets, own random numbers), and a set's numbers are the same on
    one thread as on two (each set seeds the generator of the thread that runs it)."""
    cb = _numba_baseline()
    ns, nn, _ = numpy_runs
    cs, cn, _ = cb.run(SETS, TRIALS, seed=7, threads=2)
    assert cs.shape == (SETS, 5, TRIALS) and cs.dtype == np.bool_ and cn == NAMES
    _check(agreement(ns, nn, cs, cn))
    np.testing.assert_array_equal(cb.run(SETS, TRIALS, seed=7, threads=1)[0], cs)


def test_numba_references_catch_at_numpys_rate():
    """The references, which do not learn, catch at the rate NumPy's references give over
    200,000 agents of its own (about 14 % at sigma^2 = 0.15): 60,000 trials of each within
    4 binomial standard errors (every trial meets a new agent)."""
    cb = _numba_baseline()
    cfg = CaptureExperiment()
    g, n = nb.Geometry(cfg), 200_000
    p, u, _ = nb.agent_paths(np.random.default_rng(8), n, g, cfg)
    want = nb._references(p, u, g, cfg).mean(axis=0)  # [2]
    cs, names, _ = cb.run(200, 300, learners=(), seed=9)
    assert names == ("reference1", "reference2") and cs.shape == (200, 2, 300)
    got = cs.mean(axis=(0, 2))
    se = np.sqrt(want * (1 - want) / n + got * (1 - got) / cs[:, 0].size)
    assert np.all(np.abs(got - want) < Z_TOLERANCE * se), (got, want, se)
    assert np.all((0.12 < want) & (want < 0.16))


def test_agreement_detects_a_different_task(jax_runs):
    """The check has power: a baseline of a different task (sigma^2 = 0.0225, where reference 2
    catches far more often) fails it."""
    js, jn = jax_runs
    cfg = set_field(CaptureExperiment(), "task.sigma2", 0.0225)
    ns, nn, _ = nb.run(SETS, TRIALS, cfg=cfg, seed=6)
    result = agreement(js, jn, ns, nn)
    assert not result["all_agree"]
    z = {(r["run"], r["window"]): r["z"] for r in result["rows"]}
    assert z[("reference2", "first half")] > 3 * Z_TOLERANCE


@pytest.mark.parametrize("baseline", ["numpy", "python", "numba"])
def test_baseline_updates_by_hand(baseline):
    """One trial of one ``proposed`` run with epsilon = 1, alpha = 0.5, gamma = 0.5. From zero
    tables every non-terminal TD error is gamma*b - b = -0.0035 and the terminal one r - b; each
    of the 25 steps is in its own dy cell, so each table holds 24 entries 0.5 * -0.0035 and one
    0.5 * (r - 0.007), and both layers got the same shared increments."""
    cfg = set_field(CaptureExperiment(), "learner.epsilon", 1.0)
    cfg = set_field(cfg, "learner.alpha", (0.5, 0.5))
    cfg = set_field(cfg, "learner.gamma", 0.5)
    tables = []
    if baseline in ("numpy", "numba"):
        mod = nb if baseline == "numpy" else _numba_baseline()
        s, _, _ = mod.run(1, 1, learners=("proposed",), references=False, cfg=cfg, tables=tables)
        caught = bool(s[0, 0, 0])
    else:
        caught = pb.run_one("proposed", 1, cfg=cfg, tables=tables)[0]
    r = 1.0 if caught else -1.0
    expected = sorted([0.5 * (0.5 * 0.007 - 0.007)] * 24 + [0.5 * (r - 0.007)])
    for q in tables:
        q = np.asarray(q, np.float64).ravel()
        np.testing.assert_allclose(sorted(q[q != 0]), expected, rtol=1e-5)


def _numba_baseline():
    """The Numba baseline, compiled (once a process), or the test skipped without numba."""
    pytest.importorskip("numba")
    from jaxattn.benchmarks import numba_baseline as cb

    return cb


def test_a_caught_error_keeps_its_head_and_a_stderr_its_tail():
    from jaxattn.benchmarks import ERROR_CHARS, error_text, stderr_tail

    msg = "cause " + "x" * (3 * ERROR_CHARS)
    text = error_text(RuntimeError(msg))
    assert len(text) == ERROR_CHARS
    assert text.startswith("RuntimeError: cause xx")
    tail = stderr_tail("Traceback\n" + "y" * (3 * ERROR_CHARS) + "\nValueError: the end\n\n")
    assert len(tail) == ERROR_CHARS
    assert tail.endswith("ValueError: the end")
    assert error_text(ValueError("short")) == "ValueError: short"

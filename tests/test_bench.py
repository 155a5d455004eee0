"""The benchmark suite: the shape of bench.json, and the baselines' statistical agreement with JAX.

Speed is never asserted here (the machine is shared); what is asserted is that the suite writes
every section with the right types, and that the NumPy and Python baselines compute the same
thing as the JAX trainer (their success rates agree within stated error), so the ratios in
BENCHMARKS.md compare equal work.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxattn.benchmarks import numpy_baseline as nb
from jaxattn.benchmarks import python_baseline as pb
from jaxattn.benchmarks.run import Z_TOLERANCE, agreement
from jaxattn.config import CaptureExperiment, set_field

ROOT = Path(__file__).resolve().parent.parent
NAMES = ("sarsa1", "sarsa2", "proposed", "reference1", "reference2")


@pytest.fixture(scope="module")
def bench_json(tmp_path_factory):
    """A tiny run of ``jaxattn bench --quick`` on two CPU devices, in a fresh process."""
    out = tmp_path_factory.mktemp("bench")
    env = dict(os.environ)
    env.update(
        JAX_PLATFORMS="cpu",
        XLA_FLAGS="--xla_force_host_platform_device_count=2",
        PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")])),
    )
    cmd = [
        sys.executable, "-m", "jaxattn.benchmarks.run", "--quick", "--out", str(out),
        "--runs", "1,30", "--single-device-runs", "30", "--repeats", "2",
        "--target-steps", "2e4", "--fig3", "6,40", "--agree", "6,40,2",
        "--numpy", "30", "--numpy-trials", "4", "--python-trials", "4", "--arena", "0",
        "--backends", "xla,pallas", "--pallas-runs", "30", "--command", "2,20", "--same", "2,20",
    ]  # fmt: skip
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads((out / "bench.json").read_text()), p.stdout, out


def test_bench_json_shape(bench_json):
    data, stdout, out = bench_json
    assert data["schema"] == 1 and data["quick"] is True
    assert {"machine", "versions", "settings", "capture", "baselines", "ratios", "agreement",
            "arena", "goals", "load_before", "load_after", "date"} <= set(data)  # fmt: skip
    assert data["machine"]["backend"] == "cpu" and data["machine"]["devices"] == 2
    assert set(data["versions"]) >= {"jax", "jaxlib", "numpy", "python", "jaxattn"}

    scaling = data["capture"]["scaling"]
    assert [(r["backend"], r["runs"]) for r in scaling] == [("xla", 1), ("xla", 30), ("pallas", 30)]
    assert [r["devices"] for r in scaling] == [1, 2, 2]  # one set cannot be split; 10 sets are
    for r in scaling + data["capture"]["single_device"]:
        assert r["steps_per_s"] > 0 and r["compile_s"] > 0 and r["run_s"] > 0
        assert len(r["run_s_all"]) == 2
        assert r["learner_steps_per_call"] == r["runs"] * r["chunk_trials"] * 25
        assert r["steps_per_s"] == pytest.approx(r["learner_steps_per_call"] / r["run_s"])
        assert r["us_per_dependent_step"] == pytest.approx(
            1e6 * r["run_s"] / (r["chunk_trials"] * 25)
        )
        assert 0.0 <= r["success_rate"] <= 1.0
    assert [(r["runs"], r["devices"]) for r in data["capture"]["single_device"]] == [(30, 1)]

    assert [f["requested"] for f in data["capture"]["fig3"]] == ["xla", "pallas"]
    assert [f["backend"] for f in data["capture"]["fig3"]] == ["xla", "pallas"]  # what ran
    fig3 = data["capture"]["fig3"][0]
    assert (fig3["sets"], fig3["trials"], fig3["learners"], fig3["references"]) == (6, 40, 3, 2)
    assert fig3["wall_s"] >= fig3["compile_s"] + fig3["run_s"] > 0
    assert fig3["peak_rss_bytes"] >= fig3["rss_before_train_bytes"] > 0
    assert fig3["device_peak_bytes"] is None  # CPU: RSS is the memory figure
    assert set(fig3["final_success"]) == set(NAMES)

    (npr,) = data["baselines"]["numpy"]
    assert (npr["runs"], npr["sets"], npr["trials"]) == (30, 10, 4)
    assert npr["learner_steps"] == 30 * 4 * 25 and npr["steps_per_s"] > 0
    py = data["baselines"]["python"]
    assert py["runs"] == 1 and py["learner_steps"] == 3 * 4 * 25 and py["steps_per_s"] > 0
    assert data["ratios"]["jax_1_run / python_1_run"] > 0
    assert data["ratios"]["jax_300_runs / numpy_300_runs"] is None  # 300 runs not timed here

    for label in ("numpy", "python"):
        a = data["agreement"][label]
        assert a["trials"] == 40 and a["z_tolerance"] == Z_TOLERANCE
        assert len(a["rows"]) == 2 * len(NAMES)  # two trial windows per run name
    assert data["arena"] == {"skipped": "no worlds asked for"}

    cmd = data["command"]
    assert (cmd["sets"], cmd["trials"], cmd["backend"]) == (2, 20, "xla")
    assert cmd["wall_s"] > cmd["import_s"] > 0 and cmd["compile_s"] > 0 and cmd["run_s"] > 0
    assert cmd["run_s"] >= cmd["checkpoint_s"] > 0  # snapshots are written inside the call
    assert cmd["rest_s"] == pytest.approx(
        cmd["wall_s"] - cmd["import_s"] - cmd["compile_s"] - cmd["run_s"]
    )
    same = data["same"]
    assert (same["sets"], same["trials"], same["trials_total"]) == (2, 20, 1 * 2 * 5 * 20)
    assert same["trials_differ"] == 0 and same["tables_bit_equal"] == [True, True]
    ops = data["ops"]  # interpreted on a CPU: XLA's own operations on both sides
    assert (ops["n"], ops["interpret"], ops["sqrt_precise_lowered"]) == (1024, True, False)
    assert ops["sqrt_differ"] == ops["div_differ"] == ops["floor_int_differ"] == 0
    assert ops["sqrt_precise_differ"] == 0
    assert ops["sigma2_sqrt_differ"] == ops["sigma2_sqrt_precise_differ"] == []

    goals = {g["goal"]: g for g in data["goals"]}
    fig3_goal = goals["Paper-scale Fig. 3 train call on the 2-core CPU, xla path, compile included"]
    assert fig3_goal["measured"] == pytest.approx(fig3["wall_s"])
    assert "not paper scale" in fig3_goal["note"] and fig3_goal["met"] is None
    cmd_goal = goals[
        "Paper-scale Fig. 3, the whole command on the 2-core CPU (cold process to exit)"
    ]
    assert cmd_goal["measured"] == pytest.approx(cmd["wall_s"]) and cmd_goal["met"] is None
    assert goals["Learner steps/s at 300 runs, JAX / NumPy (CPU)"]["met"] is None

    assert (out / "bench.txt").read_text().strip() in stdout
    assert "Capture learner throughput" in stdout
    assert (
        "kernel float operations vs XLA (1,024 inputs, bits): sqrt 0 (sqrt.rn 0), division 0, "
        "floor to int 0 differ; sigma2 whose sqrt differs: none (sqrt.rn: none)" in stdout
    )


# -- statistical agreement of the baselines with JAX ---------------------------------------------

SETS, TRIALS, PY_SETS = 40, 300, 6


@pytest.fixture(scope="module")
def jax_runs():
    from jaxattn.benchmarks.capture import jax_success

    return jax_success(SETS, TRIALS, seed=3)


def _check(result):
    assert result["rows"], result
    bad = [r for r in result["rows"] if not abs(r["z"]) < Z_TOLERANCE]
    assert not bad, bad


def test_numpy_baseline_agrees_with_jax(jax_runs):
    js, jn = jax_runs
    assert tuple(jn) == NAMES
    ns, nn, _ = nb.run(SETS, TRIALS, seed=4)
    assert ns.shape == (SETS, 5, TRIALS) and nn == NAMES
    result = agreement(js, jn, ns, nn, "numpy")
    _check(result)
    # The references do not learn: at sigma^2 = 0.15 both catch about 14 % of agents (SPEC §2:
    # almost equal), and the learners start near 4 % (optimistic, untrained tables).
    rates = {r["run"]: r["numpy"] for r in result["rows"] if r["window"] == "second half"}
    assert 0.11 < rates["reference1"] < 0.18 and 0.11 < rates["reference2"] < 0.18
    assert all(0.01 < rates[n] < 0.1 for n in ("sarsa1", "sarsa2", "proposed"))


def test_python_baseline_agrees_with_jax(jax_runs):
    js, jn = jax_runs
    ps, pn, _ = pb.run(PY_SETS, TRIALS, seed=5)
    assert np.asarray(ps).shape == (PY_SETS, 5, TRIALS) and pn == NAMES
    _check(agreement(js, jn, np.asarray(ps), pn, "python"))


def test_agreement_detects_a_different_task(jax_runs):
    """The check has power: a baseline of a different task (sigma^2 = 0.0225, where reference 2
    catches far more often) fails it."""
    js, jn = jax_runs
    cfg = set_field(CaptureExperiment(), "task.sigma2", 0.0225)
    ns, nn, _ = nb.run(SETS, TRIALS, cfg=cfg, seed=6)
    result = agreement(js, jn, ns, nn, "numpy")
    assert not result["all_agree"]
    z = {(r["run"], r["window"]): r["z"] for r in result["rows"]}
    assert z[("reference2", "first half")] > 3 * Z_TOLERANCE


@pytest.mark.parametrize("baseline", ["numpy", "python"])
def test_baseline_updates_by_hand(baseline):
    """One trial of one ``proposed`` run with epsilon = 1, alpha = 0.5, gamma = 0.5. From zero
    tables every non-terminal TD error is gamma*b - b = -0.0035 and the terminal one r - b; each
    of the 25 steps is in its own dy cell, so each table holds 24 entries 0.5 * -0.0035 and one
    0.5 * (r - 0.007), and both layers got the same shared increments (SPEC §1)."""
    cfg = set_field(CaptureExperiment(), "learner.epsilon", 1.0)
    cfg = set_field(cfg, "learner.alpha", (0.5, 0.5))
    cfg = set_field(cfg, "learner.gamma", 0.5)
    tables = []
    if baseline == "numpy":
        s, _, _ = nb.run(1, 1, learners=("proposed",), references=False, cfg=cfg, tables=tables)
        caught = bool(s[0, 0, 0])
    else:
        caught = pb.run_one("proposed", 1, cfg=cfg, tables=tables)[0]
    r = 1.0 if caught else -1.0
    expected = sorted([0.5 * (0.5 * 0.007 - 0.007)] * 24 + [0.5 * (r - 0.007)])
    for q in tables:
        q = np.asarray(q, np.float64).ravel()
        np.testing.assert_allclose(sorted(q[q != 0]), expected, rtol=1e-5)


def test_timeline_phases_from_marks():
    """The timeline's phases, from hand-made marks: a name called twice adds up, gaps are
    measured from one name's end to another's start, and compiles on two threads at once count
    from the first start to the last end."""
    from jaxattn.benchmarks.timeline import phases

    marks = [
        (1.0, "imports done"),
        (1.25, "backend init start"),
        (1.375, "backend init end"),
        (1.5, "build_configs start"),
        (1.75, "build_configs end"),
        (2.0, "build_configs start"),
        (2.125, "build_configs end"),
        (2.5, "sharded_chunk_fn start"),
        (2.625, "sharded_chunk_fn end"),
        (3.5, "compile start"),
        (5.75, "compile end"),
        (15.0, "train_capture end"),
        (15.5, "fig3 start"),
        (16.25, "fig3 end"),
        (17.0, "main returned"),
    ]
    got = phases(marks, exit_s=0.5)
    assert got == {
        "imports": 1.0,
        "backend init (devices; on a GPU, the CUDA context)": 0.125,
        "build params": 0.375,
        "trace and lower (from the mesh to the first compile)": 0.875,
        "compile (first start to last end)": 2.25,
        "training (chunks, snapshots)": 9.25,
        "fig3.png": 0.75,
        "main returned": 17.0,
        "exit": 0.5,
    }
    # the fused chunk as two programs: the kernel compiles on a thread from 2.75 s to 6 s while
    # the draws are lowered, then compiled from 3.5 to 5.75 s
    two = [(t, n.replace("sharded_chunk_fn", "sharded_programs")) for t, n in marks]
    two[9:9] = [(2.75, "compile (thread) start")]
    two[12:12] = [(6.0, "compile (thread) end")]
    got_two = phases(two, exit_s=0.5)
    assert got_two.pop("  of which on a thread (the fused chunk's kernel)") == 3.25
    assert got_two == {**got, "trace and lower (from the mesh to the first compile)": 0.125,
                       "compile (first start to last end)": 3.25,
                       "training (chunks, snapshots)": 9.0}  # fmt: skip


def test_choose_kernel_applies_the_stated_criterion(tmp_path):
    """The kernel's default changes only for a shorter median train call that keeps the
    throughput targets; the winner is written into a copy of the source."""
    from jaxattn.benchmarks import choose_kernel as ck

    def call(variant, *returned):
        return [{"variant": variant, "marks": [["returned", t]]} for t in returned]

    def tput(layout, block, at_30k, at_1m):
        kernel = {} if layout == "steps" else {"draws_layout": layout}
        row = {"block": block, "kernel": kernel}
        return [{**row, "runs": 30_000, "steps_per_s": at_30k},
                {**row, "runs": 999_999, "steps_per_s": at_1m}]  # fmt: skip

    rows = (call("call", 1.6, 1.5, 1.7) + call("call_block_4", 1.4, 1.45)
            + call("call_lanes", 1.2, 1.3, 1.25) + call("call_lanes_block_4", 1.0))  # fmt: skip
    kern = (tput("steps", 128, 6e9, 4.1e9) + tput("steps", 4, 6e9, 4.2e9)
            + tput("lanes", 128, 6e9, 4.1e9) + tput("lanes", 4, 6e9, 3.9e9))  # fmt: skip
    kern.append({"runs": 30_000, "block": 128, "kernel": {"prefetch": False}, "steps_per_s": 1.0})
    o1 = {"block": 4, "kernel": {}, "compiler_options": {"xla_backend_optimization_level": 1}}
    kern += [{**o1, "runs": n, "steps_per_s": 1.0} for n in (30_000, 999_999)]
    kern = kern[-2:] + kern[:-2]  # rows of other compiler options, found first, never count
    out = ck.choose(rows, kern)
    # lanes with 4 runs per program has the shortest call but 999,999 runs fall under 4e9
    assert out["chosen"] == ["lanes", 128]
    by = {(c["layout"], c["block"]): c for c in out["candidates"]}
    assert by[("steps", 128)]["train_call_s"] == 1.6  # the median of three
    assert not by[("lanes", 4)]["keeps_throughput"] and by[("lanes", 4)]["shorter_than_default"]
    assert by[("steps", 4)]["steps_per_s"] == {30_000: 6e9, 999_999: 4.2e9}  # not the -O1 rows
    # a candidate never measured at 30,000 runs cannot win; slower candidates neither
    assert ck.choose(rows, tput("steps", 128, 6e9, 4.1e9))["chosen"] == ["steps", 128]
    assert ck.choose(call("call", 1.0) + call("call_lanes", 1.2), kern)["chosen"] == ["steps", 128]
    src = tmp_path / "chunk_pallas.py"
    src.write_text('x = 1\nBLOCK = 128  # runs\nDRAWS_LAYOUT = "steps"\n')
    ck.apply("lanes", 4, src)
    assert src.read_text() == 'x = 1\nBLOCK = 4  # runs\nDRAWS_LAYOUT = "lanes"\n'
    # a call cut off before both steps' JSON was written: one line, the default stays
    with pytest.raises(SystemExit, match="train_call.json or .*kernel.json; the default stays"):
        ck.main(["--results", str(tmp_path), "--apply"])


def test_train_call_profile_summary_times_events_from_the_call(tmp_path):
    """call_profile's summary: the annotated call starts at 0, XLA's compile of a program inside
    it is found with its count, and each event's window lies inside the call's."""
    import jax
    import jax.numpy as jnp

    from jaxattn.benchmarks.train_call import profile_summary

    x = jax.block_until_ready(jnp.ones(8))  # made (and any program it takes) before the trace
    options = jax.profiler.ProfileOptions()
    options.python_tracer_level = 0
    jax.profiler.start_trace(str(tmp_path), profiler_options=options)
    with jax.profiler.TraceAnnotation("the call"):
        for k in (1.375, 2.625):  # two programs, two compiles, and nothing else compiled
            jax.jit(lambda x, k=k: jnp.sin(x) * k).lower(x).compile()
    jax.profiler.stop_trace()
    (path,) = tmp_path.glob("**/*.xplane.pb")
    out = profile_summary(path, "the call", top=500)
    by = {e["name"]: e for e in out["host"]}
    call = by["the call"]
    assert call["count"] == 1 and call["first_s"] == 0.0
    compiles = by["backend_compile_and_load"]
    assert compiles["count"] == 2
    assert 0.0 <= compiles["first_s"] <= compiles["last_end_s"] <= call["last_end_s"]
    assert 0.0 < compiles["total_s"] <= call["total_s"]
    assert out["device"] == [] or all("name" in e for e in out["device"])


def test_ops_agree_counts_differing_bits():
    """The GPU bench's check of the kernel's float operations against XLA's counts the elements
    whose bits differ and names the sigma2 values whose square root does: here the kernel's
    square root is one ulp up wherever x < 0.05, and its division XLA's own."""
    import jax
    import jax.numpy as jnp

    from jaxattn.benchmarks.kernel import _ops, ops_agree

    def ulp_up_below(x, y):
        root, div, floor_int = _ops(x, y)
        bits = jax.lax.bitcast_convert_type(root, jnp.int32) + (x < 0.05).astype(jnp.int32)
        return jax.lax.bitcast_convert_type(bits, jnp.float32), div, floor_int

    got = ops_agree(1 << 12, interpret=True, kernel_ops=ulp_up_below)
    assert got["n"] == 4096 and got["div_differ"] == got["floor_int_differ"] == 0
    assert 0 < got["sqrt_differ"] < 4096  # x is log-uniform on (e^-12, e^12)
    assert got["sigma2_sqrt_differ"] == got["sigma2_sqrt_precise_differ"] == [0.01, 0.0225]
    assert got["sqrt_precise_differ"] == got["sqrt_differ"]  # interpreted: no Triton lowering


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

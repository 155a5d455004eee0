"""``jaxattn bench [--quick] [--out DIR]``: the throughput suite; writes ``DIR/bench.json`` and
prints a table.

Sections (all in one process, one machine, one run):
  * capture scaling: learner steps/s of the library's compiled chunk at 1, 30, 300, ...
    parallel runs, for each chunk backend (``xla``; ``pallas``, the fused kernel, by default on
    a GPU), on every local device (sets spread with ``shard_map``, as the CLI does) and, on the
    CPU, on one device; compile time apart, median of repeats;
  * baselines: NumPy vectorised over runs (:mod:`benchmarks.numpy_baseline`) and a plain Python
    loop over one run (:mod:`benchmarks.python_baseline`), with the ratios;
  * agreement: success rates of both baselines against ``train_capture`` (same config, their own
    random numbers), z-scores with the stated tolerance, so the ratios compare equal work;
  * paper-scale Fig. 3 (100 sets x 3 learners x 20,000 trials, references included): wall time of
    ``train_capture`` compile included, and its peak memory, in a fresh subprocess, per backend;
  * the whole command: ``jaxattn reproduce capture`` at paper scale from a cold process to its
    exit (import, compile, snapshots, train-state saves, figures), with its own time split;
  * same numbers: both backends on one config and seed, how many trials' successes differ;
  * arena (``benchmarks/arena.py``, when it exists): physics and primitive steps/s, in a
    subprocess with a time limit (MJX rollouts have hung on the CPU, see PERFORMANCE.md);
  * goals: each goal of the benchmark issue with its measured figure.

``--quick`` keeps every section but shrinks it (under two minutes on the 2-core CPU); the
``--runs``, ``--fig3``, ``--agree`` ... options shrink it further (the tests use them).
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jaxattn

from . import error_text, stderr_tail

ROOT = Path(jaxattn.__file__).resolve().parents[1]  # holds jaxattn: a checkout or site-packages
SCHEMA = 1
CPU_RUNS = (1, 30, 300, 3_000, 30_000)
GPU_RUNS = CPU_RUNS + (300_000, 1_000_000)
QUICK_RUNS = (1, 30, 300, 3_000)
Z_TOLERANCE = 4.0  # |z| below this is agreement (two-sided; 6e-5 false-alarm rate per test)


def _use_all_cores() -> None:
    """As ``jaxattn.cli``: every CPU core a JAX device; must run before jax is imported."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n or 1}".strip()


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="jaxattn bench", description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="every section, shrunk (< 2 min on CPU)")
    p.add_argument("--out", type=Path, default=Path("results/bench"))
    p.add_argument("--runs", type=_ints, help="parallel runs to time, e.g. 1,30,300")
    p.add_argument("--single-device-runs", type=_ints, help="runs to time on one device (CPU)")
    p.add_argument("--repeats", type=int, help="timed calls per size (median reported)")
    p.add_argument("--target-steps", type=float, help="learner steps per timed call")
    p.add_argument("--fig3", type=_ints, metavar="SETS,TRIALS", help="Fig. 3 size (0,0: skip)")
    p.add_argument("--agree", type=_ints, metavar="SETS,TRIALS,PY_SETS", help="agreement size")
    p.add_argument("--numpy", type=_ints, metavar="RUNS,...", help="NumPy baseline runs")
    p.add_argument("--numpy-trials", type=int, help="trials per NumPy timing")
    p.add_argument("--python-trials", type=int, help="trials per learner of the Python timing")
    p.add_argument("--arena", type=_ints, metavar="W,...", help="arena worlds (0: skip)")
    p.add_argument("--arena-timeout", type=float, default=300.0)
    p.add_argument("--profile", type=_ints, metavar="RUNS,TRIALS", help="profile one chunk")
    p.add_argument("--backends", help="chunk backends to time: xla,pallas (default: xla on a "
                   "CPU, both on a GPU; pallas on a CPU is the interpreted kernel)")  # fmt: skip
    p.add_argument("--pallas-runs", type=_ints, help="run counts of the pallas scaling")
    p.add_argument("--command", type=_ints, metavar="SETS,TRIALS",
                   help="time the whole reproduce capture command (0,0: skip)")  # fmt: skip
    p.add_argument("--same", type=_ints, metavar="SETS,TRIALS",
                   help="both backends on one seed: differing successes (0,0: skip)")  # fmt: skip
    return p


def _ints(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(float(x)) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated integers") from None


def _settings(args, backend: str) -> dict:
    gpu = backend != "cpu"
    q = args.quick
    s = {
        "runs": QUICK_RUNS if q else (GPU_RUNS if gpu else CPU_RUNS),
        "single_device_runs": () if gpu else ((300,) if q else CPU_RUNS),
        "repeats": 3 if q else 5,
        "target_steps": (2e8 if gpu else (5e5 if q else 2e6)),
        "fig3": (100, 1_000) if q else (100, 20_000),
        "agree": (40, 300, 6) if q else (60, 2_000, 6),
        "numpy": (300,) if q else (30, 300, 3_000),
        "numpy_trials": 60 if q else 300,
        "python_trials": 100 if q else 1_000,
        "arena": ((64,) if q else ((4_096, 16_384) if gpu else (1, 64, 1_024))),
        "backends": ("xla", "pallas") if gpu else ("xla",),
        "pallas_runs": (300, 30_000) if q else (300, 3_000, 30_000, 300_000, 999_999),
        "command": (100, 1_000) if q else (100, 20_000),
        "same": ((20, 500) if q else (100, 20_000)) if gpu else ((2, 60) if q else (4, 300)),
    }
    if args.backends:
        s["backends"] = tuple(b for b in args.backends.split(",") if b)
        if any(b not in ("xla", "pallas") for b in s["backends"]):
            raise SystemExit("--backends takes xla and/or pallas")
    for key in s:
        v = getattr(args, key, None)
        if v is not None and key != "backends":
            s[key] = v
    if s["fig3"] and len(s["fig3"]) != 2:
        raise SystemExit("--fig3 takes SETS,TRIALS")
    if s["agree"] and len(s["agree"]) != 3:
        raise SystemExit("--agree takes SETS,TRIALS,PY_SETS")
    s["fig3"] = tuple(s["fig3"]) if s["fig3"] and all(s["fig3"]) else ()
    s["agree"] = tuple(s["agree"]) if s["agree"] and all(s["agree"][:2]) else ()
    s["arena"] = tuple(w for w in s["arena"] if w > 0)
    s["command"] = tuple(s["command"]) if s["command"] and all(s["command"]) else ()
    s["same"] = tuple(s["same"]) if s["same"] and all(s["same"]) else ()
    s["pallas_runs"] = tuple(r for r in s["pallas_runs"] if r > 0)
    s["numpy"] = tuple(r for r in s["numpy"] if r > 0)
    s["runs"] = tuple(r for r in s["runs"] if r > 0)
    s["single_device_runs"] = tuple(r for r in s["single_device_runs"] if r > 0)
    return s


def _machine(jax) -> dict:
    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                mem = int(line.split()[1]) * 1024
    except OSError:
        pass
    devices = jax.local_devices()
    return {
        "hostname": platform.node(),
        "platform": platform.platform(),
        "cpu": cpu,
        "cpu_cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "memory_bytes": mem,
        "backend": jax.default_backend(),
        "device_kind": devices[0].device_kind,
        "devices": len(devices),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


# -- statistics --------------------------------------------------------------------------------


def _set_means(success, names, window) -> dict:
    """name -> per-set mean success over trials ``window`` (a slice)."""
    import numpy as np

    s = np.asarray(success, dtype=np.float64)  # [sets, runs, trials]
    return {n: s[:, i, window].mean(axis=1) for i, n in enumerate(names)}


def agreement(jax_s, jax_names, other_s, other_names, label: str) -> dict:
    """Per run name and trial window: mean success over sets of JAX and of a baseline, the
    standard error of each (across sets), and ``z = diff / sqrt(se_a^2 + se_b^2)``."""
    import numpy as np

    trials = np.asarray(jax_s).shape[-1]
    half = trials // 2
    rows = []
    for wname, window in (("first half", slice(0, half)), ("second half", slice(half, trials))):
        a = _set_means(jax_s, jax_names, window)
        b = _set_means(other_s, other_names, window)
        for n in other_names:
            ma, mb = float(a[n].mean()), float(b[n].mean())
            sa = float(a[n].std(ddof=1) / math.sqrt(len(a[n])))
            sb = float(b[n].std(ddof=1) / math.sqrt(len(b[n])))
            se = math.sqrt(sa**2 + sb**2)
            z = (mb - ma) / se if se > 0 else (0.0 if ma == mb else math.inf)
            rows.append(
                {
                    "run": n,
                    "window": wname,
                    "jax": ma,
                    "jax_se": sa,
                    label: mb,
                    f"{label}_se": sb,
                    "z": z,
                    "agree": abs(z) < Z_TOLERANCE,
                }
            )
    return {
        "baseline": label,
        "sets_jax": int(np.asarray(jax_s).shape[0]),
        "sets_baseline": int(np.asarray(other_s).shape[0]),
        "trials": int(trials),
        "z_tolerance": Z_TOLERANCE,
        "rows": rows,
        "all_agree": all(r["agree"] for r in rows),
    }


# -- sections ----------------------------------------------------------------------------------


def _scaling(jax, bc, runs, devices, s, log, backend="xla") -> list[dict]:
    out = []
    for r in runs:
        try:
            row = bc.throughput(r, devices, target_steps=s["target_steps"], repeats=s["repeats"],
                                backend=backend)  # fmt: skip
        except Exception as err:  # an OOM at the largest sizes is a result, not a crash
            row = {
                "runs": r,
                "backend": backend,
                "error": error_text(err),
            }
        out.append(row)
        log(_scaling_line(row))
    return out


def _scaling_line(r: dict) -> str:
    if "error" in r:
        return f"  runs {r['runs']:>9,}: {r['error'][:120]}"
    return (
        f"  {r['backend']:<6} runs {r['runs']:>9,} dev {r['devices']} "
        f"chunk {r['chunk_trials']:>4}: "
        f"{r['steps_per_s']:>14,.0f} steps/s  {r['us_per_dependent_step']:>9.1f} us/step  "
        f"compile {r['compile_s']:5.1f} s"
    )


def _arena(worlds, quick: bool, timeout: float) -> dict:
    if not Path(__file__).with_name("arena.py").exists():
        return {"skipped": "benchmarks/arena.py does not exist yet"}
    if not worlds:
        return {"skipped": "no worlds asked for"}
    code = (
        "import json, sys; from jaxattn.benchmarks import arena; "
        f"r = arena.run(worlds={tuple(worlds)!r}, quick={quick!r}); "
        "print(json.dumps({str(k): v for k, v in r.items()}))"
    )
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    t0 = time.perf_counter()
    try:
        p = subprocess.run(
            [sys.executable, "-c", code],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout,
            check=False,
        )
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout:.0f} s (worlds {list(worlds)})"}
    if p.returncode != 0:
        return {"error": stderr_tail(p.stderr)}
    return {
        "worlds": json.loads(p.stdout.strip().splitlines()[-1]),
        "wall_s": time.perf_counter() - t0,
    }


def _goals(result: dict, gpu: bool) -> list[dict]:
    goals = []

    def goal(name, target, measured, unit, better, note=""):
        met = (
            None
            if measured is None
            else (measured <= target if better == "<=" else measured >= target)
        )
        goals.append(
            {"goal": name, "target": f"{better} {target:g} {unit}", "measured": measured,
             "unit": unit, "met": met, "note": note}
        )  # fmt: skip

    def paper_scale(row) -> str:
        if row is None:
            return "not run"
        if "wall_s" not in row:
            return row.get("error", "not run")[:200]
        if (row.get("sets"), row.get("trials")) != (100, 20_000):
            return f"not paper scale ({row['sets']} sets x {row['trials']} trials): not judged"
        return ""

    where = "one GPU" if gpu else "the 2-core CPU"
    cmd = result.get("command")
    note = paper_scale(cmd)
    goal(f"Paper-scale Fig. 3, the whole command on {where} (cold process to exit)",
         5 if gpu else 20, (cmd or {}).get("wall_s"), "s", "<=", note)  # fmt: skip
    if note:
        goals[-1]["met"] = None
    fig3 = {r.get("requested"): r for r in result["capture"].get("fig3") or []}
    for b, target in (("pallas", 1), ("xla", 5)) if gpu else (("xla", 20),):
        row = fig3.get(b)
        note = paper_scale(row)
        goal(f"Paper-scale Fig. 3 train call on {where}, {b} path, compile included", target,
             (row or {}).get("wall_s"), "s", "<=", note)  # fmt: skip
        if note:
            goals[-1]["met"] = None
    scaling = result["capture"]["scaling"]
    np300 = _rate(result["baselines"]["numpy"], 300)
    jax300 = _best(scaling, 300)
    ratio = jax300 / np300 if jax300 and np300 else None
    if gpu:
        goal("GPU learner steps/s at 30,000 runs, pallas path", 5e9,
             _rate(scaling, 30_000, "pallas"), "steps/s", ">=")  # fmt: skip
        big = [
            r["steps_per_s"]
            for r in scaling
            if r.get("runs", 0) >= 999_999 and r.get("backend") == "pallas" and "steps_per_s" in r
        ]
        goal("GPU learner steps/s at >= 1 M runs, pallas path", 4e9, max(big, default=None),
             "steps/s", ">=", "999,999 runs = 333,333 sets x 3 learners")  # fmt: skip
        goal("GPU learner steps/s at 300 runs (best path) / NumPy (this host's CPU) at 300 runs",
             1000, ratio, "x", ">=", "NumPy on the 2-core CPU: BENCHMARKS.md")  # fmt: skip
        arena = result.get("arena", {}).get("worlds") or {}
        rates = [v.get("physics_steps_per_s") for k, v in arena.items() if int(k) >= 4096]
        rates = [x for x in rates if x is not None]
        goal("Arena physics steps/s on one GPU at >= 4,096 worlds", 1e7,
             max(rates) if rates else None, "steps/s", ">=")  # fmt: skip
    else:
        goal("Learner steps/s at 300 runs, JAX / NumPy (CPU)", 30, ratio, "x", ">=")
    same = result.get("same")
    if same and "error" not in same:
        size = f"{same['sets']} sets x {same['trials']} trials, one seed"
        goal(f"Trials whose success differs between the xla and pallas paths ({size})",
             0, same["trials_differ"], "trials", "<=",
             "CPU: the interpreted kernel; GPU: two compilers' rounding")  # fmt: skip
    return goals


def _rate(rows, runs, backend: str | None = None) -> float | None:
    for r in rows:
        if r.get("runs") == runs and "steps_per_s" in r and backend in (None, r.get("backend")):
            return r["steps_per_s"]
    return None


def _best(rows, runs) -> float | None:
    """The fastest backend's steps/s at ``runs``."""
    rates = [r["steps_per_s"] for r in rows if r.get("runs") == runs and "steps_per_s" in r]
    return max(rates, default=None)


# -- table -------------------------------------------------------------------------------------


def table(result: dict) -> str:
    m = result["machine"]
    lines = [
        f"jaxattn bench{' --quick' if result['quick'] else ''}  {result['date']}",
        f"machine: {m['cpu']} x {m['cpu_cores']} cores; {m['backend']} {m['devices']} x "
        f"{m['device_kind']}; jax {result['versions'].get('jax')}; load {result['load_before']}"
        f" -> {result['load_after']}",
        "",
        "Capture learner throughput (learner steps/s; one step = one decision + one update)",
        f"{'path':<6} {'runs':>10} {'devices':>7} {'chunk':>6} {'steps/s':>15} {'us/step':>9} "
        f"{'compile s':>9} {'1-dev steps/s':>15} {'NumPy steps/s':>14} {'JAX/NumPy':>9}",
    ]
    single = {r["runs"]: r for r in result["capture"]["single_device"] if "steps_per_s" in r}
    numpy = {r["runs"]: r for r in result["baselines"]["numpy"]}
    for r in result["capture"]["scaling"]:
        path = r.get("backend", "xla")
        if "error" in r:
            lines.append(f"{path:<6} {r['runs']:>10,} error: {r['error'][:90]}")
            continue
        one = single.get(r["runs"], {}).get("steps_per_s") if path == "xla" else None
        npr = numpy.get(r["runs"], {}).get("steps_per_s")
        ratio = f"{r['steps_per_s'] / npr:.1f}" if npr else "-"
        lines.append(
            f"{path:<6} {r['runs']:>10,} {r['devices']:>7} {r['chunk_trials']:>6} "
            f"{r['steps_per_s']:>15,.0f}"
            f" {r['us_per_dependent_step']:>9.1f} {r['compile_s']:>9.2f} "
            f"{(f'{one:,.0f}' if one else '-'):>15} {(f'{npr:,.0f}' if npr else '-'):>14} "
            f"{ratio:>9}"
        )
    py = result["baselines"]["python"]
    if py:
        lines.append(f"Python, one run: {py['steps_per_s']:,.0f} steps/s")
        for k, v in result["ratios"].items():
            lines.append(f"  {k}: {v:,.1f}" if v is not None else f"  {k}: -")
    for f3 in result["capture"].get("fig3") or []:
        lines.append("")
        size = f"Fig. 3 ({f3.get('requested')}), {f3['sets']} sets x 3 learners x {f3['trials']:,}"
        if "error" in f3:
            lines.append(f"{size} trials: {f3['error'][:300]}")
        else:
            mem = f3.get("device_peak_bytes") or f3.get("peak_rss_bytes")
            kind = "device peak" if f3.get("device_peak_bytes") else "peak RSS"
            lines.append(
                f"{size} trials + references: {f3['wall_s']:.2f} s wall (compile "
                f"{f3['compile_s']:.2f} s, run {f3['run_s']:.2f} s), {kind} "
                f"{mem / 2**20:,.0f} MiB, {f3['device']}, ran {f3.get('backend')}"
            )
    c = result.get("command")
    if c:
        if "error" in c:
            lines.append(f"whole command: {c['error'][:300]}")
        else:
            lines.append(
                f"whole command, reproduce capture {c['sets']} sets x {c['trials']:,} trials "
                f"({c['backend']}): {c['wall_s']:.1f} s = import {c['import_s']:.1f} + compile "
                f"{c['compile_s']:.1f} + run {c['run_s']:.1f} (checkpoints "
                f"{c['checkpoint_s'] or 0:.1f}; written on a thread in "
                f"{c.get('checkpoint_write_s') or 0:.1f}) + rest {c['rest_s']:.1f} s"
            )

    def measured(key, label, detail):  # a result's line, or its error's, after its label
        r = result.get(key)
        if r:
            lines.append(f"{label}: {r['error'][:300]}" if "error" in r else f"{label} {detail(r)}")

    measured("same", "same numbers, xla vs pallas", lambda same: (
        f"({same['sets']} sets x {same['trials']:,} trials): "
        f"{same['trials_differ']:,} of {same['trials_total']:,} trial successes differ, "
        f"{same['runs_differ']} of {same['runs_total']} runs, first at trial "
        f"{same['first_differing_trial']}; table max |diff| "
        f"{max(same['table_max_abs_diff']):.3g}"))  # fmt: skip
    measured("ops", "kernel float operations vs XLA", lambda ops: (
        f"({ops['n']:,} inputs, bits): sqrt "
        f"{ops['sqrt_differ']:,} (sqrt.rn {ops['sqrt_precise_differ']:,}), division "
        f"{ops['div_differ']:,}, floor to int {ops['floor_int_differ']:,} differ; sigma2 whose "
        f"sqrt differs: {ops['sigma2_sqrt_differ'] or 'none'} (sqrt.rn: "
        f"{ops['sigma2_sqrt_precise_differ'] or 'none'})"))  # fmt: skip
    ag = result.get("agreement") or {}
    for label in ("numpy", "python"):
        a = ag.get(label)
        if a:
            worst = max(a["rows"], key=lambda r: abs(r["z"]))
            lines.append(
                f"agreement {label} vs JAX ({a['sets_baseline']} vs {a['sets_jax']} sets x "
                f"{a['trials']} trials): {'agree' if a['all_agree'] else 'DISAGREE'}, worst |z| = "
                f"{abs(worst['z']):.2f} ({worst['run']}, {worst['window']})"
            )
    ar = result.get("arena", {})
    lines.append("")
    if "worlds" in ar:
        lines.append(
            f"{'worlds':>8} {'physics steps/s':>16} {'primitive steps/s':>18} "
            f"{'async primitives/s':>18} {'async world-s/s':>16}"
        )
        for w, r in ar["worlds"].items():
            lines.append(
                f"{int(w):>8,} {r.get('physics_steps_per_s', float('nan')):>16,.0f} "
                f"{r.get('primitive_steps_per_s', float('nan')):>18,.1f} "
                f"{r.get('async_primitive_steps_per_s', float('nan')):>18,.1f} "
                f"{r.get('async_world_seconds_per_s', float('nan')):>16,.0f}"
            )
    else:
        lines.append(f"arena: {ar.get('skipped') or ar.get('error', '')[:300]}")
    prof = result.get("profile") or {}
    if prof.get("ops"):
        lines.append("")
        lines.append(
            f"Profile, {prof['runs']:,} runs x {prof['chunk_trials']} trials: "
            f"{prof['call_s_untraced'] * 1e6 / prof['dependent_steps']:.1f} us per dependent "
            f"step untraced, {prof['call_s_traced'] * 1e6 / prof['dependent_steps']:.1f} traced"
        )
        for o in prof["ops"][:15]:
            lines.append(
                f"  {o['us_per_step']:9.2f} us/step {o['count']:>7} x  {o['op'][:60]}"
                f"  [{o['process'][:24]}]"
            )
    lines.append("")
    lines.append("Goals")
    for g in result["goals"]:
        v = g["measured"]
        shown = "-" if v is None else (f"{v:,.3g}" if v < 1e4 else f"{v:,.3e}")
        mark = {
            True: "met",
            False: "NOT met",
            None: "not judged" if v is not None else "not measured",
        }[g["met"]]
        lines.append(f"  {g['goal']}: {shown} {g['unit']} (target {g['target']}): {mark}"
                     + (f" [{g['note']}]" if g["note"] else ""))  # fmt: skip
    return "\n".join(lines)


# -- main --------------------------------------------------------------------------------------


def main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    _use_all_cores()
    # On a GPU: no preallocation, so that the Fig. 3 and arena subprocesses (run first) find the
    # card free and the 1 M-run tables (44 GB) may use most of it.
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", "0.92")
    load_before = _load()
    t_start = time.perf_counter()

    import jax
    import numpy as np

    from jaxattn.experiments.common import versions, write_json

    from . import capture as bc
    from . import numpy_baseline as nb
    from . import python_baseline as pb

    backend = jax.default_backend()
    gpu = backend != "cpu"
    s = _settings(args, backend)
    out = Path(args.out)

    def log(msg):
        print(msg, flush=True)

    def save(final: bool = False):
        result["partial"] = not final
        result["elapsed_s"] = time.perf_counter() - t_start
        return write_json(out / "bench.json", _jsonable(result))

    log(f"jaxattn bench: {backend}, {len(jax.local_devices())} device(s), load {load_before}")
    devices = jax.local_devices()
    result: dict = {
        "schema": SCHEMA,
        "quick": bool(args.quick),
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "machine": _machine(jax),
        "versions": versions(),
        "settings": {k: list(v) if isinstance(v, tuple) else v for k, v in s.items()},
        "load_before": load_before,
        "capture": {"scaling": [], "single_device": [], "fig3": []},
        "baselines": {"numpy": [], "python": {}},
    }

    # Subprocesses first: on a GPU they need the card before this process fills it.
    if s["fig3"]:
        sets, trials = s["fig3"]
        for b in s["backends"]:
            log(f"Fig. 3 ({b}): {sets} sets x {trials} trials, references included (subprocess)")
            f3 = bc.fig3_paper_scale(sets, trials, backend=b)
            f3["requested"] = b
            result["capture"]["fig3"].append(f3)
            log(f"  wall {f3['wall_s']:.1f} s" if "wall_s" in f3 else f"  {f3['error'][-300:]}")
            save()
    if s["command"]:
        sets, trials = s["command"]
        log(f"whole command: reproduce capture --sets {sets} --trials {trials} (subprocess)")
        result["command"] = c = bc.whole_command(sets, trials)
        log(f"  wall {c['wall_s']:.1f} s" if "wall_s" in c else f"  {c['error'][-300:]}")
        save()
    log(f"arena: worlds {list(s['arena'])}")
    result["arena"] = _arena(s["arena"], bool(args.quick), args.arena_timeout)
    log(f"  {str(result['arena'])[:200]}")
    save()

    log("capture scaling, all devices:")
    scaling = result["capture"]["scaling"]
    for b in s["backends"]:
        runs = s["runs"] if b == "xla" else s["pallas_runs"]
        scaling += _scaling(jax, bc, runs, devices, s, log, backend=b)
        save()
    if s["same"] and "pallas" in s["backends"]:
        from .kernel import ops_agree, same_numbers

        def attempt(key, compute, summary):  # a kernel that fails is a result for the table
            try:
                result[key] = r = compute()
                log(f"  {summary(r)}")
            except Exception as err:
                result[key] = {"error": error_text(err)}
                log(f"  {result[key]['error']}")

        sets, trials = s["same"]
        log(f"same numbers: xla and pallas, {sets} sets x {trials} trials, one seed")
        attempt("same", lambda: same_numbers(sets, trials), lambda same: (
            f"{same['trials_differ']} of {same['trials_total']} trial successes differ; "
            f"table max |diff| {max(same['table_max_abs_diff']):.3g}"))  # fmt: skip
        log("the kernel's float operations against XLA's, bit for bit")
        # a million inputs on a GPU; interpreted (XLA's own operations) on a CPU
        attempt("ops", lambda: ops_agree(1 << 20 if gpu else 1 << 10, interpret=not gpu), str)
        save()
    if len(devices) > 1 and s["single_device_runs"]:
        log("capture scaling, one device:")
        result["capture"]["single_device"] = _scaling(
            jax, bc, s["single_device_runs"], devices[:1], s, log
        )
        save()

    log("NumPy baseline:")
    numpy_rows = result["baselines"]["numpy"]
    for r in s["numpy"]:
        sets = max(1, r // 3)
        trials = max(2, int(s["numpy_trials"] * 300 / max(r, 300)))
        row = nb.throughput(sets, trials)
        numpy_rows.append(row)
        log(f"  runs {row['runs']:>6,}: {row['steps_per_s']:,.0f} steps/s ({trials} trials)")
    log("Python baseline:")
    py = {}
    if s["python_trials"]:
        py = pb.throughput(s["python_trials"], repeats=1 if args.quick else 3)
        log(f"  one run: {py['steps_per_s']:,.0f} steps/s")
    result["baselines"]["python"] = py
    j1, j300, n300 = _rate(scaling, 1), _best(scaling, 300), _rate(numpy_rows, 300)
    best = max((r["steps_per_s"] for r in scaling if "steps_per_s" in r), default=None)
    pys = py.get("steps_per_s")
    result["ratios"] = {
        "jax_300_runs / numpy_300_runs": j300 / n300 if j300 and n300 else None,
        "jax_best / numpy_300_runs": best / n300 if best and n300 else None,
        "jax_1_run / python_1_run": j1 / pys if j1 and pys else None,
        "jax_300_runs / python_1_run": j300 / pys if j300 and pys else None,
        "numpy_300_runs / python_1_run": n300 / pys if n300 and pys else None,
    }
    save()

    result["agreement"] = {}
    if s["agree"]:
        sets, trials, py_sets = s["agree"]
        log(f"agreement: JAX and NumPy {sets} sets, Python {py_sets} sets, {trials} trials")
        js, jn = bc.jax_success(sets, trials, seed=11)
        ns, nn, _ = nb.run(sets, trials, seed=12)
        result["agreement"]["numpy"] = agreement(js, jn, ns, nn, "numpy")
        if py_sets:
            ps, pn, _ = pb.run(py_sets, trials, seed=13)
            result["agreement"]["python"] = agreement(js, jn, np.asarray(ps), pn, "python")
        for a in result["agreement"].values():
            log(f"  {a['baseline']}: {'agree' if a['all_agree'] else 'DISAGREE'}")
        save()

    if args.profile:
        runs, chunk = args.profile
        log(f"profile: {runs} runs, {chunk} trials")
        try:
            with tempfile.TemporaryDirectory() as trace:
                result["profile"] = bc.profile(runs, chunk, devices[:1], trace)
        except Exception as err:
            result["profile"] = {"error": error_text(err)}

    result["load_after"] = _load()
    result["goals"] = _goals(result, gpu)
    result["total_s"] = time.perf_counter() - t_start
    path = save(final=True)
    text = table(result)
    (out / "bench.txt").write_text(text + "\n")
    print()
    print(text)
    print(f"\nwrote {path} ({result['total_s']:.0f} s)")
    return 0


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if hasattr(x, "item"):
        return _jsonable(x.item())
    return x


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

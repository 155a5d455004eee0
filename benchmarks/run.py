"""``jaxattn bench``: throughput of the capture trainer's two chunk paths, baselines and arena.
Writes ``DIR/bench.json`` after every section (``partial`` until the end) and ``bench.txt``:

* ``capture.fig3``: paper Fig. 3's train call (100 sets x 3 learners x 20,000 trials, references
  included) per chunk path, compile included, each in a fresh process; off a GPU the fused
  kernel (``pallas``) runs interpreted, so at a tiny size;
* ``command``: the whole ``jaxattn reproduce capture`` command at paper scale, from a cold
  process to its exit: import, compile, run, files and exit seconds;
* ``arena``: the guiding arena's physics and primitive steps/s (:mod:`benchmarks.arena`);
* ``kernel_ir``: the operations of the fused kernel's Triton IR lowered for CUDA (no GPU
  needed), whole kernel and step loop, in both draws layouts (:mod:`benchmarks.kernel`);
* ``capture.scaling``: learner steps/s of each chunk path over parallel runs on every local
  device (``single_device``: the XLA path on one), compile and run seconds apart;
* ``baselines``, ``ratios``: NumPy over runs, plain Python over one run, and Numba, a compiled
  scalar loop over runs on every core (:mod:`benchmarks.numba_baseline`; with the ``bench``
  extra, else ``baselines.numba_unavailable`` says why).

``--quick`` keeps every section, shrunk; the size options shrink or skip (``0``) one.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import os
import platform
import sys
import time
from pathlib import Path

from jaxattn.trainer.options import DEFAULT, CompileOptions

from . import ROOT, error_text  # noqa: F401 (ROOT: re-exported)

SCHEMA = 2
CPU_RUNS = (1, 30, 300, 3_000, 30_000)
GPU_RUNS = CPU_RUNS + (300_000, 999_999)
PAPER = (100, 20_000)  # sets, trials
PAIRS = ("fig3", "pallas_fig3", "command", "kernel_ir")  # sizes; a 0 skips the section


def _ints(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(float(x)) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated integers") from None


# settings: name -> (type, metavar, help); defaults in _settings
SIZES = {
    "runs": (_ints, "N,...", "xla path: parallel runs to time"),
    "pallas_runs": (_ints, "N,...", "pallas path: parallel runs to time"),
    "single_device_runs": (_ints, "N,...", "xla path on one device (several devices only)"),
    "repeats": (int, "N", "timed calls per size (the median is reported)"),
    "target_steps": (float, "N", "learner steps per timed call"),
    "pallas_target_steps": (float, "N", "the same, pallas path"),
    "fig3": (_ints, "SETS,TRIALS", "Fig. 3 train call, xla path"),
    "pallas_fig3": (_ints, "SETS,TRIALS", "Fig. 3 train call, pallas path"),
    "command": (_ints, "SETS,TRIALS", "the whole reproduce capture command"),
    "kernel_ir": (_ints, "SETS,CHUNK", "the fused kernel's Triton IR"),
    "numpy": (_ints, "RUNS,...", "NumPy baseline runs"),
    "numpy_trials": (int, "N", "trials per NumPy timing at 300 runs (fewer above)"),
    "python_trials": (int, "N", "trials per learner of the Python timing (0: skip)"),
    "numba": (_ints, "RUNS,...", "Numba baseline runs (needs the bench extra)"),
    "numba_trials": (int, "N", "trials per Numba timing at 300 runs (fewer above)"),
    "arena": (_ints, "W,...", "arena worlds (0: skip)"),
}


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="jaxattn bench", description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="every section, shrunk")
    p.add_argument("--out", type=Path, default=Path("results/bench"))
    p.add_argument("--backends", help="chunk paths to time: xla,pallas (default: both)")
    p.add_argument("--option", action="append", default=[], metavar="FIELD=VALUE",
                   help="a CompileOptions field for every chunk compiled, e.g. block=4, "
                   "draws_layout=lanes, prefetch=false (repeatable)")  # fmt: skip
    p.add_argument("--arena-timeout", type=float, default=600.0, metavar="S")
    for key, (kind, meta, text) in SIZES.items():
        p.add_argument(f"--{key.replace('_', '-')}", type=kind, metavar=meta, help=text)
    return p


def _settings(args, gpu: bool) -> dict:
    q = args.quick
    fig3 = (100, 1_000) if q else PAPER
    s = {
        "runs": (1, 30, 300, 3_000) if q else (GPU_RUNS if gpu else CPU_RUNS),
        "pallas_runs": ((300, 30_000) if q else (300, 3_000, 30_000, 300_000, 999_999))
        if gpu else (30,),
        "single_device_runs": () if gpu else ((300,) if q else CPU_RUNS),
        "repeats": 3 if q else 5,
        "target_steps": 2e8 if gpu else (5e5 if q else 2e6),
        "pallas_target_steps": 2e8 if gpu else 1e4,
        "fig3": fig3, "pallas_fig3": fig3 if gpu else (2, 40), "command": fig3,
        "kernel_ir": (100, 1_000),
        "numpy": (300,) if q else (30, 300, 3_000), "numpy_trials": 60 if q else 300,
        "python_trials": 100 if q else 1_000,
        "numba": (300,) if q else (30, 300, 3_000), "numba_trials": 200 if q else 1_000,
        "arena": (64,) if q else ((4_096, 16_384) if gpu else (1, 64, 1_024)),
        "backends": tuple((args.backends or "xla,pallas").split(",")),
        "options": _option_fields(args.option),
    }  # fmt: skip
    s.update({k: v for k in SIZES if (v := getattr(args, k)) is not None})
    if set(s["backends"]) - {"xla", "pallas"}:
        raise SystemExit("--backends takes xla and/or pallas")
    for key in PAIRS:
        s[key] = tuple(s[key]) if len(s[key]) >= 2 and all(s[key][:2]) else ()
    for key in ("runs", "pallas_runs", "single_device_runs", "numpy", "numba", "arena"):
        s[key] = tuple(r for r in s[key] if r > 0)
    return s


def _option_fields(pairs: list[str]) -> dict:
    """``FIELD=VALUE`` pairs as :class:`CompileOptions` fields (checked by its constructor)."""
    kinds = {f.name: type(getattr(DEFAULT, f.name)) for f in dataclasses.fields(CompileOptions)
             if f.name != "cpu_compiler_options"}  # fmt: skip
    out = {}
    try:
        for key, _, value in (pair.partition("=") for pair in pairs):
            kind = kinds[key]
            out[key] = value.lower() in ("1", "true", "yes") if kind is bool else kind(value)
        CompileOptions(**out)
    except KeyError as err:
        raise SystemExit(f"--option {err}: the fields are {', '.join(kinds)}") from None
    except ValueError as err:
        raise SystemExit(f"--option: {err}") from None
    return out


def _machine(jax) -> dict:
    try:
        cpu = [ln for ln in Path("/proc/cpuinfo").read_text().splitlines() if "model name" in ln]
        cpu = cpu[0].split(":", 1)[1].strip()
    except (OSError, IndexError):
        cpu = platform.processor()
    return {"platform": platform.platform(), "cpu": cpu, "cpu_cores": len(os.sched_getaffinity(0)),
            "backend": jax.default_backend(), "device_kind": jax.local_devices()[0].device_kind,
            "devices": len(jax.local_devices()),
            "xla_flags": os.environ.get("XLA_FLAGS", "")}  # fmt: skip


# -- sections: each fills its keys of the result -------------------------------------------------


def _subprocesses(result: dict, s: dict, log, save, timeout: float) -> None:
    """Fig. 3 per path, the whole command and the arena, each in a fresh process (run first: on
    a GPU they need the card before this process fills it)."""
    from . import capture as bc

    for path in s["backends"]:
        size = s["fig3" if path == "xla" else "pallas_fig3"]
        if size:
            log(f"Fig. 3, {path} path: {size[0]} sets x {size[1]} trials (subprocess)")
            result["capture"]["fig3"].append(bc.fig3(*size, path, s["options"]))
            log(_fig3_line(result["capture"]["fig3"][-1]))
            save()
    if s["command"]:
        log(f"whole command: reproduce capture, {s['command'][0]} sets x {s['command'][1]} trials")
        result["command"] = bc.whole_command(*s["command"])
        log(_command_line(result["command"]))
        save()
    result["arena"] = _arena(s["arena"], result["quick"], timeout)
    log(f"arena: {str(result['arena'])[:200]}")
    save()


def _arena(worlds, quick: bool, timeout: float) -> dict:
    from .capture import _child

    if not worlds:
        return {"skipped": "no worlds asked for"}
    code = ("import json; from jaxattn.benchmarks import arena; "
            f"print(json.dumps(arena.run(worlds={tuple(worlds)!r}, quick={quick!r})))")  # fmt: skip
    t0 = time.perf_counter()
    rows, err = _child([sys.executable, "-c", code], timeout, {"worlds": list(worlds)})
    return err or {"worlds": rows, "wall_s": time.perf_counter() - t0}


def _options(s: dict) -> CompileOptions:
    from .capture import BASE_OPTIONS

    return dataclasses.replace(BASE_OPTIONS, **s["options"])


def _scaling(result: dict, s: dict, log, save, jax) -> None:
    from . import capture as bc

    devices = jax.local_devices()
    plan = [("scaling", b, r, devices) for b in s["backends"]
            for r in s["runs" if b == "xla" else "pallas_runs"]]  # fmt: skip
    if len(devices) > 1:
        plan += [("single_device", "xla", r, devices[:1]) for r in s["single_device_runs"]]
    for key, path, runs, devs in plan:
        steps = s["target_steps" if path == "xla" else "pallas_target_steps"]
        try:
            row = bc.throughput(runs, devs, target_steps=steps, repeats=s["repeats"],
                                backend=path, options=_options(s))  # fmt: skip
        except Exception as err:  # an OOM at the largest sizes is a result, not a crash
            row = {"backend": path, "runs": runs, "error": error_text(err)}
        result["capture"][key].append(row)
        log(_scaling_line(row))
        save()


def _baselines(result: dict, s: dict, log) -> None:
    from . import numpy_baseline as nb
    from . import python_baseline as pb

    rows = result["baselines"]["numpy"]
    for r in s["numpy"]:
        trials = max(2, int(s["numpy_trials"] * 300 / max(r, 300)))
        rows.append(nb.throughput(max(1, r // 3), trials))
        log(f"NumPy, {rows[-1]['runs']:,} runs: {rows[-1]['steps_per_s']:,.0f} steps/s")
    py = pb.throughput(s["python_trials"]) if s["python_trials"] else {}
    result["baselines"]["python"] = py
    if py:
        log(f"Python, one run: {py['steps_per_s']:,.0f} steps/s")
    numba = _numba(result, s, log)

    def rate(rows, runs=None):  # the fastest row's steps/s (at ``runs``)
        return max((r["steps_per_s"] for r in rows if "steps_per_s" in r
                    and runs in (None, r["runs"])), default=None)  # fmt: skip

    scaling, pys = result["capture"]["scaling"], py.get("steps_per_s")
    pairs = {"jax_300_runs / numpy_300_runs": (rate(scaling, 300), rate(rows, 300)),
             "jax_best / numpy_300_runs": (rate(scaling), rate(rows, 300)),
             "jax_1_run / python_1_run": (rate(scaling, 1), pys),
             "numpy_300_runs / python_1_run": (rate(rows, 300), pys)}  # fmt: skip
    pairs |= {f"jax_{r}_runs / numba_{r}_runs": (rate(scaling, r), rate(numba, r))
              for r in sorted({n["runs"] for n in numba}) if rate(scaling, r)}  # fmt: skip
    result["ratios"] = {k: a / b if a and b else None for k, (a, b) in pairs.items()}


def _numba(result: dict, s: dict, log) -> list[dict]:
    """The Numba rows (sized as NumPy's), or none and ``numba_unavailable`` saying why."""
    from . import numba_baseline as cb

    rows = result["baselines"]["numba"]
    why = cb.unavailable() if s["numba"] else None
    result["baselines"]["numba_unavailable"] = why
    if why:
        log(f"Numba: {why}")
        return rows
    for r in s["numba"]:
        trials = max(2, int(s["numba_trials"] * 300 / max(r, 300)))
        rows.append(cb.throughput(max(1, r // 3), trials, repeats=s["repeats"]))
        log(_numba_line(rows[-1]))
    return rows


def _numba_line(r: dict) -> str:
    return (f"Numba, {r['runs']:,} runs, {r['threads']} threads: {r['steps_per_s']:,.0f} "
            f"steps/s (compile {r['compile_s']:.2f} s, run {r['run_s']:.3f} s)")  # fmt: skip


# -- the table -----------------------------------------------------------------------------------


def _scaling_line(r: dict) -> str:
    if "error" in r:
        return f"{r['backend']:<6} {r['runs']:>9,}  error: {r['error'][:100]}"
    mark = " (interpreted)" if r["interpreted"] else ""
    return (f"{r['backend']:<6} {r['runs']:>9,} {r['devices']:>3} {r['chunk_trials']:>5} "
            f"{r['steps_per_s']:>15,.0f} {r['us_per_dependent_step']:>9.1f} "
            f"{r['compile_s']:>9.2f} {r['run_s']:>8.3f}{mark}")  # fmt: skip


def _fig3_line(f: dict) -> str:
    size = f"Fig. 3, {f['requested']} path, {f['sets']} sets x 3 learners x {f['trials']:,} trials"
    if "error" in f:
        return f"{size}: {f['error'][:300]}"
    mem = f"device peak {f['device_peak_bytes'] / 2**20:,.0f}" if f["device_peak_bytes"] else (
        f"peak RSS {f['peak_rss_bytes'] / 2**20:,.0f}")  # fmt: skip
    return (f"{size}: {f['wall_s']:.2f} s (compile {f['compile_s']:.2f} s, run "
            f"{f['run_s']:.2f} s), {mem} MiB, ran {f['backend']}")  # fmt: skip


def _command_line(c: dict) -> str:
    if "error" in c:
        return f"whole command: {c['error'][:300]}"
    return (f"whole command, reproduce capture {c['sets']} sets x {c['trials']:,} trials "
            f"({c['backend']}): {c['wall_s']:.2f} s = import {c['import_s']:.2f} + compile "
            f"{c['compile_s']:.2f} + run {c['run_s']:.2f} + files {c['files_s']:.2f} + exit "
            f"{c['exit_s']:.2f} s")  # fmt: skip


def _kernel_line(k: dict) -> str:
    if "error" in k:
        return f"kernel Triton IR: {k['error'][:300]}"
    return "\n".join(
        f"kernel Triton IR, draws by {lay}, {r['sets']} sets x {r['chunk']} trials: {r['ops']} "
        f"ops ({r['loads']} loads, {r['stores']} stores, {r['loops']} loops); step loop "
        f"{r['step_loop']['ops']} ops ({r['step_loop']['loads']} loads, "
        f"{r['step_loop']['stores']} stores)"
        for lay, r in k.items()
    )


def table(result: dict) -> str:
    """The bench's result as the text table it prints."""
    m, cap = result["machine"], result["capture"]
    lines = [
        f"jaxattn bench{' --quick' if result['quick'] else ''}  {result['date']}",
        f"machine: {m['cpu']} x {m['cpu_cores']} cores; {m['backend']} {m['devices']} x "
        f"{m['device_kind']}; jax {result['versions']['jax']}; load {result['load_before']} -> "
        f"{result['load_after']}",
        "",
        "Capture learner throughput (one step: one decision and one update of one run)",
        f"{'path':<6} {'runs':>9} {'dev':>3} {'chunk':>5} {'steps/s':>15} {'us/step':>9} "
        f"{'compile s':>9} {'run s':>8}",
    ]
    lines += [_scaling_line(r) for r in cap["scaling"] + cap["single_device"]]
    lines += [f"NumPy, {r['runs']:,} runs: {r['steps_per_s']:,.0f} steps/s"
              for r in result["baselines"]["numpy"]]  # fmt: skip
    if result["baselines"]["python"]:
        lines.append(f"Python, one run: {result['baselines']['python']['steps_per_s']:,.0f}")
    lines += [_numba_line(r) for r in result["baselines"]["numba"]]
    if why := result["baselines"].get("numba_unavailable"):
        lines.append(f"Numba: {why}")
    lines += [f"  {k}: {'-' if v is None else f'{v:,.1f}'}" for k, v in result["ratios"].items()]
    lines += [""] + [_fig3_line(f) for f in cap["fig3"]]
    lines += [_command_line(result["command"])] if result.get("command") else []
    lines += [_kernel_line(result["kernel_ir"])] if result.get("kernel_ir") else []
    ar = result["arena"]
    lines += ["", f"arena: {ar.get('skipped') or ar.get('error', '')[:300]}"] if (
        "worlds" not in ar) else [""]  # fmt: skip
    for w, r in ar.get("worlds", {}).items():
        lines.append(f"arena, {int(w):,} worlds: {r['physics_steps_per_s']:,.0f} physics steps/s, "
                     f"{r['primitive_steps_per_s']:,.1f} primitive steps/s, "
                     f"{r['async_world_seconds_per_s']:,.0f} async world-s/s")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    from jaxattn.app.cli import _use_all_cores

    args = _parser().parse_args(argv)
    _use_all_cores()  # as the CLI: every CPU core a JAX device; before jax is imported
    # on a GPU: no preallocation, so that the subprocesses (run first) find the card free
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", "0.92")
    load_before, t_start = [round(x, 2) for x in os.getloadavg()], time.perf_counter()
    import jax

    from jaxattn.files.outputs import versions, write_json

    from .kernel import kernel_ops

    s = _settings(args, jax.default_backend() == "gpu")
    result = {"schema": SCHEMA, "quick": args.quick, "partial": True,
              "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
              "machine": _machine(jax), "versions": versions(), "settings": s,
              "options": dataclasses.asdict(_options(s)), "load_before": load_before,
              "capture": {"scaling": [], "single_device": [], "fig3": []},
              "baselines": {"numpy": [], "python": {}, "numba": [], "numba_unavailable": None},
              "ratios": {}}  # fmt: skip

    def save():
        result["elapsed_s"] = time.perf_counter() - t_start
        return write_json(args.out / "bench.json", result)

    def log(msg: str) -> None:
        print(msg, flush=True)

    log(f"jaxattn bench: {jax.default_backend()}, {len(jax.local_devices())} device(s)")
    _subprocesses(result, s, log, save, args.arena_timeout)
    if s["kernel_ir"]:
        try:
            result["kernel_ir"] = kernel_ops(*s["kernel_ir"][:2], _options(s))
        except Exception as err:  # a lowering error is a result
            result["kernel_ir"] = {"error": error_text(err)}
        log(_kernel_line(result["kernel_ir"]))
    _scaling(result, s, log, save, jax)
    _baselines(result, s, log)
    result.update(partial=False, load_after=[round(x, 2) for x in os.getloadavg()])
    path = save()
    text = table(result)
    (args.out / "bench.txt").write_text(text + "\n")
    print(f"\n{text}\n\nwrote {path} ({time.perf_counter() - t_start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

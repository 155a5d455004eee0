"""Where the wall time of one `jaxattn` command goes, from a cold process to its exit.

    python -m benchmarks.timeline --out DIR [-- ARGS...]    (ARGS default: reproduce capture)

Runs the command in this process, as ``jaxattn ARGS --out DIR/run --no-progress`` would, with
marks on the way: the imports, the config and parameter building, tracing and lowering the
chunk function, XLA's compile, the training loop, each figure and output file, and the
interpreter's exit (timed by a second process that waits for this one). Writes
``DIR/timeline.json`` (``marks``: [seconds since the interpreter started, name]; ``phases``:
seconds per phase) and prints the table. The marks wrap library functions from outside (this
is a benchmark, never imported by the library); they add microseconds.
"""

from __future__ import annotations

import time

T0 = time.perf_counter()  # as early as this module can be (the interpreter started before)
T0_EPOCH = time.time()

import argparse  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import threading  # noqa: E402
from pathlib import Path  # noqa: E402

MARKS: list[tuple[float, str]] = []


def mark(name: str) -> None:
    MARKS.append((round(time.perf_counter() - T0, 4), name))


def _wrap(owner, name: str) -> None:
    """Replace ``owner.name`` (a module's function or a class's method) by one that marks its
    start and end; a call on a thread other than the main one is marked ``name (thread)``."""
    f = getattr(owner, name)

    def wrapped(*a, **k):
        label = (
            name if threading.current_thread() is threading.main_thread() else f"{name} (thread)"
        )
        mark(f"{label} start")
        try:
            return f(*a, **k)
        finally:
            mark(f"{label} end")

    setattr(owner, name, wrapped)


def _instrument() -> None:
    """Wrap what the command runs, importing only what it imports before training (the figure
    modules and orbax are imported on a thread during the compile; they are wrapped when the
    files are written)."""
    import jax

    import jaxattn.experiments.capture as cap
    import jaxattn.experiments.common as common
    import jaxattn.runs as runs
    import jaxattn.train as train

    mark("imports done")
    for mod, name in [
        (runs, "build_configs"),
        (cap, "train_capture"),
        (cap, "fig3"),
        (common, "metrics_record"),
        (common, "write_summary"),
        (train, "sharded_chunk_fn"),
        (train, "sharded_programs"),
    ]:
        _wrap(mod, name)
    write = cap._write

    def files(*a, **k):
        # The figure code is wrapped only where this process draws the figures (it has
        # imported it by now): with figure workers it has not, and importing it here (0.5 s of
        # matplotlib) would add to the files what the command itself never does.
        if "jaxattn.plots" in sys.modules:
            import jaxattn.experiments.qtables as qt
            import jaxattn.plots as plots

            for mod, name in [(qt, "write_outputs"), (plots, "dominance_maps"),
                              (plots, "policy_maps")]:  # fmt: skip
                _wrap(mod, name)
        return write(*a, **k)

    cap._write = files
    _wrap(cap, "_write")
    _wrap(jax.stages.Lowered, "compile")
    # JAX starts its backends (CUDA context, allocator) at their first use: mark that call.
    from jax._src import xla_bridge

    first = xla_bridge.backends

    def backends():
        if xla_bridge.backends_are_initialized():
            return first()
        mark("backend init start")
        try:
            return first()
        finally:
            mark("backend init end")

    xla_bridge.backends = backends


def phases(marks: list[tuple[float, str]], exit_s: float | None) -> dict[str, float]:
    """Seconds per phase: each name's start-to-end time summed over its calls, and the gaps
    between named points."""
    spent: dict[str, float] = {}
    at: dict[str, float] = {}
    opened: dict[str, float] = {}
    for t, name in marks:
        label, _, edge = name.rpartition(" ")
        if edge == "start":
            opened[label] = t
        elif edge == "end":
            if label in opened:
                spent[label] = spent.get(label, 0.0) + t - opened.pop(label)
            at[label] = t
        else:
            at.setdefault(name, t)

    # the compiles, on this thread and on others (the fused chunk's two programs at once)
    compiles = {edge: [t for t, n in marks if n in (f"compile {edge}", f"compile (thread) {edge}")]
                for edge in ("start", "end")}  # fmt: skip
    first, last = min(compiles["start"], default=None), max(compiles["end"], default=None)
    traced = at.get("sharded_chunk_fn", at.get("sharded_programs"))

    out = {
        "imports": at.get("imports done"),
        "backend init (devices; on a GPU, the CUDA context)": spent.get("backend init"),
        "build params": spent.get("build_configs"),
        "trace and lower (from the mesh to the first compile)": (
            first - traced if first is not None and traced is not None else None
        ),
        "compile (first start to last end)": last - first if first is not None else None,
        "  of which on a thread (the fused chunk's kernel)": spent.get("compile (thread)"),
        "training (chunks, snapshots)": (
            at["train_capture"] - last if "train_capture" in at and last is not None else None
        ),
        "metrics": spent.get("metrics_record"),
        "fig3.png": spent.get("fig3"),
        "fig4.png (dominance)": spent.get("dominance_maps"),
        "policy.png": spent.get("policy_maps"),
        "all files": spent.get("_write"),
        "main returned": at.get("main returned"),
        "exit": exit_s,
    }
    return {k: round(v, 3) for k, v in out.items() if v is not None}


def main(argv=None) -> dict:
    argv = list(sys.argv[1:] if argv is None else argv)
    cmd = argv[argv.index("--") + 1 :] if "--" in argv else ["reproduce", "capture"]
    own = argv[: argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(prog="python -m benchmarks.timeline")
    p.add_argument("--out", type=Path, default=Path("results/timeline"))
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(own)
    if not args.child:  # time this same command to its exit from a second process
        args.out.mkdir(parents=True, exist_ok=True)
        t = time.time()
        child = [sys.executable, "-m", "benchmarks.timeline", "--out", str(args.out), "--child"]
        rc = subprocess.call(child + ["--"] + cmd)
        t_end = time.time()
        total = t_end - t
        path = args.out / "timeline.json"
        data = json.loads(path.read_text())
        data["wall_s"] = round(total, 3)
        data["interpreter_start_s"] = round(data["start_epoch"] - t, 3)
        exit_s = round(t_end - data["end_epoch"], 3)
        data["phases"] = {
            "interpreter start": data["interpreter_start_s"],
            **phases([tuple(m) for m in data["marks"]], exit_s),
        }
        path.write_text(json.dumps(data, indent=1))
        print(f"{' '.join(cmd)}: {total:.2f} s cold process to exit (rc {rc})")
        for name, s in data["phases"].items():
            print(f"  {name:<52} {s:7.3f} s")
        return data

    from jaxattn import cli

    mark("cli imported")
    cli._use_all_cores()  # what cli.main does first, before jax is imported
    _instrument()
    rc = cli.main(cmd + ["--out", str(args.out / "run"), "--no-progress", "--force"])
    mark("main returned")
    import jax

    info = {"device": str(jax.devices()[0].device_kind), "backend": jax.default_backend()}
    end = {"start_epoch": T0_EPOCH, "end_epoch": T0_EPOCH + MARKS[-1][0]}
    (args.out / "timeline.json").write_text(
        json.dumps({"command": cmd, "rc": rc, "marks": MARKS, **info, **end}, indent=1)
    )
    cli.end_process(rc)  # as the `jaxattn` command ends: its cost is part of what is measured


if __name__ == "__main__":
    main()

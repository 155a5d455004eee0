"""``jaxattn``: reproduce the paper's figures, show the arena, benchmark.

    jaxattn reproduce NAME [--sets N] [--trials T | --episodes E] [--out DIR] [--set F=V ...]
                           [--sweep F=V1,V2 [--sweep G=W1,W2 ...]] [--resume DIR] [--force]
    jaxattn reproduce NAME ... --coordinator HOST:PORT --num-processes N --process-id I
    jaxattn reproduce all [--out DIR]
    jaxattn show guiding [--out DIR]
    jaxattn bench [--quick] [--out DIR]

``reproduce``'s subcommands are the registered experiments (:mod:`jaxattn.app.experiment`):
capture, depth, tuning, guiding, generalize, and any registered since; each one's flags, help
and examples come from its :class:`~jaxattn.app.experiment.Experiment`, and no function here is
written for one of them. ``jaxattn COMMAND --help`` explains every option and its default. Bad
input is one line on stderr naming the field, the value and what is allowed (with the fix for
the common slips), exit code 2. Every reproduce command ends by printing its results table.
"""

from __future__ import annotations

import argparse
import errno
import logging
import os
import signal
import sys
import textwrap
import threading
import traceback
from pathlib import Path

EXIT_USAGE = 2


class UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message):  # one line, exit 2, no traceback
        raise UsageError(f"{self.prog}: {message}")

    def _check_value(self, action, value):
        """A value outside a positional's choices (a command's name): one line naming the
        choices, and the nearest one where it looks like a typo (``reprodce``: reproduce)."""
        choices = action.choices
        if choices is None or value in choices:
            return
        import difflib

        names = [str(c) for c in choices]
        message = f"invalid choice: {value!r} (choose from {', '.join(names)})"
        near = difflib.get_close_matches(str(value), names, n=1)
        if near:
            message += f"; did you mean {near[0]}?"
        raise argparse.ArgumentError(action, message)


SET_HELP = (
    "set one config field; repeat for more. A list field takes its values comma-separated with "
    "no spaces; a per-layer field (learner.alpha, learner.lam) takes one value per layer, or "
    "one value for every layer. E.g. {example}. Fields: {fields} (default: none, the "
    "experiment's defaults)"
)
SWEEP_HELP = (
    "train every value of one traced field in the same compiled call, one subfolder "
    "DIR/FIELD=VALUE per value, plus DIR/sweep.png and DIR/summary.json; repeat it for a grid "
    "over several fields (their Cartesian product, still one call; folders "
    "DIR/F1=V1,F2=V2, sweep.png a heatmap per learner). A grid whose estimated memory is "
    "above half of this machine's (JAXATTN_MEMORY_LIMIT=BYTES sets the limit) is refused. "
    "Values are "
    "comma-separated with no spaces: --sweep {example}. A per-layer field "
    "separates values with ';' and layers with ',' (quote it): --sweep 'learner.alpha=0.08;0.04' "
    "sweeps both layers together, --sweep 'learner.alpha=0.08,0;0,0.08' per-layer pairs. "
    "Sweepable: {fields} (default: no sweep)"
)


def _use_all_cores(cpu_devices: int | None = None) -> None:
    """The process's XLA flags (:func:`jaxattn.trainer.host.configure`); before JAX starts."""
    from jaxattn.trainer import host

    host.configure(cpu_devices)


def _start_backend() -> None:
    """Start JAX's backend on a thread (on a GPU: the CUDA context and the device's allocator)
    while the command goes on importing the trainer and building its config; the command's
    first use of a device waits for it (JAX starts its backends under a lock). On a GPU the
    thread then imports what the fused kernel's first trace would
    (:func:`jaxattn.trainer.chunk_pallas.preload`). One process only: ``jax.distributed`` must be
    initialised before any backend starts."""
    import threading

    def start():
        try:
            import jax

            jax.devices()
            if jax.default_backend() == "gpu":
                from jaxattn.trainer import chunk_pallas

                chunk_pallas.preload()
        except Exception:  # the command's own first use of a device raises it in its own words
            pass

    # not a daemon: a process that returns from main() before the backend is up (an
    # in-process caller whose command failed early) waits for it rather than tearing XLA down
    # under it; the command itself ends with os._exit (end_process)
    threading.Thread(target=start, name="jaxattn-backend", daemon=False).start()


def _add_cluster_args(p: argparse.ArgumentParser) -> None:
    """The flags of a run spread over processes and hosts (README, "Several processes")."""
    g = p.add_argument_group(
        "several processes (jax.distributed; none given: SLURM and the clusters JAX detects)"
    )
    g.add_argument(
        "--coordinator", metavar="HOST:PORT",
        help="process 0's address, free port (default: none, one process or a detected cluster)",
    )  # fmt: skip
    g.add_argument(
        "--num-processes", type=int, metavar="N", help="processes in the run (default: 1)"
    )
    g.add_argument("--process-id", type=int, metavar="I", help="this process, 0..N-1 (default: 0)")
    g.add_argument(
        "--cpu-devices", type=int, metavar="N", help="CPU devices of this process (default: cores)"
    )


def _wrap(text: str) -> str:  # descriptions are raw (for the examples epilog): wrap them here
    return textwrap.fill(text, 88)


def _plain(text: str) -> str:
    """Docstring text for the terminal: without reStructuredText's literal markup (````x````)."""
    return text.replace("``", "")


PROGRESS_HELP = "no progress bar on stderr (default: shown)"
FORCE_HELP = "overwrite an existing non-empty --out folder (default: refuse it)"


def _output_args(p, out: str, *, set_help: str | None = None, sweep_help: str | None = None,
                 resume_help: str | None = None, cluster: bool = False) -> None:  # fmt: skip
    """The options every ``reproduce`` command shares, in help order: --out, then (where the
    command has them) --set and --sweep, --no-progress, --force, then --resume and the cluster
    flags."""
    p.add_argument(
        "--out", type=Path, default=Path(out), help="output folder (default: %(default)s)"
    )
    if set_help is not None:
        p.add_argument(
            "--set", dest="assignments", action="append", default=[], metavar="FIELD=VALUE",
            help=set_help,
        )  # fmt: skip
    if sweep_help is not None:
        p.add_argument(
            "--sweep", action="append", default=[], metavar="FIELD=V1,V2,...", help=sweep_help
        )
    p.add_argument("--no-progress", action="store_true", help=PROGRESS_HELP)
    p.add_argument("--force", action="store_true", help=FORCE_HELP)
    if resume_help is not None:
        p.add_argument("--resume", type=Path, metavar="DIR", help=resume_help)
    if cluster:
        _add_cluster_args(p)


def _experiment_parser(rsub, exp) -> None:
    """``jaxattn reproduce NAME`` of one registered experiment, from its declaration."""
    from jaxattn.app import config as C

    epilog = "examples:\n" + "".join(f"  {line}\n" for line in exp.examples)
    p = rsub.add_parser(
        exp.name, help=exp.summary, description=_wrap(exp.description),
        epilog=epilog if exp.examples else None,
    )  # fmt: skip
    cfg = exp.default_config()
    for size in exp.sizes:
        default = C.get_field(cfg, size.field)
        p.add_argument(f"--{size.flag}", type=int, help=f"{size.help} (default {default})")
    settable = [f for f in C.field_names(cfg) if f not in exp.fixed]
    set_help = SET_HELP.format(example=exp.set_example, fields=", ".join(settable))
    if exp.fixed:
        set_help += f"; not settable: {', '.join(exp.fixed)}"
    sweep_help = None
    if exp.sweepable:
        sweep_help = SWEEP_HELP.format(fields=", ".join(sorted(exp.sweepable)),
                                       example=exp.sweep_example or sweep_example(exp))  # fmt: skip
    resume_help = None
    if exp.resumable:
        resume_help = (
            "continue the interrupted run in DIR with its saved config (flags given too must "
            "not change it); a finished run is left as it is (default: start afresh in --out)"
        )
    if exp.greedy:
        p.add_argument(
            "--greedy", type=int, default=0, metavar="N",
            help="after training, play every learner's final tables greedily (epsilon = 0, "
            "learning off) on N fresh trials of each set and report that success too "
            "(jaxattn.trainer.evaluate; default: 0, none)",
        )  # fmt: skip
    _output_args(
        p, str(exp.default_out), set_help=set_help, sweep_help=sweep_help,
        resume_help=resume_help, cluster=exp.cluster,
    )  # fmt: skip


def sweep_example(exp) -> str:
    """``FIELD=V1,V2`` of one of ``exp``'s own sweepable scalar fields (a task's first), two
    values its config checks accept: the default and another."""
    from jaxattn.app import config as C
    from jaxattn.files.outputs import format_value

    cfg = exp.default_config()
    for name in sorted(exp.sweepable, key=lambda n: (not n.startswith("task."), n)):
        d = C.get_field(cfg, name)
        if isinstance(d, bool) or not isinstance(d, int | float):
            continue
        for other in (d * 2, d / 2, d + 1, d - 1) if d else (1, 0.5):
            other = type(d)(other) if isinstance(d, int) else other
            if other == d:
                continue
            try:
                exp.prepare(C.set_field(cfg, name, other))
            except C.ConfigError:
                continue
            return f"{name}={format_value(d)},{format_value(other)}"
    name = sorted(exp.sweepable)[0]
    return f"{name}=V1,V2"


def _parser() -> argparse.ArgumentParser:
    from jaxattn.app import experiment

    p = _Parser(prog="jaxattn", description=_plain(__doc__.split("\n")[0]))
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    known = experiment.names()
    rep = sub.add_parser(
        "reproduce", help=f"train and write a figure's files: {', '.join(known)} or all"
    )
    rsub = rep.add_subparsers(dest="experiment", required=True, parser_class=_Parser)
    for name in known:
        _experiment_parser(rsub, experiment.get(name))
    show = sub.add_parser("show", help="pictures of a task")
    ssub = show.add_subparsers(dest="what", required=True, parser_class=_Parser)
    sg = ssub.add_parser("guiding", help="force field, episodes and camera features of the arena")
    sg.add_argument(
        "--out", type=Path, default=Path("results/guiding_show"),
        help="output folder (default: %(default)s)",
    )  # fmt: skip
    sg.add_argument("--no-progress", action="store_true", help=PROGRESS_HELP)
    sub.add_parser("bench", help="throughput benchmarks: jaxattn bench [--quick] [--out DIR]")
    everything = experiment.project()
    allp = rsub.add_parser(
        "all",
        help="every figure, paper scale",
        description=_wrap(
            f"Every experiment at its default size, in this order: "
            f"{', '.join(e.name for e in everything)} (what make reproduce runs). Given again, "
            "it continues an interrupted experiment and leaves a finished one as it is."
        ),
    )
    allp.add_argument(
        "--out", type=Path, default=Path("results"),
        help=f"parent folder of {', '.join(e.name + '/' for e in everything)} "
        "(default: %(default)s)",
    )  # fmt: skip
    allp.add_argument("--no-progress", action="store_true", help=PROGRESS_HELP)
    allp.add_argument(
        "--force", action="store_true",
        help="start every experiment afresh, overwriting its folder (default: continue them)",
    )  # fmt: skip
    return p


_LIST_OPTIONS = {
    "--set": "--set takes one word FIELD=VALUE, list values comma-separated with no spaces",
    "--sweep": "--sweep takes one word FIELD=V1,V2,..., values comma-separated with no spaces",
}


def _slip_hint(argv: list[str], extras: list[str]) -> str:
    """``unrecognized arguments`` with, where the extras follow a --set or --sweep value, how
    to write them as one word (``--sweep task.sigma2=0.1 0.2`` -> ``task.sigma2=0.1,0.2``)."""
    message = f"unrecognized arguments: {' '.join(extras)}"
    for i, token in enumerate(argv):
        opt, inline, value = token.partition("=")
        if opt not in _LIST_OPTIONS:
            continue
        if not inline:
            if i + 1 >= len(argv):
                continue
            value = argv[i + 1]
        j = i + 1 if inline else i + 2
        tail = []
        while j < len(argv) and argv[j] in extras:
            tail.append(argv[j])
            j += 1
        if not tail:
            continue
        name, eq, rest = value.partition("=")
        parts = [rest] if eq else []
        for t in tail:
            if not eq and t.startswith("="):  # --set task.sigma2 =0.1 / --set task.sigma2 = 0.1
                t, eq = t[1:], "="
            parts.append(t)
        joined = ",".join(x.strip(",") for x in parts if x.strip(","))
        return f"{message}; {_LIST_OPTIONS[opt]}: {opt} {name.strip()}={joined}"
    return message


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = _parser()
    args, extras = parser.parse_known_args(argv)
    if extras:
        prog = parser.prog
        if getattr(args, "command", None) == "reproduce":
            prog = f"jaxattn reproduce {args.experiment}"
        raise UsageError(f"{prog}: {_slip_hint(argv, extras)}")
    if getattr(args, "resume", None) and any(a.partition("=")[0] in ("--out", "--ou")
                                             for a in argv):  # fmt: skip
        raise UsageError(
            f"jaxattn reproduce {args.experiment}: --resume DIR continues the run in DIR; "
            f"--out does not apply"
        )
    return args


def _requirements(exp) -> None:
    """An experiment's optional modules: one line with how to install a missing one."""
    import importlib.util

    for module, install in exp.requires.items():
        if importlib.util.find_spec(module) is None:
            raise UsageError(f"jaxattn reproduce {exp.name}: needs {module}: {install}")


def _resumed(exp, out: Path):
    """``(cfg, sweep)`` saved in the folder ``out`` of a run of ``exp``; a folder that another
    experiment made, or whose ``config.json`` is missing or unreadable, is one line."""
    from jaxattn.app import experiment
    from jaxattn.files.resume import saved_identity

    ident = saved_identity(out)
    maker = experiment.made_by(ident)
    if maker != exp.name:
        if maker in experiment.names() and experiment.get(maker).resumable:
            hint = f"resume it with: jaxattn reproduce {maker} --resume {out}"
        elif maker in experiment.names():
            hint = f"jaxattn reproduce {maker} does not resume; run it again with --force"
        else:
            hint = "it cannot be resumed by this command"
        raise UsageError(f"{out}: made by jaxattn reproduce {maker or '?'}, not {exp.name}; {hint}")
    return exp.from_identity(ident)


def _config(exp, args, base=None, base_sweep=None):
    """The config and sweep of the command line: ``base`` (default: the experiment's defaults)
    with --set, the size flags and --sweep applied, checked, every sweep value too. A field
    given by two of them (``--sets 4`` and ``--set run.sets=8``; ``--set`` and ``--sweep``) is
    refused."""
    from jaxattn.app import config as C

    cfg = base if base is not None else exp.config()
    given = {}  # field -> its --set assignment
    for a in args.assignments:
        name = a.partition("=")[0].strip()
        if name in exp.fixed:
            raise C.ConfigError(name, a.partition("=")[2], exp.fixed[name])
        given[name] = a
    cfg = C.apply_sets(cfg, args.assignments)
    prog = f"jaxattn reproduce {exp.name}"
    for size in exp.sizes:
        value = getattr(args, size.flag)
        if value is not None:
            if size.field in given:
                raise UsageError(
                    f"{prog}: --{size.flag} {value} and --set {given[size.field]} both give "
                    f"{size.field}: give one of them"
                )
            cfg = C.set_field(cfg, size.field, value)
    sweep = base_sweep
    sweeps = getattr(args, "sweep", [])
    if len(sweeps) == 1:
        sweep = C.parse_sweep(cfg, sweeps[0], exp.sweepable)
    elif sweeps:  # a grid: the Cartesian product of the fields' values
        sweep = C.parse_sweeps(cfg, sweeps, exp.sweepable)
    axes = [] if sweep is None else [sweep] if isinstance(sweep[0], str) else list(sweep)
    for name, values in axes:
        if name in given:
            by = next((f"--sweep {t}" for t in sweeps if t.partition("=")[0].strip() == name),
                      "the resumed run's sweep")  # fmt: skip
            raise UsageError(
                f"{prog}: --set {given[name]} and {by} both give {name}: give one of them"
            )
        for value in values:  # each value checked as the config it makes
            exp.prepare(C.set_field(cfg, name, value))
    return exp.prepare(cfg), sweep


def _report(exp, out: Path, record) -> None:
    """What every reproduce command prints at its end (process 0, which wrote the files): the
    experiment's report, else the ``summary.json`` table; then the folder."""
    from jaxattn.files.summary import print_summary, read_summary
    from jaxattn.trainer import distributed

    if distributed.is_primary():
        if exp.report is not None:
            print("\n".join(exp.report(out, record)))
        else:
            summary = read_summary(out)
            if summary is not None:
                print_summary(summary["rows"], summary["field"])
            for folder, metrics in (record or {}).items():
                if isinstance(metrics, dict) and "greedy" in metrics:
                    print(_greedy_line(folder, metrics["greedy"]))
        print(f"wrote {out}")
    else:
        n = distributed.process_count()
        print(f"process {distributed.process_index()} of {n}: done; process 0 wrote {out}")


def _greedy_line(folder, greedy: dict) -> str:
    """One folder's greedy success (``metrics.json``'s ``greedy``) as a line."""
    cells = ", ".join(f"{n} {v:.3f} ± {greedy['se'][n]:.3f}" for n, v in greedy["success"].items())
    return f"greedy ({greedy['trials']} fresh trials a set), {Path(folder).name}: {cells}"


def _greedy_memory(cfg, sweep, greedy: int) -> str | None:
    """Why the greedy evaluation's success array (sweep points x sets x learners x ``greedy``
    bytes) cannot be held, above the memory limit (:func:`jaxattn.app.runs.memory_limit`), or
    None."""
    from jaxattn.app import runs
    from jaxattn.core.learners import learner_names

    sets = getattr(getattr(cfg, "run", None), "sets", None)
    layers = getattr(getattr(cfg, "learner", None), "layers", None)
    if sets is None or layers is None:  # an experiment of other sections: its run checks
        return None
    points = len(runs.grid_points(sweep))
    need = points * sets * len(learner_names(layers)) * greedy
    limit, source = runs.memory_limit()
    if need <= limit:
        return None
    return (
        f"its success array needs about {runs.gb(need)} ({points} point(s) x {sets} "
        f"sets x learners x {greedy} trials), above the memory limit "
        f"{runs.gb(limit)} ({source}): play fewer trials"
    )


def _run_experiment(exp, cfg, out: Path, sweep, *, progress: bool, force: bool, resume: bool,
                    greedy: int = 0):  # fmt: skip
    """Run one experiment and print its report; the resume of a finished run prints that it is
    complete, and the report of what it holds."""
    from jaxattn.core import checks
    from jaxattn.files.resume import RunComplete

    why = checks.EVAL_TRIALS.problem(greedy)  # the evaluation's trial indices are int32
    if why is None and greedy:
        why = _greedy_memory(cfg, sweep, greedy)
    if why is not None:
        raise UsageError(f"jaxattn reproduce {exp.name}: --greedy {greedy}: {why}")
    extra = {"greedy": greedy} if greedy else {}
    try:
        record = exp.run(cfg, out, sweep=sweep, progress=progress, force=force, resume=resume,
                         **extra)  # fmt: skip
    except RunComplete as err:
        print(err)
        record = None
    _report(exp, out, record)


def _reproduce(args) -> int:
    """``jaxattn reproduce NAME``, for any registered experiment."""
    from jaxattn.app import experiment

    exp = experiment.get(args.experiment)
    _requirements(exp)
    resume = getattr(args, "resume", None)
    if resume and args.force:
        raise UsageError("jaxattn: --resume and --force exclude each other")
    out = Path(os.path.normpath(resume or args.out))  # `a/../b` is the folder b
    base = base_sweep = None
    if resume:  # the saved config; flags given too must not change it
        base, base_sweep = _resumed(exp, out)
    cfg, sweep = _config(exp, args, base, base_sweep)
    _run_experiment(
        exp, cfg, out, sweep, progress=not args.no_progress, force=args.force,
        resume=bool(resume), greedy=getattr(args, "greedy", 0),
    )  # fmt: skip
    return 0


def _reproduce_all(args) -> int:
    """Every project experiment at its default size. Given again, it continues each resumable
    experiment from its train state (or restarts one stopped before its first save), and
    leaves a finished one as it is; a folder holding another config's run is refused unless
    --force."""
    from jaxattn.app import experiment
    from jaxattn.files.resume import can_resume

    everything = experiment.project()
    for exp in everything:  # before hours of work, not after
        _requirements(exp)
    for exp in everything:
        out, cfg = args.out / exp.name, exp.default_config()
        sweep = exp.in_all.get("sweep")
        if exp.resumable:
            resume = not args.force and can_resume(out)
            _run_experiment(
                exp, cfg, out, sweep, progress=not args.no_progress, force=not resume,
                resume=resume,
            )  # fmt: skip
        elif args.force or exp.finished is None or not exp.finished(out, cfg):
            _run_experiment(exp, cfg, out, sweep, progress=not args.no_progress, force=True,
                            resume=False)  # fmt: skip
        else:
            print(f"{out}: finished; left as it is")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["bench"]:  # the benchmark runner sets its own flags before jax starts
        import importlib

        return importlib.import_module("jaxattn.benchmarks.run").main(argv[1:])
    from jaxattn.core.errors import ConfigError
    from jaxattn.trainer import distributed

    worker = distributed.worker_cluster()  # a process of a multi-process run (supervised)
    if worker is None:
        try:
            args = _parse(argv)
            cluster = _cluster(args)
        except (UsageError, ConfigError, distributed.DistributedError) as err:
            print(f"error: {err}", file=sys.stderr)
            return EXIT_USAGE
        if cluster is not None:
            return distributed.supervise(argv, cluster)
        return _run(argv)
    distributed.adopt_supervisor_stdio()
    try:
        code = _run(argv, worker)
    except BaseException:  # a bug: its traceback, then out without waiting for the peers
        traceback.print_exc()
        code = 1
    sys.stdout.flush()
    sys.stderr.flush()
    if code != 0:  # leave at once: the runtime's shutdown would wait for (or abort on) peers
        os._exit(code)
    return code


def _cluster(args):
    """The processes of a ``reproduce`` run, sets ``--cpu-devices``; None for one process."""
    from jaxattn.trainer import distributed

    if "coordinator" not in vars(args):  # a command without _add_cluster_args
        return None
    if args.cpu_devices is not None and not 1 <= args.cpu_devices <= 4096:
        raise UsageError(f"jaxattn: --cpu-devices {args.cpu_devices}: must be in 1..4096")
    _use_all_cores(args.cpu_devices)
    return distributed.resolve(args.coordinator, args.num_processes, args.process_id)


def _run(argv: list[str], worker=None) -> int:
    """Parse and run a command; ``worker``: the cluster this process joins first."""
    _use_all_cores()
    from jaxattn.app.config import ConfigError
    from jaxattn.files.outputs import OutputError
    from jaxattn.trainer import distributed

    usage = (UsageError, ConfigError, OutputError, distributed.DistributedError)
    _notes_as_lines()
    main_thread = threading.current_thread() is threading.main_thread()
    before = signal.signal(signal.SIGTERM, _terminated) if main_thread else None
    hook, sys.unraisablehook = sys.unraisablehook, _interrupts_not_lost(sys.unraisablehook)
    try:
        return _run_command(argv, worker, usage)
    finally:
        sys.unraisablehook = hook
        if main_thread:
            signal.signal(signal.SIGTERM, before)


def _run_command(argv: list[str], worker, usage) -> int:
    """:func:`_run`'s command, each failure as one line and its exit code."""
    from jaxattn.files.checkpoint import CheckpointError
    from jaxattn.trainer import distributed
    from jaxattn.trainer.train import NonFiniteError

    args = None
    try:
        args = _parse(argv)
        if worker is not None:
            _use_all_cores(args.cpu_devices)
            distributed.join(worker)
        elif args.command == "reproduce":
            _start_backend()
        if args.command == "reproduce" and args.experiment == "all":
            return _reproduce_all(args)
        if args.command == "reproduce":
            return _reproduce(args)
        if args.command == "show" and args.what == "guiding":
            import importlib

            from jaxattn.app.experiment import SHOW

            show = importlib.import_module(SHOW[args.what])
            for path in show.main(args.out, progress=not args.no_progress):
                print(f"wrote {path}")
            return 0
        raise UsageError(f"jaxattn: unknown command {args.command}")
    except usage as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except (CheckpointError, NonFiniteError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    except OSError as err:  # a full disk, a folder that cannot be written: one line
        print(f"error: {_io_message(err, args)}", file=sys.stderr)
        return 1
    except distributed.PeerError as err:  # process 0 failed: the same line and code here
        print(f"error: {err}", file=sys.stderr)
        return EXIT_USAGE if err.kind in {e.__name__ for e in usage} else 1
    except KeyboardInterrupt as err:
        term = isinstance(err, Terminated)
        print(f"{'terminated (SIGTERM)' if term else 'interrupted'}{_resume_hint(args)}",
              file=sys.stderr)  # fmt: skip
        return 143 if term else 130
    except Exception as err:
        if worker is None or not distributed.is_runtime_failure(err):
            raise
        who = f"process {worker.process_id} of {worker.num_processes}"
        reason = str(err).splitlines()[0][:200] if str(err) else type(err).__name__
        print(f"error: {who}: lost a peer process or the coordinator ({reason})", file=sys.stderr)
        return EXIT_USAGE


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the command is, as Ctrl-C is: the run stops as it does on SIGINT
    (every checkpoint handed to the writer is written first), and can be resumed."""


def _terminated(signum, frame):
    raise Terminated()


def _interrupts_not_lost(hook=sys.unraisablehook):
    """``sys.unraisablehook`` that sends SIGTERM or SIGINT again when its exception was raised
    where Python can only drop it (in a gc callback, such as jax's): the signal then stops the
    command at its next step instead of being lost."""

    def unraisable(info):
        if isinstance(info.exc_value, KeyboardInterrupt):
            again = signal.SIGTERM if isinstance(info.exc_value, Terminated) else signal.SIGINT
            os.kill(os.getpid(), again)
            return
        hook(info)

    return unraisable


def _resume_hint(args) -> str:
    """``; continue with: jaxattn reproduce NAME --resume DIR`` for a resumable experiment's
    run, else ``""``."""
    if args is None or getattr(args, "command", None) != "reproduce" or "resume" not in vars(args):
        return ""
    out = args.resume or args.out
    return f"; continue with: jaxattn reproduce {args.experiment} --resume {out}"


def _notes_as_lines() -> None:
    """What a resume says of what it recovered (:class:`~jaxattn.files.outputs.RecoveryWarning`)
    as one ``note:`` line on stderr each; other warnings as Python shows them."""
    import warnings

    from jaxattn.files.outputs import RecoveryWarning

    shown = warnings.showwarning
    if getattr(shown, "jaxattn_notes", False):
        return

    def show(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, RecoveryWarning):
            print(f"note: {message}", file=sys.stderr)
        else:
            shown(message, category, filename, lineno, file, line)

    show.jaxattn_notes = True
    warnings.showwarning = show
    warnings.simplefilter("always", RecoveryWarning)


# What a full disk or a folder that cannot be written gives; the run can be continued once
# the folder is writable again.
WRITE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EACCES, errno.EPERM, errno.EROFS}


def _io_message(err: OSError, args) -> str:
    """One line for an I/O error of a command: the file or folder, the reason, and for a write
    that failed for want of space or permission how to go on once it is fixed."""
    reason = err.strerror or str(err) or type(err).__name__
    name = Path(os.fsdecode(err.filename)) if err.filename else None
    if err.errno not in WRITE_ERRNOS:
        return f"{name}: {reason}" if name else reason
    out = (getattr(args, "resume", None) or getattr(args, "out", None)) if args else None
    if out is None or name is None:
        what = str(name or out or "a file")
    elif name.absolute() == Path(out).absolute():
        what = "the folder"
    elif name.absolute().is_relative_to(Path(out).absolute()):
        what = str(name.absolute().relative_to(Path(out).absolute()))
    else:
        what = str(name)
    where = f"{out}: " if out is not None else ""
    again = "then run the command again"
    if out is not None and "resume" in vars(args):  # a resumable experiment
        again = f"then continue the run: jaxattn reproduce {args.experiment} --resume {out}"
    elif getattr(args, "experiment", None) == "all":
        again = f"then continue: jaxattn reproduce all --out {out}"
    if name is not None and name.exists() and not os.access(name, os.R_OK):
        return f"{where}cannot read {what} ({reason}); make it readable, {again}"
    return f"{where}cannot write {what} ({reason}); free space or make the folder writable, {again}"


def end_process(code: int) -> None:
    """Leave with ``code`` once a command is done, skipping the interpreter's teardown.

    When :func:`main` returns, a command has written and closed every file it makes; what is
    left of the process is teardown (freeing the XLA client, its thread pools and every module),
    which changes nothing on disk. So the
    streams and logs are flushed and the process ends with ``os._exit``. A process of a
    multi-process run ends normally instead: ``jax.distributed``'s shutdown talks to its peers.
    """
    from jaxattn.trainer import distributed

    if distributed.worker_cluster() is not None:
        sys.exit(code)
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def console() -> None:
    """The ``jaxattn`` command and ``python -m jaxattn.app.cli``: :func:`main`, then
    :func:`end_process`. (An exception from main, a bug, ends the normal way, traceback first.)"""
    end_process(main())


if __name__ == "__main__":
    console()

"""``jaxattn``: reproduce the paper's figures, show the arena, benchmark.

    jaxattn reproduce capture [--sets N] [--trials T] [--out DIR] [--set F=V ...]
                              [--sweep F=V1,V2 [--sweep G=W1,W2 ...]]
    jaxattn reproduce capture|guiding|depth ... --coordinator HOST:PORT --num-processes N
                                                --process-id I [--cpu-devices N]
    jaxattn reproduce guiding [--sets N] [--episodes E] [--out DIR] [--set F=V ...] [--resume DIR]
    jaxattn reproduce depth [--sets N] [--trials T] [--out DIR] [--set F=V ...] [--no-progress]
    jaxattn reproduce generalize [--sets N] [--episodes E] [--out DIR]
    jaxattn reproduce tuning [--sets N] [--trials T] [--out DIR] [--no-progress]
    jaxattn reproduce all [--out DIR]
    jaxattn show guiding [--out DIR]
    jaxattn bench [--quick] [--out DIR]

``jaxattn COMMAND --help`` explains every option and its default. Bad input is one line on stderr
naming the field, the value and what is allowed (with the fix for the common slips), exit code 2.
Every reproduce command ends by printing its final success table (``summary.json``).
"""

from __future__ import annotations

import argparse
import errno
import logging
import os
import sys
import textwrap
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
    "one value for every layer. E.g. --set task.sigma2=0.0225 --set learner.alpha=0.08,0. "
    "Every field and its default: jaxattn/app/config.py (default: none, the paper's values)"
)
SWEEP_HELP = (
    "train every value of one traced field in the same compiled call, one subfolder "
    "DIR/FIELD=VALUE per value, plus DIR/sweep.png and DIR/summary.json; repeat it for a grid "
    "over several fields (their Cartesian product, still one call; folders "
    "DIR/F1=V1,F2=V2, sweep.png a heatmap per learner). A grid whose estimated memory is "
    "above half of this machine's (JAXATTN_MEMORY_LIMIT=BYTES sets the limit) is refused. "
    "Values are "
    "comma-separated with no spaces: --sweep task.sigma2=0.15,0.0225. A per-layer field "
    "separates values with ';' and layers with ',' (quote it): --sweep 'learner.alpha=0.08;0.04' "
    "sweeps both layers together, --sweep 'learner.alpha=0.08,0;0,0.08' per-layer pairs. "
    "Sweepable: {fields} (default: no sweep)"
)
CAPTURE_EXAMPLES = """\
examples:
  jaxattn reproduce capture --sets 8 --trials 2000 --out results/quick
  jaxattn reproduce capture --sweep task.sigma2=0.15,0.0225 --out results/sigma2
  jaxattn reproduce capture --set learner.epsilon=0.05 --set learner.alpha=0.08,0 --out results/eps
  jaxattn reproduce capture --sweep 'learner.alpha=0.08;0.04' --sets 20 --out results/alpha
  jaxattn reproduce capture --resume results/sigma2     # continue (or finish) an interrupted run
"""
GUIDING_EXAMPLES = """\
examples:
  jaxattn reproduce guiding --sets 4 --episodes 10 --out results/guiding_quick
  jaxattn reproduce guiding --set estimator.hours=1 --out results/guiding_1h
  jaxattn reproduce guiding --resume results/guiding
"""


def _use_all_cores(cpu_devices: int | None = None) -> None:
    """Expose every CPU core (or ``cpu_devices``, from ``--cpu-devices``) as a JAX device (the
    trainer spreads sets over devices), and turn off XLA CPU's concurrency-optimised scheduler,
    under which vmapped MJX rollouts of 2,048 or more worlds hung after compiling with jax
    0.10.2 (README, "The jax 0.10.2 hang"); must run before jax is imported. A user's own
    XLA_FLAGS settings win, except over ``--cpu-devices``."""
    flags = os.environ.get("XLA_FLAGS", "")
    if cpu_devices is not None:
        flags = " ".join(
            f for f in flags.split() if "xla_force_host_platform_device_count" not in f
        )
        flags = f"{flags} --xla_force_host_platform_device_count={cpu_devices}"
    if "xla_force_host_platform_device_count" not in flags:
        n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
        flags = f"{flags} --xla_force_host_platform_device_count={n or 1}"
    if "xla_cpu_enable_concurrency_optimized_scheduler" not in flags:
        flags = f"{flags} --xla_cpu_enable_concurrency_optimized_scheduler=false"
    os.environ["XLA_FLAGS"] = flags.strip()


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

    threading.Thread(target=start, name="jaxattn-backend", daemon=True).start()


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


def _parser() -> argparse.ArgumentParser:
    from jaxattn.app.config import (  # plain dataclasses: no jax import
        SWEEPABLE,
        GeneralizeRunConfig,
        GuidingRunConfig,
        RunConfig,
    )
    from jaxattn.core import defaults as D  # plain values: no jax import

    cap_run, gd_run, gen_run = RunConfig(), GuidingRunConfig(), GeneralizeRunConfig()
    depth_sets, depth_trials = D.DEPTH_SETS, D.DEPTH_TRIALS
    p = _Parser(prog="jaxattn", description=_plain(__doc__.split("\n")[0]))
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    rep = sub.add_parser("reproduce", help="train and write a figure's files")
    rsub = rep.add_subparsers(dest="experiment", required=True, parser_class=_Parser)
    cap = rsub.add_parser(
        "capture",
        help="Fig. 3 (and Fig. 4) of the paper",
        description=_wrap(
            "Train sarsa1, sarsa2 and proposed (and run the two references) on the capture "
            "task; write metrics.json, fig3.png, fig4.png, dominance.json, policy.png and "
            "Q-table snapshots into --out, and print final success ± SE."
        ),
        epilog=CAPTURE_EXAMPLES,
    )
    cap.add_argument("--sets", type=int, help=f"sets (seeds) per learner (default {cap_run.sets})")
    cap.add_argument("--trials", type=int, help=f"trials per set (default {cap_run.trials})")
    _output_args(
        cap, "results/capture", set_help=SET_HELP,
        sweep_help=SWEEP_HELP.format(fields=", ".join(sorted(SWEEPABLE))),
        resume_help="continue the interrupted run in DIR with its saved config (flags given too "
        "must not change it); a finished run is left as it is (default: start afresh in --out)",
        cluster=True,
    )  # fmt: skip
    gd = rsub.add_parser(
        "guiding",
        help="Fig. 8: the guiding task, estimator pre-learning",
        description=_wrap(
            "Pre-learn the estimator, then train sarsa1, sarsa2, proposed and random primitives "
            "on the MJX guiding arena; write metrics.json, fig8.png, estimator.json into --out, "
            "and print final success ± SE."
        ),
        epilog=GUIDING_EXAMPLES,
    )
    gd.add_argument("--sets", type=int, help=f"sets (seeds) per learner (default {gd_run.sets})")
    gd.add_argument("--episodes", type=int, help=f"episodes per set (default {gd_run.episodes})")
    _output_args(
        gd, "results/guiding", set_help=SET_HELP,
        resume_help="continue the interrupted run in DIR with its saved config; a finished run "
        "is left as it is (default: start afresh in --out)",
        cluster=True,
    )  # fmt: skip
    dp = rsub.add_parser("depth", help="when does attentive depth pay? a (σ², n) phase diagram")
    dp.add_argument("--sets", type=int, help=f"sets (seeds) per cell (default {depth_sets})")
    dp.add_argument("--trials", type=int, help=f"trials per set (default {depth_trials})")
    _output_args(
        dp, "results/depth",
        set_help=SET_HELP + "; the grid's axes task.sigma2 and task.flip_every are not settable",
        cluster=True,
    )  # fmt: skip
    tn = rsub.add_parser(
        "tuning",
        help="does the proposed learner's advantage survive tuning α and ε per learner?",
        description=_wrap(
            "Tune α (every layer) x ε per learner on tuning sets, at σ² = 0.0225 and 0.15 and "
            "on the depth task (n = 2, σ² = 0.01); retrain each learner at its chosen point on "
            "disjoint evaluation sets; write tuning.json and tuning.png into --out and print the "
            "held-out final success ± SE and the paired differences."
        ),
    )
    tune_sets, tune_trials = D.TUNING_SETS, D.TUNING_TRIALS
    tn.add_argument("--sets", type=int, help=f"sets per phase (default {tune_sets})")
    tn.add_argument("--trials", type=int, help=f"trials per set (default {tune_trials})")
    _output_args(tn, "results/tuning")
    gen = rsub.add_parser(
        "generalize", help="sarsa1, sarsa2, proposed on gymnax's MountainCar, CartPole, Acrobot"
    )
    gen.add_argument("--sets", type=int, help=f"sets (seeds) per learner (default {gen_run.sets})")
    gen.add_argument("--episodes", type=int, help=f"episodes per set (default {gen_run.episodes})")
    _output_args(gen, "results/generalize")
    show = sub.add_parser("show", help="pictures of a task")
    ssub = show.add_subparsers(dest="what", required=True, parser_class=_Parser)
    sg = ssub.add_parser("guiding", help="force field, episodes and camera features of the arena")
    sg.add_argument(
        "--out", type=Path, default=Path("results/guiding_show"),
        help="output folder (default: %(default)s)",
    )  # fmt: skip
    sg.add_argument("--no-progress", action="store_true", help=PROGRESS_HELP)
    sub.add_parser("bench", help="throughput benchmarks: jaxattn bench [--quick] [--out DIR]")
    allp = rsub.add_parser(
        "all",
        help="every figure, paper scale",
        description=_wrap(
            "The capture sweep over σ² = 0.15, 0.0225 at paper scale, the depth grid, the "
            "tuning experiment, the guiding experiment and the generalisation at their default "
            "sizes (what make reproduce runs). Given again, it continues an interrupted "
            "experiment and leaves a finished one as it is."
        ),
    )
    allp.add_argument(
        "--out", type=Path, default=Path("results"),
        help="parent folder of capture/, depth/, tuning/, guiding/ and generalize/ "
        "(default: %(default)s)",
    )  # fmt: skip
    allp.add_argument("--no-progress", action="store_true", help=PROGRESS_HELP)
    allp.add_argument(
        "--force", action="store_true",
        help="start both experiments afresh, overwriting their folders (default: continue them)",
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
    return args


def _capture_config(args, base=None, base_sweep=None):
    """The config of the command line: ``base`` (default: the defaults) with the flags applied."""
    from jaxattn.app import config as C

    cfg = base or C.CaptureExperiment()
    cfg = C.apply_sets(cfg, args.assignments)
    if args.sets is not None:
        cfg = C.set_field(cfg, "run.sets", args.sets)
    if args.trials is not None:
        cfg = C.set_field(cfg, "run.trials", args.trials)
    sweep = base_sweep
    if len(args.sweep) == 1:
        sweep = C.parse_sweep(cfg, args.sweep[0])
    elif args.sweep:  # a grid: the Cartesian product of the fields' values
        sweep = C.parse_sweeps(cfg, args.sweep)
    cfg = C.validate(C.resolve(cfg))
    return cfg, sweep


def _finish(out: Path) -> None:
    """What every reproduce command prints at its end: the summary table (process 0, which
    wrote it) and the folder."""
    from jaxattn.files.summary import print_summary, read_summary
    from jaxattn.trainer import distributed

    summary = read_summary(out) if distributed.is_primary() else None
    if summary is not None:
        print_summary(summary["rows"], summary["field"])
    _print_wrote(out)


def _complete(err) -> None:
    from jaxattn.files.summary import print_summary, read_summary

    print(err)
    summary = read_summary(err.out)
    if summary is not None:
        print_summary(summary["rows"], summary["field"])


def _reproduce_capture(args) -> int:
    from jaxattn.experiments import capture
    from jaxattn.files.resume import RunComplete, saved_identity

    out = args.resume or args.out
    if args.resume and args.force:
        raise UsageError("jaxattn: --resume and --force exclude each other")
    base = base_sweep = None
    if args.resume:  # the saved config; flags given too must not change it
        base, base_sweep = capture.config_from_identity(saved_identity(out))
    cfg, sweep = _capture_config(args, base, base_sweep)
    try:
        capture.run(
            cfg, out, sweep, progress=not args.no_progress, force=args.force,
            resume=bool(args.resume),
        )  # fmt: skip
    except RunComplete as err:
        _complete(err)
        return 0
    _finish(out)
    return 0


def _print_wrote(out, detail: str = "") -> None:
    from jaxattn.trainer import distributed

    if distributed.is_primary():
        print(f"wrote {out}{detail}")
    else:
        n = distributed.process_count()
        print(f"process {distributed.process_index()} of {n}: done; process 0 wrote {out}")


def _reproduce_guiding(args) -> int:
    from jaxattn.app import config as C
    from jaxattn.experiments import guiding
    from jaxattn.files.resume import RunComplete, saved_identity

    out = args.resume or args.out
    if args.resume and args.force:
        raise UsageError("jaxattn: --resume and --force exclude each other")
    cfg = C.GuidingExperiment()
    if args.resume:  # the saved config; flags given too must not change it
        cfg = C.from_dict(C.GuidingExperiment, saved_identity(out)["config"])
    cfg = C.apply_sets(cfg, args.assignments)
    if args.sets is not None:
        cfg = C.set_field(cfg, "run.sets", args.sets)
    if args.episodes is not None:
        cfg = C.set_field(cfg, "run.episodes", args.episodes)
    C.validate_guiding(cfg)
    try:
        guiding.run(
            cfg, out, progress=not args.no_progress, force=args.force, resume=bool(args.resume)
        )
    except RunComplete as err:
        _complete(err)
        return 0
    _finish(out)
    return 0


def _depth_config(args):
    from jaxattn.app import config as C
    from jaxattn.experiments import depth

    for a in args.assignments:
        name = a.partition("=")[0].strip()
        if name in ("task.sigma2", "task.flip_every"):
            raise C.ConfigError(
                name, a.partition("=")[2], "an axis of the depth grid (not settable)"
            )
    cfg = C.apply_sets(depth.default_config(), args.assignments)
    if args.sets is not None:
        cfg = C.set_field(cfg, "run.sets", args.sets)
    if args.trials is not None:
        cfg = C.set_field(cfg, "run.trials", args.trials)
        cfg = C.set_field(cfg, "checkpoint.trials", (args.trials,))
    return C.validate(C.resolve(cfg))


def _reproduce_depth(args) -> int:
    from jaxattn.experiments import depth

    rec = depth.run(_depth_config(args), args.out, progress=not args.no_progress, force=args.force)
    t = rec["timing"]
    ran = f"compile {t['compile_s']:.1f} s, train {t['run_s']:.1f} s, {t['chunk_backend']}"
    _print_wrote(args.out, f" ({ran}, {t['device']})")
    return 0


def _reproduce_tuning(args) -> int:
    from jaxattn.app import config as C
    from jaxattn.experiments import tuning

    cfg = tuning.default_config()
    if args.sets is not None:
        cfg = C.set_field(cfg, "run.sets", args.sets)
    if args.trials is not None:
        cfg = C.set_field(cfg, "run.trials", args.trials)
        cfg = C.set_field(cfg, "checkpoint.trials", (args.trials,))
    cfg = C.validate(C.resolve(cfg))
    record = tuning.run(cfg, args.out, progress=not args.no_progress, force=args.force)
    print("\n".join(tuning.summary_lines(record)))
    _print_wrote(args.out)
    return 0


def _needs_gymnax() -> None:
    import importlib.util

    if importlib.util.find_spec("gymnax") is None:
        raise UsageError("jaxattn: this command needs gymnax: pip install -e '.[gymnax]'")


def _reproduce_generalize(args) -> int:
    from jaxattn.app import config as C

    _needs_gymnax()
    cfg = C.GeneralizeExperiment()
    if args.sets is not None:
        cfg = C.set_field(cfg, "run.sets", args.sets)
    if args.episodes is not None:
        cfg = C.set_field(cfg, "run.episodes", args.episodes)
    C.validate_generalize(cfg)
    from jaxattn.experiments import generalize

    record = generalize.run(cfg, args.out, progress=not args.no_progress, force=args.force)
    print("\n".join(generalize.summary_lines(record)))
    print(f"wrote {args.out}")
    return 0


def _reproduce_all(args) -> int:
    """Every figure at paper scale. Re-running continues each experiment from its train state
    (or restarts one stopped before its first save) and leaves a finished one as it is; a folder
    holding another config's run is refused unless --force."""
    _needs_gymnax()  # before hours of work, not after
    from jaxattn.app import config as C
    from jaxattn.experiments import capture, depth, generalize, guiding, tuning
    from jaxattn.files.resume import RunComplete, can_resume

    def resuming(out):  # something to continue, else start afresh (nothing finished is lost)
        return not args.force and can_resume(out)

    def resumable(name, run, cfg, **extra):
        out = args.out / name
        resume = resuming(out)
        try:
            run(cfg, out, progress=not args.no_progress, force=not resume, resume=resume, **extra)
        except RunComplete as err:
            _complete(err)
            return
        _finish(out)

    resumable("capture", capture.run, C.CaptureExperiment(), sweep=("task.sigma2", [0.15, 0.0225]))
    out, cfg = args.out / "depth", depth.default_config()
    if args.force or not depth.finished(out, cfg):  # a finished grid is not trained again
        depth.run(cfg, out, progress=not args.no_progress, force=True)
    print(f"wrote {out}")
    out, cfg = args.out / "tuning", tuning.default_config()
    if args.force or not tuning.finished(out, cfg):  # a finished tuning is not run again
        tuning.run(cfg, out, progress=not args.no_progress, force=True)
    print(f"wrote {out}")
    resumable("guiding", guiding.run, C.GuidingExperiment())
    generalize.run(
        C.GeneralizeExperiment(),
        args.out / "generalize",
        progress=not args.no_progress,
        force=True,  # minutes, not hours: no train state to continue
    )
    print(f"wrote {args.out / 'generalize'}")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["bench"]:  # the benchmark runner sets its own flags before jax starts
        from jaxattn.benchmarks import run as bench_run

        return bench_run.main(argv[1:])
    from jaxattn.trainer import distributed

    worker = distributed.worker_cluster()  # a process of a multi-process run (supervised)
    if worker is None:
        try:
            args = _parse(argv)
            cluster = _cluster(args)
        except (UsageError, distributed.DistributedError) as err:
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
    from jaxattn.files.checkpoint import CheckpointError
    from jaxattn.files.outputs import OutputError
    from jaxattn.trainer import distributed
    from jaxattn.trainer.train import NonFiniteError

    usage = (UsageError, ConfigError, OutputError, distributed.DistributedError)
    args = None
    try:
        args = _parse(argv)
        if worker is not None:
            _use_all_cores(args.cpu_devices)
            distributed.join(worker)
        elif args.command == "reproduce":
            _start_backend()
        if args.command == "reproduce" and args.experiment == "capture":
            return _reproduce_capture(args)
        if args.command == "reproduce" and args.experiment == "guiding":
            return _reproduce_guiding(args)
        if args.command == "reproduce" and args.experiment == "depth":
            return _reproduce_depth(args)
        if args.command == "reproduce" and args.experiment == "generalize":
            return _reproduce_generalize(args)
        if args.command == "reproduce" and args.experiment == "tuning":
            return _reproduce_tuning(args)
        if args.command == "reproduce" and args.experiment == "all":
            return _reproduce_all(args)
        if args.command == "show" and args.what == "guiding":
            from jaxattn.experiments import show_guiding

            for path in show_guiding.main(args.out, progress=not args.no_progress):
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
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as err:
        if worker is None or not distributed.is_runtime_failure(err):
            raise
        who = f"process {worker.process_id} of {worker.num_processes}"
        reason = str(err).splitlines()[0][:200] if str(err) else type(err).__name__
        print(f"error: {who}: lost a peer process or the coordinator ({reason})", file=sys.stderr)
        return EXIT_USAGE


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
    if out is not None and "resume" in vars(args):  # capture, guiding
        again = f"then continue the run: jaxattn reproduce {args.experiment} --resume {out}"
    elif getattr(args, "experiment", None) == "all":
        again = f"then continue: jaxattn reproduce all --out {out}"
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

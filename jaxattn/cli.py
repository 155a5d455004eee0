"""``jaxattn``: reproduce the paper's figures, show the arena, benchmark.

    jaxattn reproduce capture [--sets N] [--trials T] [--out DIR] [--set F=V ...] [--sweep F=V1,V2]
    jaxattn reproduce capture|guiding|depth ... --coordinator HOST:PORT --num-processes N
                                                --process-id I [--cpu-devices N]
    jaxattn reproduce guiding [--sets N] [--episodes E] [--out DIR] [--set F=V ...] [--resume DIR]
    jaxattn reproduce depth [--sets N] [--trials T] [--out DIR] [--set F=V ...] [--no-progress]
    jaxattn reproduce generalize [--sets N] [--episodes E] [--out DIR]
    jaxattn reproduce all [--out DIR]
    jaxattn show guiding [--out DIR]
    jaxattn bench [--quick] [--out DIR]

Bad input is one line on stderr naming the field, the value and what is allowed, and exit code 2.
"""

from __future__ import annotations

import argparse
import os
import sys
import traceback
from pathlib import Path

EXIT_USAGE = 2


class UsageError(Exception):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, no traceback
        raise UsageError(f"{self.prog}: {message}")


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


def _add_cluster_args(p: argparse.ArgumentParser) -> None:
    """The flags of a run spread over processes and hosts (README, "Several processes")."""
    g = p.add_argument_group(
        "several processes (jax.distributed; none given: SLURM and the clusters JAX detects)"
    )
    g.add_argument("--coordinator", metavar="HOST:PORT", help="process 0's address, free port")
    g.add_argument("--num-processes", type=int, metavar="N", help="processes in the run")
    g.add_argument("--process-id", type=int, metavar="I", help="this process, 0..N-1")
    g.add_argument(
        "--cpu-devices", type=int, metavar="N", help="CPU devices of this process (default: cores)"
    )


def _parser() -> argparse.ArgumentParser:
    from jaxattn.config import (  # plain dataclasses: no jax import
        GeneralizeRunConfig,
        GuidingRunConfig,
        RunConfig,
    )

    cap_run, gd_run, gen_run = RunConfig(), GuidingRunConfig(), GeneralizeRunConfig()
    depth_sets, depth_trials = 20, 20000  # experiments.depth.SETS, TRIALS (no jax import here)
    p = _Parser(prog="jaxattn", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    rep = sub.add_parser("reproduce", help="train and write a figure's files")
    rsub = rep.add_subparsers(dest="experiment", required=True, parser_class=_Parser)
    cap = rsub.add_parser("capture", help="Fig. 3 (and Fig. 4) of the paper")
    cap.add_argument("--sets", type=int, help=f"sets (seeds) per learner (default {cap_run.sets})")
    cap.add_argument("--trials", type=int, help=f"trials per set (default {cap_run.trials})")
    cap.add_argument("--out", type=Path, default=Path("results/capture"))
    cap.add_argument("--set", dest="sets_", action="append", default=[], metavar="FIELD=VALUE")
    cap.add_argument("--sweep", action="append", default=[], metavar="FIELD=V1,V2,...")
    cap.add_argument("--no-progress", action="store_true")
    cap.add_argument("--force", action="store_true", help="overwrite an existing --out folder")
    cap.add_argument(
        "--resume",
        type=Path,
        metavar="DIR",
        help="continue the interrupted run in DIR (its saved config, or the same flags)",
    )
    _add_cluster_args(cap)
    gd = rsub.add_parser("guiding", help="Fig. 8: the guiding task, estimator pre-learning")
    gd.add_argument("--sets", type=int, help=f"sets (seeds) per learner (default {gd_run.sets})")
    gd.add_argument("--episodes", type=int, help=f"episodes per set (default {gd_run.episodes})")
    gd.add_argument("--out", type=Path, default=Path("results/guiding"))
    gd.add_argument("--set", dest="sets_", action="append", default=[], metavar="FIELD=VALUE")
    gd.add_argument("--no-progress", action="store_true")
    gd.add_argument("--force", action="store_true", help="overwrite an existing --out folder")
    gd.add_argument("--resume", type=Path, metavar="DIR", help="continue the run in DIR")
    _add_cluster_args(gd)
    dp = rsub.add_parser("depth", help="when does attentive depth pay? a (σ², n) phase diagram")
    dp.add_argument("--sets", type=int, help=f"sets (seeds) per cell (default {depth_sets})")
    dp.add_argument("--trials", type=int, help=f"trials per set (default {depth_trials})")
    dp.add_argument("--out", type=Path, default=Path("results/depth"))
    dp.add_argument("--set", dest="sets_", action="append", default=[], metavar="FIELD=VALUE")
    dp.add_argument("--no-progress", action="store_true")
    dp.add_argument("--force", action="store_true", help="overwrite an existing --out folder")
    _add_cluster_args(dp)
    gen = rsub.add_parser(
        "generalize", help="sarsa1, sarsa2, proposed on gymnax's MountainCar, CartPole, Acrobot"
    )
    gen.add_argument("--sets", type=int, help=f"sets (seeds) per learner (default {gen_run.sets})")
    gen.add_argument("--episodes", type=int, help=f"episodes per set (default {gen_run.episodes})")
    gen.add_argument("--out", type=Path, default=Path("results/generalize"))
    gen.add_argument("--no-progress", action="store_true")
    gen.add_argument("--force", action="store_true", help="overwrite an existing --out folder")
    show = sub.add_parser("show", help="pictures of a task")
    ssub = show.add_subparsers(dest="what", required=True, parser_class=_Parser)
    sg = ssub.add_parser("guiding", help="force field, episodes and camera features of the arena")
    sg.add_argument("--out", type=Path, default=Path("results/guiding_show"))
    sub.add_parser("bench", help="throughput benchmarks: jaxattn bench [--quick] [--out DIR]")
    allp = rsub.add_parser("all", help="every figure, paper scale")
    allp.add_argument("--out", type=Path, default=Path("results"))
    allp.add_argument("--no-progress", action="store_true")
    allp.add_argument("--force", action="store_true", help="overwrite existing result folders")
    return p


def _capture_config(args, base=None, base_sweep=None):
    """The config of the command line: ``base`` (default: the defaults) with the flags applied."""
    from jaxattn import config as C

    cfg = base or C.CaptureExperiment()
    cfg = C.apply_sets(cfg, args.sets_)
    if args.sets is not None:
        cfg = C.set_field(cfg, "run.sets", args.sets)
    if args.trials is not None:
        cfg = C.set_field(cfg, "run.trials", args.trials)
    if len(args.sweep) > 1:
        raise C.ConfigError("--sweep", args.sweep, "one sweep field at a time")
    sweep = C.parse_sweep(cfg, args.sweep[0]) if args.sweep else base_sweep
    cfg = C.validate(C.resolve(cfg))
    return cfg, sweep


def _reproduce_capture(args) -> int:
    from experiments import capture, common

    out = args.resume or args.out
    if args.resume and args.force:
        raise UsageError("jaxattn: --resume and --force exclude each other")
    base = base_sweep = None
    if args.resume:  # the saved config; flags given too must not change it
        base, base_sweep = capture.config_from_identity(common.saved_identity(out))
    cfg, sweep = _capture_config(args, base, base_sweep)
    capture.run(
        cfg, out, sweep, progress=not args.no_progress, force=args.force, resume=bool(args.resume)
    )
    _print_wrote(out)
    return 0


def _print_wrote(out, detail: str = "") -> None:
    from jaxattn import distributed

    if distributed.is_primary():
        print(f"wrote {out}{detail}")
    else:
        n = distributed.process_count()
        print(f"process {distributed.process_index()} of {n}: done; process 0 wrote {out}")


def _reproduce_guiding(args) -> int:
    from experiments import common, guiding
    from jaxattn import config as C

    out = args.resume or args.out
    if args.resume and args.force:
        raise UsageError("jaxattn: --resume and --force exclude each other")
    cfg = C.GuidingExperiment()
    if args.resume:  # the saved config; flags given too must not change it
        cfg = C.from_dict(C.GuidingExperiment, common.saved_identity(out)["config"])
    cfg = C.apply_sets(cfg, args.sets_)
    if args.sets is not None:
        cfg = C.set_field(cfg, "run.sets", args.sets)
    if args.episodes is not None:
        cfg = C.set_field(cfg, "run.episodes", args.episodes)
    C.validate_guiding(cfg)
    guiding.run(cfg, out, progress=not args.no_progress, force=args.force, resume=bool(args.resume))
    _print_wrote(out)
    return 0


def _depth_config(args):
    from experiments import depth
    from jaxattn import config as C

    for a in args.sets_:
        name = a.partition("=")[0].strip()
        if name in ("task.sigma2", "task.flip_every"):
            raise C.ConfigError(
                name, a.partition("=")[2], "an axis of the depth grid (not settable)"
            )
    cfg = C.apply_sets(depth.default_config(), args.sets_)
    if args.sets is not None:
        cfg = C.set_field(cfg, "run.sets", args.sets)
    if args.trials is not None:
        cfg = C.set_field(cfg, "run.trials", args.trials)
        cfg = C.set_field(cfg, "checkpoint.trials", (args.trials,))
    return C.validate(C.resolve(cfg))


def _reproduce_depth(args) -> int:
    from experiments import depth

    rec = depth.run(_depth_config(args), args.out, progress=not args.no_progress, force=args.force)
    t = rec["timing"]
    ran = f"compile {t['compile_s']:.1f} s, train {t['run_s']:.1f} s, {t['chunk_backend']}"
    _print_wrote(args.out, f" ({ran}, {t['device']})")
    return 0


def _needs_gymnax() -> None:
    import importlib.util

    if importlib.util.find_spec("gymnax") is None:
        raise UsageError("jaxattn: this command needs gymnax: pip install -e '.[gymnax]'")


def _reproduce_generalize(args) -> int:
    from jaxattn import config as C

    _needs_gymnax()
    cfg = C.GeneralizeExperiment()
    if args.sets is not None:
        cfg = C.set_field(cfg, "run.sets", args.sets)
    if args.episodes is not None:
        cfg = C.set_field(cfg, "run.episodes", args.episodes)
    C.validate_generalize(cfg)
    from experiments import generalize

    record = generalize.run(cfg, args.out, progress=not args.no_progress, force=args.force)
    print("\n".join(generalize.summary_lines(record)))
    print(f"wrote {args.out}")
    return 0


def _reproduce_all(args) -> int:
    """Every figure at paper scale. Re-running continues each experiment from its train state
    (a finished one just rewrites its files); a folder holding another config's run is refused
    unless --force."""
    _needs_gymnax()  # before hours of work, not after
    from experiments import capture, common, depth, generalize, guiding
    from jaxattn import config as C

    def resuming(out):  # a train state to continue, else start afresh (nothing finished is lost)
        return not args.force and common.state_path(out).exists()

    out = args.out / "capture"
    resume = resuming(out)
    capture.run(
        C.CaptureExperiment(),
        out,
        ("task.sigma2", [0.15, 0.0225]),
        progress=not args.no_progress,
        force=not resume,
        resume=resume,
    )
    out, cfg = args.out / "depth", depth.default_config()
    if args.force or not depth.finished(out, cfg):  # a finished grid is not trained again
        depth.run(cfg, out, progress=not args.no_progress, force=True)
    out = args.out / "guiding"
    resume = resuming(out)
    guiding.run(
        C.GuidingExperiment(),
        out,
        progress=not args.no_progress,
        force=not resume,
        resume=resume,
    )
    generalize.run(
        C.GeneralizeExperiment(),
        args.out / "generalize",
        progress=not args.no_progress,
        force=True,  # minutes, not hours: no train state to continue
    )
    print(f"wrote {args.out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["bench"]:  # the benchmark runner sets its own flags before jax starts
        from benchmarks import run as bench_run

        return bench_run.main(argv[1:])
    from jaxattn import distributed

    worker = distributed.worker_cluster()  # a process of a multi-process run (supervised)
    if worker is None:
        try:
            args = _parser().parse_args(argv)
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
    from jaxattn import distributed

    if "coordinator" not in vars(args):  # a command without _add_cluster_args
        return None
    if args.cpu_devices is not None and not 1 <= args.cpu_devices <= 4096:
        raise UsageError(f"jaxattn: --cpu-devices {args.cpu_devices}: must be in 1..4096")
    _use_all_cores(args.cpu_devices)
    return distributed.resolve(args.coordinator, args.num_processes, args.process_id)


def _run(argv: list[str], worker=None) -> int:
    """Parse and run a command; ``worker``: the cluster this process joins first."""
    _use_all_cores()
    from experiments.common import OutputError
    from jaxattn import distributed
    from jaxattn.checkpoint import CheckpointError
    from jaxattn.config import ConfigError
    from jaxattn.train import NonFiniteError

    usage = (UsageError, ConfigError, OutputError, distributed.DistributedError)
    try:
        args = _parser().parse_args(argv)
        if worker is not None:
            _use_all_cores(args.cpu_devices)
            distributed.join(worker)
        if args.command == "reproduce" and args.experiment == "capture":
            return _reproduce_capture(args)
        if args.command == "reproduce" and args.experiment == "guiding":
            return _reproduce_guiding(args)
        if args.command == "reproduce" and args.experiment == "depth":
            return _reproduce_depth(args)
        if args.command == "reproduce" and args.experiment == "generalize":
            return _reproduce_generalize(args)
        if args.command == "reproduce" and args.experiment == "all":
            return _reproduce_all(args)
        if args.command == "show" and args.what == "guiding":
            from experiments import show_guiding

            for path in show_guiding.main(args.out):
                print(f"wrote {path}")
            return 0
        raise UsageError(f"jaxattn: unknown command {args.command}")
    except usage as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except (CheckpointError, NonFiniteError) as err:
        print(f"error: {err}", file=sys.stderr)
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


if __name__ == "__main__":
    sys.exit(main())

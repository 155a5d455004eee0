"""Shared helpers of the experiments: atomic files, versions, value formatting."""

from __future__ import annotations

import json
import os
import platform
import secrets
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np


def write_json(path: Path, data, indent: int | None = 1) -> Path:
    """Write JSON atomically: a temporary file in the same folder, then rename.

    The file gets the permissions of any other new file (``0o666`` less the umask, as the
    figures get), not ``tempfile``'s private ``0o600``. ``indent=None`` writes it compact, with
    Python's C encoder: for files of long arrays (``metrics.json``: a paper-scale capture run's
    3.4 MB took 0.19 s indented and 0.09 s compact on the 2-core CPU). A write that fails (a
    full disk) removes the temporary file and raises an :class:`OSError` naming ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.{secrets.token_hex(6)}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(json.dumps(data, indent=indent, allow_nan=False))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as err:
        Path(tmp).unlink(missing_ok=True)
        if err.errno is not None and (err.filename is None or os.fspath(err.filename) == str(tmp)):
            raise OSError(err.errno, err.strerror, str(path)) from None
        raise
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def metrics_record(
    task: str, config: dict, sets: int, trials: int, success, result, window: int,
    start: int, **timing,
) -> dict:  # fmt: skip
    """``metrics.json`` of one config: the schema shared by every experiment.

    ``success`` bool [sets, runs, trials]; ``result`` the :class:`jaxattn.train.TrainResult`;
    ``timing`` extra timings (seconds) listed after ``run_s``.
    """
    from jaxattn.analysis import success_metrics

    return {
        "task": task,
        "config": config,
        "sets": sets,
        "trials": trials,
        **success_metrics(success, result.run_names, window),
        "timing": timing_record(result, **timing, resumed_from_trial=start),
        "versions": versions(),
    }


def timing_record(result, **extra) -> dict:
    """The ``timing`` block of a result file: compile and run seconds of the train call,
    ``extra``, and where it ran (platform, chunk backend, devices)."""
    return {
        "compile_s": result.compile_s,
        "run_s": result.run_s,
        **extra,
        "backend": result.backend,
        "chunk_backend": result.chunk_backend,
        "device": result.device,
    }


def import_in_background(*modules: str) -> None:
    """Import ``modules`` (e.g. the figure code) on a thread while the caller compiles and
    trains: XLA releases the interpreter, so the import costs no wall time on a second core."""
    import importlib
    import threading

    def load():
        for m in modules:
            importlib.import_module(m)

    threading.Thread(target=load, name="jaxattn-imports", daemon=True).start()


FIGURE_WORKERS_ENV = "JAXATTN_FIGURE_WORKERS"
FIGURE_WORKERS_MIN_CORES = 8


def figure_workers() -> int:
    """How many processes draw a run's figures beside the main one.

    ``JAXATTN_FIGURE_WORKERS`` if set (a whole number >= 0), else 3 on a machine of at least
    :data:`FIGURE_WORKERS_MIN_CORES` cores and 0 below. A worker's start (an interpreter that
    imports numpy, matplotlib and the figure code: about 2 s of one core) overlaps the compile
    and the training, which is free where cores are idle (a GPU host) but on the 2-core CPU
    would slow the training more than drawing in parallel saves.
    """
    value = os.environ.get(FIGURE_WORKERS_ENV)
    if value is None:
        return 3 if (os.cpu_count() or 1) >= FIGURE_WORKERS_MIN_CORES else 0
    try:
        n = int(value)
    except ValueError:
        n = -1
    if n < 0:
        from jaxattn.config import ConfigError

        raise ConfigError(FIGURE_WORKERS_ENV, value, "must be a whole number >= 0")
    return n


def _figure_worker_start(modules: tuple[str, ...]) -> None:
    """In a figure worker, before anything else: no accelerator (a figure needs none, and a
    second process on the GPU would take its memory), then the figure modules."""
    import importlib

    os.environ["JAX_PLATFORMS"] = "cpu"
    if "jax" in sys.modules:
        sys.modules["jax"].config.update("jax_platforms", "cpu")
    for m in modules:
        importlib.import_module(m)
    warm_figures()


def warm_figures() -> None:
    """Draw one small figure into memory: what a process's first figure pays once (the font
    cache, text layout, the constrained layout engine, colour bars, the PNG encoder), paid by a
    figure worker while the command trains. Touches no file."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = np.arange(8.0)
    fig, (a, b) = plt.subplots(1, 2, figsize=(4, 2), layout="constrained")
    a.plot(x, x, label="σ² ẏ Δx")
    a.fill_between(x, x - 1, x + 1, alpha=0.2)
    a.legend()
    a.set_title("warm-up")
    fig.colorbar(b.imshow(np.outer(x, x), cmap="RdBu_r"), ax=b)
    fig.suptitle("σ² = 0.15")
    fig.savefig(io.BytesIO(), dpi=120, format="png")
    plt.close(fig)


def _figure_call(target: str, args: tuple):
    import importlib

    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)(*args)


def _inline(target: str, args: tuple):
    import concurrent.futures

    done = concurrent.futures.Future()
    try:
        done.set_result(_figure_call(target, args))
    except Exception as err:
        done.set_exception(err)
    return done


class FigureWorkers:
    """Files drawn by ``n`` spawned worker processes at once, or (``n = 0``) in this process.

    ``submit("module:function", *args)`` returns a future of ``function(*args)`` and
    :meth:`gather` waits for them all; the arguments travel pickled (NumPy arrays and configs,
    never JAX arrays). The workers start on entering the ``with`` block, so that they import
    (and draw a first figure, :func:`warm_figures`) while the caller compiles and trains;
    leaving it cancels what was not started and stops the workers, so the caller gathers
    first. With ``n = 0`` a call runs at submit, and its error is the future's.
    """

    def __init__(self, n: int, modules: tuple[str, ...] = ()):
        self.n, self.modules, self._pool = n, tuple(modules), None
        self._given: list = []  # (future, target, args) of every submit

    def __enter__(self):
        if self.n > 0:
            import concurrent.futures
            import multiprocessing

            self._pool = concurrent.futures.ProcessPoolExecutor(
                self.n,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_figure_worker_start,
                initargs=(self.modules,),
            )
            for _ in range(self.n):  # start every worker now (the pool starts them lazily)
                self._pool.submit(int)
        return self

    def submit(self, target: str, *args):
        if self._pool is not None:
            future = self._pool.submit(_figure_call, target, args)
        else:
            future = _inline(target, args)
        self._given.append((future, target, args))
        return future

    def gather(self) -> list:
        """The results of every call submitted so far, in order; a call whose worker process
        died (or that could not start: a broken pool) is run again in this process."""
        import concurrent.futures.process

        given, self._given = self._given, []
        out = []
        for future, target, args in given:
            try:
                out.append(future.result())
            except concurrent.futures.process.BrokenProcessPool:
                out.append(_inline(target, args).result())
        return out

    def __exit__(self, kind, err, tb):
        # The workers are stopped, not waited for: once the caller has its figures, what is
        # left of a worker is its interpreter's teardown (0.4 s on a GPU host), which writes
        # nothing. (Left to end by themselves, they would outlive a command that leaves with
        # os._exit, waiting for work that never comes.)
        if self._pool is None:
            return
        pool, self._pool = self._pool, None
        workers = list(getattr(pool, "_processes", {}).values())
        for p in workers:
            p.terminate()
        # (quick once they are gone; frees the pool's queues and their semaphores now, which
        # multiprocessing's resource tracker would otherwise report as leaked)
        pool.shutdown(wait=True, cancel_futures=True)


def versions() -> dict:
    import jax
    import jaxlib
    import numpy

    import jaxattn

    return {
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "numpy": numpy.__version__,
        "jaxattn": jaxattn.__version__,
    }


def format_value(v) -> str:
    if isinstance(v, tuple | list):
        return ",".join(format_value(x) for x in v)
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


# -- resumable runs ------------------------------------------------------------------------------


class OutputError(RuntimeError):
    """The output folder cannot be used as asked (exists, or has nothing to resume)."""


class RunComplete(Exception):
    """``--resume`` of a run that has finished: nothing to do, and no file is changed."""

    def __init__(self, out: Path, trial: int):
        self.out, self.trial = Path(out), trial
        super().__init__(f"{out}: the run is complete (at {trial} of {trial}); nothing to resume")


STATE_DIR = ("checkpoints", "train_state")
IDENTITY = "config.json"  # the resolved config and sweep, written before anything compiles
AUTO_EVERY_S = 60.0  # checkpoint.every = 0: save the train state at most once a minute


@dataclass
class SavedState:
    trial: int
    tables: tuple  # learner tables [W, S, L, cells, A] per layer
    success: np.ndarray  # bool [W, S, runs, trial]


def state_path(out: Path) -> Path:
    return Path(out).joinpath(*STATE_DIR)


def _resumable(out: Path) -> Path | None:
    """The train state of ``out`` if it has one; ``None`` if it only has ``config.json`` (a run
    stopped before its first save, which resumes from trial 0); else a one-line error."""
    out = Path(out)
    if not out.is_dir():
        raise OutputError(
            f"{out}: no such folder; --resume takes the --out folder of an earlier run"
        )
    path = state_path(out)
    if path.exists():
        return path
    if (out / IDENTITY).exists():
        return None
    raise OutputError(f"{out}: nothing to resume (no {IDENTITY} or {'/'.join(STATE_DIR)})")


def can_resume(out: Path) -> bool:
    """``out`` holds a run to continue: a train state, or the ``config.json`` of one stopped
    before its first save."""
    out = Path(out)
    return state_path(out).exists() or (out / IDENTITY).exists()


def saved_identity(out: Path) -> dict:
    """The identity (config, sweep) of the run in ``out``: its train state's, or the
    ``config.json`` it wrote before compiling (read by process 0 of a multi-process run, which
    alone has the folder, and handed to all)."""
    from jaxattn import checkpoint as ckpt
    from jaxattn import distributed

    def read():
        path = _resumable(out)
        if path is None:
            return json.loads((Path(out) / IDENTITY).read_text())["identity"]
        return ckpt.read_meta(path)["identity"]

    return distributed.on_primary(read)


def write_identity(out: Path, ident: dict) -> Path:
    """``config.json``: what a resume needs to restart the run, written before compiling."""
    return write_json(Path(out) / IDENTITY, {"identity": ident, "versions": versions()})


def prepare_output(
    out: Path, ident: dict, force: bool, resume: bool, total: int | None = None
) -> SavedState | None:
    """Refuse to clobber a results folder; with ``resume`` load its train state (``None``: a run
    stopped before its first save, restarted from trial 0). Otherwise write ``config.json``.
    In a multi-process run process 0 alone does this and hands the train state to every process.

    A resume of a run whose train state is at its last trial (``total``) and which wrote its
    :data:`SUMMARY` raises :class:`RunComplete` and changes nothing.
    """
    from jaxattn import distributed

    return distributed.on_primary(_prepare_output, out, ident, force, resume, total)


def _prepare_output(
    out: Path, ident: dict, force: bool, resume: bool, total: int | None
) -> SavedState | None:
    from jaxattn import checkpoint as ckpt
    from jaxattn import distributed

    out = Path(out)
    if resume:
        path = _resumable(out)
        if path is None:
            saved_ident = json.loads((out / IDENTITY).read_text())["identity"]
            if saved_ident != ident:
                diff = ckpt.first_difference(saved_ident, ident)
                raise OutputError(f"{out}: cannot resume with a different config ({diff})")
            return None
        saved = ckpt.load(path)
        if saved.meta.get("identity") != ident:
            diff = ckpt.first_difference(saved.meta.get("identity"), ident)
            raise OutputError(f"{out}: cannot resume with a different config ({diff})")
        processes, now = saved.meta.get("processes", 1), distributed.process_count()
        if processes != now:
            raise OutputError(
                f"{out}: its train state was written by {processes} process(es); resume it "
                f"with --num-processes {processes}, not {now}"
            )
        if total is not None and saved.trial >= total and (out / SUMMARY).exists():
            raise RunComplete(out, saved.trial)
        bits = saved.arrays["success_bits"]
        shape = tuple(saved.meta["success_shape"])
        success = np.unpackbits(bits, axis=-1, count=shape[-1]).astype(bool).reshape(shape)
        n_layers = len([k for k in saved.arrays["tables"] if k.startswith("layer")])
        tables = tuple(saved.arrays["tables"][f"layer{k + 1}"] for k in range(n_layers))
        return SavedState(trial=saved.trial, tables=tables, success=success)
    if out.exists() and any(out.iterdir()):
        if not force:
            raise OutputError(
                f"{out} exists and is not empty: pass --force to overwrite it, "
                f"or --resume {out} to continue it"
            )
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    write_identity(out, ident)
    return None


class BackgroundWrites:
    """Checkpoint writes on one background thread, in the order they are given, while the
    caller goes on training or drawing figures (the writes are mostly orbax and file I/O).

    What is handed over must be the caller's to give away: host arrays it no longer changes. A
    write that failed is raised by the next :meth:`submit` or by :meth:`wait`, and the writes
    given after it are not made: the files on disk stay those of the writes before it (a train
    state saved after a snapshot that was lost would resume into a run without that snapshot).
    Leaving the ``with`` block waits for every write, also when the block raised (then a write's
    own error is dropped for the block's), so that nothing computed is lost to an early return.
    ``busy_s`` is the writer's time.
    """

    def __init__(self):
        self._pool = None
        self._pending: list = []
        self._failed: BaseException | None = None
        self.busy_s = 0.0

    def __enter__(self):
        import concurrent.futures

        self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="jaxattn-writes")
        return self

    def submit(self, fn, *args) -> None:
        for f in [f for f in self._pending if f.done()]:
            self._pending.remove(f)
            f.result()

        def timed():
            if self._failed is not None:  # an earlier write failed: this one is not made
                raise self._failed
            t0 = time.perf_counter()
            try:
                fn(*args)
            except BaseException as err:
                self._failed = err
                raise
            finally:
                self.busy_s += time.perf_counter() - t0

        self._pending.append(self._pool.submit(timed))

    def wait(self) -> None:
        """Block until every write given so far is on disk; raise the first that failed."""
        pending, self._pending = self._pending, []
        for f in pending:
            f.result()

    def __exit__(self, kind, err, tb):
        try:
            if kind is None:
                self.wait()
            else:
                import concurrent.futures

                concurrent.futures.wait(self._pending)
        finally:
            self._pool.shutdown()


class StateSaver:
    """Saves the resumable train state every ``every`` trials (0: at most once a minute)."""

    def __init__(self, out: Path, ident: dict, every: int, state: SavedState | None):
        self.path, self.ident, self.every = state_path(out), ident, every
        self.prior = state
        self.last_trial = state.trial if state else 0
        self.last_time = time.monotonic()

    def maybe_save(self, progress, final: bool = False, writes: BackgroundWrites | None = None):
        """Save if due. In a multi-process run every process calls this after each chunk:
        process 0 decides (its clock), all gather the tables, process 0 alone writes, on the
        thread of ``writes`` if given (else before returning). Returns whether it saved."""
        from jaxattn import checkpoint as ckpt
        from jaxattn import distributed

        due = (
            progress.trial - self.last_trial >= self.every
            if self.every > 0
            else time.monotonic() - self.last_time >= AUTO_EVERY_S
        )
        if not distributed.agree(due or final):
            return False
        tables = progress.tables()
        self.last_trial, self.last_time = progress.trial, time.monotonic()
        if not distributed.is_primary():
            _test_crash(progress.trial)
            return True
        success = join_success(self.prior, progress.success())
        meta = {
            "kind": "train_state",
            "trial": progress.trial,
            "identity": self.ident,
            "success_shape": list(success.shape),
            "processes": distributed.process_count(),
            "versions": versions(),
        }

        def write():
            arrays = {
                "tables": {f"layer{k + 1}": t for k, t in enumerate(tables)},
                "success_bits": np.packbits(success, axis=-1),
            }
            ckpt.save(self.path, arrays, meta)

        if writes is None:
            write()
        else:
            writes.submit(write)
        _test_crash(progress.trial, writes)
        return True


CRASH_ENV = "JAXATTN_TEST_CRASH_AFTER_TRIAL"  # tests only: "TRIAL" or "TRIAL:PROCESS"


def _test_crash(trial: int, writes: BackgroundWrites | None = None) -> None:
    """For the tests: once the train state of ``TRIAL`` trials is saved (``writes`` waited
    for), every process of the run (or process ``PROCESS`` alone) kills itself, as ``kill -9``
    would, after a barrier so that process 0's save is complete."""
    at, _, who = os.environ.get(CRASH_ENV, "").partition(":")
    if at != str(trial):
        return
    import signal

    from jaxattn import distributed

    if writes is not None:
        writes.wait()
    distributed.agree(True)
    if who in ("", str(distributed.process_index())):
        os.kill(os.getpid(), signal.SIGKILL)


def join_success(state: SavedState | None, success: np.ndarray) -> np.ndarray:
    """Success of the trials before a resume followed by those after it."""
    if state is None:
        return success
    return np.concatenate([state.success, success], axis=-1)


# -- results at a glance: the table every reproduce command ends with ----------------------------

SUMMARY = "summary.json"


def summary_rows(metrics_by_value: dict[str, dict], unit: str = "trial") -> list[dict]:
    """One row per sweep value (``""`` without a sweep) and run name: its final success (mean
    over sets of the last 10 % of trials), the standard error across sets, and the sets."""
    rows = []
    for value, m in metrics_by_value.items():
        for name, mean in m["final_success"].items():
            se = m.get("final_success_se", {}).get(name)
            rows.append({"value": value, "name": name, "final_success": mean, "se": se,
                         "sets": m["sets"], "trials": m["trials"], "unit": unit})  # fmt: skip
    return rows


def write_summary(out: Path, task: str, field: str | None, rows: list[dict]) -> Path:
    """``summary.json`` at the root of ``out``: the rows of :func:`summary_rows`. It is the last
    file a finished run writes (a resume that finds it, with the train state at the last trial,
    knows the run is complete)."""
    return write_json(Path(out) / SUMMARY, {"task": task, "field": field, "rows": rows})


def read_summary(out: Path) -> dict | None:
    path = Path(out) / SUMMARY
    return json.loads(path.read_text()) if path.exists() else None


def format_summary(rows: list[dict], field: str | None = None) -> str:
    """The rows as a small text table: one line per run name, one column per sweep value
    (``field=value``; one column without a sweep), each ``mean ± SE``."""
    names = list(dict.fromkeys(r["name"] for r in rows))
    values = list(dict.fromkeys(r["value"] for r in rows))
    cell = {(r["value"], r["name"]): r for r in rows}

    def fmt(r):
        if r is None:
            return "-"
        se = "" if r["se"] is None else f" ± {r['se']:.3f}"
        return f"{r['final_success']:.3f}{se}"

    heads = [f"{field}={v}" if field else (v or "final success") for v in values]
    table = [[""] + heads] + [[n] + [fmt(cell.get((v, n))) for v in values] for n in names]
    widths = [max(len(row[c]) for row in table) for c in range(len(table[0]))]
    first = rows[0] if rows else {"sets": 0, "trials": 0, "unit": "trial"}
    lines = [
        f"final success (mean over {first['sets']} sets of the last 10 % of "
        f"{first['trials']} {first.get('unit', 'trial')}s, ± standard error across sets):"
    ]
    for row in table:
        lines.append(
            "  " + "  ".join(x.ljust(w) for x, w in zip(row, widths, strict=True)).rstrip()
        )
    return "\n".join(lines)


def print_summary(rows: list[dict], field: str | None = None, file=None) -> None:
    """Print :func:`format_summary` (the CLI's last words after a reproduce command)."""
    print(format_summary(rows, field), file=file or sys.stdout)

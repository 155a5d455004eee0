"""Shared helpers of the experiments: atomic files, versions, value formatting."""

from __future__ import annotations

import json
import os
import platform
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np


def write_json(path: Path, data) -> Path:
    """Write JSON atomically: a temporary file in the same folder, then rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=1, allow_nan=False)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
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


STATE_DIR = ("checkpoints", "train_state")
AUTO_EVERY_S = 60.0  # checkpoint.every = 0: save the train state at most once a minute


@dataclass
class SavedState:
    trial: int
    tables: tuple  # learner tables [W, S, L, cells, A] per layer
    success: np.ndarray  # bool [W, S, runs, trial]


def state_path(out: Path) -> Path:
    return Path(out).joinpath(*STATE_DIR)


def _existing_state(out: Path) -> Path:
    path = state_path(out)
    if not path.exists():
        raise OutputError(f"{out}: nothing to resume (no {'/'.join(STATE_DIR)})")
    return path


def saved_identity(out: Path) -> dict:
    """The identity (config, sweep) of the run whose train state is in ``out`` (read by
    process 0 of a multi-process run, which alone has the folder, and handed to all)."""
    from jaxattn import checkpoint as ckpt
    from jaxattn import distributed

    return distributed.on_primary(lambda: ckpt.read_meta(_existing_state(out))["identity"])


def prepare_output(out: Path, ident: dict, force: bool, resume: bool) -> SavedState | None:
    """Refuse to clobber a results folder; with ``resume`` load its train state. In a
    multi-process run process 0 alone does this and hands the train state to every process."""
    from jaxattn import distributed

    return distributed.on_primary(_prepare_output, out, ident, force, resume)


def _prepare_output(out: Path, ident: dict, force: bool, resume: bool) -> SavedState | None:
    from jaxattn import checkpoint as ckpt
    from jaxattn import distributed

    out = Path(out)
    if resume:
        saved = ckpt.load(_existing_state(out))
        if saved.meta.get("identity") != ident:
            diff = ckpt.first_difference(saved.meta.get("identity"), ident)
            raise OutputError(f"{out}: cannot resume with a different config ({diff})")
        processes, now = saved.meta.get("processes", 1), distributed.process_count()
        if processes != now:
            raise OutputError(
                f"{out}: its train state was written by {processes} process(es); resume it "
                f"with --num-processes {processes}, not {now}"
            )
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
    return None


class StateSaver:
    """Saves the resumable train state every ``every`` trials (0: at most once a minute)."""

    def __init__(self, out: Path, ident: dict, every: int, state: SavedState | None):
        self.path, self.ident, self.every = state_path(out), ident, every
        self.prior = state
        self.last_trial = state.trial if state else 0
        self.last_time = time.monotonic()

    def maybe_save(self, progress, final: bool = False) -> bool:
        """Save if due. In a multi-process run every process calls this after each chunk:
        process 0 decides (its clock), all gather the tables, process 0 alone writes."""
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
        arrays = {
            "tables": {f"layer{k + 1}": t for k, t in enumerate(tables)},
            "success_bits": np.packbits(success, axis=-1),
        }
        meta = {
            "kind": "train_state",
            "trial": progress.trial,
            "identity": self.ident,
            "success_shape": list(success.shape),
            "processes": distributed.process_count(),
            "versions": versions(),
        }
        ckpt.save(self.path, arrays, meta)
        _test_crash(progress.trial)
        return True


CRASH_ENV = "JAXATTN_TEST_CRASH_AFTER_TRIAL"  # tests only: "TRIAL" or "TRIAL:PROCESS"


def _test_crash(trial: int) -> None:
    """For the tests: once the train state of ``TRIAL`` trials is saved, every process of the
    run (or process ``PROCESS`` alone) kills itself, as ``kill -9`` would, after a barrier so
    that process 0's save is complete."""
    at, _, who = os.environ.get(CRASH_ENV, "").partition(":")
    if at != str(trial):
        return
    import signal

    from jaxattn import distributed

    distributed.agree(True)
    if who in ("", str(distributed.process_index())):
        os.kill(os.getpid(), signal.SIGKILL)


def join_success(state: SavedState | None, success: np.ndarray) -> np.ndarray:
    """Success of the trials before a resume followed by those after it."""
    if state is None:
        return success
    return np.concatenate([state.success, success], axis=-1)

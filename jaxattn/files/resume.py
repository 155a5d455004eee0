"""A resumable run: its output folder's identity (``config.json``), the train state saved
after chunks (``checkpoints/train_state/``), and how ``--resume`` reads them back.

A run writes ``config.json`` before it compiles, then the train state every
``checkpoint.every`` trials; a resume checks that the config is the same, loads the tables and
the success so far, and continues from that trial (docs/design.md, "Reliability"). Nothing here
runs at import.
"""

from __future__ import annotations

import json
import time
import warnings
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jaxattn.files import run_folder
from jaxattn.files.background_writes import BackgroundWrites
from jaxattn.files.outputs import IDENTITY, OutputError, RecoveryWarning, versions, write_json


class RunComplete(Exception):
    """``--resume`` of a run that has finished and whose files all match its manifest: nothing
    to do, and no file is changed."""

    def __init__(self, out: Path, trial: int):
        self.out, self.trial = Path(out), trial
        super().__init__(f"{out}: the run is complete (at {trial} of {trial}); nothing to resume")


STATE_DIR = ("checkpoints", "train_state")
AUTO_EVERY_S = 60.0  # checkpoint.every = 0: save the train state at most once a minute


@dataclass
class SavedState:
    trial: int
    tables: tuple  # learner tables [W, S, L, cells, A] per layer
    success: np.ndarray  # bool [W, S, runs, trial]


def state_path(out: Path) -> Path:
    return Path(out).joinpath(*STATE_DIR)


def previous_state_path(out: Path) -> Path:
    """The train state saved before the newest one, kept so that a resume can fall back to
    it when the newest cannot be used."""
    path = state_path(out)
    return path.with_name(path.name + ".previous")


def _states(out: Path) -> tuple[Path, Path]:
    return state_path(out), previous_state_path(out)


def _check_resumable(out: Path) -> None:
    """``out`` is a run's folder (one line, :class:`OutputError`, if not)."""
    out = Path(out)
    if not out.is_dir():
        what = "is a file, not a folder" if out.exists() else "no such folder"
        raise OutputError(f"{out}: {what}; --resume takes the --out folder of an earlier run")
    if not (run_folder.is_run_folder(out) or any(p.exists() for p in _states(out))):
        raise OutputError(
            f"{out}: nothing to resume (no {IDENTITY} or {'/'.join(STATE_DIR)}): not a run's folder"
        )


def can_resume(out: Path) -> bool:
    """``out`` holds a run to continue: a train state, or the ``config.json`` of one stopped
    before its first save."""
    out = Path(out)
    return any(p.exists() for p in _states(out)) or (out / IDENTITY).exists()


def saved_identity(out: Path) -> dict:
    """The identity (config, sweep) of the run in ``out``: its ``config.json``'s, or, where
    that is missing or damaged, the one its train state records (read by process 0 of a
    multi-process run, which alone has the folder, and handed to all)."""
    from jaxattn.trainer import distributed

    def read():
        _check_resumable(out)
        return _identity(out)

    return distributed.on_primary(read)


def _identity(out: Path) -> dict:
    """:func:`read_identity`, else the identity of a train state that verifies."""
    from jaxattn.files import checkpoint as ckpt

    try:
        return read_identity(out)
    except OutputError:
        for path in _states(out):
            try:
                ident = ckpt.read_meta(path).get("identity")
            except ckpt.CheckpointError:
                continue
            if isinstance(ident, dict) and "config" in ident:
                return ident
        raise


def read_identity(out: Path) -> dict:
    """The identity in ``out/config.json``; a folder without one, or with one that cannot be
    read, is one line (:class:`OutputError`): what made the folder cannot be told."""
    path = Path(out) / IDENTITY
    why = "is missing"
    if path.exists():
        try:
            ident = json.loads(path.read_text())["identity"]
            if isinstance(ident, dict) and "config" in ident:
                return ident
            why = "holds no run identity"
        except (OSError, ValueError, KeyError, TypeError) as err:
            why = f"is unreadable ({type(err).__name__})"
    raise OutputError(
        f"{path} {why}: what made this folder, and with which config, cannot be told; "
        f"start afresh with --force (force=True) or another --out"
    )


def write_identity(out: Path, ident: dict) -> Path:
    """``config.json``: what a resume needs to restart the run, written before compiling."""
    return write_json(Path(out) / IDENTITY, {"identity": ident, "versions": versions()})


def prepare_output(
    out: Path, ident: dict, force: bool, resume: bool, total: int | None = None,
    relies_on: Callable[[int], list] | None = None,
) -> SavedState | None:  # fmt: skip
    """Take the results folder ``out`` for this run (:func:`jaxattn.files.run_folder.take`: its
    lock, held until :func:`release_output`) and return the train state to continue from.

    A fresh run (neither flag) takes a new or empty folder; ``force`` also clears a run's folder
    (never one that is not a run's); then ``config.json`` is written. ``resume`` continues the
    run in ``out`` from the newest train state that verifies (its arrays, meta and identity, and
    every checkpoint ``relies_on(trial)`` names as ``(path, config)``), ``None`` meaning trial 0;
    what it could not use is removed and said as a :class:`RecoveryWarning`. A resume of a run
    at its last trial (``total``) whose files all match its manifest raises
    :class:`RunComplete`; one whose files do not is rewritten from its final train state. In a
    multi-process run process 0 alone does this and hands the train state to every process.
    """
    from jaxattn.trainer import distributed

    return distributed.on_primary(_prepare_output, out, ident, force, resume, total, relies_on)


@contextmanager
def output_folder(out: Path, ident: dict, *, force: bool = False, resume: bool = False,
                  total: int | None = None, relies_on=None):  # fmt: skip
    """:func:`prepare_output` as a ``with`` block: it gives the train state, and the folder is
    held until the block ends."""
    state = prepare_output(out, ident, force, resume, total, relies_on)
    try:
        yield state
    finally:
        release_output(out)


def write_record(out: Path, name: str, record: dict, draw: Callable[[dict], object]) -> None:
    """The last files of a run that writes one record: ``out/name`` (JSON), what ``draw(record)``
    draws, then the manifest; by process 0 alone (the others wait for it, and fail if it
    fails)."""
    from jaxattn.trainer import distributed

    def write():
        write_json(Path(out) / name, record)
        draw(record)
        seal_output(out)

    distributed.on_primary(write)


def release_output(out: Path) -> None:
    """Drop this process's hold of the folder ``out`` (:func:`prepare_output`)."""
    run_folder.release(out)


def seal_output(out: Path) -> Path:
    """Write the manifest of the finished run in ``out`` (its last file)."""
    return run_folder.seal(out)


def _warn(text: str) -> None:
    warnings.warn(text, RecoveryWarning, stacklevel=3)


def _prepare_output(out, ident, force, resume, total, relies_on) -> SavedState | None:
    from jaxattn.files import checkpoint as ckpt

    out = Path(out)
    if not resume:
        if out.exists() and not out.is_dir():
            raise OutputError(f"{out}: exists and is not a folder; choose another --out")
        if out.is_dir() and not run_folder.is_empty(out):
            if not force:
                raise OutputError(
                    f"{out} exists and is not empty: pass --force (from Python: force=True) "
                    f"to overwrite it, or --resume {out} (resume=True) to continue it"
                )
            if not run_folder.is_run_folder(out):
                raise OutputError(
                    f"{out}: not a run's folder (no {run_folder.MARKER} or {IDENTITY}); --force "
                    f"clears only a folder a run made: choose another --out"
                )
        run_folder.take(out, clear=force)
        try:
            write_identity(out, ident)
        except BaseException:
            run_folder.release(out)
            raise
        return None
    _check_resumable(out)
    run_folder.take(out)
    try:
        for path in run_folder.clean_partial(out):
            _warn(f"{out}: removed {path.relative_to(out)}, left by a write that was stopped")
        try:
            saved_ident, repair = read_identity(out), False
        except OutputError:
            saved_ident, repair = _identity(out), True
        if saved_ident != ident:
            diff = ckpt.first_difference(saved_ident, ident)
            raise OutputError(f"{out}: cannot resume with a different config ({diff})")
        if repair:
            write_identity(out, ident)
            _warn(f"{out}: {IDENTITY} was missing or damaged; written again from the train state")
        state = _newest_good_state(out, ident, relies_on)
        if total is not None and state is not None and state.trial >= total:
            problem = run_folder.damage(out)
            if problem is None:
                raise RunComplete(out, state.trial)
            _warn(f"{out}: {problem}; writing the run's files again from its final train state")
        return state
    except BaseException:
        run_folder.release(out)
        raise


def _newest_good_state(out: Path, ident: dict, relies_on) -> SavedState | None:
    """The newest train state of ``out`` that verifies, the states before it removed; None
    (trial 0) when none does. A state written by another number of processes is refused."""
    from jaxattn.files import checkpoint as ckpt
    from jaxattn.trainer import distributed

    refused, foreign = [], []
    for path in _states(out):
        if not path.exists():
            continue
        try:
            saved = ckpt.load(path)
            if saved.meta.get("identity") != ident:
                diff = ckpt.first_difference(saved.meta.get("identity"), ident)
                foreign.append(diff)
                raise ckpt.CheckpointError(f"{path}: written by another config ({diff})")
            shape = tuple(saved.meta["success_shape"])
            if shape[-1:] != (saved.trial,):
                raise ckpt.CheckpointError(f"{path}: its success does not end at its trial")
            for needed, config in relies_on(saved.trial) if relies_on else ():
                ckpt.load(needed, expect_config=config)
        except ckpt.CheckpointError as err:
            refused.append((path, str(err)))
            continue
        processes, now = saved.meta.get("processes", 1), distributed.process_count()
        if processes != now:
            raise OutputError(
                f"{out}: its train state was written by {processes} process(es); resume it "
                f"with --num-processes {processes}, not {now}"
            )
        then = f"resuming from trial {saved.trial} ({path.name})"
        _drop(out, refused, then)
        if path != state_path(out) and not refused:
            _warn(f"{state_path(out)} is missing; {then}")
        bits = saved.arrays["success_bits"]
        success = np.unpackbits(bits, axis=-1, count=shape[-1]).astype(bool).reshape(shape)
        n_layers = len([k for k in saved.arrays["tables"] if k.startswith("layer")])
        tables = tuple(saved.arrays["tables"][f"layer{k + 1}"] for k in range(n_layers))
        if path != state_path(out):  # the one before: it becomes the newest
            path.rename(state_path(out))
        return SavedState(trial=saved.trial, tables=tables, success=success)
    if foreign and len(foreign) == len(refused):  # every state another's: is config.json?
        raise OutputError(
            f"{out}: its train state was written by another config than {IDENTITY} says "
            f"({foreign[0]}); nothing was changed: start afresh with --force (force=True) or "
            f"another --out"
        )
    _drop(out, refused, "starting again from trial 0")
    return None


def _drop(out: Path, refused: list, then: str) -> None:
    """Remove the train states that could not be used, saying why and what comes instead."""
    for path, why in refused:
        run_folder.remove(path)
        _warn(f"{why}; removed that train state, {then}")


class StateSaver:
    """Saves the resumable train state every ``every`` trials (0: at most once a minute)."""

    def __init__(self, out: Path, ident: dict, every: int, state: SavedState | None):
        self.path, self.ident, self.every = state_path(out), ident, every
        self.previous = previous_state_path(out)
        self.prior = state
        self.last_trial = state.trial if state else 0
        self.last_time = time.monotonic()

    def maybe_save(self, progress, final: bool = False, writes: BackgroundWrites | None = None):
        """Save if due. In a multi-process run every process calls this after each chunk:
        process 0 decides (its clock), all gather the tables, process 0 alone writes, on the
        thread of ``writes`` if given (else before returning). Returns whether it saved."""
        from jaxattn.files import checkpoint as ckpt
        from jaxattn.trainer import distributed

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
            ckpt.save(self.path, arrays, meta, keep=self.previous)

        if writes is None:
            write()
        else:
            writes.submit(write)
        return True


def join_success(state: SavedState | None, success: np.ndarray) -> np.ndarray:
    """Success of the trials before a resume followed by those after it."""
    if state is None:
        return success
    return np.concatenate([state.success, success], axis=-1)

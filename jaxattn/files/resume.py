"""A resumable run: its output folder's identity (``config.json``), the train state saved
after chunks (``checkpoints/train_state/``), and how ``--resume`` reads them back.

A run writes ``config.json`` before it compiles, then the train state every
``checkpoint.every`` trials; a resume checks that the config is the same, loads the tables and
the success so far, and continues from that trial (docs/design.md, "Reliability"). Nothing here
runs at import.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jaxattn.files.background_writes import BackgroundWrites
from jaxattn.files.outputs import OutputError, versions, write_json
from jaxattn.files.summary import SUMMARY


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


def previous_state_path(out: Path) -> Path:
    """The train state saved before the newest one, kept so that a resume can fall back to
    it when the newest cannot be read."""
    path = state_path(out)
    return path.with_name(path.name + ".previous")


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
    from jaxattn.trainer import distributed

    def read():
        _resumable(out)
        return read_identity(out)

    return distributed.on_primary(read)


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
        f"start afresh with --force or another --out"
    )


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
    from jaxattn.trainer import distributed

    return distributed.on_primary(_prepare_output, out, ident, force, resume, total)


def _prepare_output(
    out: Path, ident: dict, force: bool, resume: bool, total: int | None
) -> SavedState | None:
    from jaxattn.files import checkpoint as ckpt
    from jaxattn.trainer import distributed

    out = Path(out)
    if resume:
        path = _resumable(out)
        saved_ident = read_identity(out)
        if saved_ident != ident:
            diff = ckpt.first_difference(saved_ident, ident)
            raise OutputError(f"{out}: cannot resume with a different config ({diff})")
        if path is None:
            return None
        saved = _load_state(out)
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


def _load_state(out: Path):
    """The newest train state that can be read: the newest, else the one before it (a
    :class:`~jaxattn.files.checkpoint.CheckpointError` in one line when neither can)."""
    from jaxattn.files import checkpoint as ckpt

    try:
        return ckpt.load(state_path(out))
    except ckpt.CheckpointError as newest:
        previous = previous_state_path(out)
        if not previous.exists():
            raise
        try:
            return ckpt.load(previous)
        except ckpt.CheckpointError:
            raise ckpt.CheckpointError(f"{newest} (and the one before it)") from None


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
            ckpt.save(
                self.path, arrays, meta, keep=self.path.with_name(self.path.name + ".previous")
            )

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

"""Q-table checkpoints with orbax-checkpoint.

One checkpoint is a folder written atomically by orbax (it saves into a temporary folder and
renames it when complete), with two items:

* ``state``: the arrays. ``tables/<learner>/layer<k>`` float32 ``[sets, cells_k, n_actions]``
  (a snapshot of one config), or for a resumable train state ``tables/layer<k>`` float32
  ``[W, S, L, cells_k, n_actions]`` (the whole batch).
* ``meta`` (JSON): ``kind`` ("snapshot" or "train_state"), ``trial`` (trials completed), the
  resolved ``config``, ``versions``, learner ``names``, the layer ``sizes``, a SHA-256 of every
  array (``digests``) and of the meta itself (``meta_sha256``, over its canonical JSON).

Beside them :data:`FILES` lists the size and SHA-256 of every file of the folder, checked before
orbax reads any. A truncated, corrupt, edited or foreign checkpoint is refused with a clear
:class:`CheckpointError` instead of being read as wrong numbers.

Random keys need no saving: every draw is derived from (seed, set id, trial), so the train
state is the tables and the trial counter.
"""

from __future__ import annotations

import glob
import hashlib
import json
import logging
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

FORMAT = 2  # 2: the meta covered by its own digest, every file by FILES
FILES = "jaxattn_files.json"  # in a checkpoint folder: its files' sizes and SHA-256s


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be trusted (missing, truncated, corrupt, or another config's)."""


def _digest(a: np.ndarray) -> str:
    a = np.ascontiguousarray(a)
    return hashlib.sha256(str((a.dtype.str, a.shape)).encode() + a.tobytes()).hexdigest()


def _meta_digest(meta: dict) -> str:
    """SHA-256 of ``meta``'s canonical JSON, its ``meta_sha256`` key left out."""
    body = {k: v for k, v in meta.items() if k != "meta_sha256"}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def _verified_meta(path: Path, meta) -> dict:
    """``meta`` if it is a jaxattn checkpoint's meta of :data:`FORMAT` that matches its digest."""
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a jaxattn checkpoint of format {FORMAT}")
    try:
        same = meta.get("meta_sha256") == _meta_digest(meta)
    except (TypeError, ValueError):
        same = False
    if not same:
        raise CheckpointError(f"{path}: its meta is corrupt or edited (digest mismatch)")
    return meta


def _flatten(tree, prefix=""):
    if isinstance(tree, dict):
        out = {}
        for k, v in tree.items():
            out.update(_flatten(v, f"{prefix}{k}/"))
        return out
    return {prefix.rstrip("/"): np.asarray(tree)}


def _checkpointer():
    """An orbax checkpointer of this process alone: in a multi-process run only process 0
    reads and writes files (:mod:`jaxattn.trainer.distributed`), without waiting for the others."""
    import jax
    import orbax.checkpoint as ocp

    options = ocp.options.MultiprocessingOptions(
        primary_host=jax.process_index(), active_processes={jax.process_index()}
    )
    handler = ocp.CompositeCheckpointHandler(
        composite_options=ocp.CompositeOptions(multiprocessing_options=options)
    )
    return ocp.Checkpointer(handler, multiprocessing_options=options)


class _OrbaxThreadErrors(logging.Filter):
    """Drops orbax's log records of an exception in one of its writer threads: the same
    exception is raised by the save that started the thread (and :func:`save` turns it into one
    :class:`OSError`), so the record only repeats it, traceback and all."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not (
            record.levelno >= logging.ERROR
            and "orbax" in record.pathname
            and "raised an exception" in str(record.msg)
        )


_ORBAX_FILTER = _OrbaxThreadErrors()
_OS_ERROR_CODE = re.compile(r"os_error_code='?(\d+)")


def _os_error(err: BaseException, path: Path) -> OSError | None:
    """The :class:`OSError` behind a failed orbax write (a full disk, a folder that cannot be
    written), naming ``path``; ``None`` for any other failure. Orbax raises the writer's
    ``OSError`` or tensorstore's ``ValueError`` that quotes the error code."""
    seen = err
    while seen is not None:
        if isinstance(seen, OSError) and seen.errno is not None:
            return OSError(seen.errno, seen.strerror or os.strerror(seen.errno), str(path))
        found = _OS_ERROR_CODE.search(str(seen))
        if found:
            code = int(found.group(1))
            return OSError(code, os.strerror(code), str(path))
        seen = seen.__cause__ or seen.__context__
    return None


def _await_orbax_writers(timeout: float = 60.0) -> None:
    """Wait for orbax's writer threads of a failed save: one thread's error ends the save while
    the others may still be writing into its temporary folder."""
    import threading
    import time

    end = time.monotonic() + timeout
    for t in threading.enumerate():
        if type(t).__name__ == "_SignalingThread" and t is not threading.current_thread():
            threading.Thread.join(t, max(0.0, end - time.monotonic()))


def _remove_partial(tmp: Path) -> None:
    """Remove what a save into ``tmp`` left behind (orbax writes into ``<tmp>.orbax-checkpoint-
    tmp*`` first), freeing the space a failed save took."""
    import shutil

    for p in [tmp, *tmp.parent.glob(glob.escape(tmp.name) + ".orbax-checkpoint-tmp*")]:
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        elif p.exists():
            p.unlink(missing_ok=True)


def save(path, arrays: dict, meta: dict, keep: Path | None = None) -> Path:
    """Write ``arrays`` (a nested dict of arrays) and ``meta`` to the checkpoint folder ``path``.

    An existing checkpoint at ``path`` is replaced only once the new one is complete (and kept
    as ``keep``, replacing what was there, if given; a file in its place is removed). A write
    that fails for want of space or permission raises one :class:`OSError` naming ``path``; it
    leaves the existing checkpoint as it was and removes what it had written.
    """
    import orbax.checkpoint as ocp

    from jaxattn.files.run_folder import remove

    path = Path(path).absolute()
    flat = _flatten(arrays)
    meta = dict(meta, format=FORMAT, digests={k: _digest(v) for k, v in flat.items()})
    meta["meta_sha256"] = _meta_digest(meta)
    tmp = path.with_name(path.name + ".new")
    absl = logging.getLogger("absl")
    if _ORBAX_FILTER not in absl.filters:
        absl.addFilter(_ORBAX_FILTER)
    try:
        _remove_partial(tmp)
        _checkpointer().save(
            tmp,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(arrays), meta=ocp.args.JsonSave(meta)
            ),
        )
        _write_file_list(tmp)
    except Exception as err:
        _await_orbax_writers()
        _remove_partial(tmp)
        cause = _os_error(err, path)
        if cause is None:
            raise
        raise cause from None
    if path.is_dir():
        old = Path(keep).absolute() if keep is not None else path.with_name(path.name + ".old")
        remove(old)
        path.rename(old)
        tmp.rename(path)
        if keep is None:
            remove(old)
    else:
        remove(path)  # not a checkpoint (a file in its place): nothing to keep
        tmp.rename(path)
    return path


def _checkpoint_files(path: Path) -> list[Path]:
    return sorted(p for p in path.rglob("*") if p.is_file() and p.name != FILES)


def _write_file_list(path: Path) -> None:
    """:data:`FILES` in the checkpoint folder ``path``: the size and SHA-256 of its every file."""
    from jaxattn.files.outputs import write_json
    from jaxattn.files.run_folder import file_digest

    files = {
        p.relative_to(path).as_posix(): [p.stat().st_size, file_digest(p)]
        for p in _checkpoint_files(path)
    }
    write_json(path / FILES, files, indent=None)


def _check_file_list(path: Path) -> None:
    """Every file of the checkpoint ``path`` as :data:`FILES` lists it (a
    :class:`CheckpointError` naming the first that is not), checked before orbax reads any."""
    from jaxattn.files.run_folder import file_digest

    try:
        files = json.loads((path / FILES).read_text())
        if not isinstance(files, dict):
            raise ValueError
    except FileNotFoundError:
        raise CheckpointError(f"{path}: incomplete checkpoint ({FILES} is missing)") from None
    except (OSError, ValueError):
        raise CheckpointError(f"{path}: unreadable checkpoint ({FILES} is damaged)") from None
    for name, want in files.items():
        p = path / name
        try:
            same = [p.stat().st_size, file_digest(p, fresh=True)] == want
        except OSError:
            raise CheckpointError(f"{path}: incomplete checkpoint ({name} is missing)") from None
        if not same:
            raise CheckpointError(f"{path}: {name} is damaged (digest mismatch)")


@dataclass
class Checkpoint:
    arrays: dict
    meta: dict

    @property
    def trial(self) -> int:
        return int(self.meta["trial"])

    @property
    def config(self) -> dict:
        return self.meta["config"]

    @property
    def tables(self) -> dict:
        return self.arrays["tables"]


def load(path, expect_config: dict | None = None) -> Checkpoint:
    """Read a checkpoint, verifying every array against its recorded digest.

    Raises :class:`CheckpointError` if the folder is missing, incomplete, corrupt, or (given
    ``expect_config``) was written by another config.
    """
    import orbax.checkpoint as ocp

    path = Path(path).absolute()
    if not path.is_dir():
        raise CheckpointError(f"{path}: no checkpoint folder")
    _check_file_list(path)
    try:
        restored = _checkpointer().restore(
            path,
            args=ocp.args.Composite(state=ocp.args.StandardRestore(), meta=ocp.args.JsonRestore()),
        )
        arrays, meta = restored["state"], restored["meta"]
    except Exception as err:  # orbax raises many kinds; all mean "cannot be read"
        raise CheckpointError(f"{path}: unreadable checkpoint ({_first_line(err)})") from None
    meta = _verified_meta(path, meta)
    arrays = _to_numpy(arrays)
    flat = _flatten(arrays)
    digests = meta.get("digests", {})
    if set(flat) != set(digests):
        raise CheckpointError(
            f"{path}: arrays {sorted(flat)} do not match the recorded {sorted(digests)}"
        )
    for k, v in flat.items():
        if _digest(v) != digests[k]:
            raise CheckpointError(f"{path}: array {k} is corrupt (digest mismatch)")
    if expect_config is not None and meta.get("config") != expect_config:
        diff = first_difference(meta.get("config"), expect_config, other="expected")
        raise CheckpointError(f"{path}: written by another config ({diff})")
    return Checkpoint(arrays=arrays, meta=meta)


def read_meta(path) -> dict:
    """The JSON item of a checkpoint alone, checked against its own digest (no arrays are read
    or verified)."""
    import orbax.checkpoint as ocp

    path = Path(path).absolute()
    if not path.is_dir():
        raise CheckpointError(f"{path}: no checkpoint folder")
    _check_file_list(path)
    try:
        meta = _checkpointer().restore(path, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
    except Exception as err:  # orbax raises many kinds; all mean "cannot be read"
        raise CheckpointError(f"{path}: unreadable checkpoint ({_first_line(err)})") from None
    return _verified_meta(path, meta["meta"])


def _first_line(err: BaseException) -> str:
    """An exception as one line: its type and the first line of its message (orbax's are
    long)."""
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0][:300]}" if text else type(err).__name__


def _to_numpy(tree):
    if isinstance(tree, dict):
        return {k: _to_numpy(v) for k, v in tree.items()}
    return np.asarray(tree)


def first_difference(a, b, prefix="", other: str = "given") -> str:
    """``"path.to.field: saved X, given Y"`` for the first differing leaf of two JSON trees: the
    saved one ``a`` and ``b``, named ``other`` (``"given"``: the config of the command line;
    ``"expected"``: the config a reader asks for)."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if a.get(k) != b.get(k):
                return first_difference(a.get(k), b.get(k), f"{prefix}{k}.", other)
    return f"{prefix.rstrip('.')}: saved {a!r}, {other} {b!r}"


def snapshot_arrays(tables: tuple, names, sweep_index: int = 0) -> dict:
    """Tables [W, S, L, cells, A] per layer -> ``{"tables": {name: {"layer1": [S, cells, A]}}}``."""
    return {
        "tables": {
            name: {f"layer{k + 1}": np.asarray(t[sweep_index, :, i]) for k, t in enumerate(tables)}
            for i, name in enumerate(names)
        }
    }


def tables_by_learner(ckpt: Checkpoint, names) -> tuple:
    """Inverse of :func:`snapshot_arrays`: tuple over layers of [S, L, cells, A]."""
    n_layers = len(ckpt.tables[names[0]])
    return tuple(
        np.stack([ckpt.tables[n][f"layer{k + 1}"] for n in names], axis=1) for k in range(n_layers)
    )


class Snapshots(NamedTuple):
    """Snapshots of one config read back from checkpoints.

    snapshots: trial -> tuple over layers of float32 [S, L, cells_k, A] (L in ``names`` order).
    names: the learners' names.
    config: the resolved config they were written with (``config.to_dict`` form).
    """

    snapshots: dict[int, tuple]
    names: tuple[str, ...]
    config: dict


def snapshots_from_checkpoints(checkpoints) -> Snapshots:
    """Loaded snapshot checkpoints (:func:`load`) of one config, in any order,
    to the ``snapshots`` form the experiments and plots take.

    Raises ValueError if they were written by different configs or learners, or twice for the
    same trial.
    """
    checkpoints = list(checkpoints)
    if not checkpoints:
        raise ValueError("snapshots_from_checkpoints: no checkpoint given")
    first = checkpoints[0]
    names = tuple(first.meta["names"])
    out: dict[int, tuple] = {}
    for c in checkpoints:
        if c.config != first.config or tuple(c.meta["names"]) != names:
            raise ValueError(
                f"snapshots_from_checkpoints: trial {c.trial} has another config or learners "
                f"than trial {first.trial}"
            )
        if c.trial in out:
            raise ValueError(f"snapshots_from_checkpoints: trial {c.trial} given twice")
        out[c.trial] = tables_by_learner(c, names)
    return Snapshots(snapshots=dict(sorted(out.items())), names=names, config=first.config)

"""Q-table checkpoints with orbax-checkpoint.

One checkpoint is a folder written atomically by orbax (it saves into a temporary folder and
renames it when complete), with two items:

* ``state``: the arrays. ``tables/<learner>/layer<k>`` float32 ``[sets, cells_k, n_actions]``
  (a snapshot of one config), or for a resumable train state ``tables/layer<k>`` float32
  ``[W, S, L, cells_k, n_actions]`` (the whole batch).
* ``meta`` (JSON): ``kind`` ("snapshot" or "train_state"), ``trial`` (trials completed), the
  resolved ``config``, ``versions``, learner ``names``, the layer ``sizes`` and a SHA-256 of every
  array, so that a truncated, corrupt or foreign checkpoint is refused with a clear
  :class:`CheckpointError` instead of being read as wrong numbers.

Random keys need no saving: every draw is derived from (seed, set id, trial), so the train
state is the tables and the trial counter.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

FORMAT = 1


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be trusted (missing, truncated, corrupt, or another config's)."""


def _digest(a: np.ndarray) -> str:
    a = np.ascontiguousarray(a)
    return hashlib.sha256(str((a.dtype.str, a.shape)).encode() + a.tobytes()).hexdigest()


def _flatten(tree, prefix=""):
    if isinstance(tree, dict):
        out = {}
        for k, v in tree.items():
            out.update(_flatten(v, f"{prefix}{k}/"))
        return out
    return {prefix.rstrip("/"): np.asarray(tree)}


def _checkpointer():
    """An orbax checkpointer of this process alone: in a multi-process run only process 0
    reads and writes files (:mod:`jaxattn.distributed`), without waiting for the others."""
    import jax
    import orbax.checkpoint as ocp

    options = ocp.options.MultiprocessingOptions(
        primary_host=jax.process_index(), active_processes={jax.process_index()}
    )
    handler = ocp.CompositeCheckpointHandler(
        composite_options=ocp.CompositeOptions(multiprocessing_options=options)
    )
    return ocp.Checkpointer(handler, multiprocessing_options=options)


def save(path, arrays: dict, meta: dict) -> Path:
    """Write ``arrays`` (a nested dict of arrays) and ``meta`` to the checkpoint folder ``path``.

    An existing checkpoint at ``path`` is replaced only once the new one is complete.
    """
    import orbax.checkpoint as ocp

    path = Path(path).absolute()
    flat = _flatten(arrays)
    meta = dict(meta, format=FORMAT, digests={k: _digest(v) for k, v in flat.items()})
    tmp = path.with_name(path.name + ".new")
    if tmp.exists():
        import shutil

        shutil.rmtree(tmp)
    _checkpointer().save(
        tmp,
        args=ocp.args.Composite(state=ocp.args.StandardSave(arrays), meta=ocp.args.JsonSave(meta)),
    )
    if path.exists():
        import shutil

        old = path.with_name(path.name + ".old")
        if old.exists():
            shutil.rmtree(old)
        path.rename(old)
        tmp.rename(path)
        shutil.rmtree(old)
    else:
        tmp.rename(path)
    return path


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
    try:
        restored = _checkpointer().restore(
            path,
            args=ocp.args.Composite(state=ocp.args.StandardRestore(), meta=ocp.args.JsonRestore()),
        )
        arrays, meta = restored["state"], restored["meta"]
    except Exception as err:  # orbax raises many kinds; all mean "cannot be read"
        raise CheckpointError(
            f"{path}: unreadable checkpoint ({type(err).__name__}: {err})"
        ) from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a jaxattn checkpoint of format {FORMAT}")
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
        diff = first_difference(meta.get("config"), expect_config)
        raise CheckpointError(f"{path}: written by another config ({diff})")
    return Checkpoint(arrays=arrays, meta=meta)


def read_meta(path) -> dict:
    """The JSON item of a checkpoint alone (no arrays are read or verified)."""
    import orbax.checkpoint as ocp

    path = Path(path).absolute()
    if not path.is_dir():
        raise CheckpointError(f"{path}: no checkpoint folder")
    try:
        meta = _checkpointer().restore(path, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
        return meta["meta"]
    except Exception as err:  # orbax raises many kinds; all mean "cannot be read"
        raise CheckpointError(
            f"{path}: unreadable checkpoint ({type(err).__name__}: {err})"
        ) from None


def _to_numpy(tree):
    if isinstance(tree, dict):
        return {k: _to_numpy(v) for k, v in tree.items()}
    return np.asarray(tree)


def first_difference(a, b, prefix="") -> str:
    """``"path.to.field: saved X, expected Y"`` for the first differing leaf of two JSON trees."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if a.get(k) != b.get(k):
                return first_difference(a.get(k), b.get(k), f"{prefix}{k}.")
    return f"{prefix.rstrip('.')}: saved {a!r}, expected {b!r}"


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

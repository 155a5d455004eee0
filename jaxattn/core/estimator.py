"""The mesh-average estimator of the guiding task (paper §IV.A.2).

"Each cell of the mesh outputs each prediction of ỹ for the corresponding state of the cell. The
estimator calculates an average from the training data for ỹ, and fixes the output of each cell
to the average." A table over (cell, action) holds the running sum and count of the observed
target (the guided robot's next image position); after pre-learning the cell means are fixed.

Pure functions over an :class:`Estimator` NamedTuple so a fill can run inside ``jit``/``vmap``
and the filled table can be saved with orbax.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp


class Estimator(NamedTuple):
    """sums, counts: float32 [cells, n_actions] (counts as float so large fills stay exact to
    2**24 samples a cell)."""

    sums: jnp.ndarray
    counts: jnp.ndarray


def init(n_cells: int, n_actions: int) -> Estimator:
    z = jnp.zeros((n_cells, n_actions), jnp.float32)
    return Estimator(z, z)


def add(est: Estimator, cells, actions, targets, mask=None) -> Estimator:
    """Accumulate samples: ``cells``, ``actions`` int [N], ``targets`` float [N]; ``mask`` [N]
    drops samples (e.g. the target was not detected)."""
    w = jnp.ones_like(targets, jnp.float32) if mask is None else mask.astype(jnp.float32)
    return Estimator(
        est.sums.at[cells, actions].add(w * targets), est.counts.at[cells, actions].add(w)
    )


def merge(a: Estimator, b: Estimator) -> Estimator:
    return Estimator(a.sums + b.sums, a.counts + b.counts)


def means(est: Estimator, default: float = -1.0) -> jnp.ndarray:
    """The fixed cell outputs: the average target, ``default`` where a cell saw no sample."""
    return jnp.where(est.counts > 0, est.sums / jnp.maximum(est.counts, 1.0), default)


def predict(table: jnp.ndarray, cell, action, fallback):
    """The estimator's output for (cell, action), or ``fallback`` where it saw no sample
    (``table`` from :func:`means` with ``default=nan``)."""
    value = table[cell, action]
    return jnp.where(jnp.isnan(value), fallback, value)

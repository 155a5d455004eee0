"""Mesh-type function approximators (the paper's term): a continuous observation -> one cell index.

A :class:`StateMesh` is static configuration (hashable): for each observation dimension a range
``[low, high]`` and a number of equal-width cells. :func:`cell_index` clips each coordinate to its
range, bins it, and combines the bins row-major (the first dimension varies slowest), so a Q-table
over the mesh is a flat ``[mesh.size, n_actions]`` array.

Row-major order makes nested layers cheap: if layer ``k+1`` adds dimensions after those of layer
``k``, then ``cell_{k+1} = cell_k * prod(added cells) + index of the added dims``, and the
layer-``k`` cell is recovered by integer division (see :func:`parent_cell`).

Non-finite input is defined, never undefined behaviour: ``+inf`` clips to the last cell, ``-inf``
to the first, and ``NaN`` maps to the first cell of its dimension.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax.numpy as jnp

from jaxattn.core import checks
from jaxattn.core.errors import ConfigError


@dataclass(frozen=True)
class StateMesh:
    """Equal-width cells over a box. All fields are static (hashable) configuration.

    Attributes:
      low, high: per-dimension range; values outside are clipped to it.
      cells: per-dimension number of cells (>= 1).
      names: optional per-dimension labels, for plots and error messages.
    """

    low: tuple[float, ...]
    high: tuple[float, ...]
    cells: tuple[int, ...]
    names: tuple[str, ...] = ()

    def __post_init__(self):
        for name in ("low", "high", "cells", "names"):  # lists are taken as the tuples they mean
            object.__setattr__(self, name, tuple(getattr(self, name)))
        n = len(self.cells)
        if not (len(self.low) == len(self.high) == n) or (self.names and len(self.names) != n):
            raise ValueError("mesh: low, high, cells (and names) must have the same length")
        for i, (lo, hi, c) in enumerate(zip(self.low, self.high, self.cells, strict=True)):
            if int(c) != c or c < 1:
                raise ValueError(f"mesh: cells[{i}] = {c} must be an integer >= 1")
            why = checks.interval_problem(lo, hi, c)
            if why is not None:
                raise ConfigError(f"mesh: range of dimension {i}", (lo, hi), why)
        if self.size > checks.CELLS_MAX:
            raise ConfigError(
                "mesh: cells", self.cells,
                f"at most {checks.CELLS_MAX} cells in all (cell indices are int32)",
            )  # fmt: skip

    @property
    def ndim(self) -> int:
        return len(self.cells)

    @property
    def size(self) -> int:
        """Total number of cells (product of per-dimension cells)."""
        return math.prod(self.cells)

    @property
    def scale(self) -> tuple[float, ...]:
        """Cells per unit of each dimension; a bin is ``floor((x - low) * scale)`` in float32.

        A multiplication, not a division by the cell width: XLA rewrites division by a constant
        into multiplication by its reciprocal, so spelling it out keeps every implementation
        (NumPy references included) on the same float32 arithmetic.
        """
        return tuple(
            c / (hi - lo) for lo, hi, c in zip(self.low, self.high, self.cells, strict=True)
        )

    def prefix(self, ndim: int) -> StateMesh:
        """The mesh over the first ``ndim`` dimensions (a shallower nested layer)."""
        return StateMesh(self.low[:ndim], self.high[:ndim], self.cells[:ndim], self.names[:ndim])

    def centres(self, dim: int) -> list[float]:
        """Cell centres along one dimension (for plot axes)."""
        lo, hi, c = self.low[dim], self.high[dim], self.cells[dim]
        w = (hi - lo) / c
        return [lo + (i + 0.5) * w for i in range(c)]


def bin_index(mesh: StateMesh, obs: jnp.ndarray) -> jnp.ndarray:
    """Per-dimension bin of ``obs[..., :mesh.ndim]``: int32 array ``[..., mesh.ndim]``."""
    obs = jnp.asarray(obs, jnp.float32)[..., : mesh.ndim]
    low = jnp.asarray(mesh.low, jnp.float32)
    high = jnp.asarray(mesh.high, jnp.float32)
    cells = jnp.asarray(mesh.cells, jnp.int32)
    x = jnp.where(jnp.isnan(obs), low, jnp.clip(obs, low, high))
    idx = jnp.floor((x - low) * jnp.asarray(mesh.scale, jnp.float32)).astype(jnp.int32)
    return jnp.clip(idx, 0, cells - 1)


def cell_index(mesh: StateMesh, obs: jnp.ndarray) -> jnp.ndarray:
    """Flat row-major cell index of ``obs[..., :mesh.ndim]``: int32 ``[...]`` in [0, mesh.size)."""
    idx = bin_index(mesh, obs)
    flat = idx[..., 0]
    for d in range(1, mesh.ndim):
        flat = flat * mesh.cells[d] + idx[..., d]
    return flat


def feature_bin(mesh: StateMesh, dim: int, x: jnp.ndarray) -> jnp.ndarray:
    """:func:`bin_index` of one dimension, elementwise over ``x`` (any shape): the form the
    fused GPU kernel uses, with the same float32 arithmetic."""
    lo, hi = jnp.float32(mesh.low[dim]), jnp.float32(mesh.high[dim])
    x = jnp.asarray(x, jnp.float32)
    x = jnp.where(jnp.isnan(x), lo, jnp.clip(x, lo, hi))
    idx = jnp.floor((x - lo) * jnp.float32(mesh.scale[dim])).astype(jnp.int32)
    return jnp.clip(idx, 0, mesh.cells[dim] - 1)


def prefix_cells(mesh: StateMesh, features, dims) -> tuple:
    """Flat cell of each prefix mesh ``mesh.prefix(d)``, d in ``dims`` (increasing), from the
    per-dimension values ``features[d]`` (elementwise arrays): equals :func:`cell_index`."""
    out, flat = [], None
    for d in range(dims[-1]):
        b = feature_bin(mesh, d, features[d])
        flat = b if flat is None else flat * mesh.cells[d] + b
        if d + 1 in dims:
            out.append(flat)
    return tuple(out)


def parent_cell(mesh: StateMesh, cell: jnp.ndarray, ndim: int) -> jnp.ndarray:
    """The cell of the ``ndim``-dimensional prefix mesh that contains ``cell`` of ``mesh``."""
    return cell // math.prod(mesh.cells[ndim:])

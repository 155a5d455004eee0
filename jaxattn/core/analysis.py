"""Numbers computed from training results: success curves, final success, dominance."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np


def moving_average(x: np.ndarray, window: int, axis: int = -1) -> np.ndarray:
    """Trailing moving average over ``window`` trials; the first ``window - 1`` entries average
    what is there so far (an expanding window), so the output has the input's length."""
    x = np.moveaxis(np.asarray(x), axis, -1)
    if x.dtype == np.bool_:  # 0/1: integer sums are exact, so equal float64 sums bit for bit
        c = np.cumsum(x, axis=-1, dtype=np.int32 if x.shape[-1] < 2**31 else np.int64)
    else:
        c = np.cumsum(x.astype(np.float64, copy=False), axis=-1)
    n, w = x.shape[-1], max(1, min(window, x.shape[-1]))
    out = np.empty(c.shape, np.float64)
    out[..., :w] = c[..., :w] / np.arange(1, w + 1)  # expanding start: sum so far / count
    out[..., w:] = (c[..., w:] - c[..., : n - w]) / w  # slices, not a gather: 5x faster
    return np.moveaxis(out, -1, axis)


def final_window(trials: int) -> int:
    """The trials a set's final success averages: the last ceil(T / 10), at least one."""
    return max(1, math.ceil(trials / 10))


def per_set_final(success: np.ndarray) -> np.ndarray:
    """Each set's final success, float64 ``[..., sets, runs]``, from per-trial success
    ``[..., sets, runs, T]`` (bool or 0/1): its mean over the last :func:`final_window` trials
    (exact sums of the 0/1 values)."""
    success = np.asarray(success)
    last = final_window(success.shape[-1])
    return success[..., -last:].sum(axis=-1, dtype=np.float64) / last


def mean_se(x, axis: int = 0) -> tuple:
    """The mean over sets (``axis``) and its standard error, ``std(ddof=1) / sqrt(sets)``; the
    SE is NaN with one set. Floats for a 1-D ``x``, arrays otherwise."""
    x = np.asarray(x, np.float64)
    n = x.shape[axis]
    mean = x.mean(axis=axis)
    se = x.std(axis=axis, ddof=1) / math.sqrt(n) if n > 1 else np.full_like(mean, np.nan)
    if np.ndim(mean) == 0:
        return float(mean), float(se)
    return mean, se


def paired_difference(a, b) -> dict:
    """A - B over the same sets (common random numbers): ``{"value": mean over sets of the
    per-set difference, "se": those differences' standard error}`` (:func:`mean_se`)."""
    value, se = mean_se(np.asarray(a, np.float64) - np.asarray(b, np.float64))
    return {"value": value, "se": se}


def success_metrics(success: np.ndarray, names, window: int = 2000) -> dict:
    """Per-name curves from per-trial success ``[sets, runs, trials]`` (bool).

    success_rate: mean over sets of each trial's success (T floats);
    success_std: standard deviation across sets of the ``window``-trial moving average (T floats);
    final_success: mean over sets and over the last :func:`final_window` trials;
    final_success_se: its standard error across sets (:func:`mean_se`; None with one set).
    """
    success = np.asarray(success)
    if success.dtype != np.bool_:
        success = success.astype(np.float64)
    last = final_window(success.shape[-1])
    out = {"success_rate": {}, "success_std": {}, "final_success": {}, "final_success_se": {}}
    sets = success.shape[0]
    # One run at a time, on the 0/1 values (exact sums): the same floats as float64 arrays of
    # every run at once, with a tenth of the memory traffic.
    for i, name in enumerate(names):
        s_i = success[:, i]
        out["success_rate"][name] = (s_i.sum(axis=0, dtype=np.float64) / sets).tolist()
        out["success_std"][name] = moving_average(s_i, window).std(axis=0).tolist()
        mean, se = mean_se(s_i[:, -last:].sum(axis=1, dtype=np.float64) / last)
        out["final_success"][name] = mean
        out["final_success_se"][name] = se if sets > 1 else None
    return out


# -- Q-tables: total values, greedy choices, dominance (paper eq. 7) --------------------------
#
# Tables are a tuple over the K layers of float32 arrays ``[..., cells_k, n_actions]`` (any
# leading axes: sets, learners), over row-major nested meshes, so the layer-(k+1) cell of
# (s_k, j) is ``s_k * J_k + j`` with ``J_k = cells_{k+1} / cells_k`` (see ``mesh.parent_cell``).
# Everything here is NumPy on host arrays: it reads what the trainer returned or a checkpoint
# holds, and never changes it.


class Dominance(NamedTuple):
    """What :func:`dominance` returns; index ``k - 1`` holds layer k over layer k + 1.

    values:  tuple over k = 1..K-1 of float64 [..., cells_k]: D_k in [0, 1] at each layer-k cell
      (undefined where a table holds NaN, which the trainer never lets happen).
    touched: tuple over k = 1..K-1 of bool [..., cells_k]: some table value entering D_k(s_k) is
      nonzero. Tables start at exactly zero, so an untouched cell has learned nothing and its D_k
      (1 there, all values tie) says nothing about attention; maps mask it.
    """

    values: tuple
    touched: tuple


class SetMean(NamedTuple):
    """Mean and standard deviation over sets of the sets where a cell is touched.

    mean, std: float64 [...] (NaN where no set touched the cell); std has ddof = 0.
    fraction: float64 [...] the fraction of sets that touched the cell.
    """

    mean: np.ndarray
    std: np.ndarray
    fraction: np.ndarray


def learner_weights(config) -> tuple[np.ndarray, np.float32]:
    """``(lam float32 [K], bias float32)`` of a learner.

    ``config`` is a :class:`jaxattn.app.config.CaptureExperiment` (its ``learner``), a
    :class:`jaxattn.app.config.LearnerConfig` or a :class:`jaxattn.core.learners.LearnerParams`
    (e.g. one
    of ``learners.presets``): anything with ``lam`` and ``bias``, directly or under ``learner``.
    """
    src = getattr(config, "learner", config)
    lam = np.asarray(src.lam, np.float32).reshape(-1)
    return lam, np.float32(np.asarray(src.bias, np.float32))


def _check_tables(tables) -> tuple:
    tables = tuple(np.asarray(t, np.float32) for t in tables)
    if not tables:
        raise ValueError("tables: need at least one layer")
    for k, (a, b) in enumerate(zip(tables, tables[1:], strict=False)):
        if a.shape[-1] != b.shape[-1] or a.shape[:-2] != b.shape[:-2]:
            raise ValueError(f"tables: layers {k + 1} and {k + 2} have shapes {a.shape}, {b.shape}")
        if b.shape[-2] % a.shape[-2]:
            raise ValueError(
                f"tables: layer {k + 2} has {b.shape[-2]} cells, not a refinement of the "
                f"{a.shape[-2]} cells of layer {k + 1}"
            )
    return tables


def _on_cells(table: np.ndarray, n: int) -> np.ndarray:
    """A layer's rows on a deeper layer's ``n`` cells: each row repeated ``n / cells`` times."""
    return np.repeat(table, n // table.shape[-2], axis=-2)


def total_values(tables, config, depth: int | None = None) -> np.ndarray:
    """``Q_{<=d} = sum_{k<=d} lam_k * Q_k + b`` on the layer-d cells: float32 [..., cells_d, A].

    ``depth`` d defaults to K, which gives the learner's total value ``Q`` of docs/spec.md §1
    (the sum in the learner's order, in float32, so that it equals what the learner computes).
    Each shallower layer's row is the one of the layer-d cell's ancestor.
    """
    tables = _check_tables(tables)
    lam, bias = learner_weights(config)
    depth = len(tables) if depth is None else depth
    if not 1 <= depth <= len(tables) or lam.shape[0] != len(tables):
        raise ValueError(
            f"total_values: depth {depth} with {lam.shape[0]} weights and {len(tables)} layers"
        )
    n = tables[depth - 1].shape[-2]
    q = lam[0] * _on_cells(tables[0], n)
    for k in range(1, depth):
        q = q + lam[k] * _on_cells(tables[k], n)
    return q + bias


def greedy_sets(q: np.ndarray) -> np.ndarray:
    """bool [..., A]: the actions of maximal value (every tied one; none if a value is NaN)."""
    q = np.asarray(q)
    return q == q.max(axis=-1, keepdims=True)


def greedy_policy(tables, config, depth: int | None = None) -> np.ndarray:
    """The learner's greedy choice as action probabilities: float64 [..., cells_d, A].

    Ties are broken uniformly at random, as the learner does (docs/spec.md §1), so each tied
    action has probability 1 / (number of tied actions); an untouched cell (all values equal)
    is uniform.
    """
    g = greedy_sets(total_values(tables, config, depth)).astype(np.float64)
    return g / np.maximum(g.sum(axis=-1, keepdims=True), 1.0)


def touched_cells(tables, config, depth: int | None = None) -> np.ndarray:
    """bool [..., cells_d]: some layer k <= d with ``lam_k != 0`` holds a nonzero value at the
    layer-d cell's ancestor (tables start at zero, so False means nothing was learned there)."""
    tables = _check_tables(tables)
    lam, _ = learner_weights(config)
    depth = len(tables) if depth is None else depth
    n = tables[depth - 1].shape[-2]
    out = np.zeros(tables[depth - 1].shape[:-1], bool)
    for k in range(depth):
        if lam[k] != 0:
            out |= _on_cells(np.any(tables[k] != 0, axis=-1, keepdims=True), n)[..., 0]
    return out


def dominance(tables, config) -> Dominance:
    """Dominance of each layer over the next (paper eq. 7, docs/spec.md §1 "Dominance").

    For K = 2, D1 of layer-1 cell s1 with its J layer-2 refinements (s1, j), cell ``s1 * J + j``::

        D1(s1) = (1/J) * sum_j [argmax_a Q(s1, j, a) == argmax_a Q1(s1, a)]

    with the learner's total ``Q = lam1 * Q1 + lam2 * Q2 + b`` (``config``'s lam and bias) and,
    for layer 1 alone, ``lam1 * Q1 + b`` (the same argmax as Q1 for lam1 > 0). 1: layer 1
    dominates (shallow attention); 0: layer 2 dominates (deep attention).

    K layers: D_k(s_k) compares the total of layers 1..k at s_k with the total of layers 1..k+1
    at each refinement (s_k, j), ``Q_{<=k} = sum_{i<=k} lam_i Q_i + b``; D_{K-1} is D1's formula
    with Q_{<=K} = Q, the value the learner acts on.

    Ties. Tables start at zero, so ties are common early on (untried actions stay at 0), and
    the learner breaks them uniformly at random. The indicator is generalised to greedy *sets*:
    ``|G ∩ G_k| / |G ∪ G_k|`` (G = argmax set of the deeper total, G_k of the shallower). With
    unique maxima it is exactly eq. 7's Kronecker delta; identical value rows (a refinement whose
    deeper table is untouched, where the learner acts as layer k alone) give 1; and unlike a
    first-index argmax it does not depend on the order of the actions, so a left/right mirrored
    table has the mirrored D. An untouched layer-k cell (every value zero) has D = 1 and
    ``touched`` False: mask it (:func:`set_mean` does).

    Args:
      tables: tuple over K >= 2 layers of float32 [..., cells_k, A] (e.g. the ``proposed``
        learner's tables of every set, [S, cells_k, A]).
      config: where lam and bias come from (see :func:`learner_weights`).
    """
    tables = _check_tables(tables)
    if len(tables) < 2:
        raise ValueError("dominance: needs at least two layers")
    values, touched = [], []
    for k in range(1, len(tables)):
        n_k, n_deep = tables[k - 1].shape[-2], tables[k].shape[-2]
        lead = tables[k].shape[:-2]
        shallow = greedy_sets(total_values(tables, config, k))[..., :, None, :]
        deep = greedy_sets(total_values(tables, config, k + 1))
        deep = deep.reshape(lead + (n_k, n_deep // n_k, deep.shape[-1]))
        inter = np.sum(shallow & deep, axis=-1)
        union = np.sum(shallow | deep, axis=-1)
        agree = np.where(union > 0, inter / np.maximum(union, 1), np.nan)
        values.append(agree.mean(axis=-1))
        deeper = _any_deeper(tables[k], n_k, learner_weights(config)[0][k])
        touched.append(touched_cells(tables, config, k) | deeper)
    return Dominance(values=tuple(values), touched=tuple(touched))


def _any_deeper(table: np.ndarray, n: int, lam) -> np.ndarray:
    """bool [..., n]: a deeper table holds a nonzero value in some refinement of each cell."""
    if lam == 0:
        return np.zeros(table.shape[:-2] + (n,), bool)
    nz = np.any(table != 0, axis=-1)
    return np.any(nz.reshape(nz.shape[:-1] + (n, -1)), axis=-1)


def set_mean(values, touched, axis: int = 0) -> SetMean:
    """Mean and std over sets (``axis``) of ``values`` where ``touched``; NaN where none is."""
    values = np.asarray(values, np.float64)
    touched = np.broadcast_to(np.asarray(touched, bool), values.shape)
    count = touched.sum(axis=axis)
    safe = np.where(touched, values, 0.0)
    mean = np.where(count > 0, safe.sum(axis=axis) / np.maximum(count, 1), np.nan)
    dev = np.where(touched, values - np.expand_dims(mean, axis), 0.0)
    std = np.where(count > 0, np.sqrt((dev**2).sum(axis=axis) / np.maximum(count, 1)), np.nan)
    return SetMean(mean=mean, std=std, fraction=count / values.shape[axis])


def mesh_grid(x, cells, axis: int = -1) -> np.ndarray:
    """Unflatten a row-major cell axis: ``axis`` of length ``prod(cells)`` becomes the mesh's
    axes ``cells[0], cells[1], ...`` (the first varying slowest, as in ``mesh.cell_index``)."""
    x = np.asarray(x)
    axis = axis % x.ndim
    if x.shape[axis] != math.prod(cells):
        raise ValueError(f"mesh_grid: axis {axis} of {x.shape} is not {tuple(cells)} cells")
    return x.reshape(x.shape[:axis] + tuple(cells) + x.shape[axis + 1 :])


def xy_map(x, cells) -> np.ndarray:
    """Per-cell values ``[..., prod(cells)]`` over a mesh whose first two dimensions are (x, y)
    as images: ``[..., *cells[2:], cells[1], cells[0]]`` (further dimensions first, then y rows,
    x columns; row i is the y cell i, counted from the mesh's low end)."""
    g = mesh_grid(x, cells, axis=-1)
    m = len(cells)
    if m < 2:
        raise ValueError(f"xy_map: a mesh of {m} dimension(s) has no (x, y) map")
    return np.moveaxis(g, (-m, -m + 1), (-1, -2))


def dominance_map(tables, config, cells, layer: int = 1) -> SetMean:
    """D_k (k = ``layer``) over the layer-k mesh as an image, mean and std over sets of the
    touched ones.

    ``tables``: one learner's tables, tuple over layers of [S, cells_k, A]; ``cells``: the
    layer-1 mesh cells, (x, y) first (the capture task: (dx, dy)). Returns [dy, dx] images
    (``[*cells[2:], dy, dx]`` for a deeper layer-1 mesh); see :func:`dominance` for D1.

    For k >= 2, ``cells`` is the layer-k mesh's cells and the dimensions after the layer-1 ones
    (the capture task's ydot for D2) are pooled with the sets: each (dx, dy) pixel is the mean
    over every (set, ydot cell) pair that touched it, ``fraction`` the share of such pairs.
    """
    d = dominance(tables, config)
    values = xy_map(d.values[layer - 1], cells)
    touched = xy_map(d.touched[layer - 1], cells)
    if layer > 1:
        values, touched = pool_into_sets(values), pool_into_sets(touched)
    return set_mean(values, touched, axis=0)


def pool_into_sets(images: np.ndarray, keep: int = 2) -> np.ndarray:
    """``[S, *extra, *last keep axes]`` -> ``[S * prod(extra), *last keep axes]``: extra mesh
    dimensions become more samples of the set axis (for maps that average over them)."""
    images = np.asarray(images)
    return images.reshape((-1,) + images.shape[images.ndim - keep :])


def policy_map(tables, config, cells, action_values, pool_after: int | None = None) -> SetMean:
    """The greedy choice over the deepest mesh as images, mean and std over the touched sets.

    Each set's value at a cell is the expected ``action_values[a]`` of the greedy action with the
    learner's uniform tie-breaking (:func:`greedy_policy`); e.g. the capture task's moves
    (-1, 0, +1) for (left, stay, right) give -1 where every set moves left. ``config``: this
    learner's lam and bias (a preset of ``learners.presets``). ``cells``: the deepest mesh's cells.
    Returns ``[*cells[2:], cells[1], cells[0]]`` images (:func:`xy_map`). ``pool_after`` d:
    the mesh dimensions from d on are pooled with the sets (each image the mean over every
    (set, cell of those dimensions) pair that touched it), giving ``[*cells[2:d], dy, dx]``.
    """
    value = greedy_policy(tables, config) @ np.asarray(action_values, np.float64)
    values, touched = xy_map(value, cells), xy_map(touched_cells(tables, config), cells)
    if pool_after is not None and len(cells) > pool_after:
        # [S, *cells[2:d], *cells[d:], dy, dx] -> [S * prod(cells[d:]), *cells[2:d], dy, dx]
        n_pool = len(cells) - pool_after
        axes = [j - 1 for j in range(pool_after, len(cells))]  # mesh dim j >= 2 is axis j - 1

        def pool(x):
            x = np.moveaxis(x, axes, list(range(1, 1 + n_pool)))
            return x.reshape((-1,) + x.shape[1 + n_pool :])

        values, touched = pool(values), pool(touched)
    return set_mean(values, touched, axis=0)


def snapshots_at(snapshots: dict[int, tuple], sweep_index: int) -> dict[int, tuple]:
    """``TrainResult.snapshots`` (trial -> per layer [W, S, L, cells_k, A]) for one sweep value:
    trial -> per layer [S, L, cells_k, A]."""
    return {t: tuple(np.asarray(x[sweep_index]) for x in tabs) for t, tabs in snapshots.items()}


def learner_tables(tables: tuple, names, name: str) -> tuple:
    """One learner's tables (per layer [S, cells_k, A]) from per layer [S, L, cells_k, A]."""
    names = tuple(names)
    if name not in names:
        raise ValueError(f"learner {name!r} is not among {names}")
    i = names.index(name)
    return tuple(np.asarray(t)[:, i] for t in tables)


def region_means(image, x_centres, y_centres, regions: dict) -> dict[str, float | None]:
    """Mean of an image's finite values inside named regions of the (x, y) plane.

    ``image`` is [y rows, x columns] (e.g. a D1 map); ``regions`` maps a name to a predicate
    ``f(x, y) -> bool array`` over the cell centres. None where a region holds no finite value.
    """
    image = np.asarray(image, np.float64)
    x, y = np.meshgrid(np.asarray(x_centres), np.asarray(y_centres))
    out: dict[str, float | None] = {}
    for name, inside in regions.items():
        v = image[np.asarray(inside(x, y), bool) & np.isfinite(image)]
        out[name] = float(v.mean()) if v.size else None
    return out

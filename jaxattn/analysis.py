"""Numbers computed from training results: success curves, final success, dominance."""

from __future__ import annotations

import math

import numpy as np


def moving_average(x: np.ndarray, window: int, axis: int = -1) -> np.ndarray:
    """Trailing moving average over ``window`` trials; the first ``window - 1`` entries average
    what is there so far (an expanding window), so the output has the input's length."""
    x = np.moveaxis(np.asarray(x, np.float64), axis, -1)
    c = np.cumsum(x, axis=-1)
    c = np.concatenate([np.zeros(c.shape[:-1] + (1,)), c], axis=-1)
    n = x.shape[-1]
    hi = np.arange(1, n + 1)
    lo = np.maximum(0, hi - window)
    out = (c[..., hi] - c[..., lo]) / (hi - lo)
    return np.moveaxis(out, -1, axis)


def success_metrics(success: np.ndarray, names, window: int = 2000) -> dict:
    """Per-name curves from per-trial success ``[sets, runs, trials]`` (bool).

    success_rate: mean over sets of each trial's success (T floats);
    success_std: standard deviation across sets of the ``window``-trial moving average (T floats);
    final_success: mean over sets and over the last ceil(T/10) trials.
    """
    success = np.asarray(success, np.float64)
    n_trials = success.shape[-1]
    last = max(1, math.ceil(n_trials / 10))
    ma = moving_average(success, window)
    out = {"success_rate": {}, "success_std": {}, "final_success": {}}
    for i, name in enumerate(names):
        out["success_rate"][name] = success[:, i].mean(axis=0).tolist()
        out["success_std"][name] = ma[:, i].std(axis=0).tolist()
        out["final_success"][name] = float(success[:, i, -last:].mean())
    return out

"""The mesh-average estimator equals a NumPy average of the same samples."""

import jax
import jax.numpy as jnp
import numpy as np

from jaxattn.core import estimator as E


def test_cell_averages_equal_numpy_average():
    rng = np.random.default_rng(0)
    n, cells, actions = 500, 100, 8  # ~0.6 samples a cell: some cells stay empty
    c = rng.integers(0, cells, n)
    a = rng.integers(0, actions, n)
    y = rng.random(n).astype(np.float32)
    keep = rng.random(n) < 0.8
    est = E.add(E.init(cells, actions), jnp.asarray(c), jnp.asarray(a), jnp.asarray(y), keep)
    # split in two fills and merged: the same sums (order aside)
    half = n // 2
    e1 = E.add(E.init(cells, actions), c[:half], a[:half], y[:half], keep[:half])
    e2 = E.add(E.init(cells, actions), c[half:], a[half:], y[half:], keep[half:])
    merged = E.means(E.merge(e1, e2), default=np.nan)
    got = np.asarray(E.means(est, default=np.nan))
    for ci in range(cells):
        for ai in range(actions):
            sel = (c == ci) & (a == ai) & keep
            if sel.any():
                assert abs(got[ci, ai] - y[sel].astype(np.float64).mean()) < 1e-6
            else:
                assert np.isnan(got[ci, ai])
    np.testing.assert_allclose(merged, got, rtol=1e-6, equal_nan=True)
    assert np.isnan(got).any() and not np.isnan(got).all()  # both cases were exercised


def test_predict_falls_back_where_unseen():
    table = E.means(E.add(E.init(3, 2), jnp.array([1]), jnp.array([0]), jnp.array([0.25])), np.nan)
    f = jax.jit(E.predict)
    assert float(f(table, 1, 0, 0.9)) == 0.25
    assert float(f(table, 2, 1, 0.9)) == np.float32(0.9)


def test_held_out_statistics_are_exact_means_in_any_order():
    """estimator.json's held-out means are the exact means of the float32 errors, rounded
    once: the same bits for the samples in any order (a float32 reduction's result follows its
    order, hence a machine's SIMD width or threads)."""
    from fractions import Fraction

    from jaxattn.tasks.guiding.task import estimator_quality

    rng = np.random.default_rng(1)
    n, cells, actions = 50_000, 40, 6
    samples = {
        "valid": rng.random(n) < 0.9,
        "cell": rng.integers(0, cells, n),
        "action": rng.integers(0, actions, n),
        "before": np.where(rng.random(n) < 0.1, -1, rng.random(n)).astype(np.float32),
        "after": np.where(rng.random(n) < 0.1, -1, rng.random(n)).astype(np.float32),
    }
    table = rng.random((cells, actions)).astype(np.float32)
    table[rng.random((cells, actions)) < 0.2] = np.nan  # unseen (cell, action): "no change"
    got = estimator_quality(table, samples)
    order = rng.permutation(n)
    assert estimator_quality(table, {k: v[order] for k, v in samples.items()}) == got
    keep = samples["valid"] & (samples["before"] >= 0) & (samples["after"] >= 0)
    errors = np.abs(samples["before"] - samples["after"])[keep]
    exact = sum(map(Fraction, errors.tolist())) / errors.size
    assert got["samples"] == errors.size > 30_000
    assert abs(Fraction(got["no_change_mae"]) - exact) <= exact * 2**-52
    assert got["estimator_mae"] > 0 and 0 < got["covered_fraction"] < 1

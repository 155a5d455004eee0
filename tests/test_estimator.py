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

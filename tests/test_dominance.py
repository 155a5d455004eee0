"""Dominance (paper eq. 7, docs/spec.md §1) and the Fig. 4 maps, on hand-built tables."""

import itertools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxattn.app import config as C
from jaxattn.core import analysis as A
from jaxattn.core import learners as L
from jaxattn.core.mesh import cell_index, parent_cell
from jaxattn.tasks.capture import CaptureTask

PAPER = C.LearnerConfig()  # lam = (1, 1), b = 0.007


def _capture_layers():
    task = CaptureTask()
    return L.Layers.of(task)


def test_layer1_dominant_everywhere_gives_one():
    rng = np.random.default_rng(0)
    sets, n1, j, a = 3, 7, 6, 3
    q1 = np.zeros((sets, n1, a), np.float32)
    best = rng.integers(0, a, (sets, n1))
    np.put_along_axis(q1, best[..., None], 1.0, axis=-1)  # margin 1 for layer 1's choice
    q2 = rng.uniform(-0.4, 0.4, (sets, n1 * j, a)).astype(np.float32)  # never overturns it
    d = A.dominance((q1, q2), PAPER)
    assert len(d.values) == 1
    assert d.values[0].shape == (sets, n1)
    assert np.array_equal(d.values[0], np.ones((sets, n1)))
    assert d.touched[0].all()


def test_layer2_flipping_half_the_ydot_cells_gives_one_half():
    """Four layer-1 cells, J = 6 refinements each; layer 2 overturns layer 1's choice (action 1)
    in 3, 6, 1 and 0 of them."""
    n1, j = 4, 6
    q1 = np.tile(np.float32([0.0, 1.0, 0.0]), (n1, 1))
    q2 = np.zeros((n1 * j, 3), np.float32)
    flips = {0: [0, 2, 4], 1: range(6), 2: [5], 3: []}
    for s1, js in flips.items():
        for jj in js:
            q2[s1 * j + jj] = [0.0, 0.0, 2.0]  # total (0, 1, 2): the argmax moves to action 2
    d = A.dominance((q1, q2), PAPER)
    np.testing.assert_allclose(d.values[0], [0.5, 0.0, 5 / 6, 1.0], rtol=0, atol=1e-12)
    # a refinement layer 2 agrees with (same argmax, other values) still counts as layer 1's
    q2[3 * j] = [0.0, 0.5, -0.3]
    assert A.dominance((q1, q2), PAPER).values[0][3] == 1.0


def test_layer2_cell_of_s1_j_is_s1_times_J_plus_j_on_the_capture_mesh():
    """A flip written at the layer-2 cell of a real observation lowers D1 of that observation's
    layer-1 cell by 1/J, and the map puts it at that observation's (Δy row, Δx column)."""
    layers = _capture_layers()
    obs = jnp.array([0.33, 0.48, -1.7], jnp.float32)  # dx bin 13, dy bin 11, ydot bin 1
    c1, c2 = (int(c) for c in L.layer_cells(layers, obs))
    assert int(parent_cell(layers.mesh, jnp.int32(c2), 2)) == c1
    q1, q2 = (np.zeros((1, n, 3), np.float32) for n in layers.sizes)
    q1[0, c1] = [0.0, 1.0, 0.0]
    q2[0, c2] = [0.0, 0.0, 5.0]
    d = A.dominance((q1, q2), PAPER)
    assert d.values[0][0, c1] == pytest.approx(5 / 6, abs=1e-12)
    assert np.flatnonzero(d.touched[0][0]).tolist() == [c1]
    others = np.delete(d.values[0][0], c1)
    assert np.array_equal(others, np.ones(layers.sizes[0] - 1))  # untouched: all values tie
    m = A.dominance_map((q1, q2), PAPER, layers.meshes[0].cells)
    assert m.mean.shape == (25, 21)
    assert m.mean[11, 13] == pytest.approx(5 / 6, abs=1e-12)
    assert np.isnan(np.delete(m.mean.ravel(), 11 * 21 + 13)).all()
    assert int(cell_index(layers.meshes[0], obs)) == 13 * 25 + 11


@pytest.mark.parametrize(
    "config",
    [
        C.LearnerConfig(lam=(1.0, 0.5)),
        C.CaptureExperiment(learner=C.LearnerConfig(lam=(1.0, 0.5), bias=3.0)),
        L.presets(2, (0.08, 0.08), (1.0, 0.5), 0.1, 1.0, 0.007)["proposed"],
    ],
)
def test_lam_and_bias_come_from_the_config(config):
    """Q1 = (1, 0, 0), Q2 = (0, 1.5, 0) in every refinement: with lam2 = 1 the total (1, 1.5, 0)
    overturns layer 1 (D1 = 0); with lam2 = 0.5 the total (1, 0.75, 0) does not (D1 = 1)."""
    q1 = np.float32([[1.0, 0.0, 0.0]])
    q2 = np.tile(np.float32([0.0, 1.5, 0.0]), (6, 1))
    assert A.dominance((q1, q2), PAPER).values[0].tolist() == [0.0]
    assert A.dominance((q1, q2), config).values[0].tolist() == [1.0]
    lam, bias = A.learner_weights(config)
    assert lam.tolist() == [1.0, 0.5]
    q = A.total_values((q1, q2), config)
    np.testing.assert_array_equal(q[0], np.float32([1.0, 0.75, 0.0]) + bias)


def test_three_layers_compare_partial_totals():
    """K = 3 on 2 -> 4 -> 12 cells (J1 = 2, J2 = 3). D1 compares Q1 with Q1 + Q2 (layer 3 plays
    no part); D2 compares Q1 + Q2 with Q1 + Q2 + Q3, not layer 2 alone."""
    q1 = np.float32([[0.0, 3.0, 0.0], [0.0, 3.0, 0.0]])
    q2 = np.zeros((4, 3), np.float32)
    q3 = np.zeros((12, 3), np.float32)
    q2[0] = [0.0, 0.0, 4.0]  # layer-2 cell 0 (s1 = 0, j = 0) overturns layer 1: total (0, 3, 4)
    q2[2] = [1.0, 0.0, 0.0]  # alone it prefers action 0, but the total (1, 3, 0) keeps 1
    q3[0] = [0.0, 9.0, 0.0]  # refinement 0 of layer-2 cell 0 turns it back: total (0, 12, 4)
    q3[3 * 3 + 1] = [0.0, 0.0, 9.0]  # one refinement of layer-2 cell 3 overturns (0, 3, 0)
    q3[2 * 3 + 2] = [0.0, 0.0, 50.0]  # layer 3 under s1 = 1: D1 must not see it
    d = A.dominance((q1, q2, q3), C.LearnerConfig(lam=(1.0, 1.0, 1.0)))
    assert len(d.values) == 2
    np.testing.assert_allclose(d.values[0], [0.5, 1.0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(d.values[1], [2 / 3, 1.0, 2 / 3, 2 / 3], rtol=0, atol=1e-12)
    # D2 at layer-2 cell 2 is 2/3 (its refinement 2 is overturned), and would be 0 if layer 2's
    # choice were argmax Q2 alone (action 0, while the totals with Q1 choose action 1).
    assert d.touched[1].tolist() == [True, True, True, True]


def test_ties_count_the_overlap_of_greedy_sets():
    """Q1 = (1, 1, 0): layer 1's greedy set is {0, 1}. Refinements whose total's greedy set is
    {0, 1}, {0}, {2}, {1}, {0, 1} give 1, 1/2, 0, 1/2, 1: D1 = 3/5. All-zero tables: D1 = 1
    and untouched."""
    q1 = np.float32([[1.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
    q2 = np.zeros((10, 3), np.float32)
    q2[:5] = [[0, 0, 0], [0.5, 0, 0], [0, 0, 5], [0, 0.5, 0], [-1, -1, -1]]
    d = A.dominance((q1, q2), PAPER)
    np.testing.assert_allclose(d.values[0], [0.6, 1.0], rtol=0, atol=1e-12)
    assert d.touched[0].tolist() == [True, False]
    # the greedy policy breaks the same ties uniformly, as the learner does
    p = A.greedy_policy((q1, q2), PAPER)
    np.testing.assert_allclose(
        p[:5], [[0.5, 0.5, 0], [1, 0, 0], [0, 0, 1], [0, 1, 0], [0.5, 0.5, 0]]
    )
    np.testing.assert_allclose(p[5:], np.full((5, 3), 1 / 3))


def _reference_dominance(tables, lam, bias):
    """Eq. 7 with loops and Python sets, tie-generalised as documented."""

    def total(depth, cell, n_cells):  # sum_{i < depth} lam_i Q_i[ancestor of cell] + b
        q = np.float32(lam[0]) * tables[0][cell // (n_cells // tables[0].shape[0])]
        for i in range(1, depth):
            q = q + np.float32(lam[i]) * tables[i][cell // (n_cells // tables[i].shape[0])]
        return q + np.float32(bias)

    def greedy(q):
        return {a for a in range(len(q)) if q[a] == q.max()}

    out = []
    for k in range(1, len(tables)):
        n_k, n_deep = tables[k - 1].shape[0], tables[k].shape[0]
        j_k = n_deep // n_k
        d = []
        for s in range(n_k):
            g1 = greedy(total(k, s, n_k))
            acc = 0.0
            for j in range(j_k):
                g = greedy(total(k + 1, s * j_k + j, n_deep))
                acc += len(g & g1) / len(g | g1)
            d.append(acc / j_k)
        out.append(np.array(d))
    return out


@settings(max_examples=60, deadline=None)
@given(
    k=st.sampled_from([(2, 4), (3, 6), (1, 3, 6), (2, 4, 8)]),
    lam=st.lists(st.sampled_from([-1.0, 0.0, 0.5, 1.0, 2.0]), min_size=3, max_size=3),
    seed=st.integers(0, 2**31 - 1),
)
def test_matches_a_loop_reference_and_is_mirror_symmetric(k, lam, seed):
    """Small-integer tables (ties everywhere): the vectorised D equals the loop reference, is in
    [0, 1], and reversing the action order (a left/right mirror) leaves it unchanged."""
    rng = np.random.default_rng(seed)
    tables = tuple(rng.integers(-2, 3, (n, 3)).astype(np.float32) for n in k)
    cfg = C.LearnerConfig(lam=tuple(lam[: len(k)]), bias=0.007)
    d = A.dominance(tables, cfg)
    ref = _reference_dominance(tables, lam, 0.007)
    for got, want in zip(d.values, ref, strict=True):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
        assert ((got >= 0) & (got <= 1)).all()
    mirrored = A.dominance(tuple(t[:, ::-1] for t in tables), cfg)
    for got, want in zip(mirrored.values, d.values, strict=True):
        np.testing.assert_array_equal(got, want)


def test_total_values_equal_the_learners_own():
    """The host-side total value is bit for bit the learner's Q(s, .) at every observed cell."""
    layers = _capture_layers()
    rng = np.random.default_rng(1)
    tables = tuple(rng.normal(0, 0.3, (n, 3)).astype(np.float32) for n in layers.sizes)
    params = L.presets(2, (0.08, 0.08), (1.0, 0.7), 0.1, 1.0, 0.007)["proposed"]
    obs = rng.uniform([-1.2, 0.0, -3.5], [1.2, 1.1, 3.5], (200, 3)).astype(np.float32)
    cells = jax.vmap(lambda o: L.layer_cells(layers, o))(jnp.asarray(obs))
    jt = tuple(map(jnp.asarray, tables))
    want = np.asarray(jax.vmap(lambda c: L.q_values(jt, c, params))(cells))
    got = A.total_values(tables, params)[np.asarray(cells[:, -1])]
    assert len(set(np.asarray(cells[:, -1]).tolist())) > 100  # many distinct cells
    np.testing.assert_array_equal(got, want)


def test_set_mean_skips_untouched_sets():
    values = np.array([[0.5, 1.0, 0.2], [0.25, 1.0, 0.6]])
    touched = np.array([[True, False, True], [True, False, False]])
    m = A.set_mean(values, touched)
    np.testing.assert_allclose(m.mean, [0.375, np.nan, 0.2])
    np.testing.assert_allclose(m.std, [0.125, np.nan, 0.0])
    np.testing.assert_allclose(m.fraction, [1.0, 0.0, 0.5])


def test_policy_map_is_the_mean_greedy_move_over_touched_sets():
    """Set 0 moves right at a cell, set 1 ties left and stay there (expected move -1/2): the
    mean greedy move is 1/4. sarsa1 ignores ẏ: its map is the same in every ẏ column."""
    layers = _capture_layers()
    cells = layers.mesh.cells
    q1 = np.zeros((2, layers.sizes[0], 3), np.float32)
    q2 = np.zeros((2, layers.sizes[1], 3), np.float32)
    s1 = 4 * 25 + 20  # dx bin 4, dy bin 20
    q1[0, s1] = [0.0, 0.0, 1.0]
    q1[1, s1] = [0.0, 0.0, -1.0]
    sarsa1 = L.presets(2, (0.08, 0.08), (1.0, 1.0), 0.1, 1.0, 0.007)["sarsa1"]
    m = A.policy_map((q1, q2), sarsa1, cells, [-1.0, 0.0, 1.0])
    assert m.mean.shape == (6, 25, 21)
    np.testing.assert_allclose(m.mean[:, 20, 4], np.full(6, 0.25))
    np.testing.assert_allclose(m.fraction[:, 20, 4], np.ones(6))
    assert np.isnan(m.mean[:, 20, 5]).all() and (m.fraction[:, 20, 5] == 0).all()
    # sarsa2 has lam1 = 0: the same layer-1 values are invisible to it
    sarsa2 = L.presets(2, (0.08, 0.08), (1.0, 1.0), 0.1, 1.0, 0.007)["sarsa2"]
    assert np.isnan(A.policy_map((q1, q2), sarsa2, cells, [-1.0, 0.0, 1.0]).mean).all()


def test_write_outputs_dominance_json(tmp_path):
    """dominance.json holds Δy rows x Δx columns, mean and std over the sets that touched each
    cell, null where none did; fig4.png and policy.png are written beside it."""
    from jaxattn.experiments import qtables

    layers = _capture_layers()
    cfg = C.resolve(C.CaptureExperiment(run=C.RunConfig(sets=2, trials=2000)))
    names = ("sarsa1", "sarsa2", "proposed")
    j = 6

    def snapshot(flips_by_set):
        t1 = np.zeros((2, 3, layers.sizes[0], 3), np.float32)
        t2 = np.zeros((2, 3, layers.sizes[1], 3), np.float32)
        s1 = 10 * 25 + 3  # dx bin 10 (the centre), dy bin 3
        for s, flips in enumerate(flips_by_set):
            t1[s, 2, s1] = [0.0, 1.0, 0.0]
            for jj in range(flips):
                t2[s, 2, s1 * j + jj] = [3.0, 0.0, 0.0]
        return (t1, t2)

    snaps = {1000: snapshot([0, 6]), 2000: snapshot([3, 6])}
    paths = qtables.write_outputs(tmp_path, snaps, names, cfg, layers)
    assert sorted(p.name for p in paths) == ["dominance.json", "fig4.png", "policy.png"]
    for name in ("fig4.png", "policy.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rec = json.loads((tmp_path / "dominance.json").read_text())
    assert [s["trial"] for s in rec["snapshots"]] == [1000, 2000]
    assert len(rec["dy_centres"]) == 25 and len(rec["dx_centres"]) == 21
    assert rec["dx_centres"][10] == pytest.approx(0.0, abs=1e-12)
    assert rec["dy_centres"][3] == pytest.approx(0.16, abs=1e-9)
    early, final = rec["snapshots"]
    assert len(early["d1_mean"]) == 25 and len(early["d1_mean"][0]) == 21
    assert early["d1_mean"][3][10] == pytest.approx(0.5)  # sets: D1 = 1 and 0
    assert early["d1_std"][3][10] == pytest.approx(0.5)
    assert final["d1_mean"][3][10] == pytest.approx(0.25)  # sets: D1 = 1/2 and 0
    assert final["d1_std"][3][10] == pytest.approx(0.25)
    assert final["touched_fraction"][3][10] == 1.0
    cells = [(r, c) for r, c in itertools.product(range(25), range(21)) if (r, c) != (3, 10)]
    assert all(final["d1_mean"][r][c] is None for r, c in cells)
    assert all(final["touched_fraction"][r][c] == 0.0 for r, c in cells)

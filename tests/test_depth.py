"""The depth extension (docs/spec.md §2.1): flip phase, layer 3, K learners, reproduce depth."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from reference_numpy import Capture, Learner, run_trial
from test_learners import _params

from jaxattn.app import config as C
from jaxattn.app.cli import main
from jaxattn.app.runs import build_capture, capture_task, train_capture
from jaxattn.core import draws as D
from jaxattn.core import learners as L
from jaxattn.core.mesh import StateMesh
from jaxattn.tasks.capture import CaptureParams, CaptureTask
from jaxattn.trainer import train as T


@pytest.mark.parametrize("jit", [False, True])
def test_three_layer_update_by_hand(jit):
    # x (2 cells) | + y (2) | + z (2): layers of 2, 4 and 8 cells, 3 actions.
    layers = L.Layers(StateMesh((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), (2, 2, 2)), (1, 2, 3), 3)
    q1, q2, q3 = L.init(layers)
    q1 = q1.at[1].set(jnp.array([0.5, 0.0, 0.25]))
    q2 = q2.at[3].set(jnp.array([-0.25, 0.0, 0.125]))
    q3 = q3.at[6].set(jnp.array([1.0, 0.0, 0.0])).at[1].set(jnp.array([0.0, 0.0, 0.5]))
    p = _params([0.5, 0.25, 0.125], [1.0, 2.0, 0.5])
    cells = L.layer_cells(layers, jnp.array([0.7, 0.6, 0.2]))  # (1, 1*2+1, 3*2+0)
    next_cells = L.layer_cells(layers, jnp.array([0.1, 0.1, 0.9]))  # (0, 0, 1)
    assert cells.tolist() == [1, 3, 6] and next_cells.tolist() == [0, 0, 1]

    def f(q1, q2, q3):
        tables = (q1, q2, q3)
        q_sa = L.q_values(tables, cells, p)[0]  # 1*0.5 + 2*(-0.25) + 0.5*1 + 0.007 = 0.507
        q_next = L.q_values(tables, next_cells, p)[2]  # 0 + 0 + 0.5*0.5 + 0.007 = 0.257
        delta = L.td_error(q_sa, -1.0, q_next, False, p.gamma)
        return L.update(tables, cells, 0, delta, p), q_sa, delta

    f = jax.jit(f) if jit else f
    (n1, n2, n3), q_sa, delta = f(q1, q2, q3)
    want = -1.0 + 0.9 * 0.257 - 0.507  # = -1.2757
    assert float(q_sa) == pytest.approx(0.507, abs=1e-6)
    assert float(delta) == pytest.approx(want, abs=1e-6)
    assert float(n1[1, 0]) == pytest.approx(0.5 + 0.5 * want, abs=1e-6)
    assert float(n2[3, 0]) == pytest.approx(-0.25 + 0.25 * want, abs=1e-6)
    assert float(n3[6, 0]) == pytest.approx(1.0 + 0.125 * want, abs=1e-6)
    for new, old, (c, a) in ((n1, q1, (1, 0)), (n2, q2, (3, 0)), (n3, q3, (6, 0))):
        mask = np.ones(old.shape, bool)
        mask[c, a] = False  # nothing else moved
        assert np.array_equal(np.asarray(new)[mask], np.asarray(old)[mask])


def test_learner_names_and_masks():
    pre = L.presets(3, [0.08] * 3, [1.0] * 3, 0.1, 1.0, 0.007)
    assert list(pre) == ["sarsa1", "sarsa2", "sarsa3", "proposed", "proposed2"]
    np.testing.assert_array_equal(pre["sarsa3"].alpha, np.float32([0, 0, 0.08]))
    np.testing.assert_array_equal(pre["proposed2"].lam, [1, 1, 0])
    np.testing.assert_array_equal(pre["proposed"].lam, [1, 1, 1])
    assert list(L.presets(1, [0.08], [1.0], 0.1, 1.0, 0.007)) == ["sarsa1", "proposed"]


@pytest.mark.parametrize("n", [2, 3])
def test_flips_with_phase_match_numpy(n):
    """The 3-layer task stepped beside the NumPy reference on the same draws, for n = 2 and 3:
    u, the observation (ydot_prev included) and rewards agree step by step, and the phases
    drawn cover {0, ..., n - 1}."""
    task = CaptureTask(n_layers=3)
    params = CaptureParams(sigma2=0.0225, flip_every=n).as_arrays()
    ref = Capture(sigma2=0.0225, flip_every=n, n_layers=3)
    step = jax.jit(task.step_from_noise)
    observe = jax.jit(task.observe)
    rng = np.random.default_rng(n)
    phases = []
    for trial in range(12):
        (sign_noise, phase), z = task.draw_trial(jax.random.key(trial), params)
        phases.append(int(phase))
        state = task.reset_from_noise((sign_noise, phase), params)
        s = ref.reset(float(sign_noise), int(phase))
        flips = []
        for k in range(task.n_steps):
            np.testing.assert_allclose(
                np.asarray(observe(state, params)), ref.observe(s), rtol=1e-6, atol=1e-6
            )
            a = int(rng.integers(3))
            u_before = float(state.u)
            state, r, done, success = step(state, jnp.int32(a), z[k], params)
            s, r_ref, done_ref, success_ref = ref.step(s, a, float(z[k]))
            assert (float(r), bool(done), bool(success)) == (r_ref, done_ref, success_ref)
            assert float(state.u) == s["u"] and int(state.k) == s["k"]
            flips.append(float(state.u) != u_before)
        # by hand: the flips after moves k = 1..25 are exactly those with (k + phase) % n == 0
        assert flips == [(k + int(phase)) % n == 0 for k in range(1, task.n_steps + 1)]
    assert sorted(set(phases)) == list(range(n))


def test_phase_is_uniform_and_n1_is_the_papers_rule():
    task = CaptureTask(n_layers=3)
    keys = jax.random.split(jax.random.key(5), 6000)
    draw = jax.jit(jax.vmap(task.draw_trial, (0, None)))
    for n in (1, 3):
        (_, phase), _ = draw(keys, CaptureParams(flip_every=n).as_arrays())
        counts = np.bincount(np.asarray(phase), minlength=n)
        assert counts.sum() == 6000 and len(counts) == n
        # 6000 draws: each frequency within 0.025 of 1/n (> 4 standard deviations)
        np.testing.assert_allclose(counts / 6000, 1 / n, atol=0.025)
    # the normals do not depend on n or on the task's layers (the paper's draws, untouched)
    a = CaptureTask().draw_trial(keys[0], CaptureParams().as_arrays())
    b = task.draw_trial(keys[0], CaptureParams(flip_every=3).as_arrays())
    assert np.asarray(a[1]).tobytes() == np.asarray(b[1]).tobytes()
    assert float(a[0][0]) == float(b[0][0]) and int(a[0][1]) == 0


def test_ydot_prev_by_hand():
    task = CaptureTask(n_layers=3)
    params = CaptureParams(sigma2=1e-12, flip_every=2).as_arrays()
    state = task.reset_from_noise((jnp.float32(1.0), jnp.int32(1)), params)  # u = +0.2
    obs = []
    for _ in range(3):
        state, *_ = task.step_from_noise(state, jnp.int32(1), jnp.float32(0.0), params)
        obs.append(np.asarray(task.observe(state, params)))
    # phase 1, n 2: flips after moves 1 and 3, so the moves are +0.2, -0.2, -0.2 (ydot +-1 m/s)
    np.testing.assert_allclose(obs[0], [0.2, 0.96, 1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(obs[1], [0.0, 0.92, -1.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(obs[2], [-0.2, 0.88, -1.0, -1.0], atol=1e-6)
    assert CaptureTask().mesh.ndim == 3 and task.mesh.cells == (21, 25, 6, 6)
    assert task.mesh.low[3] == -3.0 and task.mesh.high[3] == 3.0


def _cfg3(sets=2, trials=30, **task):
    return C.resolve(
        C.CaptureExperiment(
            task=C.CaptureConfig(**task),
            learner=C.LearnerConfig(layers=3),
            run=C.RunConfig(sets=sets, trials=trials),
            checkpoint=C.CheckpointConfig(trials=(trials,)),
        )
    )


def test_three_layer_trainer_matches_numpy_reference():
    """Every K = 3 learner and both references of one set at n = 2, stepped by the NumPy
    reference on the trainer's own draws: identical successes, tables to float32 rounding."""
    trials = 30
    cfg = _cfg3(sets=1, trials=trials, sigma2=0.0225, flip_every=2, dy_cells=5)
    result = train_capture(cfg, chunk=16)
    assert result.run_names == (
        "sarsa1", "sarsa2", "sarsa3", "proposed", "proposed2", "reference1", "reference2",
    )  # fmt: skip
    tk, layers, tparams, lparams, _ = build_capture(cfg)
    assert layers.sizes == (21 * 5, 21 * 5 * 6, 21 * 5 * 36)
    tp = jax.tree.map(lambda x: x[0], tparams)
    mesh = (layers.mesh.low, layers.mesh.high, layers.mesh.cells)
    env = Capture(sigma2=0.0225, flip_every=2, n_layers=3)
    key = T.set_keys(0, [0])[0]
    draws = [D.task_draws(tk, key, t, tp) for t in range(trials)]
    for i, name in enumerate(result.run_names):
        ref = {"reference1": 1, "reference2": 2}.get(name)
        j = min(i, 4)
        lp = jax.tree.map(lambda x, j=j: np.asarray(x[0, j]), lparams)
        learner = Learner(layers.sizes, 3, lp.alpha, lp.lam, lp.epsilon, lp.gamma, lp.bias)
        succ = []
        for t in range(trials):
            u = None if ref else np.asarray(D.choice_uniforms(tk, key, i, t))
            (sign, phase), z = draws[t]
            noise = (float(sign), int(phase))
            succ.append(run_trial(env, learner, mesh, layers.dims, noise, np.asarray(z), u, ref))
        np.testing.assert_array_equal(result.success[0, 0, i], succ, err_msg=name)
        if not ref:
            for k in range(3):
                np.testing.assert_allclose(
                    result.tables[k][0, 0, i], learner.q[k], rtol=1e-5, atol=1e-6
                )
    assert np.any(result.tables[2][0, 0, 2])  # sarsa3 learned in its own table


def _alone(cfg, name, params):
    """One learner trained alone (learner index 0: the same choice stream for any name)."""
    tk, layers, tparams, _, _ = build_capture(cfg)
    lp = jax.tree.map(lambda x: x[None, None], params)
    return T.train(
        tk, layers, tparams, lp, [name], sets=cfg.run.sets, trials=cfg.run.trials, chunk=40
    )


def test_proposed_without_layer3_is_proposed2_bit_for_bit():
    cfg = _cfg3(sets=3, trials=80, sigma2=0.0225, flip_every=2)
    pre = L.presets(3, [0.08] * 3, [1.0] * 3, 0.1, 1.0, 0.007)
    p2 = _alone(cfg, "proposed2", pre["proposed2"])
    cut = pre["proposed"]._replace(
        alpha=pre["proposed"].alpha.at[2].set(0.0), lam=pre["proposed"].lam.at[2].set(0.0)
    )
    p = _alone(cfg, "proposed", cut)
    assert p.success.tobytes() == p2.success.tobytes()
    for a, b in zip(p.tables, p2.tables, strict=True):
        assert a.tobytes() == b.tobytes()
    assert not np.any(p.tables[2]) and np.any(p.tables[1])
    # and layers 1 + 2 of the 3-layer task are the paper's 2-layer learner, bit for bit
    cfg2 = C.set_field(cfg, "learner", C.LearnerConfig())
    two = _alone(cfg2, "proposed", L.presets(2, [0.08] * 2, [1.0] * 2, 0.1, 1.0, 0.007)["proposed"])
    assert two.success.tobytes() == p2.success.tobytes()
    for a, b in zip(two.tables, p2.tables[:2], strict=True):
        assert a.tobytes() == b.tobytes()


def test_sweep_over_n_equals_separate_runs():
    cfg = _cfg3(sets=2, trials=40, sigma2=0.0225)
    sweep = train_capture(cfg, ("task.flip_every", [1, 2, 3]))
    for w, n in ((1, 2), (2, 3)):  # n = 1 alone is the golden checksum's kind of run
        alone = train_capture(C.set_field(cfg, "task.flip_every", n))
        assert sweep.success[w].tobytes() == alone.success[0].tobytes()
        for a, b in zip(sweep.tables, alone.tables, strict=True):
            assert a[w].tobytes() == b[0].tobytes()
    assert sweep.success[1].tobytes() != sweep.success[2].tobytes()


def test_list_syntax_and_layers_in_the_config():
    cfg = C.CaptureExperiment()
    a = C.apply_sets(cfg, ["checkpoint.trials=[300,3000]", "learner.alpha=[0.05,0.08]"])
    b = C.apply_sets(cfg, ["checkpoint.trials=300,3000", "learner.alpha=0.05,0.08"])
    assert a == b and a.checkpoint.trials == (300, 3000) and a.learner.alpha == (0.05, 0.08)
    # equal per-layer values follow learner.layers; unequal ones must have K entries
    three = C.validate(C.resolve(C.apply_sets(cfg, ["learner.layers=3"])))
    assert three.learner.alpha == (0.08,) * 3 and three.learner.lam == (1.0,) * 3
    one = C.resolve(C.apply_sets(cfg, ["learner.alpha=0.05", "learner.layers=1"]))
    assert one.learner.alpha == (0.05,)
    with pytest.raises(C.ConfigError, match=r"learner.alpha = \(0.08, 0.0\): must have one value"):
        C.validate(C.resolve(C.apply_sets(cfg, ["learner.layers=3", "learner.alpha=0.08,0"])))
    assert C.parse_sweep(cfg, "learner.alpha=[0.08,0],[0,0.08]") == (
        "learner.alpha",
        [(0.08, 0.0), (0.0, 0.08)],
    )
    assert C.parse_sweep(cfg, "task.flip_every=[1,2]") == ("task.flip_every", [1, 2])
    with pytest.raises(C.ConfigError, match="not sweepable"):
        C.parse_sweep(cfg, "learner.layers=1,3")
    assert capture_task(three.task, 3).obs_names == ("dx", "dy", "ydot", "ydot_prev")


@pytest.mark.parametrize(
    "argv,fragment",
    [
        (["reproduce", "capture", "--set", "learner.layers=4"], "learner.layers = 4: must be one"),
        (["reproduce", "capture", "--set", "learner.layers=3", "--set", "learner.lam=1,0"],
         "learner.lam = (1.0, 0.0): must have one value per layer (3)"),
        (["reproduce", "depth", "--set", "learner.layers=2"], "the depth experiment needs 3"),
        (["reproduce", "depth", "--sets", "0"], "run.sets = 0: must be an integer"),
        (["reproduce", "depth", "--set", "task.sigma2=0.1"], "an axis of the depth grid"),
        (["reproduce", "guiding", "--set", "learner.layers=3"], "learner.layers = 3: must be"),
    ],
)  # fmt: skip
def test_bad_depth_input(tmp_path, capsys, argv, fragment):
    assert main(argv + ["--no-progress", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert fragment in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_reproduce_depth_writes_its_files(tmp_path, capsys):
    """A tiny grid through the CLI: depth.json's schema and numbers that follow from the
    success bits (paired differences, SE), depth.png."""
    out = tmp_path / "depth"
    argv = ["reproduce", "depth", "--sets", "3", "--trials", "40", "--no-progress"]
    assert main(argv + ["--out", str(out)]) == 0
    data = json.loads((out / "depth.json").read_text())
    assert (out / "depth.png").stat().st_size > 10_000
    assert [(c["sigma2"], c["n"]) for c in data["cells"]] == [
        (s, n) for n in (1, 2, 3) for s in (0.01, 0.0225, 0.05, 0.1, 0.15, 0.3)
    ]
    names = ["sarsa1", "sarsa2", "sarsa3", "proposed", "proposed2", "reference1", "reference2"]
    assert data["names"] == names and data["window"] == 4
    for c in data["cells"]:
        f, d = c["final_success"], c["differences"]
        best = max(("sarsa1", "sarsa2", "sarsa3"), key=lambda s: f[s])
        assert c["best_single"] == best
        assert d["proposed - best single"]["value"] == pytest.approx(f["proposed"] - f[best])
        assert d["proposed - proposed2"]["value"] == pytest.approx(f["proposed"] - f["proposed2"])
        gap = d["reference2 - reference1"]["value"]
        assert gap == pytest.approx(f["reference2"] - f["reference1"])
        assert set(c["final_se"]) == set(names) and all(v >= 0 for v in c["final_se"].values())
        assert set(c["trials_to_reference1"]) == set(names[:5])
    assert main(argv + ["--out", str(out)]) == 2  # an existing folder is not overwritten
    assert "exists and is not empty" in capsys.readouterr().err
    # `reproduce all` does not train a finished grid of the same config again
    from jaxattn.experiments import depth

    assert depth.finished(out, depth.default_config(3, 40))
    assert not depth.finished(out, depth.default_config(3, 50))
    assert not depth.finished(tmp_path / "nothing", depth.default_config(3, 40))


def test_cell_record_by_hand():
    from jaxattn.experiments.depth import cell_record, trials_to_reach

    names = ["sarsa1", "sarsa2", "sarsa3", "proposed", "proposed2", "reference1", "reference2"]
    # 2 sets, 10 trials (window 1: the last trial); per-set final successes chosen by hand
    success = np.zeros((2, 7, 10), bool)
    last = {"sarsa1": (1, 0), "sarsa2": (1, 1), "proposed": (1, 1), "reference2": (1, 1)}
    for name, bits in last.items():
        success[:, names.index(name), -1] = bits
    success[:, names.index("reference1"), :5] = True  # mean 0.5
    success[:, names.index("proposed"), 3:] = True  # ma >= 0.5 from trial 4
    c = cell_record(0.1, 2, success, names)
    assert c["best_single"] == "sarsa2" and c["final_success"]["sarsa1"] == 0.5
    assert c["final_se"]["sarsa1"] == pytest.approx(np.std([1, 0], ddof=1) / np.sqrt(2))
    assert c["differences"]["proposed - best single"] == {"value": 0.0, "se": 0.0}
    d = c["differences"]["proposed2 - best single"]
    assert d["value"] == -1.0 and d["se"] == 0.0
    assert (
        c["trials_to_reference1"]["proposed"] == 4 and c["trials_to_reference1"]["sarsa3"] is None
    )
    assert trials_to_reach(np.array([[0, 1, 1, 0]]), 0.5, 2) == 2
    assert trials_to_reach(np.array([[1, 0, 0, 0]]), 0.5, 2) == 2  # full windows only
    assert trials_to_reach(np.array([[0, 0, 0, 1]]), 0.75, 2) is None


def test_depth_task_on_the_fused_kernel_equals_xla():
    """The 3-layer task with random flip phases (n = 1 and 3 in one sweep) through the fused
    kernel (interpreted on the CPU): the same successes and tables, bit for bit, as XLA."""
    cfg = _cfg3(sets=1, trials=16, sigma2=0.0225)
    a, b = (
        train_capture(C.set_field(cfg, "run.backend", be), ("task.flip_every", [1, 3]), chunk=8)
        for be in ("xla", "pallas")
    )
    assert (a.chunk_backend, b.chunk_backend) == ("xla", "pallas")
    assert a.success.tobytes() == b.success.tobytes()
    for x, y in zip(a.tables, b.tables, strict=True):
        assert x.tobytes() == y.tobytes()
    assert np.any(a.tables[2])


def test_three_layer_dominance_and_policy_by_hand():
    """D2 of a hand-built 3-layer table: in one layer-2 cell s2, Q3 prefers `right` in 3 of its
    6 ydot_prev refinements and is untouched (all tie) in the other 3, so D2(s2) =
    (3 * |{right}| / |{left, stay, right}| + 3 * 1) / 6 = 2/3; D1 there is untouched (null).
    The policy map, pooled over ydot_prev, moves right (+1) where touched: half the pairs."""
    from jaxattn.experiments import qtables

    cfg = _cfg3()
    _, layers, _, _, _ = build_capture(cfg)
    tables = [np.zeros((1, 1, n, 3), np.float32) for n in layers.sizes]  # [S, L, cells, A]
    dx, dy, ydot = 10, 3, 4  # the layer-2 cell (dx cell, dy cell, ydot cell)
    s2 = (dx * 25 + dy) * 6 + ydot
    for i in range(3):
        tables[2][0, 0, s2 * 6 + i, 2] = 1.0
    rec = qtables.dominance_record({10: tuple(tables)}, ("proposed",), cfg, layers)
    snap = rec["snapshots"][0]
    assert snap["d1_mean"][dy][dx] is None and snap["touched_fraction"][dy][dx] == 0.0
    assert snap["d2_mean"][dy][dx] == pytest.approx(2 / 3)
    assert snap["d2_touched_fraction"][dy][dx] == pytest.approx(1 / 6)  # 1 of 6 ydot cells
    flat = [v for row in snap["d2_mean"] for v in row]
    assert sum(v is not None for v in flat) == 1  # nothing else touched
    from jaxattn.core import analysis as A

    pre = qtables.learner_presets(cfg, layers)["proposed"]
    one = tuple(t[:, 0] for t in tables)
    m = A.policy_map(one, pre, layers.mesh.cells, [-1.0, 0.0, 1.0], pool_after=3)
    assert m.mean.shape == (6, 25, 21)  # [ydot, dy, dx]
    assert m.mean[ydot, dy, dx] == 1.0 and m.fraction[ydot, dy, dx] == 0.5
    assert np.isnan(m.mean).sum() == m.mean.size - 1

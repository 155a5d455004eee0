"""Evaluation (``jaxattn.trainer.evaluate``): trained tables played without learning on trials
no training run draws, for any task and chunk path; the tables come back bit for bit, a learner's
result does not depend on the others evaluated beside it, and epsilon = 0 acts greedily."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_episodic import Chain, Hop

from jaxattn.app import config as C
from jaxattn.app.runs import build_configs, train_capture
from jaxattn.core import analysis
from jaxattn.core import learners as L
from jaxattn.core.draws import set_keys
from jaxattn.trainer import evaluate as E
from jaxattn.trainer.options import FAST_CPU_COMPILE, CompileOptions

SETS, TRIALS, EVAL = 3, 300, 40
FAST = CompileOptions(cpu_compiler_options=FAST_CPU_COMPILE)  # the capture task's, as its runs


@pytest.fixture(scope="module")
def capture():
    cfg = C.resolve(C.CaptureExperiment(run=C.RunConfig(sets=SETS, trials=TRIALS, seed=5)))
    batch = build_configs(cfg, [cfg])
    result = train_capture(cfg, snapshot_trials=())
    ev = E.evaluate_result(result, *batch[:4], trials=EVAL, seed=5, references=True, options=FAST)
    return batch, result, ev


def test_the_tables_come_back_unchanged_and_a_second_call_repeats_it(capture):
    batch, result, ev = capture
    assert ev.run_names == batch.names + ("reference1", "reference2")
    assert ev.success.shape == (1, SETS, 5, EVAL)
    for a, b in zip(ev.tables, result.tables, strict=True):
        assert a.tobytes() == b.tobytes()
    again = E.evaluate_result(
        result, *batch[:4], trials=EVAL, seed=5, references=True, options=FAST
    )
    np.testing.assert_array_equal(again.success, ev.success)
    # the references play other trials than the training's first ones
    ref = ev.success_of("reference1")
    assert ref.any() and not np.array_equal(ref, result.success_of("reference1")[..., :EVAL])


def test_a_learner_alone_or_beside_others_plays_the_same_trials(capture):
    batch, result, ev = capture
    alone = E.evaluate_result(
        result, *batch[:4], trials=EVAL, seed=5, learners=["proposed"], options=FAST
    )
    assert alone.run_names == ("proposed",)
    np.testing.assert_array_equal(alone.success_of("proposed"), ev.success_of("proposed"))
    # two sweep values of the same tables and params are the same evaluation
    two = E.evaluate(
        batch.task, batch.layers, jax.tree.map(lambda x: np.concatenate([x, x]), batch.tparams),
        tuple(np.concatenate([t, t]) for t in result.tables),
        jax.tree.map(lambda x: np.concatenate([x, x]), batch.lparams), batch.names,
        sets=SETS, trials=EVAL, seed=5, options=FAST,
    )  # fmt: skip
    for n in batch.names:
        np.testing.assert_array_equal(two.success_of(n)[1], ev.success_of(n)[0])


def test_the_evaluation_trials_are_no_training_trials(capture):
    """Evaluation trial e is trial EVAL_TRIAL0 + e of the trainer's own draws: started at trial
    0 from zero tables with learning on, the evaluation of the batch's first learner (the
    trainer's learner 0) is its training run bit for bit, so at EVAL_TRIAL0 it draws other
    trials' keys, none of which a training trial draws."""
    batch, result, _ = capture
    zeros = tuple(np.zeros_like(t[:, :, :1]) for t in result.tables)
    first = jax.tree.map(lambda x: np.asarray(x)[:, :1], batch.lparams)
    replay = E.evaluate(
        batch.task, batch.layers, batch.tparams, zeros, first, batch.names[:1], sets=SETS,
        trials=TRIALS, seed=5, epsilon=None, learning=True, trial0=0, options=FAST,
    )  # fmt: skip
    np.testing.assert_array_equal(replay.success_of("sarsa1"), result.success_of("sarsa1"))
    for a, b in zip(replay.tables, result.tables, strict=True):
        assert a[:, :, 0].tobytes() == b[:, :, 0].tobytes()

    def keys(trials):  # every trial key (task stream, learner 0's choice stream) of the sets
        fold = jax.vmap(jax.vmap(jax.random.fold_in, (None, 0)), (0, None))
        streams = [jax.vmap(lambda k, s=s: jax.random.fold_in(k, s))(set_keys(5, range(SETS)))
                   for s in (0, 1)]  # fmt: skip
        data = [np.asarray(jax.random.key_data(fold(k, jnp.asarray(trials, jnp.uint32))))
                for k in streams]  # fmt: skip
        return {tuple(x) for d in data for x in d.reshape(-1, d.shape[-1])}

    trained, played = keys(range(TRIALS)), keys(E.evaluation_trials(EVAL))
    assert len(trained) == 2 * SETS * TRIALS and len(played) == 2 * SETS * EVAL
    assert not trained & played
    assert list(E.evaluation_trials(2)) == [E.EVAL_TRIAL0, E.EVAL_TRIAL0 + 1]


def _chain_tables(rng, layers, sets):
    """Distinct values everywhere (no greedy ties), the same in every set: [1, S, 1, cells, A]."""
    return tuple(
        np.broadcast_to(rng.permutation(n * 3).reshape(n, 3).astype(np.float32) / (n * 3),
                        (1, sets, 1, n, 3)).copy()
        for n in layers.sizes
    )  # fmt: skip


def test_epsilon_zero_takes_the_greedy_action_in_every_step():
    task = Chain()
    layers = L.Layers.of(task)
    lp = {"proposed": L.presets(2, numpy=True)["proposed"]}
    tables = _chain_tables(np.random.default_rng(0), layers, 4)
    greedy = analysis.greedy_policy(tuple(t[0, 0, 0] for t in tables), lp["proposed"])
    assert greedy.max(-1).min() == 1.0  # a unique greedy action in every finest cell
    best = jnp.asarray(greedy.argmax(-1), jnp.int32)

    def off_greedy(state, action, new, reward, done, success, params):
        cell = L.layer_cells(layers, task.observe(state, params))[-1]
        return (action != best[cell]).astype(jnp.float32)

    measures = {"off_greedy": off_greedy, "steps": lambda *a: 1.0, "reward": lambda *a: a[3]}
    tp = {"unused": np.float32(0.0)}
    out = {}
    for eps in (0.0, 0.5):
        out[eps] = E.evaluate(task, layers, tp, tables, lp, sets=4, trials=30, epsilon=eps,
                              measures=measures, record_returns=True, references=True)  # fmt: skip
    assert out[0.0].measure_of("off_greedy", "proposed").sum() == 0
    assert out[0.5].measure_of("off_greedy", "proposed").sum() > 0
    for ev in out.values():
        # a measure's play is the same trial: its reward measure is the return, its steps the
        # episode's length (an episode ends on success, failure or the time limit)
        np.testing.assert_array_equal(ev.measure_of("reward", "proposed"),
                                      ev.returns_of("proposed"))  # fmt: skip
        steps = ev.measure_of("steps", "proposed")
        assert steps.min() >= 3 and steps.max() <= task.max_steps
        np.testing.assert_array_equal(ev.success_of("proposed") > 0,
                                      ev.returns_of("proposed") == 1.0)  # fmt: skip
        # the reference always moves right: it reaches the end in 3 steps unless it slips
        assert ev.measure_of("steps", "always_right").min() == 3
    refs = E.evaluate_references(task, layers, tp, sets=4, trials=30, measures=measures)
    assert refs.run_names == ("always_right",) and refs.tables == ()
    np.testing.assert_array_equal(refs.success, out[0.0].success[:, :, 1:])
    np.testing.assert_array_equal(refs.measure_of("steps", "always_right"),
                                  out[0.0].measure_of("steps", "always_right"))  # fmt: skip
    # without measures the same trials (the plays with measures are extra ones)
    plain = E.evaluate(task, layers, tp, tables, lp, sets=4, trials=30, epsilon=0.5)
    np.testing.assert_array_equal(plain.success, out[0.5].success[:, :, :1])


def test_actions_lasting_several_steps_and_the_fused_kernel():
    """A task with ``decides`` (its decisions a measure) on the XLA path, and the Chain on the
    fused kernel (interpreted on the CPU): the same numbers as XLA."""
    hop = Hop()
    layers = L.Layers.of(hop)
    lp = L.presets(2, numpy=True)
    tables = _chain_tables(np.random.default_rng(1), layers, 2)
    one = {"sarsa2": lp["sarsa2"]}
    ev = E.evaluate(
        hop, layers, {"unused": np.float32(0.0)}, tables, one, sets=2, trials=20, epsilon=0.3,
        measures={"decisions": lambda s, a, n, r, d, ok, p: hop.decides(s, p),
                  "steps": lambda *step: 1.0},
    )  # fmt: skip
    decisions, steps = ev.measure_of("decisions", "sarsa2"), ev.measure_of("steps", "sarsa2")
    assert decisions.min() >= 1 and np.all(decisions <= steps) and (decisions < steps).any()
    chain = Chain()
    runs = [E.evaluate(chain, layers, {"unused": np.float32(0.0)}, tables, one, sets=2,
                       trials=8, epsilon=0.2, backend=b, references=True)
            for b in ("xla", "pallas")]  # fmt: skip
    assert runs[1].chunk_backend == "pallas"
    np.testing.assert_array_equal(runs[0].success, runs[1].success)


def test_inputs_it_cannot_play_are_refused(capture):
    batch, result, _ = capture
    with pytest.raises(ValueError, match=r"tables must be one array \[W, S, L, cells_k, A\]"):
        E.evaluate(*batch[:2], batch.tparams, tuple(t[0] for t in result.tables),
                   batch.lparams, batch.names, sets=SETS, trials=5)  # fmt: skip
    with pytest.raises(ValueError, match="measures need learning off"):
        E.evaluate(*batch[:2], batch.tparams, result.tables, batch.lparams, batch.names,
                   sets=SETS, trials=5, learning=True, measures={"n": lambda *a: 1.0})  # fmt: skip
    with pytest.raises(ValueError, match="must lie in"):
        E.evaluate(*batch[:2], batch.tparams, result.tables, batch.lparams, batch.names,
                   sets=SETS, trials=2**30 + 1)  # fmt: skip

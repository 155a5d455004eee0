"""The library's front door: the task protocol, presets(), train()'s checks of what it is given,
and TrainResult by name. Every refusal is one line naming the argument; every accepted
shorthand trains bit for bit what the batched form trains."""

import dataclasses
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_episodic import Chain

from jaxattn.app import config as C
from jaxattn.app.runs import build_capture
from jaxattn.core import learners as L
from jaxattn.core.mesh import StateMesh
from jaxattn.tasks.capture import CaptureTask
from jaxattn.trainer import protocol
from jaxattn.trainer import train as T

CHAIN_LAYERS = L.Layers(StateMesh((-0.5, -1.5), (6.5, 1.5), (7, 3)), (1, 2), 3)
KW = {"sets": 2, "trials": 12}


def _chain(task=None, lparams=None, names=None, **kw):
    lparams = L.presets(2, numpy=True) if lparams is None else lparams
    return T.train(task or Chain(), CHAIN_LAYERS, {"unused": np.zeros(1)}, lparams, names,
                   **KW, **kw)  # fmt: skip


def _same(a, b):
    assert a.run_names == b.run_names
    np.testing.assert_array_equal(a.success, b.success)
    for x, y in zip(a.tables, b.tables, strict=True):
        np.testing.assert_array_equal(x, y)


def _stacked():
    pre = L.presets(2, numpy=True)
    return jax.tree.map(lambda x: x[None], L.stack_learners(pre)), tuple(pre)


# -- the protocol --------------------------------------------------------------------------------


def test_every_library_task_conforms_to_the_protocol():
    from jaxattn.tasks import classic_control
    from jaxattn.tasks.guiding.task import GuidingTask

    tasks = [CaptureTask(), CaptureTask(n_layers=3), GuidingTask(), Chain()]
    tasks += [classic_control.make(name)[0] for name in classic_control.ENVIRONMENTS]
    for task in tasks:
        assert isinstance(task, protocol.Task), type(task).__name__
        assert protocol.missing(task) is None
    # the fused kernel's narrower protocol: the capture task, not the MJX arena
    assert isinstance(CaptureTask(), protocol.KernelTask)
    assert not isinstance(GuidingTask(), protocol.KernelTask)


@pytest.mark.parametrize("member", ["step_from_noise", "observe", "max_steps"])
def test_train_names_the_missing_member_of_the_protocol(member):
    class Partial(Chain):
        pass

    setattr(Partial, member, None)
    with pytest.raises(TypeError, match=rf"^train: task Partial has no \w+ '{member}' "):
        _chain(Partial())


# -- presets -------------------------------------------------------------------------------------


def test_presets_default_to_the_papers_values_and_take_one_value_for_every_layer():
    pre = L.presets()
    assert tuple(pre) == ("sarsa1", "sarsa2", "proposed")
    np.testing.assert_array_equal(pre["proposed"].alpha, np.float32([0.08, 0.08]))
    np.testing.assert_array_equal(pre["sarsa2"].alpha, np.float32([0.0, 0.08]))
    np.testing.assert_array_equal(pre["sarsa1"].lam, np.float32([1.0, 0.0]))
    assert (float(pre["proposed"].epsilon), float(pre["proposed"].gamma)) == (
        np.float32(0.1), 1.0)  # fmt: skip
    assert float(pre["proposed"].bias) == np.float32(0.007)
    one = L.presets(2, alpha=0.1)
    np.testing.assert_array_equal(one["proposed"].alpha, np.float32([0.1, 0.1]))
    np.testing.assert_array_equal(one["sarsa1"].alpha, np.float32([0.1, 0.0]))
    three = L.presets(3, alpha=[0.1, 0.2, 0.3])
    np.testing.assert_array_equal(three["proposed2"].alpha, np.float32([0.1, 0.2, 0.0]))
    # the experiment configs take the same defaults
    lc = C.LearnerConfig()
    assert lc.alpha == (0.08, 0.08) and lc.epsilon == 0.1 and lc.bias == 0.007


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"alpha": [0.1, 0.2, 0.3]}, r"^presets: alpha must be one value for every layer or 2 "),
        ({"lam": np.ones((2, 2))}, r"^presets: lam must be one value for every layer or 2 "),
        ({"epsilon": [0.1, 0.2]}, r"^presets: epsilon must be one number, got shape \(2,\)$"),
        ({"n_layers": 0}, r"^presets: n_layers must be an integer >= 1, got 0$"),
    ],
)
def test_presets_refuse_in_one_line(kwargs, message):
    with pytest.raises(ValueError, match=message):
        L.presets(**kwargs)


# -- train()'s boundary --------------------------------------------------------------------------


def test_the_presets_mapping_and_unbatched_params_train_what_the_batched_form_trains():
    lparams, names = _stacked()
    batched = _chain(lparams=lparams, names=names)
    assert batched.run_names == ("sarsa1", "sarsa2", "proposed", "always_right")
    assert batched.success.shape == (1, 2, 4, 12)
    _same(batched, _chain())  # the mapping, names from its keys
    _same(batched, _chain(lparams=jax.tree.map(lambda x: x[0], lparams), names=names))  # [L]
    # task params without the sweep axis: the capture task's, one sweep value
    cfg = C.CaptureExperiment(run=C.RunConfig(sets=2, trials=8))
    task, layers, tparams, lparams, names = build_capture(cfg)
    a = T.train(task, layers, tparams, lparams, names, sets=2, trials=8)
    b = T.train(task, layers, jax.tree.map(lambda x: x[0], tparams), L.presets(numpy=True),
                sets=2, trials=8)  # fmt: skip
    _same(a, b)


def test_train_refuses_a_names_count_that_does_not_match_the_learners():
    lparams, _ = _stacked()
    with pytest.raises(
        ValueError, match=r"^train: learner_names has 2 names \(a, b\) for 3 learners in lparams$"
    ):
        _chain(lparams=lparams, names=("a", "b"))
    with pytest.raises(TypeError, match=r"^train: learner_names is required with stacked "):
        _chain(lparams=lparams)


@pytest.mark.parametrize(
    ("lparams", "message"),
    [
        (L.presets(2, numpy=True)["proposed"], r"^train: lparams.epsilon must be \[W, L\] "),
        ({"x": 1.0}, r"^train: lparams as a mapping must map names to LearnerParams$"),
        ([1, 2], r"^train: lparams must be LearnerParams \(leaves \[W, L, \.\.\.\]\) or a "),
    ],
)
def test_train_refuses_params_it_cannot_read(lparams, message):
    with pytest.raises((ValueError, TypeError), match=message):
        _chain(lparams=lparams, names=("proposed",))


@pytest.mark.parametrize(
    ("sizes", "message"),
    [
        ({"sets": 0}, r"sets = 0: must be an integer in \[1, 10000000\]$"),
        ({"trials": 0}, r"trials = 0: must be an integer in \[1, 2147483648\] \(trial indices "),
        ({"trials": -5}, r"trials = -5: must be an integer in \[1, 2147483648\]"),
        ({"trials": 2.5}, r"trials = 2.5: must be an integer in \[1, 2147483648\]"),
        ({"sets": True}, r"sets = True: must be an integer in \[1, 10000000\]$"),
        ({"chunk": 0}, "chunk = 0: must be None or an integer >= 1$"),
        ({"start_trial": 9}, r"start_trial = 9: must be an integer in \[0, trials=8\]$"),
        ({"seed": -1}, r"seed = -1: must be an integer in \[0, 2\*\*32\)$"),
        ({"set_ids": []}, r"set_ids = \[\]: must be sets=2 distinct integers in \[0, 2\*\*32\)$"),
        ({"set_ids": [1, 1]}, r"set_ids = \[1, 1\]: must be sets=2 distinct integers in "),
        ({"snapshot_trials": (9,)}, r"snapshot_trials = \(9,\): each must be an integer in \[0, "),
    ],
)
def test_train_refuses_impossible_sizes_in_one_line(sizes, message):
    """What the command line refuses, the library refuses too, before anything compiles."""
    kwargs = {"sets": 2, "trials": 8} | sizes
    task, layers, tparams, _, _ = build_capture(C.CaptureExperiment())
    with pytest.raises(ValueError, match="^train: " + message) as err:
        T.train(task, layers, tparams, L.presets(numpy=True), **kwargs)
    assert "\n" not in str(err.value)


def test_train_refuses_learner_params_of_another_depth():
    pre = L.presets(3, numpy=True)
    with pytest.raises(ValueError, match=r"^train: lparams.alpha must be \[W, L, K\] = "
                       r"\(1, 5, 2\) \(K = 2 layers\), got shape \(1, 5, 3\)$"):  # fmt: skip
        _chain(lparams=pre)


def test_train_refuses_task_params_without_the_sweep_axis_of_the_learners():
    cfg = C.CaptureExperiment(run=C.RunConfig(sets=2, trials=8))
    task, layers, tparams, lparams, names = build_capture(cfg)
    two = jax.tree.map(lambda x: np.concatenate([x, x]), tparams)
    with pytest.raises(ValueError, match=r"^train: every tparams leaf must have the sweep axis "
                       r"W = 1 of lparams first, got leading sizes \[2\]$"):  # fmt: skip
        T.train(task, layers, two, lparams, names, sets=2, trials=8)


@dataclasses.dataclass(frozen=True)
class Longer(Chain):
    extra: int = 1

    def observe(self, state, params):
        x = Chain.observe(self, state, params)
        return jnp.concatenate([x, jnp.zeros(self.extra, x.dtype)])


@pytest.mark.parametrize(("extra", "got"), [(1, 3), (-1, 1)])
def test_train_refuses_an_observation_that_does_not_fit_the_mesh(extra, got):
    task = Longer(extra=extra) if extra > 0 else _Shorter()
    with pytest.raises(ValueError, match=rf"^train: task \w+\.observe gives shape \({got},\), "
                       r"but the layers' mesh has 2 dimensions: expected \(2,\)$"):  # fmt: skip
        _chain(task)


class _Shorter(Chain):
    def observe(self, state, params):
        return Chain.observe(self, state, params)[:1]


class IntegerReward(Chain):
    """Chain with its rewards as int32: the trainer casts them to float32."""

    def step_from_noise(self, state, action, u, params):
        state, r, done, success = Chain.step_from_noise(self, state, action, u, params)
        return state, r.astype(jnp.int32), done, success


def test_integer_rewards_are_cast_and_train_as_floats():
    a = _chain(record_returns=True)
    b = _chain(IntegerReward(), record_returns=True)
    _same(a, b)
    np.testing.assert_array_equal(a.returns, b.returns)
    assert b.returns.dtype == np.float32 and np.abs(b.returns).max() == 1.0


# -- TrainResult by name -------------------------------------------------------------------------


def test_train_result_by_name():
    r = _chain()
    np.testing.assert_array_equal(r.success_of("proposed"), r.success[:, :, 2])
    np.testing.assert_array_equal(r.success_of("always_right"), r.success[:, :, 3])
    for got, want in zip(r.tables_of("sarsa2"), r.tables, strict=True):
        np.testing.assert_array_equal(got, want[:, :, 1])
    # the last ceil(12 / 10) = 2 trials of both sets
    want = r.success[0, :, 0, -2:].mean()
    assert r.final_success("sarsa1").tolist() == [want]
    with pytest.raises(KeyError, match="reference policy"):
        r.tables_of("always_right")
    with pytest.raises(KeyError, match=r"'oracle': not a run of this result"):
        r.success_of("oracle")


# -- one algorithm -------------------------------------------------------------------------------

ROOT = Path(__file__).resolve().parents[1] / "jaxattn"


def test_the_td_update_and_the_pending_rule_are_written_once():
    """The TD update (``alpha * delta``), the pending-transition rule and the terminal update
    live in jaxattn/core/algorithm.py; the chunk paths call them and repeat none of it. The
    learner's single-transition API (learners.transition) computes its TD error with the
    same td_error."""
    sources = {p.name: p.read_text() for p in ROOT.rglob("*.py")}
    patterns = {
        "td_error(": r"\btd_error\(",
        "alpha * delta": r"alpha\w*(\[\w+\])? \* (jnp\.where\()?delta",
        "Pending(": r"\bPending\(",
        "same (cell, action)": r"== pend\.action",
    }
    for label, pattern in patterns.items():
        found = sorted(n for n, text in sources.items() if re.search(pattern, text))
        assert found in (["algorithm.py"], ["algorithm.py", "learners.py"]), (label, found)
    for path in ("chunk_xla.py", "chunk_pallas.py"):
        for word in ("td_error", "pend.has", ".reward -", "Pending("):
            assert word not in sources[path], (path, word)


def test_no_module_assigns_another_modules_tuning_variable():
    assigned = re.compile(r"^\s*(chunk_pallas|chunk_xla|train|T|options)\.[A-Z_]+\s*=", re.M)
    for folder in ("jaxattn", "benchmarks", "experiments", "tests"):
        for path in (ROOT.parent / folder).rglob("*.py"):
            assert not assigned.search(path.read_text()), path
    assert not (ROOT.parent / "benchmarks" / "choose_kernel.py").exists()


# -- each default once, each range beside its field ----------------------------------------------


def test_the_configs_take_the_tasks_and_learners_defaults():
    from jaxattn.core import defaults as D
    from jaxattn.tasks.capture import CaptureParams

    tc, params, task = C.CaptureConfig(), CaptureParams(), CaptureTask()
    for name, value in D.CAPTURE_PARAMS.items():
        assert getattr(tc, name) == getattr(params, name) == value, name
    for name, value in D.CAPTURE_TASK.items():
        assert getattr(tc, name) == getattr(task, name) == value, name
    assert (C.RunConfig().sets, C.RunConfig().trials) == (D.SETS, D.TRIALS) == (100, 20_000)
    pre = L.presets()["proposed"]
    lc = C.LearnerConfig()
    assert np.float32(lc.epsilon) == pre.epsilon and np.float32(lc.bias) == pre.bias
    np.testing.assert_array_equal(np.float32(lc.alpha), pre.alpha)


SPECIAL = {  # fields whose rule ties them to another field, checked by code of their own
    "CaptureConfig": {"random_start_sign", "dx_range", "ydot_range"},
    "LearnerConfig": {"layers"},
    "CheckpointConfig": {"trials"},
}


def test_every_config_field_declares_its_range_or_is_a_named_special_rule():
    classes = [C.CaptureConfig, C.LearnerConfig, C.RunConfig, C.CheckpointConfig,
               C.GuidingConfig, C.EstimatorConfig, C.GuidingRunConfig,
               C.GuidingCheckpointConfig, C.GeneralizeRunConfig]  # fmt: skip
    for cls in classes:
        for f in dataclasses.fields(cls):
            has = isinstance(f.metadata.get("range"), C.Range)
            assert has != (f.name in SPECIAL.get(cls.__name__, set())), (cls.__name__, f.name)
            if has:  # the default is in its own range
                assert f.metadata["range"].problem(getattr(cls(), f.name)) is None


@pytest.mark.parametrize(
    ("bound", "value", "message"),
    [
        (C.Range(lo=1, hi=64, integer=True), 0, "must be an integer in [1, 64]"),
        (C.Range(lo=1, hi=64, integer=True), 2.0, "must be an integer in [1, 64]"),
        (C.Range(lo=0, lo_open=True), 0.0, "must be > 0"),
        (C.Range(lo=0, hi=1, each=True), (0.5, float("nan")), "each must be in [0, 1]"),
        (
            C.Range(lo=0, finite_text="must be a finite number"),
            float("inf"),
            "must be a finite number",
        ),  # fmt: skip
        (C.Range(choices=("a", "b")), "c", "must be one of a, b"),
    ],
)
def test_a_range_says_what_is_allowed(bound, value, message):
    assert bound.problem(value) == message


def _learner_defaults_agree(lc: C.LearnerConfig) -> None:
    pre = L.presets(lc.layers)["proposed"]
    assert np.float32(lc.epsilon) == pre.epsilon and np.float32(lc.bias) == pre.bias
    assert np.float32(lc.gamma) == pre.gamma
    np.testing.assert_array_equal(np.float32(lc.alpha), pre.alpha)
    np.testing.assert_array_equal(np.float32(lc.lam), pre.lam)


def _capture_defaults_agree(cfg) -> None:
    from jaxattn.tasks.capture import CaptureParams

    params, task = CaptureParams(), CaptureTask()
    for name in dataclasses.asdict(params):
        if name not in ("sigma2", "flip_every"):  # the depth and tuning grids' axes
            assert getattr(cfg.task, name) == getattr(params, name), name
    for name in ("start_gap", "speed", "dt", "dx_range", "dx_cells", "dy_cells", "ydot_range",
                 "ydot_cells"):  # fmt: skip
        assert getattr(cfg.task, name) == getattr(task, name), name


def _guiding_defaults_agree(cfg) -> None:
    from jaxattn.tasks import guiding as G
    from jaxattn.tasks.guiding.task import FEATURE_BINS, YDOT_BINS, GuidingTask, table2_mesh

    env, task = G.GuidingParams(), GuidingTask()
    assert cfg.task.time_limit == env.time_limit == task.time_limit == 30.0
    for name in ("reward_overlap", "reward_toward", "reward_success"):
        assert getattr(cfg.task, name) == getattr(env, name), name
    assert cfg.task.feature_bins == tuple(FEATURE_BINS[n] for n in G.OBSERVATION_NAMES)
    assert list(FEATURE_BINS) == list(G.OBSERVATION_NAMES)
    assert cfg.task.ydot_bins == YDOT_BINS
    bins = dict(zip(G.OBSERVATION_NAMES, cfg.task.feature_bins, strict=True))
    assert table2_mesh(bins, cfg.task.ydot_bins) == task.mesh


@pytest.mark.parametrize("name", ["capture", "depth", "tuning", "guiding", "generalize"])
def test_every_experiments_defaults_are_the_library_objects_defaults(name):
    """ "The task with its defaults" is one thing: each experiment's default config holds the
    defaults of the library objects it builds (docs/spec.md)."""
    from jaxattn.app import experiment

    cfg = experiment.get(name).default_config()
    _learner_defaults_agree(cfg.learner)
    if hasattr(cfg, "task") and isinstance(cfg.task, C.CaptureConfig):
        _capture_defaults_agree(cfg)
    elif hasattr(cfg, "task"):
        _guiding_defaults_agree(cfg)

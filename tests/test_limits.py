"""The float32 and int32 edges: the rules of jaxattn.core.checks, held by the command and the
library alike. A number float32 cannot hold, or one it rounds to a refused 0, is refused in one
line naming the field, at the command (exit 2, before anything is written) and in train() and
evaluate() (ConfigError, before anything compiles)."""

import dataclasses

import jax
import numpy as np
import pytest
from test_boundary import CHAIN_LAYERS
from test_episodic import Chain

from jaxattn.app import config as C
from jaxattn.app import runs
from jaxattn.app.cli import main
from jaxattn.core import checks
from jaxattn.core import learners as L
from jaxattn.core.errors import ConfigError
from jaxattn.core.mesh import StateMesh
from jaxattn.tasks.capture import CaptureParams, CaptureTask
from jaxattn.trainer import evaluate as E
from jaxattn.trainer import train as T

F32 = "float32 holds |x| <= 3.40282e+38"
ZERO = "float32 rounds it to 0"
N_POS = "must be a finite number > 0"
FIN = "must be a finite number"
FLIP = "must be an integer >= 1, at most 2147483647 (int32)"
INT32_TRIALS = "must be an integer in [1, 2147483648] (trial indices are int32)"
IDS = "must be sets=2 distinct integers in [0, 2**32)"

# -- the rules -------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("x", "held"),
    [
        (0.1, 0.10000000149011612),
        (checks.F32_MAX, checks.F32_MAX),
        (3.5e38, float("inf")),
        (-1e39, float("-inf")),
        (1e-39, 0.0),  # a subnormal: 0 where subnormals flush to zero
        (1e-50, 0.0),
        (checks.F32_TINY, checks.F32_TINY),
    ],
)
def test_float32_is_the_value_the_program_holds(x, held):
    assert checks.float32(x) == held


@pytest.mark.parametrize(
    ("rule", "value", "message"),
    [
        (checks.CAPTURE["sigma2"], 1e-50, f"{N_POS}; {ZERO}"),
        (checks.CAPTURE["sigma2"], 1e-39, f"{N_POS}; {ZERO}"),
        (checks.CAPTURE["sigma2"], 1e39, f"{N_POS}; {F32}"),
        (checks.FINITE, 1e300, f"{FIN}; {F32}"),
        (checks.FINITE, -3.5e38, f"{FIN}; {F32}"),
        (checks.UNIT, float("nan"), "must be in [0, 1]"),
        (checks.CAPTURE["flip_every"], 2**31, FLIP),
        (checks.Rule(nan=True), float("inf"), "must be a finite number or NaN"),
    ],
)  # fmt: skip
def test_a_rule_refuses_what_float32_or_int32_cannot_hold(rule, value, message):
    assert rule.problem(value) == message


@pytest.mark.parametrize(
    ("rule", "value"),
    [
        (checks.FINITE, checks.F32_MAX),
        (checks.FINITE, 1e-45),  # 0 in float32, and 0 is allowed
        (checks.CAPTURE["sigma2"], checks.F32_TINY),
        (checks.CAPTURE["flip_every"], 2**31 - 1),
        (checks.Rule(nan=True), float("nan")),
    ],
)
def test_a_rule_takes_the_edges_float32_and_int32_hold(rule, value):
    assert rule.problem(value) is None


def test_the_configs_and_the_trainer_read_one_definition_of_each_rule():
    ranges = {f.name: f.metadata.get("range") for f in dataclasses.fields(C.CaptureConfig)}
    for name, rule in checks.CAPTURE.items():
        assert ranges[name] is rule, name
    assert set(checks.CAPTURE) == {f.name for f in dataclasses.fields(CaptureParams)} - {
        "random_start_sign"
    }
    assert CaptureTask.param_rules is checks.CAPTURE
    ranges = {f.name: f.metadata["range"] for f in dataclasses.fields(C.LearnerConfig)
              if "range" in f.metadata}  # fmt: skip
    assert set(ranges) == set(checks.LEARNER) == set(L.LearnerParams._fields)
    for name, rule in checks.LEARNER.items():
        assert ranges[name].one() == rule, name
    run = {f.name: f.metadata["range"] for f in dataclasses.fields(C.RunConfig)}
    assert run["sets"] is checks.SETS and run["trials"] is checks.RUN_TRIALS
    # a training run's trials stay below the evaluation's, and both fit int32
    assert checks.RUN_TRIALS.hi < checks.EVAL_TRIAL0 == E.EVAL_TRIAL0
    assert checks.EVAL_TRIAL0 + checks.EVAL_TRIALS.hi == checks.TRIAL_END == 2**31


def test_a_mesh_float32_cannot_bin_is_refused():
    with pytest.raises(ConfigError, match=r"float32 rounds them to 1, 1$"):
        StateMesh((1.0,), (1.00000001,), (4,))
    with pytest.raises(ConfigError, match=r"float32 holds \|x\| <= 3.40282e\+38$"):
        StateMesh((-1e39,), (1e39,), (4,))
    with pytest.raises(ConfigError, match=r"its 100000 cells are too narrow for float32"):
        StateMesh((0.0,), (2e-34,), (100_000,))
    with pytest.raises(ConfigError, match=r"at most 2147483648 cells in all \(cell indices are"):
        StateMesh((0.0, 0.0), (1.0, 1.0), (65_536, 65_537))


# -- the command -----------------------------------------------------------------------------------

R = ["reproduce", "capture", "--no-progress"]
TINY = ["--sets", "1", "--trials", "2"]

EDGES = [
    (["--set", "task.sigma2=1e39"], f"task.sigma2 = 1e+39: {N_POS}; {F32}"),
    (["--set", "task.sigma2=1e-50"], f"task.sigma2 = 1e-50: {N_POS}; {ZERO}"),
    (["--set", "task.u0=1e39"], f"task.u0 = 1e+39: {FIN}; {F32}"),
    (["--set", "task.robot_radius=1e39"], f"task.robot_radius = 1e+39: {FIN}; {F32}"),
    (["--set", "task.move=1e-40"], f"task.move = 1e-40: must be > 0; {ZERO}"),
    (["--set", "task.dx_range=-1e39,1e39"],
     f"task.dx_range = (-1e+39, 1e+39): must be two finite numbers, low < high; {F32}"),
    (["--set", "task.ydot_range=1,1.00000001"],
     "task.ydot_range = (1.0, 1.00000001): must be two finite numbers, low < high; float32 "
     "rounds them to 1, 1"),
    (["--set", "task.speed=1e-20", "--set", "task.dt=1e-20", "--set", "task.start_gap=1e-40"],
     f"task.start_gap = 1e-40: must be > 0; {ZERO}"),
    (["--set", "learner.bias=1e300"], f"learner.bias = 1e+300: {FIN}; {F32}"),
    (["--set", "learner.lam=1e39"], f"learner.lam = (1e+39, 1e+39): each {FIN}; {F32}"),
    (["--set", "task.flip_every=2147483648"], f"task.flip_every = 2147483648: {FLIP}"),
    (["--sweep", "task.flip_every=1,2147483648"], f"task.flip_every = 2147483648: {FLIP}"),
    (["--sweep", "task.sigma2=0.1,1e-50"], f"task.sigma2 = 1e-50: {N_POS}; {ZERO}"),
    (["--greedy", "1000000000000"],
     "jaxattn reproduce capture: --greedy 1000000000000: must be an integer in [0, 1073741824]"),
    (["--set", "run.sets=1e12", "--sets", "4", "--trials", "2"],
     "jaxattn reproduce capture: --sets 4 and --set run.sets=1e12 both give run.sets: give "
     "one of them"),
    (["--set", "task.sigma2=0.3", "--sweep", "task.sigma2=0.1,0.2"],
     "jaxattn reproduce capture: --set task.sigma2=0.3 and --sweep task.sigma2=0.1,0.2 both "
     "give task.sigma2: give one of them"),
]  # fmt: skip


@pytest.mark.parametrize(("argv", "message"), EDGES, ids=[" ".join(a) for a, _ in EDGES])
def test_the_command_refuses_what_float32_or_int32_cannot_hold(tmp_path, capsys, argv, message):
    out = tmp_path / "out"
    sizes = [] if "--sets" in argv else TINY
    assert main(R + sizes + argv + ["--out", str(out)]) == 2
    assert capsys.readouterr().err == f"error: {message}\n"  # one line, no traceback
    assert not out.exists()  # refused before any file is written


@pytest.mark.parametrize("limit", ["inf", "1e400", "-5", "0", "nan"])
def test_the_command_refuses_a_memory_limit_it_cannot_use(tmp_path, capsys, monkeypatch, limit):
    monkeypatch.setenv(runs.MEMORY_LIMIT_ENV, limit)
    out = tmp_path / "out"
    assert main(R + TINY + ["--sweep", "task.sigma2=0.1,0.2", "--out", str(out)]) == 2
    assert capsys.readouterr().err == (
        f"error: JAXATTN_MEMORY_LIMIT = {limit!r}: must be bytes, a finite number > 0, e.g. 8G\n"
    )
    assert not out.exists()


def test_the_command_refuses_a_greedy_evaluation_above_the_memory_limit(tmp_path, capsys,
                                                                        monkeypatch):  # fmt: skip
    monkeypatch.setenv(runs.MEMORY_LIMIT_ENV, "1M")
    out = tmp_path / "out"
    argv = R + ["--sets", "2", "--trials", "2", "--greedy", "1000000", "--out", str(out)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err == (
        "error: jaxattn reproduce capture: --greedy 1000000: its success array needs about "
        "5.7 MB (1 point(s) x 2 sets x learners x 1000000 trials), above the memory limit "
        "1.0 MB (JAXATTN_MEMORY_LIMIT=1M): play fewer trials\n"
    )
    assert not out.exists()


def test_a_value_float32_rounds_to_an_allowed_0_is_taken():
    cfg = C.apply_sets(C.CaptureExperiment(), ["learner.gamma=1e-50", "learner.bias=-1e-45"])
    assert C.validate(C.resolve(cfg)).learner.gamma == 1e-50


# -- the library -----------------------------------------------------------------------------------

TASK = CaptureTask()
LAYERS = L.Layers.of(TASK)


def _train(tparams=None, lparams=None, names=None, **kw):
    tparams = CaptureParams().as_numpy() if tparams is None else tparams
    lparams = L.presets(numpy=True) if lparams is None else lparams
    return T.train(TASK, LAYERS, tparams, lparams, names, **({"sets": 2, "trials": 8} | kw))


def _presets(**values):
    """presets() with ``values`` written in after its own checks (what a caller's own arrays
    may hold)."""
    pre = L.presets(numpy=True)
    return {n: p._replace(**{k: np.full_like(getattr(p, k), v) for k, v in values.items()})
            for n, p in pre.items()}  # fmt: skip


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"epsilon": np.nan}, "learner.epsilon = nan: must be in [0, 1]"),
        ({"epsilon": -1.0}, "learner.epsilon = -1.0: must be in [0, 1]"),
        ({"epsilon": 2.0}, "learner.epsilon = 2.0: must be in [0, 1]"),
        ({"alpha": 5.0}, "learner.alpha = 5.0: must be in [0, 1]"),
        ({"gamma": np.nan}, "learner.gamma = nan: must be in [0, 1]"),
        ({"lam": np.inf}, "learner.lam = inf: must be a finite number"),
        ({"bias": np.nan}, "learner.bias = nan: must be a finite number"),
    ],
)
def test_train_refuses_learner_params_the_command_refuses(values, message):
    with pytest.raises(ConfigError) as err:
        _train(lparams=_presets(**values))
    assert str(err.value) == message


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"epsilon": float("nan")}, "learner.epsilon = nan: must be in [0, 1]"),
        ({"alpha": 5}, "learner.alpha = 5.0: must be in [0, 1]"),
        ({"bias": 1e300}, f"learner.bias = 1e+300: {FIN}; {F32}"),
        ({"lam": [1.0, 1e39]}, f"learner.lam = 1e+39: {FIN}; {F32}"),
    ],
)  # fmt: skip
def test_presets_refuse_what_the_command_refuses(kwargs, message):
    with pytest.raises(ConfigError) as err:
        L.presets(**kwargs, numpy=True)
    assert str(err.value) == message


@pytest.mark.parametrize(
    ("params", "message"),
    [
        (CaptureParams(sigma2=np.nan), "task.sigma2 = nan: must be a finite number > 0"),
        (CaptureParams(sigma2=-1.0), "task.sigma2 = -1.0: must be a finite number > 0"),
        (CaptureParams(sigma2=1e39), f"task.sigma2 = 1e+39: {N_POS}; {F32}"),
        (CaptureParams(sigma2=np.float32(1e-40)),
         f"task.sigma2 = 9.99994610111476e-41: {N_POS}; {ZERO}"),
        (CaptureParams(u0=np.inf), "task.u0 = inf: must be a finite number"),
        (CaptureParams(robot_radius=np.nan), "task.robot_radius = nan: must be a finite number"),
        (CaptureParams(flip_every=0), f"task.flip_every = 0: {FLIP}"),
        (CaptureParams(flip_every=2**31), f"task.flip_every = 2147483648: {FLIP}"),
    ],
)  # fmt: skip
def test_train_and_evaluate_refuse_task_params_the_command_refuses(params, message):
    with pytest.raises(ConfigError) as err:
        _train(tparams=params)
    assert str(err.value) == message
    tables = tuple(np.zeros((1, 2, 3, size, 3), np.float32) for size in LAYERS.sizes)
    with pytest.raises(ConfigError) as err:
        E.evaluate(TASK, LAYERS, params, tables, L.presets(numpy=True), sets=2, trials=4)
    assert str(err.value) == message


def test_any_tasks_params_are_finite_numbers_float32_holds():
    layers, lp = CHAIN_LAYERS, L.presets(2, numpy=True)
    for value, message in [
        (np.float64(1e39), f"task.unused = 1e+39: {FIN}; {F32}"),
        (np.nan, f"task.unused = nan: {FIN}"),
        (np.int64(2**31), "task.unused = 2147483648: must be an integer in [-2147483648, "
                          "2147483647]"),
    ]:  # fmt: skip
        with pytest.raises(ConfigError) as err:
            T.train(Chain(), layers, {"unused": np.asarray([value])}, lp, sets=2, trials=4)
        assert str(err.value) == message
    # a task's own rule: the guiding estimator's table is NaN where it saw no sample
    from jaxattn.tasks import guiding as G
    from jaxattn.tasks.guiding.task import GuidingTask, GuidingTaskParams

    params = GuidingTaskParams(env=G.GuidingParams(), estimator=np.full((3, 5), np.nan))
    T.check_task_params(GuidingTask, params)
    with pytest.raises(ConfigError, match=r"^task.env.time_limit = inf: must be a finite number$"):
        T.check_task_params(GuidingTask, params.replace(env=G.GuidingParams(time_limit=np.inf)))
    with pytest.raises(ConfigError, match=r"^task.estimator = inf: must be a finite number or NaN"):
        T.check_task_params(GuidingTask, params.replace(estimator=np.full((3, 5), np.inf)))


def _stacked():
    pre = L.presets(numpy=True)
    return jax.tree.map(lambda x: x[None], L.stack_learners(pre))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"start_trial": 2**31, "trials": 2**31 + 1},
         f"train: trials = 2147483649: {INT32_TRIALS}"),
        ({"start_trial": 2**31},
         "train: start_trial = 2147483648: must be an integer in [0, trials=8]"),
        ({"sets": 10**12}, "train: sets = 1000000000000: must be an integer in [1, 10000000]"),
        ({"trials": 10**12}, f"train: trials = 1000000000000: {INT32_TRIALS}"),
        ({"set_ids": [0, 1, 2]}, f"train: set_ids = [0, 1, 2]: {IDS}"),
        ({"set_ids": [0, 2**32]}, f"train: set_ids = [0, 4294967296]: {IDS}"),
        ({"set_ids": 5}, f"train: set_ids = 5: {IDS}"),
        ({"lparams": _stacked(), "names": "abc"},
         "train: learner_names = 'abc': must be a sequence of distinct strings"),
        ({"lparams": _stacked(), "names": ("a", "a", "b")},
         "train: learner_names = ('a', 'a', 'b'): must be distinct strings"),
    ],
)  # fmt: skip
def test_train_refuses_sizes_ids_and_names_it_cannot_hold(kwargs, message):
    with pytest.raises(ConfigError) as err:
        _train(**kwargs)
    assert str(err.value) == message


def test_train_refuses_a_run_whose_results_cannot_fit_this_machine():
    with pytest.raises(ConfigError, match=r"^train: trials = 2147483648: the results of 10000000 "
                       r"sets x 1 sweep values x 5 runs need about 100001232\.1 GB of host "
                       r"memory, above this machine's "):  # fmt: skip
        _train(sets=10**7, trials=2**31)


@pytest.mark.parametrize(
    ("tables", "got"),
    [
        ((np.zeros((1, 2, 3, 525, 3), np.float32),), "['float32 (1, 2, 3, 525, 3)']"),
        (tuple(np.zeros((1, 2, 3, s, 3), np.int32) for s in LAYERS.sizes),
         "['int32 (1, 2, 3, 525, 3)', 'int32 (1, 2, 3, 3150, 3)']"),
        (np.zeros((1, 2, 3, 525, 3)), "not a sequence of arrays"),
    ],
)  # fmt: skip
def test_a_resumes_tables_are_checked_for_count_shape_and_dtype(tables, got):
    with pytest.raises(ValueError) as err:
        _train(tables=tables, start_trial=4)
    assert str(err.value) == (
        "train: tables must be one array [W, S, L, cells_k, A] of floats per layer, shapes "
        f"[(1, 2, 3, 525, 3), (1, 2, 3, 3150, 3)]; got {got}"
    )


def test_evaluate_refuses_its_own_arguments_in_one_line():
    tables = tuple(np.zeros((1, 2, 3, size, 3), np.float32) for size in LAYERS.sizes)
    args = (TASK, LAYERS, CaptureParams().as_numpy(), tables, L.presets(numpy=True))
    with pytest.raises(ConfigError, match=r"^evaluate: epsilon = nan: must be in \[0, 1\] or Non"):
        E.evaluate(*args, sets=2, trials=4, epsilon=float("nan"))
    with pytest.raises(ConfigError, match=r"^evaluate: trials = 1073741825: must be an integer in "
                       r"\[1, 1073741824\]: trials trial0=1073741824 \.\. "):  # fmt: skip
        E.evaluate(*args, sets=2, trials=2**30 + 1)
    with pytest.raises(ConfigError, match=r"^evaluate: trial0 = 2147483648: must be an integer "):
        E.evaluate(*args, sets=2, trials=1, trial0=2**31)


def test_evaluate_names_the_learner_and_the_evaluation_trial_of_a_non_finite_update():
    """Learning off, a total value float32 cannot hold still makes a NaN increment (0 x inf):
    the error names the learner whose tables were played, not the evaluation's inner run."""
    lp = {"calm": L.presets(2, numpy=True)["proposed"],
          "wild": L.presets(2, lam=3e38, numpy=True)["proposed"]}  # fmt: skip
    tables = tuple(np.full((1, 2, 2, s, 3), 2.0, np.float32) for s in CHAIN_LAYERS.sizes)
    with pytest.raises(T.NonFiniteError) as err:
        E.evaluate(Chain(), CHAIN_LAYERS, {"unused": np.zeros(1)}, tables, lp, sets=2, trials=3)
    assert str(err.value) == (
        "non-finite Q-value update in learner wild (set 0, sweep value 0) at evaluation trial 1 "
        "(trial index 1073741824)"
    )
    assert (err.value.run, err.value.set_id, err.value.sweep, err.value.trial) == (0, 0, 0, 2**30)

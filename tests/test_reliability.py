"""Reliability: validation, resume after SIGKILL, refusals, determinism, properties."""

import hashlib
import json
import shutil
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxattn.app import config as C
from jaxattn.app.cli import main
from jaxattn.app.runs import train_capture
from jaxattn.core import learners as L
from jaxattn.core.mesh import StateMesh, cell_index
from jaxattn.files import checkpoint as ckpt
from jaxattn.trainer.train import NonFiniteError

R = ["reproduce", "capture", "--no-progress", "--out"]

# (argv after `reproduce capture --no-progress --out DIR`, exit code, message fragment)
BAD_CLI = [
    (["--set", "task.sigma2=abc"], 2, "task.sigma2 = 'abc': not a valid float"),
    (["--set", "task.sigma2=0"], 2, "task.sigma2 = 0.0: must be a finite number > 0"),
    (["--set", "task.sigma2=-1"], 2, "task.sigma2 = -1.0: must be a finite number > 0"),
    (["--set", "task.sigma2=inf"], 2, "task.sigma2 = inf"),
    (["--set", "task.sigma2=nan"], 2, "task.sigma2 = nan"),
    (["--set", "learner.epsilon=1.5"], 2, "learner.epsilon = 1.5: must be in [0, 1]"),
    (["--set", "learner.epsilon=-0.1"], 2, "learner.epsilon = -0.1: must be in [0, 1]"),
    (["--set", "learner.gamma=2"], 2, "learner.gamma = 2.0: must be in [0, 1]"),
    (["--set", "learner.alpha=1.5"], 2, "learner.alpha = (1.5, 1.5): each must be in [0, 1]"),
    (["--set", "learner.alpha=-0.01"], 2, "each must be in [0, 1]"),
    (["--set", "learner.alpha=0.1,0.2,0.3"], 2, "must have one value per layer (2)"),
    (["--set", "learner.bias=x"], 2, "learner.bias = 'x': not a valid float"),
    (["--set", "task.dx_cells=0"], 2, "task.dx_cells = 0: must be an integer in [1, 100000]"),
    (["--set", "task.dx_cells=2.5"], 2, "task.dx_cells = '2.5': not a valid int"),
    (["--set", "task.dx_range=1,-1"], 2, "task.dx_range = (1.0, -1.0): must be two finite"),
    (["--set", "task.ydot_range=0,0"], 2, "task.ydot_range = (0.0, 0.0)"),
    (["--set", "task.ydot_range=0"], 2, "task.ydot_range = (0.0,)"),
    (["--set", "task.move=0"], 2, "task.move = 0.0: must be > 0"),
    (["--set", "task.flip_every=0"], 2, "task.flip_every = 0: must be an integer >= 1"),
    (["--set", "task.start_gap=0.5001"], 2, "task.start_gap = 0.5001: must be a whole number"),
    (["--set", "task.random_start_sign=maybe"], 2, "not a valid bool"),
    (["--sets", "0"], 2, "run.sets = 0: must be an integer in [1, 10000000]"),
    (["--trials", "0"], 2, "run.trials = 0: must be an integer in [1, 100000000]"),
    (["--sets", "abc"], 2, "argument --sets: invalid int value: 'abc'"),
    (["--set", "run.seed=-1"], 2, "run.seed = -1: must be an integer in [0, 2**32)"),
    (["--set", "run.chunk=0"], 2, "run.chunk = 0: must be an integer >= 1"),
    (["--set", "task.sigm2=1"], 2, "unknown field; did you mean task.sigma2?"),
    (["--set", "learnr.epsilon=0.1"], 2, "did you mean learner.epsilon?"),
    (["--set", "nonsense"], 2, "expected FIELD=VALUE"),
    (["--set", "task.sigma2="], 2, "task.sigma2 = '': empty value"),
    (["--sweep", "task.sigma2="], 2, "a sweep needs one or more comma-separated values"),
    (["--sweep", "x="], 2, "x = 'x=': unknown field"),
    (["--sweep", "task.sigma2"], 2, "expected FIELD=V1,V2,..."),
    (["--sweep", "task.dx_cells=1,2"], 2, "task.dx_cells = '1,2': not sweepable"),
    (["--sweep", "task.sigma2=0.1,0.1"], 2, "sweep values must be distinct"),
    (["--sweep", "task.sigma2=0.1,-1"], 2, "task.sigma2 = -1.0: must be a finite number > 0"),
    (["--sweep", "task.sigma2=0.1", "--sweep", "task.sigma2=0.2"], 2, "may be swept once"),
    (["--set", "checkpoint.trials=0"], 2, "checkpoint.trials = (0,): each must be an integer in"),
    (["--trials", "100", "--set", "checkpoint.trials=500"], 2, "in [1, run.trials=100]"),
    (["--set", "checkpoint.every=-1"], 2, "checkpoint.every = -1: must be an integer >= 0"),
    (["--bogus"], 2, "unrecognized arguments: --bogus"),
]


@pytest.mark.parametrize("argv,code,fragment", BAD_CLI, ids=[" ".join(b[0]) for b in BAD_CLI])
def test_bad_cli_input(tmp_path, capsys, argv, code, fragment):
    assert main(R + [str(tmp_path / "out")] + argv) == code
    err = capsys.readouterr().err
    assert fragment in err, err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "out").exists()  # nothing was started


def test_bad_commands(tmp_path, capsys):
    assert main(["reproduce", "nope"]) == 2
    assert "invalid choice: 'nope'" in capsys.readouterr().err
    assert main(["reproduce", "capture", "--resume", str(tmp_path / "none")]) == 2
    assert "none: no such folder; --resume takes the --out folder" in capsys.readouterr().err
    assert main(["reproduce", "capture", "--resume", str(tmp_path), "--force"]) == 2
    assert "--resume and --force exclude each other" in capsys.readouterr().err


def test_bad_library_input():
    with pytest.raises(ValueError, match=r"cells\[0\] = 0 must be an integer >= 1"):
        StateMesh((0.0,), (1.0,), (0,))
    with pytest.raises(ValueError, match="low < high"):
        StateMesh((1.0,), (0.0,), (3,))
    with pytest.raises(ValueError, match="strictly increasing"):
        L.Layers(StateMesh((0.0, 0.0), (1.0, 1.0), (2, 2)), (2, 2), 3)
    with pytest.raises(C.ConfigError, match="task.sigma2 = -0.5"):
        train_capture(C.CaptureExperiment(task=C.CaptureConfig(sigma2=-0.5)))
    with pytest.raises(C.ConfigError, match="unknown field"):
        C.from_dict(C.RunConfig, {"setz": 3})
    with pytest.raises(ckpt.CheckpointError, match="no checkpoint folder"):
        ckpt.load("/nonexistent/ckpt")


def _small(tmp_path, name, *extra):
    return R + [str(tmp_path / name), "--sets", "3", "--trials", "600", *extra]


def test_existing_results_are_not_overwritten(tmp_path, capsys):
    assert main(_small(tmp_path, "a")) == 0
    before = (tmp_path / "a" / "metrics.json").read_bytes()
    assert main(_small(tmp_path, "a", "--set", "learner.epsilon=0.2")) == 2
    assert "exists and is not empty: pass --force" in capsys.readouterr().err
    assert (tmp_path / "a" / "metrics.json").read_bytes() == before
    assert main(_small(tmp_path, "a", "--set", "learner.epsilon=0.2", "--force")) == 0
    cfg = json.loads((tmp_path / "a" / "metrics.json").read_text())["config"]
    assert cfg["learner"]["epsilon"] == 0.2


def test_resume_needs_the_folders_config_json_and_its_own_experiment(tmp_path, capsys):
    out = tmp_path / "a"
    assert main(_small(tmp_path, "a")) == 0
    # another experiment's command names the one that made the folder
    assert main(["reproduce", "guiding", "--resume", str(out)]) == 2
    err = capsys.readouterr().err
    assert err == (
        f"error: {out}: made by jaxattn reproduce capture, not guiding; resume it with: "
        f"jaxattn reproduce capture --resume {out}\n"
    )
    assert main(["reproduce", "depth", "--resume", str(out)]) == 2  # depth does not resume
    assert "unrecognized arguments: --resume" in capsys.readouterr().err
    # a folder whose config.json is missing or unreadable, with no train state to tell its
    # config either, is refused
    for state in (out / "checkpoints").glob("train_state*"):
        shutil.rmtree(state)
    (out / "config.json").write_text("{not json")
    assert main(["reproduce", "capture", "--resume", str(out)]) == 2
    err = capsys.readouterr().err
    assert "config.json is unreadable (JSONDecodeError): what made this folder" in err
    assert err.count("\n") == 1
    (out / "config.json").unlink()
    assert main(["reproduce", "capture", "--resume", str(out)]) == 2
    err = capsys.readouterr().err
    assert "config.json is missing: what made this folder, and with which config, cannot be " \
           "told; start afresh with --force (force=True) or another --out" in err  # fmt: skip


def test_json_records_write_a_missing_statistic_as_null_and_refuse_infinity(tmp_path):
    """The standard error of one set is NaN in arrays and null in JSON (depth.json of
    ``--sets 1`` was a ValueError traceback); an infinity is no statistic and is refused."""
    from jaxattn.files.outputs import read_json, write_json

    path = write_json(tmp_path / "r.json", {"se": float("nan"), "rows": [1.5, np.float64("nan")]})
    assert read_json(path) == {"se": None, "rows": [1.5, None]}
    with pytest.raises(ValueError, match="Out of range float"):
        write_json(tmp_path / "inf.json", {"x": float("inf")})
    assert not (tmp_path / "inf.json").exists() and list(tmp_path.iterdir()) == [path]


def test_background_writes_keep_order_wait_and_raise():
    """Checkpoint writes on their thread: done in the order given, all on disk after wait()
    and after the block (also one that raised), a failed write raised by the next submit."""
    from jaxattn.files.background_writes import BackgroundWrites

    done = []

    def slow(i):
        time.sleep(0.02 * (5 - i))  # the first given is the slowest
        done.append(i)

    def broken():
        raise OSError("disk full")

    with BackgroundWrites() as writes:
        for i in range(5):
            writes.submit(slow, i)
        assert done != [0, 1, 2, 3, 4]  # still writing
        writes.wait()
        assert done == [0, 1, 2, 3, 4] and writes.busy_s >= 0.02 * 15
        writes.submit(broken)
        with pytest.raises(OSError, match="disk full"):
            writes.wait()
    with pytest.raises(KeyError):
        with BackgroundWrites() as writes:
            writes.submit(slow, 0)
            raise KeyError("the block failed")
    assert done[-1] == 0 and len(done) == 6  # waited for, though the block raised
    with pytest.raises(OSError, match="disk full"):
        with BackgroundWrites() as writes:
            writes.submit(broken)
            while not writes._pending[0].done():
                time.sleep(0.001)
            writes.submit(slow, 4)


def test_figure_workers_draw_the_same_files(tmp_path, monkeypatch):
    """Figures drawn by spawned worker processes (as on a machine of many cores) are the same
    bytes as those drawn in the command's own process, and a bad worker count is refused."""
    from jaxattn.figures import figure_workers as fw

    files = ("fig3.png", "fig4.png", "policy.png", "dominance.json", "summary.json")
    got = {}
    for n in ("0", "2"):
        monkeypatch.setenv(fw.FIGURE_WORKERS_ENV, n)
        assert fw.figure_workers() == int(n)
        assert main(_small(tmp_path, n, "--trials", "200")) == 0
        got[n] = {f: (tmp_path / n / f).read_bytes() for f in files}
    assert got["0"] == got["2"]
    monkeypatch.setenv(fw.FIGURE_WORKERS_ENV, "-1")
    with pytest.raises(C.ConfigError, match="JAXATTN_FIGURE_WORKERS = '-1': must be a whole"):
        fw.figure_workers()
    monkeypatch.setenv(fw.FIGURE_WORKERS_ENV, "two")
    assert main(_small(tmp_path, "bad")) == 2  # refused before anything is written
    assert not (tmp_path / "bad").exists()


def test_figure_workers_that_cannot_start_leave_the_figures_to_this_process():
    """A pool whose workers fail to start (here: a module they cannot import) is broken; the
    calls given to it run again in the calling process, in order."""
    from jaxattn.figures.figure_workers import FigureWorkers

    with FigureWorkers(1, ("no_such_module_of_jaxattn",)) as figures:
        figures.submit("json:dumps", [1, 2])
        figures.submit("math:hypot", 3.0, 4.0)
        assert figures.gather() == ["[1, 2]", 5.0]


# The final tables of this small run pin the semantics of task, learner and trainer: any change
# to what a run computes changes this digest (jax is pinned in pyproject.toml). Recompute it
# only for an intended change of semantics, and say so in the commit.
GOLDEN = "1a92c8816455f8c599d48cbbfc76696eff9b0a8e15495132f2201923605d087e"


def test_golden_checksum():
    cfg = C.CaptureExperiment(
        run=C.RunConfig(sets=2, trials=50, seed=0), checkpoint=C.CheckpointConfig(trials=(50,))
    )
    r = train_capture(cfg)
    assert hashlib.sha256(b"".join(t.tobytes() for t in r.tables)).hexdigest() == GOLDEN
    assert int(r.success.sum()) == 43


@pytest.mark.parametrize("backend", ["xla", "pallas"])
def test_non_finite_values_stop_the_run(backend):
    """Both chunk paths stop at the first non-finite increment, and name the same learner, set
    and trial (the fused kernel, interpreted here, sums each increment times 0 to find one)."""
    cfg = C.CaptureExperiment(
        learner=C.LearnerConfig(alpha=(1.0, 1.0), lam=(40.0, 40.0)),
        run=C.RunConfig(sets=2, trials=200, chunk=50, backend=backend),
        checkpoint=C.CheckpointConfig(trials=(200,)),
    )
    with pytest.raises(
        NonFiniteError, match=r"in learner sarsa1 \(set 0, sweep value 0\) at trial 80$"
    ):
        train_capture(cfg)


floats = st.floats(allow_nan=True, allow_infinity=True, width=32)


@settings(max_examples=200, deadline=None)
@given(st.lists(floats, min_size=3, max_size=3))
def test_mesh_index_always_in_range(obs):
    mesh = StateMesh((-1.05, 0.02, -3.0), (1.05, 1.02, 3.0), (21, 25, 6))
    idx = int(cell_index(mesh, jnp.asarray(obs, jnp.float32)))
    assert 0 <= idx < mesh.size
    # NaN is the first cell of its dimension, +-inf the clipped edges (documented in mesh.py)
    for d, (x, n) in enumerate(zip(obs, mesh.cells, strict=True)):
        b = (idx // int(np.prod(mesh.cells[d + 1 :]))) % n
        if np.isnan(x) or x == -np.inf:
            assert b == 0
        elif x == np.inf:
            assert b == n - 1


@jax.jit
def _update_once(values, reward, q_next, alpha, gamma):
    """One update of a two-layer learner whose tables hold ``values``: (new tables, Q(s, a)
    before and after, the TD error). Compiled once for every example below."""
    layers = L.Layers(StateMesh((0.0, 0.0), (1.0, 1.0), (2, 2)), (1, 2), 3)
    tables = (jnp.full((2, 3), values[0]), jnp.full((4, 3), values[1]))
    p = L.LearnerParams(
        jnp.stack([alpha, alpha]), jnp.float32([1, 1]), jnp.float32(0.1), gamma, jnp.float32(0.007)
    )
    cells = L.layer_cells(layers, jnp.float32([0.3, 0.7]))
    q_sa = L.q_values(tables, cells, p)[1]
    delta = L.td_error(q_sa, reward, q_next, False, p.gamma)
    new = L.update(tables, cells, 1, delta, p)
    return new, q_sa, L.q_values(new, cells, p)[1], delta


@settings(max_examples=100, deadline=None)
@given(
    st.lists(st.floats(-100, 100, width=32), min_size=2, max_size=2),
    st.floats(-1, 1, width=32),
    st.floats(-100, 100, width=32),
    st.floats(0, 1, width=32),
    st.floats(0, 1, width=32),
)
def test_learner_update_stays_finite(values, reward, q_next, alpha, gamma):
    args = (values, reward, q_next, alpha, gamma)
    new, q_sa, q_new, delta = _update_once(*(np.float32(x) for x in args))
    assert all(bool(jnp.all(jnp.isfinite(t))) for t in new)
    # the shared TD error moves the total value toward the target by (alpha1 + alpha2) * delta
    moved = float(q_new - q_sa)
    assert moved == pytest.approx(2 * alpha * float(delta), rel=1e-4, abs=1e-3)

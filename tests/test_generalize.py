"""``jaxattn reproduce generalize``: the summary's numbers, one compile per environment, files."""

import json

import numpy as np
import pytest
from compiles import count_chunk_compiles

from jaxattn.app import cli
from jaxattn.experiments import generalize


def test_summary_numbers_by_hand():
    """Final values, paired differences, standard errors and episodes to the threshold of a
    hand-made run: 2 sets x 3 learners x 10 episodes (window 1, final = the last episode)."""
    success = np.zeros((2, 3, 10), bool)
    success[:, 2, 4:] = True  # proposed succeeds from episode 5 on, in both sets
    success[0, 1, 8:] = True  # sarsa2: set 0 from episode 9 on
    returns = np.arange(60, dtype=np.float32).reshape(2, 3, 10)
    s = generalize.summarize(success, returns, list(generalize.LEARNERS), 10)
    assert s["window"] == 1 and s["final_episodes"] == 1
    lr = s["learners"]
    assert lr["proposed"]["final_success"] == (1.0, 0.0)
    assert lr["sarsa2"]["final_success"] == (0.5, 0.5)  # sets 1 and 0: SE = std(ddof=1)/sqrt(2)
    assert lr["sarsa1"]["final_success"] == (0.0, 0.0)
    np.testing.assert_allclose(lr["sarsa2"]["mean_success"], (0.1, 0.1))
    # returns: set 0 learner 1 ends at 19, set 1 at 49 -> mean 34, SE 15
    np.testing.assert_allclose(lr["sarsa2"]["final_return"], (34.0, 15.0))
    assert s["threshold"]["success"] == 0.5
    assert lr["proposed"]["episodes_to_threshold"] == 5
    assert lr["sarsa2"]["episodes_to_threshold"] == 9  # the set mean reaches 0.5 at episode 9
    assert lr["sarsa1"]["episodes_to_threshold"] is None
    np.testing.assert_allclose(s["paired"]["proposed - sarsa2"]["final_success"], (0.5, 0.5))
    np.testing.assert_allclose(s["paired"]["proposed - sarsa1"]["final_return"], (20.0, 0.0))
    assert len(lr["proposed"]["success_curve"]) == 10


def test_cli_small_run_one_compile_per_environment(tmp_path, capsys):
    """The command at a small size (3 chunks of the default 100 episodes an environment): one
    compiled chunk function per environment, the JSON's curves and the figure written, returns
    within each task's bounds."""
    out = tmp_path / "gen"
    argv = ["reproduce", "generalize", "--sets", "2", "--episodes", "250", "--out", str(out)]
    rc, n = count_chunk_compiles(lambda: cli.main(argv + ["--no-progress"]))
    assert rc == 0 and n == 3
    rec = json.loads((out / "generalize.json").read_text())
    assert (out / "generalize.png").stat().st_size > 10_000
    assert list(rec["environments"]) == ["mountaincar", "cartpole", "acrobot"]
    bounds = {"mountaincar": (-200, -1), "cartpole": (1, 500), "acrobot": (-500, 0)}
    for name, env in rec["environments"].items():
        assert set(env["learners"]) == {"sarsa1", "sarsa2", "proposed"}
        for d in env["learners"].values():
            assert len(d["success_curve"]) == len(d["return_curve"]) == 250
            lo, hi = bounds[name]
            assert all(lo <= r <= hi for r in d["return_curve"]), (name, d["return_curve"])
        assert env["layer1"] == list(env["layer2"][: len(env["layer1"])])
    assert rec["sets"] == 2 and rec["episodes"] == 250


@pytest.mark.parametrize(
    "flags, field",
    [(["--sets", "0"], "run.sets"), (["--episodes", "-3"], "run.episodes")],
)
def test_bad_sizes_exit_2_naming_the_field(tmp_path, capsys, flags, field):
    argv = ["reproduce", "generalize", "--out", str(tmp_path / "x"), *flags]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and field in err and "Traceback" not in err


def test_without_gymnax_the_command_names_the_install_line(tmp_path, capsys, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "gymnax" else real(name, *a)
    )
    assert cli.main(["reproduce", "generalize", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "pip install -e '.[gymnax]'" in err
    assert not (tmp_path / "x").exists()  # refused before anything was written

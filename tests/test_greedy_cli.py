"""`reproduce capture --greedy N` and `reproduce depth --greedy N`: each learner's final tables
played greedily, learning off, on N fresh trials of each set (jaxattn.trainer.evaluate),
recorded beside the on-policy success; the same numbers as a separate evaluation of the same
training."""

import json

import numpy as np

from jaxattn.app import config as C
from jaxattn.app.cli import main
from jaxattn.app.runs import build_capture, train_capture
from jaxattn.core.analysis import mean_se
from jaxattn.trainer.evaluate import evaluate_result


def test_capture_greedy_equals_a_separate_evaluation(tmp_path, capsys):
    out = tmp_path / "g"
    argv = ["reproduce", "capture", "--no-progress", "--sets", "3", "--trials", "60"]
    assert main(argv + ["--greedy", "25", "--out", str(out)]) == 0
    assert "greedy (25 fresh trials a set)" in capsys.readouterr().out
    got = json.loads((out / "metrics.json").read_text())["greedy"]
    cfg = C.CaptureExperiment(run=C.RunConfig(sets=3, trials=60))
    result = train_capture(cfg)
    ev = evaluate_result(result, *build_capture(C.resolve(cfg))[:4], trials=25, seed=0)
    assert got["trials"] == 25 and list(got["success"]) == ["sarsa1", "sarsa2", "proposed"]
    for name in got["success"]:
        mean, se = mean_se(ev.per_set(name)[0])
        assert got["success"][name] == mean and got["se"][name] == se
    assert main(argv + ["--greedy", "-1", "--out", str(tmp_path / "x")]) == 2
    assert "--greedy -1: must be an integer in [0, 1073741824]" in capsys.readouterr().err


def test_depth_greedy_is_in_every_cell(tmp_path):
    out = tmp_path / "d"
    argv = ["reproduce", "depth", "--no-progress", "--sets", "2", "--trials", "20"]
    assert main(argv + ["--greedy", "10", "--out", str(out)]) == 0
    cells = json.loads((out / "depth.json").read_text())["cells"]
    learners = ["sarsa1", "sarsa2", "sarsa3", "proposed", "proposed2"]
    for cell in cells:
        assert list(cell["greedy_success"]) == learners and cell["greedy_trials"] == 10
        assert all(0 <= v <= 1 for v in cell["greedy_success"].values())
        assert all(np.isfinite(v) for v in cell["greedy_se"].values())

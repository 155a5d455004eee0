"""Grid sweeps: several --sweep fields as one compiled call, their folders and summary, the
memory refusal, and a resume of an interrupted grid."""

import json

import numpy as np
import pytest

from jaxattn.app import batch, runs
from jaxattn.app import config as C
from jaxattn.app.cli import main
from jaxattn.app.runs import train_capture
from jaxattn.experiments import capture
from jaxattn.files import resume
from jaxattn.files.summary import format_summary

R = ["reproduce", "capture", "--no-progress", "--out"]
SMALL = ["--sets", "2", "--trials", "60", "--set", "run.chunk=30", "--set", "task.sigma2=0.0225"]
GRID = ["--sweep", "learner.alpha=0.04;0.16", "--sweep", "learner.epsilon=0.05,0.2"]
POINTS = [
    "learner.alpha=0.04,learner.epsilon=0.05",
    "learner.alpha=0.04,learner.epsilon=0.2",
    "learner.alpha=0.16,learner.epsilon=0.05",
    "learner.alpha=0.16,learner.epsilon=0.2",
]


def _cfg():
    return C.resolve(
        C.CaptureExperiment(
            task=C.CaptureConfig(sigma2=0.0225), run=C.RunConfig(sets=2, trials=60, chunk=30)
        )
    )


def test_a_2x2_grid_equals_its_four_separate_runs_bit_for_bit():
    cfg = _cfg()
    grid = [("learner.alpha", [(0.04, 0.04), (0.16, 0.16)]), ("learner.epsilon", [0.05, 0.2])]
    together = train_capture(cfg, grid)
    assert together.success.shape[0] == 4
    points = runs.grid_points(grid)
    assert points == [((0.04, 0.04), 0.05), ((0.04, 0.04), 0.2), ((0.16, 0.16), 0.05),
                      ((0.16, 0.16), 0.2)]  # fmt: skip
    for w, (alpha, eps) in enumerate(points):
        one = C.set_field(C.set_field(cfg, "learner.alpha", alpha), "learner.epsilon", eps)
        alone = train_capture(one)
        assert together.success[w].tobytes() == alone.success[0].tobytes(), w
        for a, b in zip(together.tables, alone.tables, strict=True):
            assert a[w].tobytes() == b[0].tobytes(), w
    # the points differ: the grid is not one run four times
    assert len({together.tables[1][w].tobytes() for w in range(4)}) == 4


def test_grid_folders_summary_and_table(tmp_path, capsys):
    out = tmp_path / "g"
    assert main(R + [str(out), *SMALL, *GRID]) == 0
    printed = capsys.readouterr().out
    folders = sorted(p.name for p in out.iterdir() if p.is_dir() and p.name != "checkpoints")
    assert folders == sorted(POINTS)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["field"] == ["learner.alpha", "learner.epsilon"]
    rows = summary["rows"]
    assert list(dict.fromkeys(r["value"] for r in rows)) == POINTS
    assert len(rows) == 4 * 5  # every grid point x (3 learners + 2 references)
    for point in POINTS:
        m = json.loads((out / point / "metrics.json").read_text())
        alpha, eps = (float(x.split("=")[1]) for x in point.split(","))
        assert m["config"]["learner"]["alpha"] == [alpha, alpha]
        assert m["config"]["learner"]["epsilon"] == eps
        got = {r["name"]: (r["final_success"], r["se"]) for r in rows if r["value"] == point}
        want = {n: (m["final_success"][n], m["final_success_se"][n]) for n in m["final_success"]}
        assert got == want
    table = format_summary(rows, summary["field"])
    assert printed == table + f"\nwrote {out}\n"
    lines = table.splitlines()
    assert lines[1].split() == ["grid", "point", "sarsa1", "sarsa2", "proposed", "reference1",
                                "reference2"]  # fmt: skip
    assert [line.split()[0] for line in lines[2:]] == POINTS
    assert (out / "sweep.png").stat().st_size > 10_000


def test_grid_point_names_and_identity_round_trip():
    cfg = _cfg()
    one = ("learner.alpha", [(0.04, 0.04), (0.08, 0.0)])
    # one field is named as a grid's point is
    assert batch.point_name(one, 0) == "learner.alpha=0.04"
    assert batch.point_name(one, 1) == "learner.alpha=[0.08,0]"
    grid = [("learner.alpha", [(0.04, 0.04), (0.08, 0.0)]), ("task.sigma2", [0.15, 0.0225])]
    names = [batch.point_name(grid, w) for w in range(4)]
    assert names == ["learner.alpha=0.04,task.sigma2=0.15", "learner.alpha=0.04,task.sigma2=0.0225",
                     "learner.alpha=[0.08,0],task.sigma2=0.15",
                     "learner.alpha=[0.08,0],task.sigma2=0.0225"]  # fmt: skip
    for sweep in (None, one, grid):
        ident = json.loads(json.dumps(capture.identity(cfg, sweep)))
        back_cfg, back = capture.EXPERIMENT.from_identity(ident)
        assert back_cfg == cfg
        assert runs.as_grid(back) == runs.as_grid(sweep)
    # one field keeps its saved form (runs saved before grids resume)
    assert capture.identity(cfg, one)["sweep"] == ["learner.alpha", [[0.04, 0.04], [0.08, 0.0]]]


def test_a_field_swept_twice_is_one_line_exit_2(tmp_path, capsys):
    argv = R + [str(tmp_path / "x"), *SMALL, "--sweep", "task.sigma2=0.1,0.2"]
    assert main(argv + ["--sweep", "task.sigma2=0.3"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "each field may be swept once" in err, err


def test_memory_estimate_and_refusal(tmp_path, capsys, monkeypatch):
    cfg = _cfg()
    batch = runs.build_configs(cfg, [cfg] * 24)
    r = cfg.run
    est = runs.batch_memory(batch, sets=r.sets, trials=r.trials, chunk=r.chunk,
                            snapshots=len(cfg.checkpoint.trials))  # fmt: skip
    cells = (21 * 25, 21 * 25 * 6)
    tables = sum(2 * 24 * 3 * c * 3 * 4 for c in cells)  # S x W x L x cells x A x 4 per layer
    assert est["tables"] == 2 * tables  # on the devices and the host's final copy
    assert est["snapshots"] == len(cfg.checkpoint.trials) * tables
    assert est["success"] == 24 * 2 * 5 * 60
    parts = ("tables", "snapshots", "chunk", "success")
    assert est["total"] == sum(est[k] for k in parts)
    assert est["device"] == tables + est["chunk"] and est["host"] == est["total"] - est["device"]
    monkeypatch.setenv(runs.MEMORY_LIMIT_ENV, "1M")
    assert runs.memory_limit() == (2**20, "JAXATTN_MEMORY_LIMIT=1M")
    out = tmp_path / "big"
    sizes = SMALL[:-2]  # without its --set task.sigma2: the grid sweeps that field
    assert main(R + [str(out), *sizes, *GRID, "--sweep", "task.sigma2=0.1,0.2"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert "--sweep: 8 grid points need about" in err and "above the memory limit 1.0 MB" in err
    assert err.endswith("sets it): sweep fewer values, or fewer sets or checkpoint.trials\n")
    assert not out.exists()  # refused before any file is written
    monkeypatch.setenv(runs.MEMORY_LIMIT_ENV, "1K")
    assert main(R + [str(out), *sizes]) == 2  # no sweep: the run, and what to make fewer
    err = capsys.readouterr().err
    assert err.startswith("error: the run needs about ") and "--sweep" not in err, err
    assert err.endswith("sets it): fewer sets or checkpoint.trials\n"), err
    monkeypatch.setenv(runs.MEMORY_LIMIT_ENV, "1M")
    with pytest.raises(runs.GridTooLarge, match="above the memory limit"):
        train_capture(cfg, ("task.sigma2", [0.1, 0.2, 0.3, 0.4]))
    monkeypatch.setenv(runs.MEMORY_LIMIT_ENV, "lots")
    with pytest.raises(C.ConfigError, match="JAXATTN_MEMORY_LIMIT = 'lots': must be bytes"):
        runs.memory_limit()


def test_an_interrupted_grid_resumes_to_the_uninterrupted_numbers(tmp_path, monkeypatch, capsys):
    args = [*SMALL, *GRID, "--set", "checkpoint.every=30"]
    whole = tmp_path / "whole"
    assert main(R + [str(whole), *args]) == 0
    real = resume.StateSaver.maybe_save

    def interrupted(self, progress, final=False, writes=None):
        saved = real(self, progress, final=final, writes=writes)
        if saved and progress.trial == 30:
            raise KeyboardInterrupt
        return saved

    out = tmp_path / "cut"
    with monkeypatch.context() as mp:
        mp.setattr(resume.StateSaver, "maybe_save", interrupted)
        assert main(R + [str(out), *args]) == 130
    assert not (out / "summary.json").exists()
    from jaxattn.files import checkpoint as ckpt

    assert ckpt.load(resume.state_path(out)).trial == 30
    capsys.readouterr()
    assert main(["reproduce", "capture", "--no-progress", "--resume", str(out)]) == 0
    for point in POINTS:
        a = json.loads((out / point / "metrics.json").read_text())
        b = json.loads((whole / point / "metrics.json").read_text())
        a.pop("timing"), b.pop("timing")
        assert a == b, point
        for trial in (60,):
            name = f"checkpoints/trial_{trial:09d}"
            ta, tb = ckpt.load(out / point / name).tables, ckpt.load(whole / point / name).tables
            for learner in ta:
                for layer in ta[learner]:
                    assert np.array_equal(ta[learner][layer], tb[learner][layer])
    assert (out / "summary.json").read_text() == (whole / "summary.json").read_text()


def test_on_an_accelerator_the_guard_counts_device_and_host_memory_apart(monkeypatch):
    """With accelerators, what lives on the devices is held against each device's memory
    (spread over them) and the rest against the host's limit, never their sum against it."""
    cfg = _cfg()
    batch = runs.build_configs(cfg, [cfg] * 24)
    r = cfg.run
    est = runs.batch_memory(batch, sets=r.sets, trials=r.trials, chunk=r.chunk, snapshots=2)
    monkeypatch.setenv(runs.MEMORY_LIMIT_ENV, str(est["host"]))  # the host part just fits
    monkeypatch.setattr(runs, "device_memory", lambda: (est["device"] // 2 + 8, 2, "a GPU's"))
    runs.check_memory(est, 24)  # device part over two devices fits too: no refusal
    assert est["total"] > est["host"]  # while the sum would have been refused
    monkeypatch.setattr(runs, "device_memory", lambda: (est["device"] // 3, 2, "a GPU's memory"))
    with pytest.raises(runs.GridTooLarge, match=r"on each of 2 device\(s\) .* of a GPU's memory"):
        runs.check_memory(est, 24)
    monkeypatch.setattr(runs, "device_memory", lambda: (est["device"], 1, "a GPU's memory"))
    monkeypatch.setenv(runs.MEMORY_LIMIT_ENV, str(est["host"] - 1))
    with pytest.raises(runs.GridTooLarge, match=r"grid points need about .* on the host"):
        runs.check_memory(est, 24)
    monkeypatch.setattr(runs, "device_memory", lambda: None)  # a CPU: the whole sum
    monkeypatch.setenv(runs.MEMORY_LIMIT_ENV, str(est["total"] - 1))
    with pytest.raises(runs.GridTooLarge, match="above the memory limit"):
        runs.check_memory(est, 24)


def test_no_snapshots_and_what_a_run_writes(tmp_path, capsys):
    """``--set checkpoint.trials=`` takes no snapshots (and draws nothing from them); the line a
    run prints before it starts bounds what it writes."""
    out = tmp_path / "none"
    argv = ["reproduce", "capture", "--out", str(out), *SMALL]
    assert main([*argv, "--set", "checkpoint.trials="]) == 0
    err = capsys.readouterr().err
    line = next(x for x in err.splitlines() if x.startswith("capture: writes at most about"))
    assert "(no snapshots, train state 2 x " in line, line
    saved = json.loads((out / "config.json").read_text())["identity"]["config"]["checkpoint"]
    assert saved["trials"] == []
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["train_state"]
    assert not (out / "fig4.png").exists() and not (out / "dominance.json").exists()
    assert (out / "fig3.png").exists()
    assert main(["reproduce", "capture", "--no-progress", "--resume", str(out)]) == 0
    assert "the run is complete" in capsys.readouterr().out
    cfg = C.resolve(C.apply_sets(_cfg(), ["checkpoint.trials=20,60"]))
    b = runs.build_configs(cfg, [cfg])
    disk = runs.estimate_disk(b, sets=2, trials=60, snapshots=2)
    tables = 2 * 3 * sum(c * 3 * 4 for c in (21 * 25, 21 * 25 * 6))  # S x L x cells x A x 4
    assert disk["snapshots"] == 2 * tables
    assert disk["train_state"] == 2 * (tables + 2 * 5 * 8)  # and 60 success bits in 8 bytes
    none = runs.estimate_disk(b, sets=2, trials=60, snapshots=0)
    assert none["total"] == disk["total"] - disk["snapshots"]
    on_disk = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    assert on_disk <= none["total"]

"""What a new user meets first: readable figures (Fig. 4's colour bar, Fig. 3's y range and
labels), plain help text, "did you mean" for a command's typo, the resume refusal's wording, and
a full disk during a run: one line, exit 1, and a run that resumes to the same numbers."""

import argparse
import errno
import itertools
import json
import os
from pathlib import Path

import matplotlib.figure
import numpy as np
import pytest

from jaxattn.app import config as C
from jaxattn.app.cli import _parser, main
from jaxattn.core.mesh import StateMesh
from jaxattn.experiments import capture
from jaxattn.figures import plots
from jaxattn.files import checkpoint as ckpt
from jaxattn.files import outputs, resume

R = ["reproduce", "capture", "--no-progress", "--out"]
# Four train states (every 10 trials) and two snapshots: each run takes a few seconds.
TINY = ["--sets", "2", "--trials", "40", "--set", "run.chunk=10", "--set", "checkpoint.every=10",
        "--set", "checkpoint.trials=20,40"]  # fmt: skip


def _figures(monkeypatch) -> list:
    """The figures the plots functions draw, kept open (drawn, not written)."""
    kept = []

    def keep(fig, path, tight=True):
        fig.canvas.draw()
        kept.append(fig)
        return Path(path)

    monkeypatch.setattr(plots, "save", keep)
    return kept


def _overlap(a, b) -> bool:
    return a.x0 < b.x1 and b.x0 < a.x1 and a.y0 < b.y1 and b.y0 < a.y1


# -- Fig. 4: the colour bar ----------------------------------------------------------------------


@pytest.mark.parametrize("snapshots", [1, 3])
def test_fig4_colour_bar_labels_do_not_overlap(monkeypatch, tmp_path, snapshots):
    figs = _figures(monkeypatch)
    mesh = StateMesh((-1.0, 0.0), (1.0, 1.0), (8, 6), names=("dx", "dy"))
    img = np.linspace(0, 1, 48).reshape(6, 8)
    panels = [(f"trial {t:,}", img) for t in range(1000, 1000 * (snapshots + 1), 1000)]
    title = "Fig. 4: dominance of layer 1 (proposed), mean over 100 sets, σ² = 0.0225, n = 2"
    plots.dominance_maps(panels, mesh, tmp_path / "fig4.png", robot_radius=0.1, title=title)
    (fig,) = figs
    renderer = fig.canvas.get_renderer()
    bar = fig.axes[-1]  # the colour bar's axes
    ticks = [t for t in bar.get_xticklabels() if t.get_visible() and t.get_text()]
    assert [t.get_text() for t in ticks] == ["0", "0.5", "1"]
    boxes = [t.get_window_extent(renderer) for t in ticks]
    label = bar.xaxis.label
    said = " ".join(label.get_text().replace("\u00a0", " ").split())
    assert "0 (red): layer 2 dominates (deep), 1 (blue): layer 1 dominates (shallow)" in said
    boxes.append(label.get_window_extent(renderer))
    boxes.append(fig._suptitle.get_window_extent(renderer))
    for a, b in itertools.combinations(boxes, 2):
        assert not _overlap(a, b), (a, b)
    # the label and the title are no wider than the figure's panels and colour bar
    width = max(ax.get_window_extent(renderer).x1 for ax in fig.axes) - min(
        ax.get_window_extent(renderer).x0 for ax in fig.axes
    )
    for box in boxes[-2:]:
        assert box.width <= 1.25 * width, (box.width, width)


# -- Fig. 3: y range, labels, title ----------------------------------------------------------------


def _spiky_success(trials: int, rate: float, seed: int = 0) -> np.ndarray:
    """[sets, runs, trials] successes at ``rate``, every run succeeding at the first trial (the
    spike of the expanding average's start)."""
    rng = np.random.default_rng(seed)
    s = rng.random((3, 2, trials)) < rate
    s[..., 0] = True
    return s


@pytest.mark.parametrize("trials", [400, 6000])
def test_fig3_y_range_fits_the_curves_not_the_first_trials_spike(monkeypatch, tmp_path, trials):
    figs = _figures(monkeypatch)
    success = _spiky_success(trials, 0.1)
    plots.success_curves(success, ["sarsa1", "reference1"], tmp_path / "f.png", title="σ² = 0.15")
    (fig,) = figs
    axes = [ax for ax in fig.axes if ax.get_xlabel() == "trial"]
    assert len(axes) == 2
    for ax, w in zip(axes, (2000, 200), strict=True):
        low, high = ax.get_ylim()
        assert low == 0
        skip = min(w, trials // 10)  # the first window, at most a tenth of the run
        tops = [float(np.max(line.get_ydata()[skip:])) for line in ax.lines]
        for band in ax.collections:  # the ± std bands
            xy = np.concatenate([p.vertices for p in band.get_paths()])
            tops.append(float(xy[xy[:, 0] >= skip + 1, 1].max()))
        curve_max = max(tops)
        assert curve_max < high <= 1.25 * curve_max + 0.02, (high, curve_max)
        assert high < 0.5  # the spike (1.0 at trial 1) is not what sets it
        if trials < w:  # a running mean from the first trial, said as such
            assert "running mean from trial 1" in ax.get_ylabel()
            assert "moving average" not in ax.get_ylabel()
            assert ax.get_title().startswith("running mean from trial 1, mean ± std over 3 sets")
            assert f"fewer than the {w:,}-trial window" in ax.get_title()
        else:
            assert f"mean over the last {w:,} trials" in ax.get_ylabel()
            assert ax.get_title().startswith(f"{w:,}-trial moving average, mean ± std over 3 sets")
    assert fig.get_suptitle() == "success rate per trial: σ² = 0.15"


def test_fig3_from_metrics_has_the_same_range_and_labels(monkeypatch, tmp_path):
    figs = _figures(monkeypatch)
    success = _spiky_success(5000, 0.05)
    plots.success_curves(success, ["sarsa1", "reference1"], tmp_path / "a.png", title="t")
    metrics = {"success_rate": {n: success[:, i].mean(0).tolist()
                                for i, n in enumerate(["sarsa1", "reference1"])}}  # fmt: skip
    plots.success_curves_from_metrics(metrics, tmp_path / "b.png", title="t")
    a, b = ([ax for ax in f.axes if ax.get_xlabel() == "trial"] for f in figs)
    for x, y in zip(a, b, strict=True):  # (without the bands metrics.json does not record)
        assert x.get_ylabel() == y.get_ylabel()
        assert x.get_ylim()[0] == y.get_ylim()[0] == 0
        assert 0.05 < y.get_ylim()[1] <= x.get_ylim()[1] < 0.2


# -- help text, typos of a command -------------------------------------------------------------


def _parsers(parser, path=("jaxattn",)):
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _parsers(sub, path + (name,))


def test_help_text_has_no_markup():
    for path, parser in _parsers(_parser()):
        text = parser.format_help()
        for markup in ("``", "`", ":func:", ":class:", ":data:", ".. "):
            assert markup not in text, (" ".join(path), markup)
    top = _parser().format_help()
    assert "jaxattn: reproduce the paper's figures" in top


@pytest.mark.parametrize(
    "argv,hint",
    [
        (["reprodce"], "did you mean reproduce?"),
        (["reproduce", "captur"], "did you mean capture?"),
        (["reproduce", "guidng", "--sets", "2"], "did you mean guiding?"),
        (["shwo", "guiding"], "did you mean show?"),
        (["show", "guidin"], "did you mean guiding?"),
    ],
)
def test_a_command_typo_says_did_you_mean(capsys, argv, hint):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: jaxattn") and hint in err, err
    assert "invalid choice" in err and err.count("\n") == 1 and "Traceback" not in err


def test_a_command_far_from_any_gets_no_guess(capsys):
    assert main(["reproduce", "zzzzzz"]) == 2
    err = capsys.readouterr().err
    assert "invalid choice: 'zzzzzz'" in err and "did you mean" not in err


# -- resume with a changed flag ------------------------------------------------------------------


def test_resume_with_a_changed_flag_names_saved_and_given(tmp_path, capsys):
    cfg = C.validate(C.resolve(C.CaptureExperiment(task=C.CaptureConfig(sigma2=0.1))))
    ident = capture.identity(cfg, None)
    before = tmp_path / "before"  # stopped before its first save: config.json alone
    before.mkdir()
    resume.write_identity(before, ident)
    assert main(["reproduce", "capture", "--resume", str(before), "--set", "task.sigma2=0.2"]) == 2
    err = capsys.readouterr().err
    assert "cannot resume with a different config (config.task.sigma2: saved 0.1, given 0.2)" in err
    assert "expected" not in err
    saved = tmp_path / "saved"  # with a train state
    saved.mkdir()
    resume.write_identity(saved, ident)
    ckpt.save(
        resume.state_path(saved), {"tables": {"layer1": np.zeros((1, 1, 1, 2, 3), np.float32)}},
        {"kind": "train_state", "trial": 5, "identity": ident},
    )  # fmt: skip
    assert main(["reproduce", "capture", "--resume", str(saved), "--set", "task.sigma2=0.2"]) == 2
    err = capsys.readouterr().err
    assert "(config.task.sigma2: saved 0.1, given 0.2)" in err, err
    # a reader that expects a config still says "expected"
    assert ckpt.first_difference({"a": 1}, {"a": 2}, other="expected") == "a: saved 1, expected 2"


# -- a full disk during a run --------------------------------------------------------------------


def _without_timing(path: Path) -> dict:
    m = json.loads(path.read_text())
    m.pop("timing")
    return m


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    """The uninterrupted run the resumed ones must equal."""
    out = tmp_path_factory.mktemp("whole") / "run"
    assert main(R + [str(out)] + TINY) == 0
    return out


def _no_space(*_):
    return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def _fail_orbax_json(monkeypatch, name: str, nth: int):
    """Orbax's own write of a checkpoint's JSON item fails (in orbax's writer thread, as a full
    disk makes it) at the ``nth`` checkpoint whose folder is named ``name...``."""
    from orbax.checkpoint._src.handlers import json_checkpoint_handler as jch

    real = jch.JsonCheckpointHandler._save_fn
    seen = []

    async def save_fn(self, x, directory):
        if Path(str(directory)).parent.name.startswith(name):
            seen.append(directory)
            if len(seen) == nth:
                raise _no_space()
        return await real(self, x, directory)

    monkeypatch.setattr(jch.JsonCheckpointHandler, "_save_fn", save_fn)


def _fail_atomic_json(monkeypatch, name: str):
    """The atomic write of ``name`` fails at its flush to disk."""
    real = os.fsync

    def fsync(fd):
        if f".{name}." in os.readlink(f"/proc/self/fd/{fd}"):
            raise _no_space()
        return real(fd)

    monkeypatch.setattr(outputs.os, "fsync", fsync)


def _fail_figure(monkeypatch, name: str):
    """The PNG encoder of figure ``name`` fails (it raises an OSError that names no file)."""
    real = matplotlib.figure.Figure.savefig

    def savefig(self, fname, *args, **kwargs):
        if f".{name}." in str(fname):
            Path(fname).write_bytes(b"\x89PNG partial")
            raise _no_space()
        return real(self, fname, *args, **kwargs)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", savefig)


FAILURES = {
    "snapshot at trial 20": (lambda mp: _fail_orbax_json(mp, "trial_000000020", 1), "checkpoints/"),
    "last train state": (lambda mp: _fail_orbax_json(mp, "train_state", 4), "checkpoints/"),
    "metrics.json": (lambda mp: _fail_atomic_json(mp, "metrics.json"), "metrics.json"),
    "fig4.png": (lambda mp: _fail_figure(mp, "fig4.png"), "fig4.png"),
}


@pytest.mark.timeout(300)
@pytest.mark.parametrize("failure", list(FAILURES))
def test_a_full_disk_is_one_line_and_the_run_resumes_to_the_same_numbers(
    tmp_path, monkeypatch, capfd, whole, failure
):
    inject, what = FAILURES[failure]
    out = tmp_path / "run"
    with monkeypatch.context() as mp:
        inject(mp)
        assert main(R + [str(out)] + TINY) == 1
    err = capfd.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err and "absl" not in err, err
    assert err.startswith(f"error: {out}: cannot write {what}"), err
    assert "(No space left on device)" in err and f"--resume {out}" in err, err
    assert not (out / "summary.json").exists()
    leftovers = [p for p in out.rglob("*") if p.name.endswith((".tmp", ".new")) or "-tmp" in p.name]
    assert not leftovers, leftovers  # a failed write frees what it took
    # space freed: the run continues from its last train state and ends as if never stopped
    assert main(["reproduce", "capture", "--no-progress", "--resume", str(out)]) == 0
    assert _without_timing(out / "metrics.json") == _without_timing(whole / "metrics.json")
    assert (out / "dominance.json").read_text() == (whole / "dominance.json").read_text()
    for trial in (20, 40):
        name = f"checkpoints/trial_{trial:09d}"
        a, b = ckpt.load(out / name).tables, ckpt.load(whole / name).tables
        for learner in a:
            for layer in a[learner]:
                assert a[learner][layer].tobytes() == b[learner][layer].tobytes()
    for png in ("fig3.png", "fig4.png", "policy.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", png


def test_an_unwritable_output_folder_is_one_line(tmp_path, capfd, monkeypatch):
    blocked = tmp_path / "blocked"

    def denied(self, *args, **kwargs):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(self))

    monkeypatch.setattr(Path, "mkdir", denied)
    assert main(R + [str(blocked)] + TINY) == 2  # an --out that cannot be used
    err = capfd.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err == f"error: {blocked}: cannot create the folder (Permission denied)\n", err

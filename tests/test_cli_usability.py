"""A new user's first hour: help on every option, hints for the common slips,
the summary table and summary.json, file permissions, and the resume edge cases."""

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from jaxattn.app import config as C
from jaxattn.app.cli import _parser, main
from jaxattn.core.analysis import moving_average, success_metrics
from jaxattn.files.resume import write_identity
from jaxattn.files.summary import format_summary

R = ["reproduce", "capture", "--no-progress", "--out"]
SMALL = ["--sets", "3", "--trials", "300"]


def _subparsers(parser, path=()):
    """Every (command path, parser) of the CLI."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield path + (name,), sub
                yield from _subparsers(sub, path + (name,))


def test_every_option_has_help_with_its_default():
    commands = dict(_subparsers(_parser()))
    assert {("reproduce", "capture"), ("reproduce", "guiding"), ("show", "guiding")} <= set(
        commands
    )
    for path, parser in commands.items():
        for action in parser._actions:
            if not action.option_strings or action.dest == "help":
                continue
            text = action.help or ""
            assert "default" in text, (path, action.option_strings, text)
    cap = commands[("reproduce", "capture")]
    helps = {a.option_strings[0]: a.help for a in cap._actions if a.option_strings}
    assert "--set task.sigma2=0.0225 --set learner.alpha=0.08,0" in helps["--set"]
    assert "one value per layer" in helps["--set"]
    assert "comma-separated with no spaces: --sweep task.sigma2=0.15,0.0225" in helps["--sweep"]
    assert "--sweep 'learner.alpha=0.08;0.04' sweeps both layers" in helps["--sweep"]
    assert "'learner.alpha=0.08,0;0,0.08' per-layer pairs" in helps["--sweep"]


def test_capture_help_ends_with_complete_examples(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["reproduce", "capture", "--help"])
    assert exit_.value.code == 0
    text = capsys.readouterr().out
    tail = text[text.index("examples:") :].splitlines()[1:]
    assert len(tail) >= 4 and all(
        line.strip().startswith("jaxattn reproduce capture") for line in tail
    )
    # every example parses (into its own folder) as the CLI would run it
    for line in tail:
        argv = line.split("#")[0].split()[1:]
        argv = [a.strip("'") for a in argv]
        args = _parser().parse_args(argv)
        assert args.command == "reproduce" and args.experiment == "capture"


# (argv after `reproduce capture --no-progress --out DIR`, message fragment)
SLIPS = [
    (
        ["--sweep", "task.sigma2=0.1", "0.2"],
        "unrecognized arguments: 0.2; --sweep takes one word FIELD=V1,V2,..., values "
        "comma-separated with no spaces: --sweep task.sigma2=0.1,0.2",
    ),
    (["--sweep", "task.sigma2=0.1,", "0.2", "0.3"], "--sweep task.sigma2=0.1,0.2,0.3"),
    (["--sweep", "task.sigma2", "0.1,0.2"], ": --sweep task.sigma2=0.1,0.2"),
    (
        ["--set", "task.sigma2", "0.1"],
        "unrecognized arguments: 0.1; --set takes one word FIELD=VALUE, list values "
        "comma-separated with no spaces: --set task.sigma2=0.1",
    ),
    (["--set", "task.sigma2", "=", "0.1"], ": --set task.sigma2=0.1"),
    (["--set=learner.alpha=0.08,", "0"], ": --set learner.alpha=0.08,0"),
    (
        ["--sweep", "learner.alpha=0.05,0.08"],
        "learner.alpha = '0.05,0.08': ambiguous for a per-layer field: separate sweep values "
        "with ';' and layers with ',' (quote it): 'learner.alpha=0.05;0.08' sweeps every layer "
        "together, --set learner.alpha=0.05,0.08 sets one value per layer",
    ),
    (["--sweep", "learner.lam=1,0"], "learner.lam = '1,0': ambiguous for a per-layer field"),
    (["--trials", "10", "20"], "unrecognized arguments: 20"),  # no --set/--sweep: no hint
]


@pytest.mark.parametrize("argv,fragment", SLIPS, ids=[" ".join(s[0]) for s in SLIPS])
def test_common_slips_say_how_to_fix_them(tmp_path, capsys, argv, fragment):
    assert main(R + [str(tmp_path / "out")] + argv) == 2
    err = capsys.readouterr().err
    assert fragment in err, err
    assert err.count("\n") == 1 and "Traceback" not in err
    if not any(a.startswith(("--set", "--sweep")) for a in argv):
        assert "takes one word" not in err
    assert not (tmp_path / "out").exists()


def test_per_layer_sweeps_with_semicolons_are_unambiguous():
    cfg = C.CaptureExperiment()
    assert C.parse_sweep(cfg, "learner.alpha=0.05;0.08") == (
        "learner.alpha",
        [(0.05, 0.05), (0.08, 0.08)],
    )
    assert C.parse_sweep(cfg, "learner.alpha=0.08,0;0,0.08") == (
        "learner.alpha",
        [(0.08, 0.0), (0.0, 0.08)],
    )
    assert C.parse_sweep(cfg, "learner.alpha=0.05") == ("learner.alpha", [(0.05, 0.05)])
    assert C.parse_sweep(cfg, "task.sigma2=0.1,0.2") == ("task.sigma2", [0.1, 0.2])


def test_resume_of_a_missing_or_empty_folder(tmp_path, capsys):
    assert main(["reproduce", "capture", "--resume", str(tmp_path / "gone")]) == 2
    err = capsys.readouterr().err
    assert f"{tmp_path / 'gone'}: no such folder; --resume takes the --out folder" in err
    assert err.count("\n") == 1
    (tmp_path / "empty").mkdir()
    assert main(["reproduce", "guiding", "--resume", str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err
    assert (
        "empty: nothing to resume (no config.json or checkpoints/train_state): not a run's" in err
    )
    assert not (tmp_path / "gone").exists() and not any((tmp_path / "empty").iterdir())


def test_final_success_standard_error_by_hand():
    # 3 sets, 1 run, 10 trials: the last 10 % is the last trial, 1, 0, 1 in the three sets
    success = np.zeros((3, 1, 10), bool)
    success[[0, 2], 0, -1] = True
    m = success_metrics(success, ["a"], window=5)
    assert m["final_success"]["a"] == pytest.approx(2 / 3)
    # std (ddof 1) of (1, 0, 1) is sqrt(1/3); / sqrt(3) -> 1/3
    assert m["final_success_se"]["a"] == pytest.approx(1 / 3)
    assert success_metrics(success[:1], ["a"], window=5)["final_success_se"]["a"] is None


def _float_reference(success, window):
    """The metrics as plain float64 NumPy, every run at once (the code before the exact-sum
    path): the cumulative-sum moving average with its expanding start, means and stds."""
    x = np.asarray(success, np.float64)
    c = np.cumsum(x, axis=-1)
    n, w = x.shape[-1], min(window, x.shape[-1])
    ma = np.empty_like(c)
    ma[..., :w] = c[..., :w] / np.arange(1, w + 1)
    ma[..., w:] = (c[..., w:] - c[..., : n - w]) / w
    last = -(-n // 10)
    return x.mean(axis=0), ma.std(axis=0), x[..., -last:].mean(axis=-1).mean(axis=0), ma


@pytest.mark.parametrize("shape,window", [((7, 3, 400), 50), ((2, 2, 9), 20), ((40, 1, 1000), 1)])
def test_success_metrics_on_exact_sums_equal_float64_bit_for_bit(shape, window):
    """Successes are summed as integers, one run at a time; the floats must be exactly those
    of float64 arithmetic on the whole array (the README's numbers do not move)."""
    success = np.random.default_rng(sum(shape)).random(shape) < 0.3
    rate, std, final, ma = _float_reference(success, window)
    assert np.array_equal(moving_average(success, window), ma)
    assert np.array_equal(moving_average(success.astype(np.float64), window), ma)
    m = success_metrics(success, [f"r{i}" for i in range(shape[1])], window)
    for i in range(shape[1]):
        assert m["success_rate"][f"r{i}"] == rate[i].tolist()
        assert m["success_std"][f"r{i}"] == std[i].tolist()
        assert m["final_success"][f"r{i}"] == float(final[i])


def test_summary_table_format():
    rows = [
        {"value": v, "name": n, "final_success": f, "se": se, "sets": 3, "trials": 300}
        for v, n, f, se in [
            ("0.15", "sarsa1", 0.1, 0.0123),
            ("0.15", "proposed", 0.25, None),
            ("0.0225", "sarsa1", 0.3, 0.02),
            ("0.0225", "proposed", 0.35, 0.01),
        ]
    ]
    assert format_summary(rows, "task.sigma2").splitlines() == [
        "final success (mean over 3 sets of the last 10 % of 300 trials, ± standard error "
        "across sets):",
        "            task.sigma2=0.15  task.sigma2=0.0225",
        "  sarsa1    0.100 ± 0.012     0.300 ± 0.020",
        "  proposed  0.250             0.350 ± 0.010",
    ]
    one = [dict(r, value="") for r in rows[:2]]
    assert format_summary(one).splitlines()[1:] == [
        "            final success",
        "  sarsa1    0.100 ± 0.012",
        "  proposed  0.250",
    ]


def _files(folder: Path) -> dict:
    """Every file of a run folder but its lock (``.jaxattn-run``): bytes, mtime and mode."""
    return {
        p.relative_to(folder): (p.read_bytes(), p.stat().st_mtime_ns, p.stat().st_mode)
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name != ".jaxattn-run"
    }


def test_sweep_summary_permissions_and_a_complete_resume(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(R + [str(out), *SMALL, "--sweep", "task.sigma2=0.15,0.0225"]) == 0
    printed = capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    assert summary["task"] == "capture" and summary["field"] == "task.sigma2"
    rows = summary["rows"]
    assert [(r["value"], r["name"]) for r in rows[:2]] == [("0.15", "sarsa1"), ("0.15", "sarsa2")]
    for value in ("0.15", "0.0225"):
        m = json.loads((out / f"task.sigma2={value}" / "metrics.json").read_text())
        got = {r["name"]: (r["final_success"], r["se"]) for r in rows if r["value"] == value}
        want = {n: (m["final_success"][n], m["final_success_se"][n]) for n in m["final_success"]}
        assert got == want and len(got) == 5
    # the command's last words: the table of summary.json, then the folder
    assert printed == format_summary(rows, "task.sigma2") + f"\nwrote {out}\n"

    # JSON files get the figures' permissions (0o666 less the umask), not 0o600
    umask = os.umask(0)
    os.umask(umask)
    modes = {p.name: p.stat().st_mode & 0o777 for p in out.rglob("*") if p.is_file()}
    for name in ("metrics.json", "dominance.json", "summary.json", "config.json", "fig3.png"):
        assert modes[name] == 0o666 & ~umask, (name, oct(modes[name]))
    assert modes["fig3.png"] == modes["sweep.png"] == modes["metrics.json"]

    # --resume of the finished run: it says so, prints the table, and changes no file (but the
    # lock's, which names who held the folder last)
    before = _files(out)
    time.sleep(0.01)
    assert main(["reproduce", "capture", "--no-progress", "--resume", str(out)]) == 0
    said = capsys.readouterr().out
    assert said.startswith(f"{out}: the run is complete (at 300 of 300); nothing to resume\n")
    assert format_summary(rows, "task.sigma2") in said
    assert _files(out) == before


@pytest.mark.timeout(300)
def test_killed_before_the_first_save_resumes_from_trial_0(tmp_path):
    """SIGKILL right after the run wrote config.json (while it compiles): --resume restarts it
    from trial 0 with the config it was started with, and ends as an uninterrupted run."""
    args = [*SMALL, "--set", "task.sigma2=0.0225", "--set", "learner.epsilon=0.05"]
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "jaxattn.app.cli", "reproduce", "capture", "--no-progress"]
    proc = subprocess.Popen(cmd + ["--out", str(out)] + args, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while not (out / "config.json").exists() and proc.poll() is None:
        assert time.monotonic() < deadline
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (out / "checkpoints" / "train_state").exists(), "killed too late"
    saved = json.loads((out / "config.json").read_text())["identity"]
    assert saved["config"]["learner"]["epsilon"] == 0.05
    # no flags but --resume: the config comes from config.json
    resumed = subprocess.run(cmd + ["--resume", str(out)], capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    assert main(R + [str(tmp_path / "whole")] + args) == 0
    a = json.loads((out / "metrics.json").read_text())
    b = json.loads((tmp_path / "whole" / "metrics.json").read_text())
    assert a["timing"]["resumed_from_trial"] == 0
    a.pop("timing"), b.pop("timing")
    assert a == b
    # a resume that changes the config is refused, also before the first save
    (tmp_path / "k2").mkdir()
    write_identity(tmp_path / "k2", saved)
    assert main(["reproduce", "capture", "--resume", str(tmp_path / "k2"), "--trials", "7"]) == 2


def _examples():
    from jaxattn.app import experiment

    for name in experiment.names():
        exp = experiment.get(name)
        for line in exp.examples:
            yield name, line


CHEAP = {"capture": ["--sets", "2", "--trials", "20"], "depth": ["--sets", "2", "--trials", "20"]}


@pytest.mark.parametrize(("name", "line"), list(_examples()), ids=lambda x: str(x)[:60])
def test_every_help_example_parses_and_the_cheap_ones_run(name, line, tmp_path, capsys):
    """Each example of each `--help` epilog is a command the parser takes as written (quotes
    and comments as a shell reads them); those of the quick experiments run at a tiny size."""
    import shlex

    argv = shlex.split(line, comments=True)
    assert argv[:3] == ["jaxattn", "reproduce", name]
    args = _parser().parse_args(argv[1:])
    assert args.experiment == name
    if name not in CHEAP or "--resume" in argv:
        return
    out = ["--out", str(tmp_path / "out")]  # the last --out wins: nothing lands in results/
    assert main(argv[1:] + CHEAP[name] + out + ["--no-progress"]) == 0, capsys.readouterr().err


def test_every_set_example_in_the_help_is_accepted():
    """The `--set` example of each experiment's help applies to its own defaults."""
    import shlex

    from jaxattn.app import experiment

    for name in experiment.names():
        exp = experiment.get(name)
        words = shlex.split(exp.set_example)
        assignments = [w for w in words if w != "--set"]
        assert len(assignments) == words.count("--set") >= 1, name
        exp.prepare(C.apply_sets(exp.config(), assignments))
        assert exp.set_example in next(
            a.help for a in _subparsers_of(name)._actions if "--set" in a.option_strings
        )


def _subparsers_of(name):
    return dict(_subparsers(_parser()))[("reproduce", name)]


def test_the_command_line_is_built_without_importing_jax():
    """Every experiment module declares its EXPERIMENT without importing JAX (its heavy imports
    sit in its functions), so `jaxattn ... --help` and a bad flag answer at once."""
    code = (
        "import sys\nfrom jaxattn.app.cli import _parser\n_parser()\n"
        "print(sorted(m for m in ('jax', 'matplotlib', 'orbax') if m in sys.modules))"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert run.stdout.strip() == "[]"

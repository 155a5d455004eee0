"""A run folder one can trust: only a run's folder is cleared or continued, one writer at a
time, every file covered by the manifest written last, and a resume that repairs damage from
the newest state that verifies, or says why it cannot in one line."""

import json
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from jaxattn.app.cli import main
from jaxattn.files import checkpoint as ckpt
from jaxattn.files import run_folder

CLI = [sys.executable, "-m", "jaxattn.app.cli", "reproduce", "capture", "--no-progress"]
# 2 sets x 400 trials, a train state every 100 trials, snapshots at 100 and 400
SMALL = ["--sets", "2", "--trials", "400", "--set", "run.chunk=50", "--set",
         "checkpoint.every=100", "--set", "checkpoint.trials=100,400"]  # fmt: skip
RESUME = ["reproduce", "capture", "--no-progress", "--resume"]
# the soak's run: one set x 200 trials, a train state every 40, snapshots at 40 and 200
SOAK = ["--sets", "1", "--trials", "200", "--set", "run.chunk=20", "--set", "checkpoint.every=40",
        "--set", "checkpoint.trials=40,200"]  # fmt: skip
SOAK_SNAPSHOTS = (40, 200)


def _run(out: Path, *extra) -> int:
    return main(["reproduce", "capture", "--no-progress", "--out", str(out), *SMALL, *extra])


def _numbers(out: Path, snapshots=(100, 400)) -> dict:
    """What a run computed: metrics.json without its timing, summary.json, every snapshot's
    tables (bytes)."""
    metrics = json.loads((out / "metrics.json").read_text())
    metrics.pop("timing")
    snaps = {}
    for trial in snapshots:
        loaded = ckpt.load(out / "checkpoints" / f"trial_{trial:09d}")
        snaps[trial] = {
            (name, layer): a.tobytes()
            for name, layers in loaded.tables.items()
            for layer, a in layers.items()
        }
    return {"metrics": metrics, "summary": json.loads((out / "summary.json").read_text()),
            "snapshots": snaps}  # fmt: skip


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished run, its numbers, and a finished run of another config (for swapped files)."""
    root = tmp_path_factory.mktemp("finished")
    assert _run(root / "run") == 0
    assert _run(root / "other", "--set", "task.sigma2=0.0225") == 0
    return root / "run", _numbers(root / "run"), root / "other"


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, symlinks=True)
    return dst


def _one_line(err: str) -> None:
    assert err.count("\n") == 1 and "Traceback" not in err, err


# -- only a run's folder -------------------------------------------------------------------------


def test_force_and_resume_touch_only_a_run_folder(tmp_path, capsys, monkeypatch):
    sbx = tmp_path / "sbx"
    (sbx / "inner").mkdir(parents=True)
    (sbx / "precious.txt").write_text("mine")
    monkeypatch.chdir(sbx / "inner")
    assert _run(Path(".."), "--force") == 2
    err = capsys.readouterr().err
    assert "..: not a run's folder (no .jaxattn-run or config.json); --force clears only" in err
    _one_line(err)
    assert main([*RESUME, ".."]) == 2
    err = capsys.readouterr().err
    assert "..: nothing to resume" in err
    _one_line(err)
    assert (sbx / "precious.txt").read_text() == "mine" and (sbx / "inner").is_dir()
    assert sorted(p.name for p in sbx.iterdir()) == ["inner", "precious.txt"]


def test_bad_out_folders_are_one_line_with_exit_2(tmp_path, capsys, monkeypatch):
    (tmp_path / "file").write_text("x")
    cases = [
        (tmp_path / "file", "file: exists and is not a folder; choose another --out"),
        (Path("/proc/nope/x"), "/proc/nope/x: cannot create the folder ("),
    ]
    for out, fragment in cases:
        assert _run(out) == 2
        err = capsys.readouterr().err
        assert fragment in err, err
        _one_line(err)
    assert main([*RESUME, str(tmp_path / "file")]) == 2
    err = capsys.readouterr().err
    assert "file: is a file, not a folder; --resume takes the --out folder" in err
    # `ghost/../x` is the folder x: no empty ghost/ is left behind
    monkeypatch.chdir(tmp_path)
    assert main(["reproduce", "capture", "--no-progress", "--out", "ghost/../x", "--sets", "1",
                 "--trials", "10"]) == 0  # fmt: skip
    assert not (tmp_path / "ghost").exists() and (tmp_path / "x" / "manifest.json").is_file()


# -- one writer ----------------------------------------------------------------------------------

HOLD = """
import sys, time
from jaxattn.files import run_folder
run_folder.take(sys.argv[1])
print("held", flush=True)
time.sleep(600)
"""


def test_a_second_writer_is_refused_and_a_dead_holders_lock_is_not(finished, tmp_path, capsys):
    run, numbers, _ = finished
    out = _copy(run, tmp_path / "busy")
    (out / "summary.json").unlink()  # a run still going
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(out)], stdout=subprocess.PIPE,
                              text=True)  # fmt: skip
    try:
        assert holder.stdout.readline() == "held\n"
        for argv in ([*RESUME, str(out)], ["reproduce", "capture", "--out", str(out), "--force"],
                     ["reproduce", "capture", "--out", str(out)]):  # fmt: skip
            before = sorted(p.relative_to(out) for p in out.rglob("*"))
            assert main(argv) == 2
            err = capsys.readouterr().err
            if "--force" in argv or "--resume" in argv:
                assert f"in use by the run of pid {holder.pid} on host " in err, err
            else:
                assert "exists and is not empty" in err
            _one_line(err)
            assert sorted(p.relative_to(out) for p in out.rglob("*")) == before
    finally:
        holder.kill()
        holder.wait()
    assert main([*RESUME, str(out)]) == 0  # the lock died with its holder
    assert _numbers(out) == numbers


# -- every file covered --------------------------------------------------------------------------


def _damage(path: Path, how: str, other: Path) -> None:
    """Damage the file ``path``: ``delete``, ``truncate``, ``flip`` a byte, or ``swap`` in
    ``other`` (another run's file of the same name)."""
    data = path.read_bytes()
    if how == "delete":
        path.unlink()
    elif how == "truncate":
        path.write_bytes(data[: len(data) // 2])
    elif how == "flip":
        raw = bytearray(data or b"\0")
        raw[len(raw) // 2] ^= 0x01
        path.write_bytes(bytes(raw))
    else:
        shutil.copyfile(other, path)


def test_every_file_of_a_finished_run_is_covered(finished, tmp_path):
    """Each file of a finished run, damaged each way, is seen: by the manifest (so the run is
    not "complete"), and by the checkpoint it belongs to (so its arrays are not read)."""
    run, _, other = finished
    files = sorted(p.relative_to(run) for p in run.rglob("*") if p.is_file())
    files = [f for f in files if f.name != run_folder.MARKER]
    assert run_folder.damage(run) is None
    assert {"metrics.json", "summary.json", "config.json", "fig3.png", "fig4.png", "policy.png",
            "dominance.json", "manifest.json"} <= {str(f) for f in files}  # fmt: skip
    seen = 0
    for name in files:
        ways = ["delete", "truncate", "flip"]
        theirs = other / name
        if theirs.is_file() and theirs.read_bytes() != (run / name).read_bytes():
            ways.append("swap")
        for how in ways:
            out = _copy(run, tmp_path / "copy")
            _damage(out / name, how, theirs)
            assert run_folder.damage(out) is not None, (name, how)
            if name.parts[0] == "checkpoints" and len(name.parts) > 2:
                with pytest.raises(ckpt.CheckpointError):
                    ckpt.load(out / name.parts[0] / name.parts[1])
            shutil.rmtree(out)
            seen += 1
    assert seen > 3 * len(files) > 100


@pytest.mark.parametrize(
    "damage",
    [
        "rm metrics.json",
        "truncate summary.json",
        "flip fig3.png",
        "rm checkpoints/trial_000000400",
        "edit trial checkpoints/train_state/meta/metadata",
        "swap config.json",
        "rm config.json",
    ],
)
def test_a_damaged_finished_run_is_repaired_to_the_same_numbers(finished, tmp_path, capsys,
                                                                damage):  # fmt: skip
    run, numbers, other = finished
    out = _copy(run, tmp_path / "run")
    verb, *rest = damage.split()
    target = out / rest[-1]
    if verb == "rm":
        shutil.rmtree(target) if target.is_dir() else target.unlink()
    elif verb == "truncate":
        target.write_bytes(target.read_bytes()[:10])
    elif verb == "flip":
        raw = bytearray(target.read_bytes())
        raw[len(raw) // 2] ^= 0x20
        target.write_bytes(bytes(raw))
    elif verb == "edit":  # the resume-steering edit: another trial in the meta
        text = target.read_text()
        assert '"trial": 400' in text
        target.write_text(text.replace('"trial": 400', '"trial": 300'))
    elif verb == "swap":
        shutil.copyfile(other / rest[-1], target)
    code = main([*RESUME, str(out)])
    err = capsys.readouterr().err
    if damage == "swap config.json":  # another config's identity: refused, nothing changed
        assert code == 2, err
        assert "its train state was written by another config than config.json says (" in err
        _one_line(err)
        return
    assert code == 0, err
    assert "Traceback" not in err
    assert all(line.startswith("note: ") for line in err.splitlines()), err
    assert run_folder.damage(out) is None
    assert _numbers(out) == numbers
    assert main([*RESUME, str(out)]) == 0  # and now it is complete
    assert "the run is complete (at 400 of 400)" in capsys.readouterr().out


# -- recovery of an interrupted run --------------------------------------------------------------


def _interrupted(run: Path, out: Path) -> Path:
    """A copy of ``run`` as if killed after its last train state: outputs not yet written."""
    out = _copy(run, out)
    for name in ("manifest.json", "summary.json", "metrics.json", "fig3.png"):
        (out / name).unlink()
    return out


def test_recovery_uses_the_newest_state_that_verifies(finished, tmp_path, capsys):
    run, numbers, other = finished
    state = Path("checkpoints/train_state")
    previous = Path("checkpoints/train_state.previous")
    assert ckpt.read_meta(run / previous)["trial"] == 300
    cases = {  # damage -> the trial the resume starts from
        "newest missing": (lambda o: shutil.rmtree(o / state), 300),
        "newest another config's": (
            lambda o: (shutil.rmtree(o / state), shutil.copytree(other / state, o / state)),
            300,
        ),
        "newest a file": (lambda o: (shutil.rmtree(o / state), (o / state).write_text("x")), 300),
        "both missing": (lambda o: (shutil.rmtree(o / state), shutil.rmtree(o / previous)), 0),
        "a snapshot the newest needs": (
            lambda o: shutil.rmtree(o / "checkpoints" / "trial_000000400"),
            300,
        ),
        "the early snapshot": (lambda o: shutil.rmtree(o / "checkpoints" / "trial_000000100"), 0),
    }
    for i, (case, (damage, start)) in enumerate(cases.items()):
        out = _interrupted(run, tmp_path / str(i))
        damage(out)
        (out / ".metrics.json.0123abcd.tmp").write_text("{")  # a killed write's leftover
        assert main([*RESUME, str(out)]) == 0, case
        err = capsys.readouterr().err
        assert f"from trial {start}" in err or case == "both missing", (case, err)
        assert "removed .metrics.json.0123abcd.tmp" in err
        assert not (out / ".metrics.json.0123abcd.tmp").exists()
        assert _numbers(out) == numbers, case
        metrics = json.loads((out / "metrics.json").read_text())
        assert metrics["timing"]["resumed_from_trial"] == start, case
        # never a folder that every later resume refuses
        assert main([*RESUME, str(out)]) == 0, case
        assert "the run is complete" in capsys.readouterr().out


# -- killed at random moments --------------------------------------------------------------------


@pytest.mark.timeout(500)
def test_soak_killed_at_random_moments_then_resumed_equals_uninterrupted(tmp_path):
    """Runs killed (SIGKILL) at 30 seeded random moments, each resumed after, over their
    checkpoint, snapshot, figure and record writes, end with the numbers of the run that was
    never stopped; a run that finished between kills is checked and started again."""
    out = tmp_path / "soak"
    fresh = CLI + ["--out", str(out), *SOAK]
    t0 = time.monotonic()
    subprocess.run(fresh, check=True, capture_output=True)
    whole_s = time.monotonic() - t0
    numbers = _numbers(out, SOAK_SNAPSHOTS)
    shutil.rmtree(out)
    rng = random.Random(20261225)
    kills = 0
    for _ in range(80):
        if (out / run_folder.MANIFEST).exists():  # finished between kills: check, then again
            assert _numbers(out, SOAK_SNAPSHOTS) == numbers and run_folder.damage(out) is None
            shutil.rmtree(out)
        cmd = CLI + ["--resume", str(out)] if (out / "config.json").exists() else fresh
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            proc.wait(timeout=rng.uniform(0.2, whole_s))
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGKILL)
            kills += 1
        _, err = proc.communicate()
        assert b"Traceback" not in err, err.decode()
        assert proc.returncode in (0, -signal.SIGKILL), err.decode()
        if kills == 30:
            break
    assert kills == 30
    resumed = subprocess.run(CLI + ["--resume", str(out)], capture_output=True, text=True)
    assert resumed.returncode == 0 and "Traceback" not in resumed.stderr, resumed.stderr
    assert _numbers(out, SOAK_SNAPSHOTS) == numbers
    assert run_folder.damage(out) is None


def test_sigterm_is_one_line_and_resumable(finished, tmp_path):
    """SIGTERM, as soon as the run has taken its folder: one line, exit 143, and a resume ends
    with the numbers of a run never stopped."""
    _, numbers, _ = finished
    out = tmp_path / "term"
    proc = subprocess.Popen(CLI + ["--out", str(out), *SMALL], stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not (out / "config.json").exists() and time.monotonic() < deadline:
        time.sleep(0.005)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate()
    assert proc.returncode == 143, err
    assert err == f"terminated (SIGTERM); continue with: jaxattn reproduce capture --resume {out}\n"
    assert not (out / "manifest.json").exists()
    assert main([*RESUME, str(out)]) == 0
    assert _numbers(out) == numbers


def test_a_sigterm_python_had_to_drop_is_sent_again(monkeypatch):
    """SIGTERM's exception raised inside a gc callback (jax's) is dropped by Python: the
    command's unraisable hook sends the signal again, so that it stops the run at its next
    step; other dropped exceptions go to the hook before it."""
    from types import SimpleNamespace

    from jaxattn.app import cli

    got, passed = [], []
    before = signal.signal(signal.SIGTERM, lambda *a: got.append("TERM"))
    try:
        hook = cli._interrupts_not_lost(passed.append)
        hook(SimpleNamespace(exc_value=cli.Terminated()))
        time.sleep(0.05)
        other = SimpleNamespace(exc_value=ValueError("x"))
        hook(other)
    finally:
        signal.signal(signal.SIGTERM, before)
    assert got == ["TERM"] and passed == [other]

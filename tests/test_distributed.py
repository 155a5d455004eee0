"""One run across processes (jax.distributed, README "Several processes"), on this CPU.

The processes are spawned once for the module, in two rounds of concurrent runs of a tiny
capture sweep (4 sets x 60 trials x 2 sweep values, chunks of 20, a train state every 20):

1. a single process with 2 CPU devices (the reference); two processes of 1 device each; two
   processes of 1 device each that kill themselves (SIGKILL, every process) right after the
   train state of trial 40 is saved; a process whose coordinator never answers.
2. the killed pair resumed by both processes; a single process trying to resume a copy of the
   pair's train state (another process count); a pair whose process 1 dies after trial 40;
   the first pair again without --force (process 0 refuses the existing folder).

Each spawned process is a full JAX start (about 10 s on 2 cores).
"""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from jaxattn.files import checkpoint as ckpt

ROOT = Path(__file__).resolve().parents[1]
# its sitecustomize kills a process after a given train-state save (JAXATTN_TEST_CRASH_AFTER_TRIAL)
CRASH_HOOK = ROOT / "tests" / "crash_hook"
RUN = [
    "reproduce", "capture", "--sets", "4", "--trials", "60",
    "--sweep", "task.sigma2=0.15,0.0225",
    "--set", "run.chunk=20", "--set", "checkpoint.every=20", "--set", "checkpoint.trials=20,60",
    "--no-progress",
]  # fmt: skip
CRASH_TRIAL = 40
NEVER_TIMEOUT_S = 3  # the coordinator-never-answers process's join timeout
NEVER_BOUND_S = 90  # its whole life: a JAX start on a loaded 2-core machine, plus the timeout
WAIT_S = 600


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


SPAWNED: list[subprocess.Popen] = []


def _spawn(args, **extra):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), str(CRASH_HOOK)]))
    env.update({"JAXATTN_INIT_TIMEOUT_S": "120", "JAXATTN_HEARTBEAT_TIMEOUT_S": "20", **extra})
    env.pop("XLA_FLAGS", None)
    p = subprocess.Popen(
        [sys.executable, "-m", "jaxattn.app.cli", *args],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    SPAWNED.append(p)
    return p


def _pair(outs, args=RUN, **env):
    """Two processes of one CPU device each; process i gets ``--out``/``--resume`` ``outs[i]``."""
    port = _free_port()
    flag = "--resume" if args is not RUN else "--out"
    return [
        _spawn(
            [*args, flag, str(out), "--cpu-devices", "1", "--coordinator", f"127.0.0.1:{port}"]
            + ["--num-processes", "2", "--process-id", str(i)],
            **env,
        )
        for i, out in enumerate(outs)
    ]


def _finish(procs):
    """(exit code, stdout, stderr, seconds) of each process; kills the group on a timeout."""
    t0 = time.monotonic()
    done = []
    for p in procs:
        try:
            out, err = p.communicate(timeout=max(1, WAIT_S - (time.monotonic() - t0)))
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            out, err = p.communicate()
        done.append((p.returncode, out, err, time.monotonic() - t0))
    return done


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    try:
        yield _runs(tmp_path_factory.mktemp("distributed"))
    finally:  # no process outlives the module, whatever failed
        for p in SPAWNED:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()


def _runs(d: Path) -> dict:
    t0 = time.monotonic()
    single = _spawn([*RUN, "--out", str(d / "single"), "--cpu-devices", "2"])
    pair = _pair([d / "pair", d / "pair_p1"])
    crashed = _pair([d / "crash", d / "crash_p1"], JAXATTN_TEST_CRASH_AFTER_TRIAL=str(CRASH_TRIAL))
    never = _spawn(
        [*RUN, "--out", str(d / "never"), "--cpu-devices", "1"]
        + ["--coordinator", f"127.0.0.1:{_free_port()}", "--num-processes", "2"]
        + ["--process-id", "1"],
        JAXATTN_INIT_TIMEOUT_S=str(NEVER_TIMEOUT_S),
    )
    never_started = time.monotonic()
    r = {"dir": d}
    r["never"] = _finish([never])[0]
    r["never_s"] = time.monotonic() - never_started
    r["single"], *r["pair"] = _finish([single, *pair])
    r["crashed"] = _finish(crashed)
    r["crash_state"] = ckpt.read_meta(d / "crash" / "checkpoints" / "train_state")["trial"]
    r["crash_files"] = sorted(p.name for p in (d / "crash").rglob("metrics.json"))
    shutil.copytree(d / "crash", d / "crash_copy")
    other_count = _spawn(["reproduce", "capture", "--resume", str(d / "crash_copy")])
    resumed = _pair([d / "crash", d / "crash_p1"], ["reproduce", "capture", "--no-progress"])
    orphaned = _pair(
        [d / "orphan", d / "orphan_p1"], JAXATTN_TEST_CRASH_AFTER_TRIAL=f"{CRASH_TRIAL}:1"
    )
    existing = _pair([d / "pair", d / "pair_p1"])  # no --force: process 0 refuses, all stop
    r["resumed"] = _finish(resumed)
    r["existing"] = _finish(existing)
    r["other_count"] = _finish([other_count])[0]
    r["orphaned"] = _finish(orphaned)
    r["wall_s"] = time.monotonic() - t0
    return r


def _metrics(folder: Path) -> dict:
    """Every metrics.json under ``folder`` (relative path -> record without ``timing``)."""
    out = {}
    for path in sorted(folder.rglob("metrics.json")):
        m = json.loads(path.read_text())
        m.pop("timing")
        out[str(path.relative_to(folder))] = m
    return out


def _tables(folder: Path) -> dict:
    """Every checkpoint array under ``folder`` (snapshots and the newest train state; the one
    before it depends on when the run was stopped), by path."""
    out = {}
    for meta in sorted(folder.rglob("checkpoints/*/meta")):
        if meta.parent.name.endswith(".previous"):
            continue
        c = ckpt.load(meta.parent)
        for k, v in ckpt._flatten(c.arrays).items():
            out[f"{meta.parent.relative_to(folder)}/{k}"] = v
    return out


def _assert_same(a: Path, b: Path):
    ma, mb = _metrics(a), _metrics(b)
    assert len(ma) == 2 and ma == mb  # one metrics.json per sweep value
    ta, tb = _tables(a), _tables(b)
    # per sweep value: 2 snapshots x 3 learners x 2 layers; train state: 2 layers + success bits
    assert len(ta) == 2 * 2 * 3 * 2 + 3 and sorted(ta) == sorted(tb)
    for k in ta:
        assert ta[k].dtype == tb[k].dtype and np.array_equal(ta[k], tb[k]), k


def test_two_processes_equal_one_process_of_two_devices(runs):
    d = runs["dir"]
    rc, out, err, _ = runs["single"]
    assert rc == 0, err
    assert (
        json.loads((d / "single" / "task.sigma2=0.15" / "metrics.json").read_text())["timing"][
            "device"
        ]
        == "2 x cpu"
    )
    (rc0, out0, err0, _), (rc1, out1, err1, _) = runs["pair"]
    assert rc0 == 0 and rc1 == 0, err0 + err1
    # process 0 ends with the summary table and the folder; process 1 with one line
    assert out0.strip().endswith(f"wrote {d / 'pair'}") and "final success (mean" in out0
    assert out1.strip() == f"process 1 of 2: done; process 0 wrote {d / 'pair_p1'}"
    assert not (d / "pair_p1").exists()  # process 1 writes nothing
    m = json.loads((d / "pair" / "task.sigma2=0.15" / "metrics.json").read_text())
    assert m["timing"]["device"] == "2 x cpu (2 processes)"
    _assert_same(d / "single", d / "pair")


def test_killed_pair_resumes_to_the_same_result(runs):
    d = runs["dir"]
    for rc, _, err, _ in runs["crashed"]:  # the supervisor's one line for a killed process
        lines = err.strip().splitlines()
        assert rc == 2 and len(lines) == 1 and "ended by signal 9" in lines[0], err
    assert runs["crash_state"] == CRASH_TRIAL and runs["crash_files"] == []
    for rc, _, err, _ in runs["resumed"]:
        assert rc == 0, err
    assert not (d / "crash_p1").exists()
    _assert_same(d / "single", d / "crash")
    m = json.loads((d / "crash" / "task.sigma2=0.15" / "metrics.json").read_text())
    assert m["timing"]["resumed_from_trial"] == CRASH_TRIAL


def test_resume_with_another_process_count_is_refused(runs):
    rc, out, err, _ = runs["other_count"]
    assert rc == 2 and err.strip().count("\n") == 0, err
    assert "written by 2 process(es); resume it with --num-processes 2, not 1" in err
    state = runs["dir"] / "crash_copy" / "checkpoints" / "train_state"
    assert ckpt.read_meta(state)["trial"] == CRASH_TRIAL  # untouched


def test_unanswered_coordinator_exits_2_in_time_and_writes_nothing(runs):
    rc, out, err, _ = runs["never"]
    assert rc == 2 and out == "", (out, err)
    assert err.strip().count("\n") == 0 and "no answer from the coordinator" in err, err
    assert f"within {NEVER_TIMEOUT_S} s" in err
    assert runs["never_s"] < NEVER_BOUND_S
    assert not (runs["dir"] / "never").exists()


def test_a_dead_peer_stops_the_other_process_in_time(runs):
    d = runs["dir"]
    (rc0, out0, err0, s0), (rc1, _, err1, _) = runs["orphaned"]
    assert rc1 == 2 and "process 1 of 2: ended by signal 9" in err1, err1
    lines = err0.strip().splitlines()
    assert rc0 == 2 and len(lines) == 1 and out0 == "", (out0, err0)
    assert lines[0].startswith("error: process 0 of 2: lost a peer process"), err0
    # nothing written after the failure: the train state of trial 40 stays, no metrics
    assert ckpt.read_meta(d / "orphan" / "checkpoints" / "train_state")["trial"] == CRASH_TRIAL
    assert not list((d / "orphan").rglob("metrics.json")) and not (d / "orphan_p1").exists()


def test_an_error_of_process_0_stops_every_process(runs):
    d = runs["dir"]
    (rc0, _, err0, _), (rc1, _, err1, _) = runs["existing"]
    line = (
        f"error: {d / 'pair'} exists and is not empty: pass --force (from Python: force=True) "
        f"to overwrite it, or --resume {d / 'pair'} (resume=True) to continue it"
    )
    assert rc0 == 2 and err0.strip() == line, err0
    assert rc1 == 2 and err1.strip() == err0.strip().replace("error: ", "error: process 0: ")
    assert not (d / "pair_p1").exists()

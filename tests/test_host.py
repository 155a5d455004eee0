"""One x86-64 instruction set for XLA's CPU code (jaxattn.trainer.host): set on import, kept
when a user names one, recorded in every run's files; the capture task's numbers do not depend
on it."""

import json
import os
import subprocess
import sys

from test_reliability import GOLDEN

from jaxattn.app.cli import main
from jaxattn.trainer import host


def test_the_instruction_set_is_capped_on_x86_64_only(monkeypatch):
    monkeypatch.setattr(host.platform, "machine", lambda: "x86_64")
    assert host.with_cpu_isa("") == "--xla_cpu_max_isa=AVX2"
    assert host.with_cpu_isa("--a=1") == "--a=1 --xla_cpu_max_isa=AVX2"
    assert host.with_cpu_isa("--xla_cpu_max_isa=SSE4_2") == "--xla_cpu_max_isa=SSE4_2"
    monkeypatch.setattr(host.platform, "machine", lambda: "aarch64")
    assert host.with_cpu_isa("--a=1") == "--a=1"
    monkeypatch.setenv("XLA_FLAGS", "--a=1 --xla_cpu_max_isa=AVX")
    assert host.cpu_isa() == "AVX"
    monkeypatch.setenv("XLA_FLAGS", "--a=1")
    assert host.cpu_isa() == "host"


def test_import_sets_it_and_a_run_records_it(tmp_path, capsys):
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    code = "import os, jaxattn; print(os.environ.get('XLA_FLAGS', ''))"
    flags = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    want = "--xla_cpu_max_isa=AVX2" if host.is_x86_64() else ""
    assert flags.stdout.strip() == want
    out = tmp_path / "run"
    argv = ["reproduce", "capture", "--no-progress", "--sets", "2", "--trials", "20"]
    assert main(argv + ["--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["versions"]["cpu_isa"] == host.cpu_isa() == (want.partition("=")[2] or "host")


GOLDEN_RUN = """
import hashlib
from jaxattn.app import config as C
from jaxattn.app.runs import train_capture
cfg = C.CaptureExperiment(run=C.RunConfig(sets=2, trials=50, seed=0),
                          checkpoint=C.CheckpointConfig(trials=(50,)))
r = train_capture(cfg)
print(hashlib.sha256(b"".join(t.tobytes() for t in r.tables)).hexdigest())
"""


def test_the_capture_golden_checksum_does_not_depend_on_the_instruction_set():
    """The capture task's numbers are the same compiled for SSE4.2 as for AVX2 (the guiding
    arena's are not: its physics amplifies the last bits; docs/design.md)."""
    if not host.is_x86_64():
        return
    env = dict(os.environ, XLA_FLAGS="--xla_cpu_max_isa=SSE4_2")
    run = subprocess.run([sys.executable, "-c", GOLDEN_RUN], env=env, capture_output=True,
                         text=True, check=True)  # fmt: skip
    assert run.stdout.strip() == GOLDEN

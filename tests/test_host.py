"""One x86-64 instruction set for XLA's CPU code (jaxattn.trainer.host): set on import, kept
when a user names one, recorded in every run's files as what XLA really compiled for (a cap
that came after JAX's backend started is recorded and warned about as not applied); the capture
task's numbers do not depend on it."""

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


RECORDED = """
import sys, warnings
import jax
if sys.argv[1] == "started":
    jax.devices()  # the backend starts, with the XLA_FLAGS of this moment
import jaxattn
from jaxattn.files.outputs import versions
jax.devices()
print(versions()["cpu_isa"])
"""


def _recorded(when: str, flags: str | None = None) -> tuple[str, list[str]]:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    if flags is not None:
        env["XLA_FLAGS"] = flags
    run = subprocess.run([sys.executable, "-c", RECORDED, when], env=env, capture_output=True,
                         text=True, check=True)  # fmt: skip
    return run.stdout.strip(), [line for line in run.stderr.splitlines() if "cap" in line]


def test_a_cap_that_came_after_the_backend_started_is_recorded_as_not_applied():
    """XLA reads XLA_FLAGS once, when JAX's backend starts: a process that ran jax before
    ``import jaxattn`` compiles for the host, and its records say so (one warning line); jax
    imported but not started still takes the cap; a user's own cap from the start is kept."""
    if not host.is_x86_64():
        assert _recorded("started") == ("host", [])
        return
    isa, warned = _recorded("started")
    assert isa == "host (AVX2 cap not applied: JAX started before jaxattn)"
    assert len(warned) == 1 and "RuntimeWarning: AVX2 cap not applied" in warned[0], warned
    assert _recorded("imported") == ("AVX2", [])
    assert _recorded("started", "--xla_cpu_max_isa=AVX") == ("AVX", [])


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


OPENBLAS = """
import os
import jaxattn
import scipy.linalg
from jaxattn.files.outputs import versions
from jaxattn.trainer.host import openblas_core
print(os.environ.get("OPENBLAS_CORETYPE"), openblas_core(), versions()["openblas"])
"""


def test_the_blas_kernels_are_pinned_and_recorded_and_a_users_own_win():
    """scipy's OpenBLAS, which jaxlib's CPU LAPACK calls (MJX's Cholesky), picks its kernels
    for the host when it loads: import jaxattn pins them to AVX2's on an x86-64 CPU with AVX2
    and FMA, a run records what the loaded library uses, and a user's OPENBLAS_CORETYPE wins."""
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_CORETYPE"}
    out = subprocess.run([sys.executable, "-c", OPENBLAS], env=env, capture_output=True,
                         text=True, timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stderr
    if host.is_x86_64() and {"avx2", "fma"} <= host._cpu_flags():
        assert out.stdout.split() == ["Haswell"] * 3
    own = subprocess.run([sys.executable, "-c", OPENBLAS], capture_output=True, text=True,
                         env={**env, "OPENBLAS_CORETYPE": "Sandybridge"}, timeout=120)  # fmt: skip
    assert own.returncode == 0, own.stderr
    assert own.stdout.split() == ["Sandybridge"] * 3

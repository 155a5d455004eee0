"""One run across processes and hosts: JAX's multi-controller runtime (``jax.distributed``).

Every process runs the same program on its own devices; the trainer's mesh spans the devices of
all processes (``jax.devices()``), so each process computes its own block of sets. Process 0
gathers what the files need (success curves, snapshots, train state) and alone writes them; the
others write nothing.

Joining. :func:`resolve` turns ``--coordinator HOST:PORT --num-processes N --process-id I`` (all
three, or none) into a :class:`Cluster`; with none it asks JAX's own cluster detection (SLURM,
Open MPI, Kubernetes, Cloud TPU: ``jax.distributed.initialize``'s) and stays single-process where
it finds nothing. :func:`join` calls ``jax.distributed.initialize`` with bounded timeouts; CPU
processes talk through gloo (``jax_cpu_collectives_implementation``).

Failure. JAX's runtime ends a process whose coordinator never answers, or whose peer died, with
an abort and pages of C++ log, not with a Python exception. So the CLI runs each process of a
multi-process run as a child of a small supervisor (:func:`supervise`), which keeps the
runtime's log off the terminal, and turns any such end into one line and exit code 2. Bounds:

* coordinator unreachable: ``JAXATTN_INIT_TIMEOUT_S`` (default 120 s) after the start;
* a peer dies: at its next collective when its sockets close (a crashed process on a live
  host), else about ``JAXATTN_HEARTBEAT_TIMEOUT_S`` (default 60 s) after its last heartbeat.

Both are capped at 300 s (5 minutes); the tests shorten them.

The collectives here (:func:`gather`, :func:`broadcast`, :func:`agree`, :func:`on_primary`) are
plain local calls in a single-process run.
"""

from __future__ import annotations

import os
import pickle
import re
import signal
import subprocess
import sys
import tempfile
from dataclasses import dataclass

INIT_TIMEOUT_ENV = "JAXATTN_INIT_TIMEOUT_S"
HEARTBEAT_TIMEOUT_ENV = "JAXATTN_HEARTBEAT_TIMEOUT_S"
RUNTIME_LOG_ENV = "JAXATTN_RUNTIME_LOG"  # keep the runtime's (C++) log of a child in this file
WORKER_ENV = "JAXATTN_WORKER"  # set in a supervised child: "coordinator,num_processes,process_id"
STDIO_FDS_ENV = "JAXATTN_STDIO_FDS"  # the supervisor's "stdout,stderr", for the child's Python
DEFAULT_INIT_TIMEOUT_S = 120
DEFAULT_HEARTBEAT_TIMEOUT_S = 60
SHUTDOWN_TIMEOUT_S = 300
EXIT_FAILED = 2


class DistributedError(RuntimeError):
    """A multi-process run cannot go on (bad joining arguments, a peer or coordinator lost)."""


class PeerError(RuntimeError):
    """Process 0 failed at a step the others wait for; ``kind`` is its exception's class name."""

    def __init__(self, message: str, kind: str):
        super().__init__(message)
        self.kind = kind


@dataclass(frozen=True)
class Cluster:
    coordinator: str  # HOST:PORT of process 0's coordination service
    num_processes: int
    process_id: int

    def encode(self) -> str:
        return f"{self.coordinator},{self.num_processes},{self.process_id}"

    @staticmethod
    def decode(text: str) -> Cluster:
        coordinator, n, i = text.rsplit(",", 2)
        return Cluster(coordinator, int(n), int(i))


def _timeout(env: str, default: int) -> int:
    raw = os.environ.get(env)
    if raw is None:
        return default
    if not raw.isdigit() or not 1 <= int(raw) <= 300:
        raise DistributedError(f"{env}={raw!r}: must be an integer number of seconds in 1..300")
    return int(raw)


def init_timeout_s() -> int:
    return _timeout(INIT_TIMEOUT_ENV, DEFAULT_INIT_TIMEOUT_S)


def heartbeat_timeout_s() -> int:
    return _timeout(HEARTBEAT_TIMEOUT_ENV, DEFAULT_HEARTBEAT_TIMEOUT_S)


def resolve(
    coordinator: str | None, num_processes: int | None, process_id: int | None
) -> Cluster | None:
    """The cluster of the command line, else the one JAX detects; None for a single process."""
    given = {
        "--coordinator": coordinator,
        "--num-processes": num_processes,
        "--process-id": process_id,
    }
    if all(v is None for v in given.values()):
        return _detect()
    missing = [k for k, v in given.items() if v is None]
    if missing:
        raise DistributedError(
            f"{', '.join(missing)}: missing (--coordinator, --num-processes and --process-id "
            "go together)"
        )
    if not re.fullmatch(r"[^\s:]+:\d+|\[[0-9a-fA-F:.]+\]:\d+", coordinator) or not (
        1 <= int(coordinator.rsplit(":", 1)[1]) <= 65535
    ):
        raise DistributedError(
            f"--coordinator {coordinator!r}: must be HOST:PORT with PORT in 1..65535"
        )
    if not 1 <= num_processes <= 65536:
        raise DistributedError(f"--num-processes {num_processes}: must be in 1..65536")
    if not 0 <= process_id < num_processes:
        raise DistributedError(
            f"--process-id {process_id}: must be in 0..{num_processes - 1} (--num-processes - 1)"
        )
    return None if num_processes == 1 else Cluster(coordinator, num_processes, process_id)


def _detect() -> Cluster | None:
    """JAX's own cluster detection (the one ``jax.distributed.initialize()`` runs without
    arguments): SLURM, Open MPI, Kubernetes, Cloud TPU, and ``JAX_COORDINATOR_ADDRESS``."""
    from jax._src import clusters  # jax.distributed's detector; it has no public name

    coordinator, n, i, _ = clusters.ClusterEnv.auto_detect_unset_distributed_params(
        os.environ.get("JAX_COORDINATOR_ADDRESS"), None, None, None, None, init_timeout_s()
    )
    if coordinator is None or n is None or i is None or n <= 1:
        return None
    return Cluster(coordinator, int(n), int(i))


# -- the supervisor (no jax in this process) -----------------------------------------------------


def _die_with_parent() -> None:  # in the child before exec: SIGKILL when the supervisor dies
    try:
        import ctypes

        ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG (Linux)
    except (OSError, AttributeError):
        pass


def supervise(argv: list[str], cluster: Cluster) -> int:
    """Run ``jaxattn argv`` as process ``cluster.process_id`` in a child; return its exit code,
    or print one line and return 2 where the JAX runtime ended it (abort, signal).

    The child's Python writes to this process's stdout and stderr (progress, results, errors);
    its file descriptors 1 and 2, where the runtime's C++ code (gloo, the coordination service)
    prints and logs, go to a temporary file (or to ``$JAXATTN_RUNTIME_LOG``) that is read here
    to name the cause.
    """
    keep = os.environ.get(RUNTIME_LOG_ENV)
    log = open(keep, "w+b") if keep else tempfile.TemporaryFile()  # noqa: SIM115
    fds = (os.dup(1), os.dup(2))
    env = dict(os.environ, **{WORKER_ENV: cluster.encode(), STDIO_FDS_ENV: f"{fds[0]},{fds[1]}"})
    try:
        child = subprocess.Popen(
            [sys.executable, "-m", "jaxattn.app.cli", *argv],
            env=env,
            stdout=log,
            stderr=log,
            pass_fds=fds,
            preexec_fn=_die_with_parent,
        )
        try:
            rc = child.wait()
        except KeyboardInterrupt:  # the child got the terminal's SIGINT too, and says so
            child.send_signal(signal.SIGINT)
            child.wait()
            return 130
        if rc in (0, 1, 2, 130):  # the child's own result; it printed its own line
            return rc
        log.seek(0)
        text = log.read().decode(errors="replace")
        print(f"error: {_cause(text, cluster, rc)}", file=sys.stderr)
        return EXIT_FAILED
    finally:
        for fd in fds:
            os.close(fd)
        log.close()


def _cause(log: str, cluster: Cluster, rc: int) -> str:
    who = f"process {cluster.process_id} of {cluster.num_processes}"
    hint = f" (set {RUNTIME_LOG_ENV}=FILE to keep the JAX runtime's log)"
    if "RegisterTask" in log or "DEADLINE_EXCEEDED" in log and "connect" in log.lower():
        waited = f"within {init_timeout_s()} s ({INIT_TIMEOUT_ENV})"
        if cluster.process_id == 0:
            return f"{who}: not every process joined at {cluster.coordinator} {waited}{hint}"
        return f"{who}: no answer from the coordinator at {cluster.coordinator} {waited}{hint}"
    if rc == -signal.SIGABRT and "distributed service detected fatal errors" in log:
        return f"{who}: lost a peer process or the coordinator; the run stopped{hint}"
    how = f"signal {-rc}" if rc < 0 else f"exit code {rc}"
    return f"{who}: ended by {how}{hint}"


# -- inside a process of the run -----------------------------------------------------------------


def worker_cluster() -> Cluster | None:
    """The cluster this process was started in by :func:`supervise` (None if not so started)."""
    raw = os.environ.get(WORKER_ENV)
    return Cluster.decode(raw) if raw else None


def adopt_supervisor_stdio() -> None:
    """Point Python's ``sys.stdout`` and ``sys.stderr`` at the supervisor's (file descriptors 1
    and 2 of this process hold the runtime's log)."""
    fds = os.environ.get(STDIO_FDS_ENV)
    if fds:
        out, err = (int(fd) for fd in fds.split(","))
        sys.stdout = os.fdopen(out, "w", buffering=1, closefd=False)
        sys.stderr = os.fdopen(err, "w", buffering=1, closefd=False)


def join(cluster: Cluster) -> None:
    """``jax.distributed.initialize`` with bounded timeouts; CPU collectives through gloo."""
    import jax

    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator_address=cluster.coordinator,
        num_processes=cluster.num_processes,
        process_id=cluster.process_id,
        initialization_timeout=init_timeout_s(),
        heartbeat_timeout_seconds=heartbeat_timeout_s(),
        shutdown_timeout_seconds=SHUTDOWN_TIMEOUT_S,
    )


def process_index() -> int:
    import jax

    return jax.process_index()


def process_count() -> int:
    import jax

    return jax.process_count()


def is_primary() -> bool:
    """True in process 0 (the one that writes files), and in a single-process run."""
    return process_index() == 0


def label() -> str:
    """`` [process i of n]`` in a multi-process run (for progress bars), else ``""``."""
    n = process_count()
    return f" [process {process_index()} of {n}]" if n > 1 else ""


def gather(x):
    """A (possibly sharded over several processes) array as a NumPy array on every process.

    A collective in a multi-process run: every process must call it at the same point.
    """
    import numpy as np

    if getattr(x, "is_fully_addressable", True):
        return np.asarray(x)
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(x, tiled=True))


def _broadcast_bytes(data: bytes | None) -> bytes:
    import numpy as np
    from jax.experimental import multihost_utils as mu

    primary = is_primary()
    n = mu.broadcast_one_to_all(np.int64(len(data) if primary else 0))
    buf = np.frombuffer(data, np.uint8) if primary else np.zeros(int(n), np.uint8)
    return np.asarray(mu.broadcast_one_to_all(buf)).tobytes()


def broadcast(value):
    """Process 0's ``value`` (any picklable object) on every process. A collective."""
    if process_count() == 1:
        return value
    return pickle.loads(_broadcast_bytes(pickle.dumps(value) if is_primary() else None))


def agree(flag: bool) -> bool:
    """Process 0's ``flag`` on every process (decisions that must be the same everywhere)."""
    return bool(broadcast(bool(flag)))


def on_primary(fn, *args, **kwargs):
    """Run ``fn`` on process 0 alone and hand its result to every process. A collective.

    If ``fn`` raises on process 0, it raises there as usual and every other process raises a
    :class:`PeerError` with the same message, so that no process waits for a failed one.
    """
    if process_count() == 1:
        return fn(*args, **kwargs)
    outcome = None
    if is_primary():
        try:
            outcome = ("ok", fn(*args, **kwargs))
        except Exception as err:
            broadcast(("error", (type(err).__name__, str(err))))
            raise
    kind, value = broadcast(outcome)
    if kind == "error":
        name, message = value
        raise PeerError(f"process 0: {message}", name)
    return value


def is_runtime_failure(err: BaseException) -> bool:
    """An error raised by a collective whose peer is gone (gloo, the coordination service)."""
    text = f"{type(err).__name__}: {err}"
    return any(s in text for s in ("Gloo", "gloo", "UNAVAILABLE", "DEADLINE_EXCEEDED", "Barrier"))

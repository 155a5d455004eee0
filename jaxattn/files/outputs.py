"""The files of a results folder: atomic JSON, the ``metrics.json`` record every experiment
writes, the versions it records, and how a sweep value names its folder.

Nothing here runs at import; a function writes only the file it is asked to write.
"""

from __future__ import annotations

import functools
import json
import os
import platform
import secrets
from pathlib import Path

IDENTITY = "config.json"  # a run's resolved config and sweep, written before anything compiles


class OutputError(RuntimeError):
    """The output folder cannot be used as asked (exists, or has nothing to resume)."""


class RecoveryWarning(UserWarning):
    """A resume that could not use all it found in its folder, saying what it used instead (the
    command line prints it as one ``note:`` line)."""


def write_json(path: Path, data, indent: int | None = 1) -> Path:
    """Write JSON atomically: a temporary file in the same folder, then rename.

    The file gets the permissions of any other new file (``0o666`` less the umask, as the
    figures get), not ``tempfile``'s private ``0o600``. A float NaN is written as null (an
    infinity is refused, ValueError). ``indent=None`` writes it compact, with
    Python's C encoder, about twice as fast for files of long arrays (``metrics.json``). A write
    that fails (a full disk) removes the temporary file and raises an :class:`OSError` naming
    ``path``.
    """
    path = Path(path)
    text = json.dumps(_nan_as_null(data), indent=indent, allow_nan=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.{secrets.token_hex(6)}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as err:
        Path(tmp).unlink(missing_ok=True)
        if err.errno is not None and (err.filename is None or os.fspath(err.filename) == str(tmp)):
            raise OSError(err.errno, err.strerror, str(path)) from None
        raise
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _nan_as_null(x):
    """``x`` with every float NaN as None: a statistic that has no value (the standard error of
    one set) is NaN in arrays and null in JSON. An infinity stays, and is refused."""
    if isinstance(x, float):
        return None if x != x else x
    if isinstance(x, dict):
        return {k: _nan_as_null(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_nan_as_null(v) for v in x]
    return x


def read_json(path: Path):
    """The JSON value in ``path``, or None if there is no such file or it does not parse (a
    results file a run had not finished writing, say)."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def metrics_record(
    task: str, config: dict, sets: int, trials: int, success, result, window: int,
    start: int, **timing,
) -> dict:  # fmt: skip
    """``metrics.json`` of one config: the schema shared by every experiment.

    ``success`` bool [sets, runs, trials]; ``result`` the
    :class:`jaxattn.trainer.train.TrainResult`;
    ``timing`` extra timings (seconds) listed after ``run_s``.
    """
    from jaxattn.core.analysis import success_metrics

    return {
        "task": task,
        "config": config,
        "sets": sets,
        "trials": trials,
        **success_metrics(success, result.run_names, window),
        "timing": timing_record(result, **timing, resumed_from_trial=start),
        "versions": versions(),
    }


def timing_record(result, **extra) -> dict:
    """The ``timing`` block of a result file: compile and run seconds of the train call,
    ``extra``, and where it ran (platform, chunk backend, devices)."""
    return {
        "compile_s": result.compile_s,
        "run_s": result.run_s,
        **extra,
        "backend": result.platform,  # the platform (key kept for old files)
        "chunk_backend": result.chunk_backend,
        "device": result.device,
    }


# The packages whose versions the numbers of a run depend on: XLA's code (jax, jaxlib), the
# host's arithmetic (numpy, ml_dtypes; scipy's LAPACK, which jaxlib's CPU linear algebra
# calls), the arena's physics (mujoco, mujoco-mjx) and the classic-control dynamics (gymnax).
# requirements.lock pins them all (docs/dependencies.md).
NUMBERS_DEPEND_ON = ("jax", "jaxlib", "numpy", "ml_dtypes", "scipy", "mujoco", "mujoco-mjx",
                     "gymnax")  # fmt: skip


def versions() -> dict:
    """Where a run's numbers come from: Python, every package of :data:`NUMBERS_DEPEND_ON`
    (None where one is not installed), jaxattn, the instruction set XLA compiled for and the
    kernels of the OpenBLAS jaxlib's CPU linear algebra calls."""
    from jaxattn.trainer.host import cpu_isa

    packages, openblas = _installed()
    return {
        **packages,
        "cpu_isa": cpu_isa(),  # the instruction set XLA compiled CPU code for
        "openblas": openblas,  # the kernels of scipy's OpenBLAS (jaxlib's CPU LAPACK)
    }


@functools.cache
def _installed() -> tuple[dict, str | None]:
    """What :func:`versions` reads of the installation, once a process (it does not change)."""
    from importlib import metadata

    import jaxattn
    from jaxattn.trainer.host import openblas_core

    def version(name):
        try:
            return metadata.version(name)
        except metadata.PackageNotFoundError:
            return None

    packages = {"python": platform.python_version()}
    packages |= {name: version(name) for name in NUMBERS_DEPEND_ON}
    packages["jaxattn"] = jaxattn.__version__
    return packages, openblas_core()


def format_value(v) -> str:
    if isinstance(v, tuple | list):
        return ",".join(format_value(x) for x in v)
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)

"""Shared helpers of the experiments: atomic files, versions, value formatting."""

from __future__ import annotations

import json
import os
import platform
import tempfile
from pathlib import Path


def write_json(path: Path, data) -> Path:
    """Write JSON atomically: a temporary file in the same folder, then rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=1, allow_nan=False)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def versions() -> dict:
    import jax
    import jaxlib
    import numpy

    import jaxattn

    return {
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "numpy": numpy.__version__,
        "jaxattn": jaxattn.__version__,
    }


def format_value(v) -> str:
    if isinstance(v, tuple | list):
        return ",".join(format_value(x) for x in v)
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)

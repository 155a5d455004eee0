"""The throughput suite (``jaxattn bench``) and its NumPy and pure-Python baselines."""

from pathlib import Path

import jaxattn

ROOT = Path(jaxattn.__file__).resolve().parents[1]  # holds jaxattn, put on subprocesses' path

# What a bench JSON keeps of a caught error (a Triton or XLA message names its cause past its
# first few hundred characters); without jax, for code that starts jax only in subprocesses.
ERROR_CHARS = 2000


def error_text(err: BaseException) -> str:
    """A caught exception as ``Type: message``, its first :data:`ERROR_CHARS` characters."""
    return f"{type(err).__name__}: {err}"[:ERROR_CHARS]


def stderr_tail(stderr: str) -> str:
    """A failed subprocess's stderr: its last :data:`ERROR_CHARS` characters (where it ends)."""
    return stderr.strip()[-ERROR_CHARS:]

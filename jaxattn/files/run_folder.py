"""A run's output folder as a unit: what marks it as a run's, one writer at a time, and the
manifest that says it is complete (docs/design.md, "Reliability").

* :data:`MARKER` (``.jaxattn-run``) is made when a run takes a new or empty folder. Only a
  folder holding it, or the ``config.json`` of a run, is ever cleared (``force``) or continued
  (``resume``): anything else is refused and nothing in it is touched.
* A run holds an exclusive ``flock`` on the marker for its life, the holder's pid, host and
  start written inside. The OS drops the lock when the process ends, however it ends, so a
  killed run leaves no lock behind.
* :data:`MANIFEST` (``manifest.json``), written last, holds the size and SHA-256 of every other
  file of the folder. A run is complete when its manifest is there and every file matches it.

Nothing here runs at import; every function acts only on the folder it is given.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import os
import shutil
import socket
import threading
import time
from pathlib import Path

from jaxattn.files.outputs import IDENTITY, OutputError, write_json

MARKER = ".jaxattn-run"
MANIFEST = "manifest.json"
FORMAT = 1


class FolderInUse(OutputError):
    """Another live process holds the folder's lock."""


# folder (resolved) -> the open file whose flock this process holds
_HELD: dict[str, int] = {}
_HELD_LOCK = threading.Lock()


def _key(out: Path) -> str:
    return os.path.realpath(out)


def is_run_folder(out: Path) -> bool:
    """``out`` was made by a run: it holds :data:`MARKER` or a ``config.json`` with a run
    identity."""
    out = Path(out)
    if (out / MARKER).is_file():
        return True
    try:
        data = json.loads((out / IDENTITY).read_text())
    except (OSError, ValueError):
        return False
    return isinstance(data, dict) and isinstance(data.get("identity"), dict)


def is_empty(out: Path) -> bool:
    """``out`` is a folder with nothing in it but (possibly) its :data:`MARKER`."""
    return all(p.name == MARKER for p in Path(out).iterdir())


def holder(out: Path) -> str:
    """Who holds (or last held) the lock of ``out``: ``pid P on host H since T``."""
    try:
        info = json.loads((Path(out) / MARKER).read_text() or "{}")
        return f"pid {info['pid']} on host {info['host']} since {info['since']}"
    except (OSError, ValueError, KeyError, TypeError):
        return "another process"


def make_folder(out: Path) -> None:
    """Create ``out`` (and its parents, the path normalised first, so that ``a/../b`` makes no
    ``a``); a path that cannot be a folder is one :class:`OutputError` saying why."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out}: exists and is not a folder; choose another --out")
    try:
        Path(os.path.abspath(out)).mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutputError(
            f"{out}: cannot create the folder ({err.strerror or type(err).__name__})"
        ) from None


def take(out: Path, clear: bool = False) -> None:
    """Hold the lock of the folder ``out`` (made if missing) for this process, writing
    :data:`MARKER` with the holder's pid, host and time; with ``clear``, then remove every other
    entry of the folder. The caller has checked that ``out`` is new, empty or a run's.

    Another live holder is a :class:`FolderInUse` naming it. This process's own earlier hold of
    the same folder (a run that raised) is released first.
    """
    out = Path(out)
    make_folder(out)
    release(out)
    path = out / MARKER
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as err:
        raise OutputError(
            f"{out}: cannot write the folder ({err.strerror or type(err).__name__})"
        ) from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as err:
        os.close(fd)
        if err.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            raise
        raise FolderInUse(
            f"{out}: in use by the run of {holder(out)}; wait for it to end, or choose "
            f"another --out"
        ) from None
    info = {
        "made_by": "jaxattn",
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "since": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    os.ftruncate(fd, 0)
    os.pwrite(fd, json.dumps(info).encode(), 0)
    with _HELD_LOCK:
        _HELD[_key(out)] = fd
    if clear:
        for entry in out.iterdir():
            if entry.name != MARKER:
                remove(entry)


def release(out: Path) -> None:
    """Drop this process's lock of ``out`` (nothing if it holds none)."""
    with _HELD_LOCK:
        fd = _HELD.pop(_key(out), None)
    if fd is not None:
        os.close(fd)  # closing the descriptor releases its flock


def holds(out: Path) -> bool:
    """This process holds the lock of ``out``."""
    return _key(out) in _HELD


def remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)


def _is_partial(path: Path) -> bool:
    """What a killed write leaves: :func:`~jaxattn.files.outputs.write_json`'s temporary files,
    a checkpoint being written (``*.new``, orbax's ``*.orbax-checkpoint-tmp*``) or being swapped
    (``*.old``)."""
    name = path.name
    return (
        (name.startswith(".") and name.endswith(".tmp"))
        or ".orbax-checkpoint-tmp" in name
        or (path.parent.name == "checkpoints" and name.endswith((".new", ".old")))
    )


def clean_partial(out: Path) -> list[Path]:
    """Remove what killed writes left in ``out`` (:func:`_is_partial`); returns what went."""
    gone = []
    for path in sorted(Path(out).rglob("*"), key=lambda p: len(p.parts)):
        if path.exists() and _is_partial(path):
            remove(path)
            gone.append(path)
    return gone


# (device, inode) -> (size, mtime_ns, sha256) of files hashed already: a checkpoint's files are
# hashed as it is written (on the writer's thread), so that sealing the run reads none of them
# again (a rename, as of a checkpoint into its place, keeps the inode)
_DIGESTS: dict[tuple[int, int], tuple[int, int, str]] = {}


def file_digest(path: Path, fresh: bool = False) -> str:
    """SHA-256 of the file ``path``; unless ``fresh``, the one remembered while its size and
    mtime stay the same."""
    st = os.stat(path)
    known = _DIGESTS.get((st.st_dev, st.st_ino))
    if not fresh and known is not None and known[:2] == (st.st_size, st.st_mtime_ns):
        return known[2]
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    digest = h.hexdigest()
    _DIGESTS[(st.st_dev, st.st_ino)] = (st.st_size, st.st_mtime_ns, digest)
    return digest


def _files(out: Path) -> list[Path]:
    """Every file of ``out`` the manifest covers: all but the marker, the manifest and partial
    writes."""
    out = Path(out)
    skip = {out / MARKER, out / MANIFEST}
    return sorted(
        p
        for p in out.rglob("*")
        if p.is_file() and p not in skip and not any(_is_partial(q) for q in (p, *p.parents))
    )


def seal(out: Path) -> Path:
    """Write :data:`MANIFEST`: the size and SHA-256 of every file of ``out``, as the last file
    of a finished run."""
    out = Path(out)
    files = {
        p.relative_to(out).as_posix(): {"size": p.stat().st_size, "sha256": file_digest(p)}
        for p in _files(out)
    }
    return write_json(out / MANIFEST, {"format": FORMAT, "files": files})


def damage(out: Path) -> str | None:
    """What is wrong with the finished run in ``out``: its manifest missing or unreadable, or
    the first file missing or not matching it; None when every file is as sealed."""
    out = Path(out)
    try:
        manifest = json.loads((out / MANIFEST).read_text())
    except FileNotFoundError:
        return f"{MANIFEST} is missing"
    except (OSError, ValueError):
        return f"{MANIFEST} is unreadable"
    ok = isinstance(manifest, dict) and manifest.get("format") == FORMAT
    files = manifest.get("files") if ok else None
    if not isinstance(files, dict):
        return f"{MANIFEST} is unreadable"
    for name, want in files.items():
        path = out / name
        if not path.is_file():
            return f"{name} is missing"
        try:
            if (
                path.stat().st_size != want["size"]
                or file_digest(path, fresh=True) != want["sha256"]
            ):
                return f"{name} is damaged (its digest does not match {MANIFEST})"
        except (OSError, KeyError, TypeError):
            return f"{name} is unreadable"
    return None

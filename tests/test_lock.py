"""The locked environment: the running one is requirements.lock's, the lock covers every
dependency the project declares, and a run's record names the versions its numbers depend on.

Run as a script (``python tests/test_lock.py OLD NEW``, as ``make lock`` does), it prints what
moved between two locks.
"""

import re
import sys
import tomllib
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LOCK = ROOT / "requirements.lock"
PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;\\]+)", re.MULTILINE)


def canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def read_lock(path: Path = LOCK) -> dict[str, str]:
    """name (canonical) -> version of every package a lock pins."""
    return {canonical(n): v for n, v in PIN.findall(Path(path).read_text())}


def test_every_package_of_the_lock_is_installed_at_its_version():
    locked = read_lock()
    assert len(locked) > 100
    wrong = {}
    for name, want in locked.items():
        try:
            got = metadata.version(name)
        except metadata.PackageNotFoundError:
            got = None
        if got != want:
            wrong[name] = (want, got)
    assert not wrong, f"not as requirements.lock has them (locked, installed): {wrong}"


def test_every_hash_is_a_sha256_and_every_pin_has_one():
    text = LOCK.read_text()
    blocks = re.split(r"\n(?=[A-Za-z0-9])", text.split("\n", 2)[2])
    for block in blocks:
        assert PIN.match(block), block[:80]
        hashes = re.findall(r"--hash=sha256:([0-9a-f]+)", block)
        assert hashes and all(len(h) == 64 for h in hashes), block[:80]


def _requirement_names(specs) -> set[str]:
    return {canonical(re.split(r"[\s\[<>=!~;]", s.strip(), maxsplit=1)[0]) for s in specs}


def test_the_lock_covers_every_dependency_the_project_declares():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    declared = _requirement_names(project["dependencies"])
    for extra in ("dev", "gymnax", "docs", "bench"):  # the extras `make venv` installs
        declared |= _requirement_names(project["optional-dependencies"][extra])
    assert declared - set(read_lock()) == set()


def test_a_runs_record_names_the_locked_versions_its_numbers_depend_on():
    from jaxattn.files.outputs import NUMBERS_DEPEND_ON, versions

    locked, record = read_lock(), versions()
    assert {"jax", "jaxlib", "numpy", "mujoco", "mujoco-mjx"} <= set(NUMBERS_DEPEND_ON)
    for name in NUMBERS_DEPEND_ON:
        assert record[name] == locked[canonical(name)], name


def moved(before: dict[str, str], after: dict[str, str]) -> list[str]:
    """One line per package that a new lock adds, drops or moves."""
    lines = []
    for name in sorted(set(before) | set(after)):
        old, new = before.get(name), after.get(name)
        if old != new:
            lines.append(f"  {name}: {old or '(none)'} -> {new or '(none)'}")
    return lines


if __name__ == "__main__":
    lines = moved(read_lock(sys.argv[1]), read_lock(sys.argv[2]))
    print("what moved in the lock:" if lines else "the lock is unchanged")
    print("\n".join(lines))

"""Packaging: the installed project holds one top-level package, ``jaxattn``;
experiments/ and benchmarks/ install as jaxattn.experiments and jaxattn.benchmarks (symlinks in
jaxattn/ to the repository's folders), and import by those names from a checkout."""

import tomllib
from pathlib import Path

from setuptools import find_packages

ROOT = Path(__file__).resolve().parents[1]


def test_only_jaxattn_is_a_top_level_package():
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    packages = find_packages(ROOT, **cfg["packages"]["find"])
    assert {p.split(".")[0] for p in packages} == {"jaxattn"}
    assert {"jaxattn.experiments", "jaxattn.benchmarks", "jaxattn.tasks"} <= set(packages)
    for name in ("experiments", "benchmarks"):
        link = ROOT / "jaxattn" / name
        assert link.is_symlink() and link.resolve() == (ROOT / name).resolve()


def test_checkout_imports_them_by_the_installed_names():
    import jaxattn.benchmarks.run as bench_run
    import jaxattn.experiments.common as common

    assert Path(common.__file__).resolve() == ROOT / "experiments" / "common.py"
    assert bench_run.ROOT == ROOT  # the folder its subprocesses put on PYTHONPATH

"""An experiment of one's own is found by ``jaxattn`` itself, as the project's are: a file
named in ``$JAXATTN_EXPERIMENTS``, or a package's entry point of the group
``jaxattn.experiments``. Driven through the real console script, from outside the repository."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from jaxattn.app import experiment

ROOT = Path(__file__).resolve().parents[1]
JAXATTN = str(Path(sys.executable).parent / "jaxattn")


def _page_code() -> str:
    """The experiment docs/adding-an-experiment.md builds, as one file."""
    page = (ROOT / "docs" / "adding-an-experiment.md").read_text()
    return page.split("```python\n", 1)[1].split("```", 1)[0]


def _jaxattn(*argv, cwd: Path, **env) -> subprocess.CompletedProcess:
    environ = {k: v for k, v in os.environ.items() if k not in ("JAXATTN_EXPERIMENTS",)}
    environ.update(env)
    return subprocess.run([JAXATTN, *argv], cwd=cwd, env=environ, capture_output=True,
                          text=True, timeout=300)  # fmt: skip


@pytest.fixture(scope="module")
def outside(tmp_path_factory):
    """A folder outside the repository with the page's experiment as a file (walk.py) and as
    an installed package (site/walkpkg, its entry point in site/walkpkg-0.1.dist-info)."""
    root = tmp_path_factory.mktemp("outside")
    (root / "walk.py").write_text(_page_code())
    pkg = root / "site" / "walkpkg"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text(_page_code().replace("experiment.register(WALK)", ""))
    info = root / "site" / "walkpkg-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: walkpkg\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[jaxattn.experiments]\nwalk = walkpkg:WALK\n")
    return root


def test_a_file_named_in_the_environment_is_a_subcommand_whose_hints_work(outside):
    env = {"JAXATTN_EXPERIMENTS": str(outside / "walk.py")}
    top = _jaxattn("--help", cwd=outside, **env)
    said = " ".join(top.stdout.split())  # (argparse wraps the help)
    assert top.returncode == 0 and "capture, depth, generalize, guiding, tuning, walk or" in said
    run = _jaxattn("reproduce", "walk", "--no-progress", "--sets", "2", "--trials", "20",
                   "--out", "w", cwd=outside, **env)  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert (outside / "w" / "metrics.json").is_file() and "wrote w" in run.stdout
    # the hint of another experiment's command names a command that works
    wrong = _jaxattn("reproduce", "capture", "--resume", "w", cwd=outside, **env)
    assert wrong.returncode == 2
    hint = wrong.stderr.split("resume it with: ", 1)[1].strip()
    assert hint == "jaxattn reproduce walk --resume w"
    again = _jaxattn(*hint.split()[1:], "--no-progress", cwd=outside, **env)
    assert again.returncode == 0 and "the run is complete" in again.stdout, again.stderr
    missing = _jaxattn("reproduce", "--help", cwd=outside, JAXATTN_EXPERIMENTS="nope.py")
    assert missing.returncode == 2
    assert missing.stderr == ("error: JAXATTN_EXPERIMENTS = 'nope.py': no such file; a module "
                              "name or a .py file\n")  # fmt: skip


def test_an_installed_packages_entry_point_is_a_subcommand_and_two_of_one_name_are_refused(
    outside,
):
    site = {"PYTHONPATH": str(outside / "site")}
    helped = _jaxattn("reproduce", "walk", "--help", cwd=outside, **site)
    assert helped.returncode == 0, helped.stderr
    assert "jaxattn reproduce walk --sweep task.slip=0.1,0.3" in helped.stdout
    env = {"JAXATTN_EXPERIMENTS": str(outside / "walk.py"), **site}
    both = _jaxattn("reproduce", "--help", cwd=outside, **env)
    assert both.returncode == 2
    line = both.stderr
    assert line.count("\n") == 1 and "Traceback" not in line, line
    assert "experiment = 'walk': declared twice: by entry point walkpkg:WALK of walkpkg and " \
           f"by register() in {outside / 'walk.py'}:" in line  # fmt: skip


def test_the_projects_experiments_come_through_the_same_door():
    assert [e.name for e in experiment.project()] == [
        "capture", "depth", "tuning", "guiding", "generalize"]  # fmt: skip
    assert set(experiment.names()) >= {"capture", "depth", "tuning", "guiding", "generalize"}

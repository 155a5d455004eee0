"""Packaging: the installed project holds one top-level package, ``jaxattn``;
experiments/ and benchmarks/ install as jaxattn.experiments and jaxattn.benchmarks (symlinks in
jaxattn/ to the repository's folders), and import by those names from a checkout."""

import ast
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
    import jaxattn.experiments.capture as capture

    assert Path(capture.__file__).resolve() == ROOT / "experiments" / "capture.py"
    assert bench_run.ROOT == ROOT  # the folder its subprocesses put on PYTHONPATH


# What the library does for every experiment (jaxattn.files.outputs, .resume, .background_writes,
# .figure_workers, .summary): no experiment defines it again.
MACHINERY = {
    "write_json", "versions", "format_value", "metrics_record", "timing_record", "OutputError",
    "RunComplete", "SavedState", "StateSaver", "state_path", "can_resume", "saved_identity",
    "write_identity", "prepare_output", "join_success", "BackgroundWrites", "FigureWorkers",
    "figure_workers", "warm_figures", "import_in_background", "summary_rows", "write_summary",
    "read_summary", "format_summary", "print_summary",
}  # fmt: skip
MACHINERY_MODULES = {"concurrent", "multiprocessing", "tempfile", "threading"}


def test_experiments_hold_no_file_resume_or_worker_machinery():
    """Each file of experiments/ is an experiment: its config, the train call, what it writes.
    It defines none of the library's output, resume, writer-thread, figure-worker or summary
    code, imports no process pool, thread or temporary file, and renames no file itself."""
    files = sorted((ROOT / "experiments").glob("*.py"))
    assert len(files) >= 8
    found = []
    for path in files:
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
                if node.name.lstrip("_") in MACHINERY:
                    found.append(f"{path.name}:{node.lineno}: defines {node.name}")
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.name.split(".")[0] in MACHINERY_MODULES:
                        found.append(f"{path.name}:{node.lineno}: imports {alias.name}")
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                if (node.module or "").split(".")[0] in MACHINERY_MODULES:
                    found.append(f"{path.name}:{node.lineno}: imports from {node.module}")
                if node.module == "os" and {"replace", "rename"} & {a.name for a in node.names}:
                    found.append(f"{path.name}:{node.lineno}: imports os.replace/os.rename")
            elif isinstance(node, ast.Attribute) and node.attr in ("replace", "rename"):
                if isinstance(node.value, ast.Name) and node.value.id == "os":
                    found.append(f"{path.name}:{node.lineno}: calls os.{node.attr}")
    assert found == []


def test_no_module_stands_beside_a_folder_of_its_name():
    """A module about a package's subject lives in that package: for every folder F under
    jaxattn/ there is no F.py and no F_*.py beside it (the guiding arena's trainer task is
    jaxattn/tasks/guiding/task.py, not jaxattn/tasks/guiding_task.py)."""
    folders = [
        p
        for p in (ROOT / "jaxattn").rglob("*")
        if p.is_dir() and p.name != "__pycache__" and "__pycache__" not in p.parts
    ]
    assert ROOT / "jaxattn" / "tasks" / "guiding" in folders
    beside = [
        str(f.relative_to(ROOT))
        for d in folders
        for f in d.parent.glob("*.py")
        if f.stem == d.name or f.stem.startswith(d.name + "_")
    ]
    assert beside == []


def _copy_sources(dest: Path) -> Path:
    """What a wheel is built from (pyproject, README, the package and its two symlinked
    folders), copied so that the build's own files (build/, *.egg-info) stay out of the
    checkout."""
    import shutil

    dest.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, dest / name)
    skip = shutil.ignore_patterns("__pycache__", "*.egg-info")
    for name in ("jaxattn", "experiments", "benchmarks"):
        shutil.copytree(ROOT / name, dest / name, symlinks=True, ignore=skip)
    return dest


def test_a_wheel_installed_in_a_fresh_venv_reproduces_capture(tmp_path):
    """``pip install .`` (not editable): a wheel of the checkout, installed with ``--no-deps``
    into a fresh venv that sees this venv's dependencies, runs ``jaxattn reproduce capture``
    from a folder outside the checkout, importing jaxattn from its own site-packages."""
    import os
    import subprocess
    import sys
    import sysconfig

    python = sys.executable
    # the build backend the pyproject asks for (setuptools>=77) in an isolated build env
    wheels = tmp_path / "wheels"
    subprocess.run(
        [python, "-m", "pip", "wheel", "--quiet", "--no-deps", "-w", str(wheels),
         str(_copy_sources(tmp_path / "src"))],
        check=True, cwd=tmp_path,
    )  # fmt: skip
    (wheel,) = wheels.glob("jaxattn-*.whl")
    venv = tmp_path / "venv"
    subprocess.run([python, "-m", "venv", "--without-pip", str(venv)], check=True)
    fresh = venv / "bin" / "python"
    subprocess.run(
        [python, "-m", "pip", "--python", str(fresh), "install", "--quiet", "--no-deps",
         "--no-index", str(wheel)],
        check=True, cwd=tmp_path,
    )  # fmt: skip
    site = Path(
        subprocess.run(
            [fresh, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            check=True, capture_output=True, text=True,
        ).stdout.strip()
    )  # fmt: skip
    # jax and the rest from this venv, after the fresh venv's own site-packages (a plain path
    # in a .pth: this venv's editable-install hook in its own .pth files is not run)
    (site / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env["JAX_PLATFORMS"] = "cpu"
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    where = subprocess.run(
        [fresh, "-c", "import jaxattn, jaxattn.experiments.capture as c; "
         "print(jaxattn.__file__); print(c.__file__)"],
        check=True, capture_output=True, text=True, cwd=elsewhere, env=env,
    ).stdout.split()  # fmt: skip
    assert len(where) == 2
    for path in map(Path, where):
        assert path.is_relative_to(site) and not path.resolve().is_relative_to(ROOT), path
    out = tmp_path / "out"
    run = subprocess.run(
        [venv / "bin" / "jaxattn", "reproduce", "capture", "--sets", "2", "--trials", "20",
         "--no-progress", "--out", str(out)],
        capture_output=True, text=True, cwd=elsewhere, env=env, timeout=300,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr
    assert (out / "metrics.json").is_file() and (out / "summary.json").is_file()
    assert run.stdout.strip().endswith(f"wrote {out}")

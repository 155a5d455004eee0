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


# What the library does for every experiment (jaxattn.outputs, .resume, .background_writes,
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


"""What an experiment is, and the registry the command line loops over.

An experiment is one module of ``experiments/`` that declares an :class:`Experiment`: its name
and help, its config (a frozen dataclass whose fields carry their defaults and ranges,
:mod:`jaxattn.app.config`), how a config is checked, how it runs and what it prints at the end.
:func:`register` adds one to the registry; :func:`get` and :func:`names` read it. The
``reproduce`` subcommands, their flags, help, "did you mean" and ``reproduce all`` are made
from this table (:mod:`jaxattn.app.cli`), and a library user runs any entry the same way:

>>> from jaxattn.app import experiment
>>> capture = experiment.get("capture")
>>> cfg = capture.prepare(capture.config())          # the defaults, checked
>>> # capture.run(cfg, "results/capture")             # what `jaxattn reproduce capture` does

Every experiment is found the same way (:func:`names`, :func:`get`): the entry points of the
group ``jaxattn.experiments`` (the project's own are declared in its ``pyproject.toml``; a
package of one's own declares ``[project.entry-points."jaxattn.experiments"]`` the same way),
then the modules or files named in ``$JAXATTN_EXPERIMENTS`` (separated by ``:``), each of which
defines ``EXPERIMENT`` or calls :func:`register`, then those registered in this process. An
entry is imported when first asked for, so that building the command line imports no JAX.
"""

from __future__ import annotations

import difflib
import functools
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from jaxattn.core.errors import ConfigError

GROUP = "jaxattn.experiments"  # the entry-point group experiments are declared in
ENV = "JAXATTN_EXPERIMENTS"  # modules or .py files of experiments, separated by os.pathsep
PROJECT = "jaxattn"  # the distribution whose experiments `jaxattn reproduce all` runs, in order
# `jaxattn show WHAT`: pictures of a task, name -> module with main(out, progress) -> paths.
SHOW = {"guiding": "jaxattn.experiments.show_guiding"}


def _unchanged(cfg):
    return cfg


@dataclass(frozen=True)
class Size:
    """A size flag of the command line (``--sets N``): the config field it sets and its help."""

    flag: str  # "sets" -> --sets
    field: str  # "run.sets"
    help: str  # "sets (seeds) per learner"


SETS = Size("sets", "run.sets", "sets (seeds) per learner")
TRIALS = Size("trials", "run.trials", "trials per set")
EPISODES = Size("episodes", "run.episodes", "episodes per set")


@dataclass(frozen=True)
class Experiment:
    """One experiment: everything the command line and a library user need to run it.

    ``run(cfg, out, *, sweep, progress, force, resume)`` trains and writes the files into
    ``out``, and returns the record; ``sweep`` is ``None``, ``(field, values)`` or a list of
    them (a grid), over ``sweepable`` fields only. It raises
    :class:`jaxattn.files.resume.RunComplete` for a ``resume`` of a finished run.
    ``report(out, record)``: the lines printed at the end (default: the ``summary.json`` table).
    ``finished(out, cfg)``: ``out`` holds this config's finished run (``reproduce all`` leaves it
    alone); None for a resumable experiment, whose resume of a finished run says so itself.
    """

    name: str
    summary: str  # one line, in `jaxattn reproduce --help`
    description: str  # the paragraph of `jaxattn reproduce NAME --help`
    config: Callable[[], Any]  # the default config
    run: Callable[..., Any]
    prepare: Callable[[Any], Any] = _unchanged  # resolve and check a config (ConfigError)
    sizes: tuple[Size, ...] = (SETS, TRIALS)
    sweepable: frozenset[str] = frozenset()  # fields --sweep takes (none: no --sweep)
    fixed: Mapping[str, str] = field(default_factory=dict)  # field -> why --set refuses it
    resumable: bool = False  # --resume continues an interrupted run
    cluster: bool = False  # runs over several processes (--coordinator ...)
    examples: tuple[str, ...] = ()  # command lines, shown under "examples:" in --help
    set_example: str = "--set learner.epsilon=0.05"  # in the help of --set
    sweep_example: str = ""  # FIELD=V1,V2 in the help of --sweep ("": one made from its fields)
    report: Callable[[Path, Any], list[str]] | None = None
    finished: Callable[[Path, Any], bool] | None = None
    in_all: Mapping[str, Any] = field(default_factory=dict)  # run() arguments in `all`
    order: int = 0  # its place in `jaxattn reproduce all` (the project's experiments)
    requires: Mapping[str, str] = field(default_factory=dict)  # module -> how to install it
    greedy: bool = False  # --greedy N: run(..., greedy=N) also plays the final tables greedily

    @property
    def default_out(self) -> Path:
        return Path("results") / self.name

    def default_config(self):
        """:attr:`config`, checked (:attr:`prepare`)."""
        return self.prepare(self.config())

    def identity(self, cfg, sweep=None) -> dict:
        """What a resumed run must match, and what says which experiment made a folder
        (``config.json``): the experiment's name, the resolved config and the sweep."""
        return identity(self.name, cfg, sweep)

    def from_identity(self, ident: dict):
        """Inverse of :meth:`identity`: ``(cfg, sweep)``."""
        from jaxattn.app import config as C

        cfg = C.from_dict(type(self.config()), ident["config"])
        return cfg, decode_sweep(ident.get("sweep"))


_REGISTRY: dict[str, Experiment] = {}
_SOURCE: dict[str, str] = {}  # name -> where it was declared
_LOADED_ENV: set[str] = set()  # the $JAXATTN_EXPERIMENTS entries imported so far


def _declare(exp: Experiment, source: str, replace: bool = False) -> Experiment:
    if not isinstance(exp, Experiment):
        raise TypeError(f"{source}: an Experiment, not {type(exp).__name__}")
    known = _REGISTRY.get(exp.name)
    if known is not None and known is not exp and not replace:
        raise ConfigError(
            "experiment", exp.name, f"declared twice: by {_SOURCE[exp.name]} and by {source}"
        )
    _REGISTRY[exp.name] = exp
    _SOURCE.setdefault(exp.name, source)
    if replace:  # its source is the entry it replaces (so names() finds no second one)
        _SOURCE[exp.name] = _SOURCE.get(exp.name, source)
    return exp


def register(exp: Experiment, replace: bool = False) -> Experiment:
    """Add ``exp`` to the registry (the command line shows it from then on). A name already
    taken by another experiment is refused (one line naming both) unless ``replace``."""
    if not isinstance(exp, Experiment):
        raise TypeError(f"register: an Experiment, not {type(exp).__name__}")
    return _declare(exp, f"register() in {_caller()}", replace)


def _caller() -> str:
    import inspect

    frame = inspect.stack()[2]
    return f"{frame.filename}:{frame.lineno}"


def unregister(name: str) -> None:
    """Remove ``name`` (an experiment added with :func:`register`)."""
    _REGISTRY.pop(name, None)
    _SOURCE.pop(name, None)


@functools.cache
def _entry_points() -> tuple:
    """The group's entry points, read once a process (reading them scans every installed
    distribution)."""
    from importlib.metadata import entry_points

    return tuple(entry_points(group=GROUP))


def _project_names() -> list[str]:
    """The names of the project's own experiments."""
    return [ep.name for ep in _entry_points() if ep.dist is not None and ep.dist.name == PROJECT]


def _load_env() -> None:
    """Import what ``$JAXATTN_EXPERIMENTS`` names (once each): a module name or a ``.py`` file
    that defines ``EXPERIMENT`` or calls :func:`register`."""
    for item in [x for x in os.environ.get(ENV, "").split(os.pathsep) if x.strip()]:
        if item in _LOADED_ENV:
            continue
        _LOADED_ENV.add(item)
        module = _import(item.strip())
        exp = getattr(module, "EXPERIMENT", None)
        if exp is not None:
            _declare(exp, f"{ENV}={item}")


def _import(item: str):
    """The module ``item`` names: a path to a ``.py`` file, or a module to import."""
    import importlib.util
    import sys

    if item.endswith(".py") or os.sep in item:
        path = Path(item).expanduser()
        if not path.is_file():
            raise ConfigError(ENV, item, "no such file; a module name or a .py file")
        name = f"jaxattn_user_{path.stem}"
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
        return module
    try:
        return importlib.import_module(item)
    except ModuleNotFoundError as err:
        raise ConfigError(ENV, item, f"cannot import it ({err})") from None


def names() -> list[str]:
    """Every experiment's name: the entry points' (the project's first, in their order), those
    of ``$JAXATTN_EXPERIMENTS``, then those registered since. Two with one name are refused in
    one line naming both sources."""
    _load_env()
    found = []
    for ep in _entry_points():
        if ep.name in found:
            first = next(e for e in _entry_points() if e.name == ep.name)
            raise ConfigError(
                "experiment", ep.name, f"declared twice: by {_ep_source(first)} and by "
                f"{_ep_source(ep)}",
            )  # fmt: skip
        found.append(ep.name)
        known = _SOURCE.get(ep.name)
        if known is not None and not known.startswith("entry point"):
            raise ConfigError(
                "experiment", ep.name, f"declared twice: by {_ep_source(ep)} and by {known}"
            )
    return found + [n for n in _REGISTRY if n not in found]


def _ep_source(ep) -> str:
    dist = f" of {ep.dist.name}" if ep.dist is not None else ""
    return f"entry point {ep.value}{dist}"


def project() -> list[Experiment]:
    """The project's own experiments, in the order `jaxattn reproduce all` runs them (their
    :attr:`Experiment.order`)."""
    return sorted((get(name) for name in _project_names()), key=lambda e: e.order)


def get(name: str) -> Experiment:
    """The experiment ``name`` (imported on first use). An unknown name is one line naming the
    known ones and the nearest."""
    known = names()
    if name not in _REGISTRY:
        for ep in _entry_points():
            if ep.name == name:
                _declare(ep.load(), _ep_source(ep))
                break
    if name not in _REGISTRY:
        near = difflib.get_close_matches(name, known, n=1)
        hint = f"; did you mean {near[0]}?" if near else ""
        raise ConfigError("experiment", name, f"unknown; known: {', '.join(known)}{hint}")
    return _REGISTRY[name]


def _plain_values(values) -> list:
    return [list(v) if isinstance(v, tuple) else v for v in values]


def encode_sweep(sweep):
    """A sweep as JSON: ``[field, values]`` for one field, ``[[field, values], ...]`` for a
    grid, None without one."""
    from jaxattn.app.runs import as_grid

    grid = as_grid(sweep)
    if len(grid) == 1:
        return [grid[0][0], _plain_values(grid[0][1])]
    return [[name, _plain_values(values)] for name, values in grid] or None


def decode_sweep(saved):
    """Inverse of :func:`encode_sweep` (per-layer values as tuples)."""
    if saved is None:
        return None

    def values(vs):
        return [tuple(v) if isinstance(v, list) else v for v in vs]

    if isinstance(saved[0], str):
        return (saved[0], values(saved[1]))
    return [(name, values(vs)) for name, vs in saved]


def identity(name: str, cfg, sweep=None) -> dict:
    """``{"task": name, "config": ..., "sweep": ...}`` (:meth:`Experiment.identity`)."""
    from jaxattn.app import config as C

    return {"task": name, "config": C.to_dict(cfg), "sweep": encode_sweep(sweep)}


def made_by(ident: dict) -> str | None:
    """The name of the experiment that wrote an identity (``config.json``)."""
    name = ident.get("task") if isinstance(ident, dict) else None
    return name if isinstance(name, str) else None

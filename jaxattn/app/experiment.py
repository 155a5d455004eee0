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

The project's own experiments are listed in :data:`BUILTIN` by module name and imported when
first asked for, so that building the command line imports no JAX.
"""

from __future__ import annotations

import difflib
import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from jaxattn.core.errors import ConfigError

# The project's experiments, in the order `jaxattn reproduce all` runs them: name -> module.
BUILTIN = {
    "capture": "jaxattn.experiments.capture",
    "depth": "jaxattn.experiments.depth",
    "tuning": "jaxattn.experiments.tuning",
    "guiding": "jaxattn.experiments.guiding",
    "generalize": "jaxattn.experiments.generalize",
}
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
    report: Callable[[Path, Any], list[str]] | None = None
    finished: Callable[[Path, Any], bool] | None = None
    in_all: Mapping[str, Any] = field(default_factory=dict)  # run() arguments in `all`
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


def register(exp: Experiment, replace: bool = False) -> Experiment:
    """Add ``exp`` to the registry (the command line shows it from then on). A name already
    taken is refused unless ``replace``."""
    if not isinstance(exp, Experiment):
        raise TypeError(f"register: an Experiment, not {type(exp).__name__}")
    if not replace and exp.name in names() and _REGISTRY.get(exp.name) is not exp:
        raise ValueError(f"register: an experiment named {exp.name!r} is registered already")
    _REGISTRY[exp.name] = exp
    return exp


def unregister(name: str) -> None:
    """Remove ``name`` (an experiment added with :func:`register`)."""
    _REGISTRY.pop(name, None)


def names() -> list[str]:
    """Every experiment's name: the project's (:data:`BUILTIN`, in order), then those
    registered since."""
    return list(BUILTIN) + [n for n in _REGISTRY if n not in BUILTIN]


def get(name: str) -> Experiment:
    """The experiment ``name`` (a project experiment is imported on first use). An unknown
    name is one line naming the known ones and the nearest."""
    if name not in _REGISTRY and name in BUILTIN:
        module = importlib.import_module(BUILTIN[name])
        _REGISTRY[name] = module.EXPERIMENT
    if name not in _REGISTRY:
        known = names()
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

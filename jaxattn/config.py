"""Typed experiment configs, validation, and ``--set`` / ``--sweep`` parsing.

Every number the paper or docs/spec.md fixes is a default here, never a constant buried in code.
``(paper)`` marks the paper's values, ``(chosen)`` ours (the README lists them).

Static fields (shapes: mesh cells and ranges, trial geometry, sets, trials) are hashable config;
the traced fields (task params such as ``sigma2`` and every learner param) can be swept: all
values of a sweep train in the same compiled call.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
from dataclasses import dataclass, field, fields, replace
from typing import Any

from jaxattn import defaults as D

BACKENDS = ("auto", "xla", "pallas")  # run.backend (jaxattn.train.chunk_runner)


class ConfigError(ValueError):
    """A bad config value; ``str(err)`` is one line: the field, the value and what is allowed."""

    def __init__(self, name: str, value: Any, allowed: str):
        self.field, self.value, self.allowed = name, value, allowed
        super().__init__(f"{name} = {value!r}: {allowed}")


@dataclass(frozen=True)
class CaptureConfig:
    """The capture task (docs/spec.md §2)."""

    robot_radius: float = 0.1  # R [m] (paper)
    move: float = 0.2  # Delta [m] (paper)
    u0: float = 0.2  # |u| [m] (paper)
    sigma2: float = 0.15  # sigma^2 [m^2] (paper)
    flip_every: int = 1  # n (paper)
    random_start_sign: bool = True  # (chosen)
    start_gap: float = 1.0  # [m] (paper)
    speed: float = 0.2  # v [m/s] (paper)
    dt: float = 0.2  # [s] (paper)
    dx_range: tuple[float, float] = (-1.05, 1.05)  # (chosen)
    dx_cells: int = 21  # (chosen)
    dy_cells: int = 25  # (chosen) one a step
    ydot_range: tuple[float, float] = (-3.0, 3.0)  # [m/s] (chosen)
    ydot_cells: int = 6  # (chosen)


@dataclass(frozen=True)
class LearnerConfig:
    """The learners (docs/spec.md §1, §2.1). ``alpha`` and ``lam`` are per layer (``layers``
    entries); one value sets every layer, and equal values follow ``layers`` when it changes."""

    alpha: tuple[float, ...] = (D.ALPHA, D.ALPHA)  # (paper)
    lam: tuple[float, ...] = (D.LAM, D.LAM)  # (paper)
    bias: float = D.BIAS  # b, optimistic action selection (paper)
    epsilon: float = D.EPSILON  # (chosen)
    gamma: float = D.GAMMA  # (chosen)
    layers: int = 2  # K nested layers (static): 2 is the paper's system; 1 or 3 (docs/spec.md §2.1)


@dataclass(frozen=True)
class RunConfig:
    sets: int = 100  # (paper)
    trials: int = 20000  # (paper)
    seed: int = 0
    chunk: int = 1000  # trials per compiled call (never changes a number)
    # how a chunk runs: "auto" takes the fused GPU kernel on a GPU when the task supports it,
    # else XLA; "xla"; "pallas" (on a CPU the interpreted kernel: slow, for tests)
    backend: str = "auto"


@dataclass(frozen=True)
class CheckpointConfig:
    # Q-table snapshots after these trials; () resolves to "early" and "final":
    # (min(1000, run.trials), run.trials), i.e. (1000, 20000) at paper scale.
    trials: tuple[int, ...] = ()
    every: int = 0  # resume checkpoints every this many trials (0: only at snapshots)


@dataclass(frozen=True)
class CaptureExperiment:
    task: CaptureConfig = field(default_factory=CaptureConfig)
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    run: RunConfig = field(default_factory=RunConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)


@dataclass(frozen=True)
class GuidingConfig:
    """The guiding learning task (docs/spec.md §3; its meshes are chosen in the guiding task)."""

    # s of simulated time per episode (chosen by the guiding study: docs/results/guiding.md)
    time_limit: float = 30.0
    # bins over [0, 1] of the 7 Table II features (neck yaw; guided robot's image centre, cos,
    # sin; cage's image centre, left edge, right edge); each detectable one also gets a bin
    # of its own for "not detected" (chosen by the guiding study: docs/results/guiding.md)
    feature_bins: tuple[int, ...] = (1, 3, 1, 1, 3, 1, 1)
    ydot_bins: int = 3  # bins of the estimator's prediction over [0, 1] (chosen)
    reward_overlap: float = 0.1  # guided robot and cage overlap in the image (paper)
    reward_toward: float = 1.0  # from an overlap, the guiding robot moves toward it (paper)
    reward_success: float = 10.0  # guided robot in the cage, seen there (paper)


@dataclass(frozen=True)
class EstimatorConfig:
    hours: float = 10.0  # simulated hours of random primitives (paper)
    worlds: int = 256  # vmapped worlds sharing them
    holdout_steps: int = 48  # segments (1 s) per world of a fill chunk and of the held-out check
    seed: int = 1


@dataclass(frozen=True)
class GuidingRunConfig:
    sets: int = 100  # (paper)
    episodes: int = 300  # (chosen; docs/results/guiding.md)
    seed: int = 0
    chunk: int = 2  # episodes per compiled call (never changes a number)


@dataclass(frozen=True)
class GuidingCheckpointConfig:
    every: int = 0  # resume checkpoints every this many episodes (0: at most once a minute)


@dataclass(frozen=True)
class GuidingExperiment:
    task: GuidingConfig = field(default_factory=GuidingConfig)
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    run: GuidingRunConfig = field(default_factory=GuidingRunConfig)
    checkpoint: GuidingCheckpointConfig = field(default_factory=GuidingCheckpointConfig)


@dataclass(frozen=True)
class GeneralizeRunConfig:
    """``jaxattn reproduce generalize`` (gymnax classic control; meshes in
    jaxattn.tasks.classic_control)."""

    sets: int = 100  # (paper: 100 sets a figure)
    episodes: int = 2000  # per environment (chosen; docs/results/generalize.md)
    seed: int = 0
    chunk: int = 100  # episodes per compiled call (never changes a number)


@dataclass(frozen=True)
class GeneralizeExperiment:
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    run: GeneralizeRunConfig = field(default_factory=GeneralizeRunConfig)


# Fields whose values are traced arrays (may be swept); all others are static.
SWEEPABLE = {
    "task.robot_radius",
    "task.move",
    "task.u0",
    "task.sigma2",
    "task.flip_every",
    "task.random_start_sign",
    "learner.alpha",
    "learner.lam",
    "learner.bias",
    "learner.epsilon",
    "learner.gamma",
}


# Fields that choose how a run executes and never change a number it computes: they are left
# out of the config that metrics.json, snapshots and resume identities record (a run started
# with one backend may be resumed with another; metrics.json's timing says which one ran).
EXECUTION_ONLY = ("run.backend",)


def to_dict(cfg) -> dict:
    """Every field that defines what a run computes, resolved, as plain JSON-able values
    (``EXECUTION_ONLY`` fields are left out)."""
    out = dataclasses.asdict(cfg)
    for name in EXECUTION_ONLY:
        *path, leaf = name.split(".")
        d = out
        for part in path:
            d = d.get(part, {}) if isinstance(d, dict) else {}
        if isinstance(d, dict):
            d.pop(leaf, None)

    def fix(x):
        if isinstance(x, dict):
            return {k: fix(v) for k, v in x.items()}
        if isinstance(x, tuple | list):
            return [fix(v) for v in x]
        return x

    return fix(out)


def from_dict(cls, data: dict):
    """Inverse of :func:`to_dict` (unknown keys are refused)."""
    kwargs = {}
    names = [f.name for f in fields(cls)]
    for key, value in data.items():
        if key not in names:
            raise ConfigError(key, value, f"unknown field; known: {', '.join(names)}")
        default = getattr(cls(), key)
        if dataclasses.is_dataclass(default):
            kwargs[key] = from_dict(type(default), value)
        elif isinstance(default, tuple):
            kwargs[key] = tuple(value)
        else:
            kwargs[key] = value
    return cls(**kwargs)


def field_names(cfg, prefix: str = "") -> list[str]:
    """Dotted names of every leaf field."""
    out = []
    for f in fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out += field_names(v, f"{prefix}{f.name}.")
        else:
            out.append(prefix + f.name)
    return out


def get_field(cfg, name: str):
    for part in name.split("."):
        cfg = getattr(cfg, part)
    return cfg


def _unknown(cfg, name: str, value) -> ConfigError:
    known = field_names(cfg)
    close = difflib.get_close_matches(name, known, n=1, cutoff=0.5)
    hint = f"unknown field; did you mean {close[0]}?" if close else "unknown field"
    return ConfigError(name, value, hint)


def _element_kind(cfg, name: str) -> type:
    """Element type of a tuple field, from its annotation (``tuple[int, ...]`` -> int)."""
    *path, leaf = name.split(".")
    for part in path:
        cfg = getattr(cfg, part)
    annotation = str(next(f.type for f in fields(cfg) if f.name == leaf))
    return int if "int" in annotation else float


def parse_value(cfg, name: str, text: str):
    """Parse ``text`` as a value of field ``name`` (its type is the default's type)."""
    if name not in field_names(cfg):
        raise _unknown(cfg, name, text)
    default = get_field(cfg, name)
    text = text.strip()
    if text == "":
        raise ConfigError(name, text, "empty value")

    def scalar(kind, t):
        t = t.strip()
        try:
            if kind is bool:
                if t.lower() in ("1", "true", "yes", "on"):
                    return True
                if t.lower() in ("0", "false", "no", "off"):
                    return False
                raise ValueError
            if kind is str:
                return t
            if kind is int:
                f = float(t)
                if not f.is_integer():
                    raise ValueError
                return int(f)
            return float(t)
        except ValueError:
            raise ConfigError(name, text, f"not a valid {kind.__name__}") from None

    if isinstance(default, tuple):
        kind = _element_kind(cfg, name)
        inner = _unbracket(text)
        if inner.strip() == "":
            raise ConfigError(name, text, "empty list")
        values = tuple(scalar(kind, p) for p in inner.split(","))
        if name.startswith("learner.") and len(values) == 1:
            values = values * _n_layers(cfg, len(default))  # one value sets every layer
        return values
    return scalar(type(default), text)


def _unbracket(text: str) -> str:
    """``[a,b]`` -> ``a,b`` (a list may be written either way); other text unchanged."""
    t = text.strip()
    return t[1:-1] if t.startswith("[") and t.endswith("]") else t


def _n_layers(cfg, fallback: int) -> int:
    learner = getattr(cfg, "learner", None)
    return getattr(learner, "layers", fallback) if learner is not None else fallback


def set_field(cfg, name: str, value):
    """A copy of ``cfg`` with dotted field ``name`` replaced."""
    head, _, rest = name.partition(".")
    if not rest:
        return replace(cfg, **{head: value})
    return replace(cfg, **{head: set_field(getattr(cfg, head), rest, value)})


def apply_sets(cfg, assignments: list[str]):
    """Apply ``FIELD=VALUE`` strings (the CLI's ``--set``)."""
    for a in assignments:
        name, eq, text = a.partition("=")
        if not eq:
            raise ConfigError(a, a, "expected FIELD=VALUE")
        cfg = set_field(cfg, name.strip(), parse_value(cfg, name.strip(), text))
    return cfg


def parse_sweep(cfg, text: str) -> tuple[str, list]:
    """``FIELD=V1,V2,...`` -> (field, values).

    A per-layer field (``learner.alpha``, ``learner.lam``) separates its sweep values with
    ``;`` and the layers of one value with ``,`` (``learner.alpha=0.05;0.08`` sweeps every layer
    together, 0.05 then 0.08; ``learner.alpha=0.08,0;0,0.08`` sweeps per-layer tuples), or
    brackets its tuples (``learner.alpha=[0.08,0],[0,0.08]``). ``learner.alpha=0.05,0.08``
    could mean either, so it is refused with that hint. The whole list may be bracketed too
    (``task.flip_every=[1,2]``).
    """
    name, eq, rest = text.partition("=")
    name = name.strip()
    if not eq:
        raise ConfigError("--sweep", text, "expected FIELD=V1,V2,...")
    if name not in field_names(cfg):
        raise _unknown(cfg, name, text)
    if name not in SWEEPABLE:
        raise ConfigError(
            name, rest, f"not sweepable (static shape); sweepable: {', '.join(sorted(SWEEPABLE))}"
        )
    per_layer = name.startswith("learner.") and isinstance(get_field(cfg, name), tuple)
    if per_layer and "," in rest and ";" not in rest and "[" not in rest:
        one = ";".join(p.strip() for p in rest.split(","))
        raise ConfigError(
            name,
            rest,
            f"ambiguous for a per-layer field: separate sweep values with ';' and layers with "
            f"',' (quote it): '{name}={one}' sweeps every layer together, "
            f"--set {name}={rest} sets one value per layer",
        )
    items = _sweep_items(name, rest, isinstance(get_field(cfg, name), tuple))
    if not items or any(not p.strip() for p in items):
        raise ConfigError(name, rest, "a sweep needs one or more comma-separated values")
    values = [parse_value(cfg, name, p) for p in items]
    if len(set(map(repr, values))) != len(values):
        raise ConfigError(name, rest, "sweep values must be distinct")
    return name, values


_GROUP = re.compile(r"\[([^\[\]]*)\]")


def _sweep_items(name: str, rest: str, per_layer: bool) -> list[str]:
    """A sweep's values: ``a,b`` or ``[a,b]``; per-layer ``a,b;c,d`` or ``[a,b],[c,d]``."""
    t = rest.strip()
    if per_layer and "[" in t:
        inner = t[1:-1] if t.startswith("[[") and t.endswith("]]") else t
        if _GROUP.sub("", inner).strip(" ,;"):
            raise ConfigError(name, rest, "expected per-layer lists like [0.08,0],[0,0.08]")
        return _GROUP.findall(inner)
    t = _unbracket(t)
    if not t.strip():
        return []
    return t.split(";" if per_layer and ";" in t else ",")


def _follow_layers(lc: LearnerConfig) -> LearnerConfig:
    """Per-layer values that are all equal (one value for every layer, as the defaults are)
    take ``layers`` entries; others are left for validation to check."""
    for name in ("alpha", "lam"):
        v = getattr(lc, name)
        if (
            isinstance(v, tuple)
            and v
            and len(set(v)) == 1
            and isinstance(lc.layers, int)
            and 1 <= lc.layers <= 3
            and len(v) != lc.layers
        ):
            lc = replace(lc, **{name: (v[0],) * lc.layers})
    return lc


def resolve(cfg: CaptureExperiment) -> CaptureExperiment:
    """Fill the fields whose defaults depend on others (``checkpoint.trials``; per-layer
    learner values of equal entries follow ``learner.layers``)."""
    cfg = replace(cfg, learner=_follow_layers(cfg.learner))
    if not cfg.checkpoint.trials and isinstance(cfg.run.trials, int) and cfg.run.trials >= 1:
        t = cfg.run.trials
        snaps = tuple(sorted({min(1000, t), t}))
        cfg = replace(cfg, checkpoint=replace(cfg.checkpoint, trials=snaps))
    return cfg


def _check(ok: bool, name: str, value, allowed: str):
    if not ok:
        raise ConfigError(name, value, allowed)


def _finite(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def _validate_learner(lc: LearnerConfig, allowed_layers=(1, 2, 3)) -> None:
    _check(
        isinstance(lc.layers, int)
        and not isinstance(lc.layers, bool)
        and lc.layers in allowed_layers,
        "learner.layers",
        lc.layers,
        f"must be one of {', '.join(map(str, allowed_layers))}",
    )
    n_layers = lc.layers
    for name in ("alpha", "lam"):
        v = getattr(lc, name)
        _check(
            isinstance(v, tuple) and len(v) == n_layers,
            f"learner.{name}",
            v,
            f"must have one value per layer ({n_layers})",
        )
    for a in lc.alpha:
        _check(_finite(a) and 0 <= a <= 1, "learner.alpha", lc.alpha, "each must be in [0, 1]")
    for lam in lc.lam:
        _check(_finite(lam), "learner.lam", lc.lam, "each must be a finite number")
    _check(_finite(lc.bias), "learner.bias", lc.bias, "must be a finite number")
    _check(
        _finite(lc.epsilon) and 0 <= lc.epsilon <= 1,
        "learner.epsilon",
        lc.epsilon,
        "must be in [0, 1]",
    )
    _check(_finite(lc.gamma) and 0 <= lc.gamma <= 1, "learner.gamma", lc.gamma, "must be in [0, 1]")


def _int_in(v, name: str, lo: int, hi: int) -> None:
    _check(
        isinstance(v, int) and not isinstance(v, bool) and lo <= v <= hi,
        name,
        v,
        f"must be an integer in [{lo}, {hi}]",
    )


def validate_guiding(cfg: GuidingExperiment) -> GuidingExperiment:
    """Check every field of the guiding experiment before anything compiles."""
    t, e, r = cfg.task, cfg.estimator, cfg.run
    _check(
        _finite(t.time_limit) and 1 <= t.time_limit <= 3600,
        "task.time_limit",
        t.time_limit,
        "must be a number of seconds in [1, 3600]",
    )
    _check(
        isinstance(t.feature_bins, tuple) and len(t.feature_bins) == 7,
        "task.feature_bins",
        t.feature_bins,
        "must have 7 values, one per Table II feature",
    )
    for b in t.feature_bins:
        _check(
            isinstance(b, int) and 1 <= b <= 64,
            "task.feature_bins",
            t.feature_bins,
            "each must be an integer in [1, 64]",
        )
    _int_in(t.ydot_bins, "task.ydot_bins", 1, 64)
    for name in ("reward_overlap", "reward_toward", "reward_success"):
        v = getattr(t, name)
        _check(_finite(v) and abs(v) <= 1e6, f"task.{name}", v, "must be a finite number")
    _validate_learner(cfg.learner, allowed_layers=(2,))  # the guiding task has two layers
    _check(
        _finite(e.hours) and 0 < e.hours <= 1000,
        "estimator.hours",
        e.hours,
        "must be a number of hours in (0, 1000]",
    )
    _int_in(e.worlds, "estimator.worlds", 1, 1_000_000)
    _int_in(e.holdout_steps, "estimator.holdout_steps", 1, 1_000_000)
    _int_in(e.seed, "estimator.seed", 0, 2**32 - 1)
    _int_in(r.sets, "run.sets", 1, 1_000_000)
    _int_in(r.episodes, "run.episodes", 1, 10_000_000)
    _int_in(r.seed, "run.seed", 0, 2**32 - 1)
    _int_in(r.chunk, "run.chunk", 1, 1_000_000)
    _int_in(cfg.checkpoint.every, "checkpoint.every", 0, 10_000_000)
    return cfg


def validate_generalize(cfg: GeneralizeExperiment) -> GeneralizeExperiment:
    """Check every field of the generalisation experiment before anything compiles."""
    _validate_learner(cfg.learner)
    r = cfg.run
    _int_in(r.sets, "run.sets", 1, 1_000_000)
    _int_in(r.episodes, "run.episodes", 1, 10_000_000)
    _int_in(r.seed, "run.seed", 0, 2**32 - 1)
    _int_in(r.chunk, "run.chunk", 1, 1_000_000)
    return cfg


def validate(cfg: CaptureExperiment) -> CaptureExperiment:
    """Check every field (types, ranges, combinations) before anything compiles."""
    t, lc, r, c = cfg.task, cfg.learner, cfg.run, cfg.checkpoint
    for name in ("robot_radius", "move", "u0", "start_gap", "speed", "dt"):
        v = getattr(t, name)
        _check(_finite(v), f"task.{name}", v, "must be a finite number")
    _check(t.robot_radius > 0, "task.robot_radius", t.robot_radius, "must be > 0")
    _check(t.move > 0, "task.move", t.move, "must be > 0")
    _check(t.u0 >= 0, "task.u0", t.u0, "must be >= 0")
    _check(
        _finite(t.sigma2) and t.sigma2 > 0, "task.sigma2", t.sigma2, "must be a finite number > 0"
    )
    _check(
        isinstance(t.flip_every, int) and t.flip_every >= 1,
        "task.flip_every",
        t.flip_every,
        "must be an integer >= 1",
    )
    _check(t.start_gap > 0, "task.start_gap", t.start_gap, "must be > 0")
    _check(t.speed > 0, "task.speed", t.speed, "must be > 0")
    _check(t.dt > 0, "task.dt", t.dt, "must be > 0")
    steps = t.start_gap / (t.speed * t.dt)
    _check(
        abs(steps - round(steps)) < 1e-6 and round(steps) >= 1,
        "task.start_gap",
        t.start_gap,
        f"must be a whole number (>= 1) of steps speed*dt = {t.speed * t.dt:g} m",
    )
    _check(round(steps) <= 10_000, "task.start_gap", t.start_gap, "at most 10000 steps a trial")
    for name in ("dx_range", "ydot_range"):
        v = getattr(t, name)
        _check(
            len(v) == 2 and all(_finite(x) for x in v) and v[0] < v[1],
            f"task.{name}",
            v,
            "must be two finite numbers, low < high",
        )
    for name in ("dx_cells", "dy_cells", "ydot_cells"):
        v = getattr(t, name)
        _check(
            isinstance(v, int) and 1 <= v <= 100_000,
            f"task.{name}",
            v,
            "must be an integer in [1, 100000]",
        )
    _validate_learner(lc)
    _check(
        isinstance(r.sets, int) and 1 <= r.sets <= 10_000_000,
        "run.sets",
        r.sets,
        "must be an integer in [1, 10000000]",
    )
    _check(
        isinstance(r.trials, int) and 1 <= r.trials <= 100_000_000,
        "run.trials",
        r.trials,
        "must be an integer in [1, 100000000]",
    )
    _check(
        isinstance(r.seed, int) and 0 <= r.seed < 2**32,
        "run.seed",
        r.seed,
        "must be an integer in [0, 2**32)",
    )
    _check(
        isinstance(r.chunk, int) and r.chunk >= 1, "run.chunk", r.chunk, "must be an integer >= 1"
    )
    _check(r.backend in BACKENDS, "run.backend", r.backend, f"must be one of {', '.join(BACKENDS)}")
    for tr in c.trials:
        _check(
            isinstance(tr, int) and 1 <= tr <= r.trials,
            "checkpoint.trials",
            c.trials,
            f"each must be an integer in [1, run.trials={r.trials}]",
        )
    _check(
        isinstance(c.every, int) and c.every >= 0,
        "checkpoint.every",
        c.every,
        "must be an integer >= 0 (0: only at checkpoint.trials)",
    )
    return cfg

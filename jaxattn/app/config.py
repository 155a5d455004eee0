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
import re
from dataclasses import MISSING, dataclass, field, fields, replace

from jaxattn.core import checks
from jaxattn.core import defaults as D
from jaxattn.core.errors import ConfigError
from jaxattn.trainer.options import BACKENDS

Range = checks.Rule  # the values a config field takes (jaxattn.core.checks.Rule)


def bounded(default=MISSING, *, factory=MISSING, rule: Range | None = None, **range_args):
    """A dataclass field with its :class:`Range` beside it: ``rule`` (one of the shared rules
    of :mod:`jaxattn.core.checks`) with ``range_args`` changed, or a rule of ``range_args``."""
    if rule is None:
        rule = Range(**range_args)
    elif range_args:
        rule = replace(rule, **range_args)
    meta = {"range": rule}
    if factory is not MISSING:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


def check_fields(section, prefix: str) -> None:
    """Check every field of ``section`` that declares a :class:`Range`, in declaration order;
    the first bad one raises :class:`ConfigError` named ``prefix.field``."""
    for f in fields(section):
        bound = f.metadata.get("range")
        if bound is None:
            continue
        value = getattr(section, f.name)
        why = bound.problem(value)
        if why is not None:
            raise ConfigError(f"{prefix}.{f.name}", value, why)


_P, _T, _R = D.CAPTURE_PARAMS, D.CAPTURE_TASK, checks.CAPTURE
_POSITIVE = {"rule": checks.POSITIVE}
_CELLS = {"lo": 1, "hi": 100_000, "integer": True}


@dataclass(frozen=True)
class CaptureConfig:
    """The capture task (docs/spec.md §2); defaults from :mod:`jaxattn.core.defaults`, the
    traced fields' rules from :data:`jaxattn.core.checks.CAPTURE` (the trainer's too)."""

    robot_radius: float = bounded(_P["robot_radius"], rule=_R["robot_radius"])  # R [m] (paper)
    move: float = bounded(_P["move"], rule=_R["move"])  # Delta [m] (paper)
    u0: float = bounded(_P["u0"], rule=_R["u0"])  # |u| (paper)
    sigma2: float = bounded(_P["sigma2"], rule=_R["sigma2"])  # sigma^2 [m^2] (paper)
    flip_every: int = bounded(_P["flip_every"], rule=_R["flip_every"])  # n (paper: 1)
    random_start_sign: bool = _P["random_start_sign"]  # (chosen)
    start_gap: float = bounded(_T["start_gap"], **_POSITIVE)  # [m] (paper)
    speed: float = bounded(_T["speed"], **_POSITIVE)  # v [m/s] (paper)
    dt: float = bounded(_T["dt"], **_POSITIVE)  # [s] (paper)
    dx_range: tuple[float, float] = _T["dx_range"]  # (chosen)
    dx_cells: int = bounded(_T["dx_cells"], **_CELLS)  # (chosen)
    dy_cells: int = bounded(_T["dy_cells"], **_CELLS)  # (chosen) one a step
    ydot_range: tuple[float, float] = _T["ydot_range"]  # [m/s] (chosen)
    ydot_cells: int = bounded(_T["ydot_cells"], **_CELLS)  # (chosen)


_LR = checks.LEARNER


@dataclass(frozen=True)
class LearnerConfig:
    """The learners (docs/spec.md §1, §2.1). ``alpha`` and ``lam`` are per layer (``layers``
    entries); one value sets every layer, and equal values follow ``layers`` when it changes.
    The rules: :data:`jaxattn.core.checks.LEARNER` (the trainer's too)."""

    alpha: tuple[float, ...] = bounded((D.ALPHA, D.ALPHA), rule=_LR["alpha"], each=True)  # (paper)
    lam: tuple[float, ...] = bounded((D.LAM, D.LAM), rule=_LR["lam"], each=True)  # (paper)
    bias: float = bounded(D.BIAS, rule=_LR["bias"])  # b, optimistic action selection (paper)
    epsilon: float = bounded(D.EPSILON, rule=_LR["epsilon"])  # (chosen)
    gamma: float = bounded(D.GAMMA, rule=_LR["gamma"])  # (chosen)
    layers: int = 2  # K nested layers (static): 2 is the paper's system; 1 or 3 (docs/spec.md §2.1)


@dataclass(frozen=True)
class RunConfig:
    sets: int = bounded(D.SETS, rule=checks.SETS)  # (paper)
    trials: int = bounded(D.TRIALS, rule=checks.RUN_TRIALS)  # (paper)
    seed: int = bounded(0, rule=checks.SEED)
    chunk: int = bounded(1000, lo=1, integer=True)  # trials per compiled call (no number moves)
    # how a chunk runs: "auto" takes the fused GPU kernel on a GPU when the task supports it,
    # else XLA; "xla"; "pallas" (on a CPU the interpreted kernel: slow, for tests)
    backend: str = bounded("auto", choices=BACKENDS)


@dataclass(frozen=True)
class CheckpointConfig:
    # Q-table snapshots after these trials; None resolves to "early" and "final":
    # (min(1000, run.trials), run.trials), i.e. (1000, 20000) at paper scale; () takes none
    # (`--set checkpoint.trials=`: no snapshots, and so no Fig. 4, policy.png, dominance.json)
    trials: tuple[int, ...] | None = None
    # resume checkpoints every this many trials (0: only at snapshots)
    every: int = bounded(
        0, lo=0, integer=True, text="must be an integer >= 0 (0: only at checkpoint.trials)"
    )


@dataclass(frozen=True)
class CaptureExperiment:
    task: CaptureConfig = field(default_factory=CaptureConfig)
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    run: RunConfig = field(default_factory=RunConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)


_BINS = {"lo": 1, "hi": 64, "integer": True}
_REWARD = {"lo": -1e6, "hi": 1e6, "text": "must be a finite number"}


@dataclass(frozen=True)
class GuidingConfig:
    """The guiding learning task (docs/spec.md §3; its meshes are chosen in the guiding task)."""

    # docs/spec.md §3: the library's GuidingParams and GuidingTask read the same defaults
    time_limit: float = bounded(
        D.GUIDING_TIME_LIMIT, lo=1, hi=3600, text="must be a number of seconds in [1, 3600]"
    )  # s of simulated time per episode (chosen by the guiding study)
    # bins over [0, 1] of the 7 Table II features (neck yaw; guided robot's image centre, cos,
    # sin; cage's image centre, left edge, right edge), each detectable one with a bin of its
    # own for "not detected" (chosen by the guiding study)
    feature_bins: tuple[int, ...] = bounded(
        tuple(D.GUIDING_FEATURE_BINS.values()), each=True, **_BINS
    )
    ydot_bins: int = bounded(D.GUIDING_YDOT_BINS, **_BINS)  # the estimator's prediction (chosen)
    reward_overlap: float = bounded(D.GUIDING_REWARDS["reward_overlap"], **_REWARD)  # (paper)
    reward_toward: float = bounded(D.GUIDING_REWARDS["reward_toward"], **_REWARD)  # (paper)
    reward_success: float = bounded(D.GUIDING_REWARDS["reward_success"], **_REWARD)  # (paper)


_SEED = {"lo": 0, "hi": 2**32 - 1, "integer": True}
_MILLION = {"lo": 1, "hi": 1_000_000, "integer": True}


@dataclass(frozen=True)
class EstimatorConfig:
    hours: float = bounded(10.0, lo=0, lo_open=True, hi=1000,
                           text="must be a number of hours in (0, 1000]")  # (paper)  # fmt: skip
    worlds: int = bounded(256, **_MILLION)  # vmapped worlds sharing them
    # segments (1 s) per world of a fill chunk and of the held-out check
    holdout_steps: int = bounded(48, **_MILLION)
    seed: int = bounded(1, **_SEED)


@dataclass(frozen=True)
class GuidingRunConfig:
    sets: int = bounded(100, **_MILLION)  # (paper)
    episodes: int = bounded(300, lo=1, hi=10_000_000, integer=True)  # (chosen; results/guiding)
    seed: int = bounded(0, **_SEED)
    chunk: int = bounded(2, **_MILLION)  # episodes per compiled call (never changes a number)


@dataclass(frozen=True)
class GuidingCheckpointConfig:
    # resume checkpoints every this many episodes (0: at most once a minute)
    every: int = bounded(0, lo=0, hi=10_000_000, integer=True)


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

    sets: int = bounded(100, **_MILLION)  # (paper: 100 sets a figure)
    # per environment (chosen; docs/results/generalize.md)
    episodes: int = bounded(2000, lo=1, hi=10_000_000, integer=True)
    seed: int = bounded(0, **_SEED)
    chunk: int = bounded(100, **_MILLION)  # episodes per compiled call (never changes a number)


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
        elif isinstance(default, tuple) or (default is None and isinstance(value, list)):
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


def _annotation(cfg, name: str) -> str:
    *path, leaf = name.split(".")
    for part in path:
        cfg = getattr(cfg, part)
    return str(next(f.type for f in fields(cfg) if f.name == leaf))


def _is_list_field(cfg, name: str) -> bool:
    return "tuple" in _annotation(cfg, name)


def _element_kind(cfg, name: str) -> type:
    """Element type of a tuple field, from its annotation (``tuple[int, ...]`` -> int)."""
    return int if "int" in _annotation(cfg, name) else float


def parse_value(cfg, name: str, text: str):
    """Parse ``text`` as a value of field ``name`` (its type is the default's type)."""
    if name not in field_names(cfg):
        raise _unknown(cfg, name, text)
    default = get_field(cfg, name)
    text = text.strip()
    listed = isinstance(default, tuple) or (default is None and _is_list_field(cfg, name))
    if listed and _unbracket(text).strip() == "":
        return ()  # an empty list: validation says where one is allowed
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

    if listed:
        kind = _element_kind(cfg, name)
        values = tuple(scalar(kind, p) for p in _unbracket(text).split(","))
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


def parse_sweep(cfg, text: str, sweepable=None) -> tuple[str, list]:
    """``FIELD=V1,V2,...`` -> (field, values).

    A per-layer field (``learner.alpha``, ``learner.lam``) separates its sweep values with
    ``;`` and the layers of one value with ``,`` (``learner.alpha=0.05;0.08`` sweeps every layer
    together, 0.05 then 0.08; ``learner.alpha=0.08,0;0,0.08`` sweeps per-layer tuples), or
    brackets its tuples (``learner.alpha=[0.08,0],[0,0.08]``). ``learner.alpha=0.05,0.08``
    could mean either, so it is refused with that hint. The whole list may be bracketed too
    (``task.flip_every=[1,2]``). ``sweepable``: the fields a sweep may change (default:
    :data:`SWEEPABLE`, the capture task's and the learners' traced fields).
    """
    sweepable = SWEEPABLE if sweepable is None else sweepable
    name, eq, rest = text.partition("=")
    name = name.strip()
    if not eq:
        raise ConfigError("--sweep", text, "expected FIELD=V1,V2,...")
    if name not in field_names(cfg):
        raise _unknown(cfg, name, text)
    if name not in sweepable:
        why = "static shape" if name not in SWEEPABLE else "this experiment does not sweep it"
        raise ConfigError(
            name, rest, f"not sweepable ({why}); sweepable: {', '.join(sorted(sweepable))}"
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


def parse_sweeps(cfg, texts, sweepable=None) -> list[tuple[str, list]]:
    """Several ``--sweep FIELD=V1,V2,...`` (:func:`parse_sweep` each) -> ``[(field, values)]``,
    the axes of a grid whose points are the Cartesian product of the values (first field
    outermost). A field given twice is refused."""
    axes = [parse_sweep(cfg, t, sweepable) for t in texts]
    names = [name for name, _ in axes]
    for i, name in enumerate(names):
        if name in names[:i]:
            raise ConfigError("--sweep", name, "each field may be swept once (one --sweep each)")
    return axes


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
    if cfg.checkpoint.trials is None and isinstance(cfg.run.trials, int) and cfg.run.trials >= 1:
        t = cfg.run.trials
        snaps = tuple(sorted({min(1000, t), t}))
        cfg = replace(cfg, checkpoint=replace(cfg.checkpoint, trials=snaps))
    return cfg


def _check(ok: bool, name: str, value, allowed: str):
    if not ok:
        raise ConfigError(name, value, allowed)


def validate_learner(lc: LearnerConfig, allowed_layers=(1, 2, 3)) -> None:
    """The learner's fields: their ranges, and the rules that tie them to ``layers``."""
    _check(
        isinstance(lc.layers, int)
        and not isinstance(lc.layers, bool)
        and lc.layers in allowed_layers,
        "learner.layers",
        lc.layers,
        f"must be one of {', '.join(map(str, allowed_layers))}",
    )
    for name in ("alpha", "lam"):
        v = getattr(lc, name)
        _check(
            isinstance(v, tuple) and len(v) == lc.layers,
            f"learner.{name}",
            v,
            f"must have one value per layer ({lc.layers})",
        )
    check_fields(lc, "learner")


def validate(cfg: CaptureExperiment) -> CaptureExperiment:
    """Check every field (types, ranges, combinations) before anything compiles: the ranges
    declared beside the fields (:class:`Range`), then the rules that tie fields together."""
    t, r, c = cfg.task, cfg.run, cfg.checkpoint
    check_fields(t, "task")
    steps = t.start_gap / (t.speed * t.dt)
    _check(
        abs(steps - round(steps)) < 1e-6 and round(steps) >= 1,
        "task.start_gap",
        t.start_gap,
        f"must be a whole number (>= 1) of steps speed*dt = {t.speed * t.dt:g} m",
    )
    _check(round(steps) <= 10_000, "task.start_gap", t.start_gap, "at most 10000 steps a trial")
    step_gap = checks.POSITIVE.problem(t.speed * t.dt)  # the mesh's dy and the task use it
    _check(step_gap is None, "task.dt", t.dt, f"speed * dt = {t.speed * t.dt:g} m {step_gap}")
    for name, cells in (("dx_range", t.dx_cells), ("ydot_range", t.ydot_cells)):
        v = getattr(t, name)
        pair = isinstance(v, tuple | list) and len(v) == 2
        why = checks.interval_problem(*v, cells) if pair else "must be two numbers, low < high"
        _check(why is None, f"task.{name}", v, why)
    validate_learner(cfg.learner)
    n_cells = t.dx_cells * t.dy_cells * t.ydot_cells ** (cfg.learner.layers - 1)
    _check(
        n_cells <= checks.CELLS_MAX,
        "task.dx_cells",
        t.dx_cells,
        f"the deepest layer's mesh has {n_cells} cells (dx_cells x dy_cells x ydot_cells per "
        f"layer beyond the first), at most {checks.CELLS_MAX} (cell indices are int32)",
    )
    check_fields(r, "run")
    _check(isinstance(c.trials, tuple), "checkpoint.trials", c.trials, "must be a list of trials")
    for tr in c.trials:
        _check(
            isinstance(tr, int) and 1 <= tr <= r.trials,
            "checkpoint.trials",
            c.trials,
            f"each must be an integer in [1, run.trials={r.trials}]",
        )
    check_fields(c, "checkpoint")
    return cfg

"""The values a run may hold, each rule written once.

The experiment configs (:mod:`jaxattn.app.config`) declare these rules beside their fields, and
the trainer (:func:`jaxattn.trainer.train.train`, :func:`jaxattn.trainer.evaluate.evaluate`)
checks the parameters and sizes it is given with the same rules and messages before anything
compiles: a bad value is a :class:`~jaxattn.core.errors.ConfigError`, one line naming the field,
the value and what is allowed.

The compiled program holds its numbers as float32 and its trial indices as int32. A number rule
therefore holds for the value and for the float32 value the program computes with: a number
float32 cannot hold (``|x|`` above :data:`F32_MAX`) is refused, and so is one that float32
rounds to 0 or to a subnormal (which a GPU flushes to 0) where the rule refuses 0.
"""

from __future__ import annotations

import math
import numbers
import struct
from dataclasses import dataclass, replace

from jaxattn.core.errors import ConfigError

F32_MAX = 3.4028234663852886e38  # the largest finite float32
F32_TINY = 1.1754943508222875e-38  # the smallest normal float32
INT32_MAX = 2**31 - 1
# Trial indices are int32: a run's trials are 0 .. TRIAL_END - 1.
TRIAL_END = 2**31
# The first evaluation trial (jaxattn.trainer.evaluate); training runs stay below it.
EVAL_TRIAL0 = 2**30


def float32(x: float) -> float:
    """``x`` as the compiled program holds it: rounded to float32, ``±inf`` beyond
    :data:`F32_MAX`, and 0 for a subnormal."""
    if not math.isfinite(x):
        return x
    try:
        y = struct.unpack("<f", struct.pack("<f", x))[0]
    except OverflowError:
        return math.copysign(math.inf, x)
    return 0.0 if abs(y) < F32_TINY else y


def _number(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def _fmt(x) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


@dataclass(frozen=True)
class Rule:
    """The values a field takes.

    Numbers in ``[lo, hi]`` (``lo_open``/``hi_open``: the bound excluded; None: unbounded),
    whole numbers with ``integer``, one of ``choices``; with ``each``, a tuple whose every entry
    is. Without ``integer`` a number is held as float32 (see the module docstring); ``nan``
    allows NaN too (a value that is not there). ``text`` is what the error says is allowed
    (default: from the bounds); ``finite_text``, what it says of a value that is not a finite
    number (default: ``text``)."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    integer: bool = False
    each: bool = False
    choices: tuple = ()
    text: str = ""
    finite_text: str = ""
    nan: bool = False

    @property
    def allowed(self) -> str:
        if self.text:
            return self.text
        if self.choices:
            return f"must be one of {', '.join(map(str, self.choices))}"
        kind = "an integer " if self.integer else ""
        lo, hi = self.lo, self.hi
        if lo is not None and hi is not None:
            left, right = "(" if self.lo_open else "[", ")" if self.hi_open else "]"
            text = f"must be {kind}in {left}{_fmt(lo)}, {_fmt(hi)}{right}"
        elif lo is not None:
            text = f"must be {kind}{'>' if self.lo_open else '>='} {_fmt(lo)}"
        else:
            text = "must be an integer" if self.integer else "must be a finite number"
        if self.nan:
            text += " or NaN"
        return ("each " + text) if self.each else text

    def one(self) -> Rule:
        """The rule of one entry of an ``each`` rule."""
        return replace(self, each=False)

    def problem(self, value) -> str | None:
        """What is wrong with ``value`` (the allowed text), or None."""
        if self.each and not isinstance(value, tuple):
            return self.allowed
        for x in value if self.each else (value,):
            why = self._problem(x)
            if why is not None:
                return why
        return None

    def _problem(self, x) -> str | None:
        if self.choices:
            return None if x in self.choices else self.allowed
        if not _number(x) or (self.integer and not isinstance(x, int)):
            return self.allowed
        if self.nan and isinstance(x, float) and math.isnan(x):
            return None
        if not self.integer and not math.isfinite(x):
            return self.finite_text or self.allowed
        if not self._within(x):
            return self.allowed
        if self.integer:
            return None
        held = float32(x)
        if not math.isfinite(held):
            return f"{self.finite_text or self.allowed}; float32 holds |x| <= {F32_MAX:g}"
        if not self._within(held):
            return f"{self.allowed}; float32 rounds it to {held:g}"
        return None

    def _within(self, x) -> bool:
        lo, hi = self.lo, self.hi
        if lo is not None and (x < lo or (self.lo_open and x == lo)):
            return False
        return not (hi is not None and (x > hi or (self.hi_open and x == hi)))

    def check(self, name: str, value) -> None:
        """Raise :class:`ConfigError` named ``name`` if ``value`` breaks the rule."""
        why = self.problem(value)
        if why is not None:
            raise ConfigError(name, value, why)


# -- numbers ---------------------------------------------------------------------------------------
FINITE = Rule()  # any number float32 holds
POSITIVE = Rule(lo=0, lo_open=True, finite_text="must be a finite number")
NON_NEGATIVE = Rule(lo=0, finite_text="must be a finite number")
UNIT = Rule(lo=0, hi=1)
INT32 = Rule(lo=-(2**31), hi=INT32_MAX, integer=True)
UINT32 = Rule(lo=0, hi=2**32 - 1, integer=True)

# -- the learners' parameters (jaxattn.core.learners.LearnerParams; LearnerConfig) -----------------
LEARNER = {
    "alpha": UNIT,  # each layer's
    "lam": FINITE,  # each layer's
    "bias": FINITE,
    "epsilon": UNIT,
    "gamma": UNIT,
}

_AT_MOST_INT32 = f"must be an integer >= 1, at most {INT32_MAX} (int32)"

# -- the capture task's traced parameters (jaxattn.tasks.capture.CaptureParams; CaptureConfig) ----
CAPTURE = {
    "robot_radius": POSITIVE,
    "move": POSITIVE,
    "u0": NON_NEGATIVE,
    "sigma2": Rule(lo=0, lo_open=True, text="must be a finite number > 0"),
    "flip_every": Rule(lo=1, hi=INT32_MAX, integer=True, text=_AT_MOST_INT32),
}

# -- sizes -----------------------------------------------------------------------------------------
SETS = Rule(lo=1, hi=10_000_000, integer=True)  # sets of a run (RunConfig.sets, train's sets)
# trials of a training run (RunConfig.trials): below EVAL_TRIAL0, so no evaluation trial is one
RUN_TRIALS = Rule(lo=1, hi=100_000_000, integer=True)
# trials of a train call: trial indices 0 .. trials - 1 are int32
TRIALS = Rule(lo=1, hi=TRIAL_END, integer=True,
              text=f"must be an integer in [1, {TRIAL_END}] (trial indices are int32)")  # fmt: skip
# trials of an evaluation from EVAL_TRIAL0 (evaluate's trials; the command's --greedy, 0: none)
EVAL_TRIALS = Rule(lo=0, hi=TRIAL_END - EVAL_TRIAL0, integer=True)
SEED = Rule(lo=0, hi=2**32, hi_open=True, integer=True, text="must be an integer in [0, 2**32)")


def whole(x):
    """``x`` as a Python int where it is an integer of any type (NumPy's too), else ``x``
    itself (so that a rule with ``integer`` refuses a float or a bool)."""
    if isinstance(x, numbers.Integral) and not isinstance(x, bool):
        return int(x)
    return x


def interval_problem(low, high, cells) -> str | None:
    """What the compiled program cannot hold of one mesh dimension (``cells`` cells over
    ``[low, high]``, binned in float32 at ``cells / (high - low)`` a unit), or None."""
    if not all(isinstance(x, numbers.Real) and not isinstance(x, bool) for x in (low, high)):
        return "must be two finite numbers, low < high"
    low, high = float(low), float(high)
    lo, hi = float32(low), float32(high)
    if not (math.isfinite(low) and math.isfinite(high) and low < high):
        return "must be two finite numbers, low < high"
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return f"must be two finite numbers, low < high; float32 holds |x| <= {F32_MAX:g}"
    if not lo < hi:
        return f"must be two finite numbers, low < high; float32 rounds them to {lo:g}, {hi:g}"
    scale = float32(cells / (high - low))
    if not math.isfinite(scale) or scale <= 0:
        return f"its {cells} cells are too narrow for float32 (cells / (high - low) = {scale:g})"
    return None


CELLS_MAX = INT32_MAX + 1  # cell indices are int32: a mesh has at most this many cells

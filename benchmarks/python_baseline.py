"""Baseline (b): one run of the capture task as a plain Python loop.

Python floats and lists, the standard library's ``random``; no NumPy in the loop. The semantics
are those of :mod:`benchmarks.numpy_baseline` and the JAX trainer: ``Q = lam1*Q1 + lam2*Q2 + b``,
epsilon-greedy with uniform random tie-breaking, SARSA with one shared TD error over both layers,
``delta = r - Q(s, a)`` at the terminal transition. Imports nothing from JAX.
"""

from __future__ import annotations

import math
import random
import time

from jaxattn.app.config import CaptureExperiment

LEARNERS = ("sarsa1", "sarsa2", "proposed")
REFERENCES = ("reference1", "reference2")
_MASKS = {"sarsa1": (1.0, 0.0), "sarsa2": (0.0, 1.0), "proposed": (1.0, 1.0)}


def _bin(x: float, low: float, high: float, cells: int) -> int:
    x = min(max(x, low), high)
    return min(max(int(math.floor((x - low) / ((high - low) / cells))), 0), cells - 1)


def run_one(name: str, trials: int, *, cfg: CaptureExperiment | None = None, seed: int = 0,
            tables: list | None = None) -> list[bool]:  # fmt: skip
    """Success of each trial of one run of ``name`` (a learner or a reference). If ``tables``
    is a list, the final flat tables ``Q1``, ``Q2`` (index ``3 * cell + action``) go into it."""
    cfg = cfg or CaptureExperiment()
    t, lc = cfg.task, cfg.learner
    rng = random.Random(seed)
    n_steps = int(round(t.start_gap / (t.speed * t.dt)))
    step_gap = t.speed * t.dt
    dy_low, dy_high = 0.5 * step_gap, t.start_gap + 0.5 * step_gap
    nx, ny, nz = t.dx_cells, t.dy_cells, t.ydot_cells
    sigma = math.sqrt(t.sigma2)
    learner = name in _MASKS
    m1, m2 = _MASKS.get(name, (0.0, 0.0))
    a1, a2 = lc.alpha[0] * m1, lc.alpha[1] * m2
    par = (lc.lam[0] * m1, lc.lam[1] * m2, a1, a2, lc.epsilon, lc.gamma, lc.bias)
    q1 = [0.0] * (nx * ny * 3)
    q2 = [0.0] * (nx * ny * nz * 3)
    out = []
    for _ in range(trials):
        u = -t.u0 if (t.random_start_sign and rng.random() < 0.5) else t.u0
        p = x_r = ydot = 0.0
        prev = None  # (index into q1, index into q2, Q(s, a))
        for k in range(n_steps):
            if learner:
                c1 = _bin(p - x_r, *t.dx_range, nx) * ny + _bin(
                    t.start_gap - k * step_gap, dy_low, dy_high, ny
                )
                c2 = c1 * nz + _bin(ydot, *t.ydot_range, nz)
                a, prev = _learner_step(rng, q1, q2, c1, c2, prev, par)
            else:
                err = (p if name == "reference1" else p + u) - x_r
                a = 2 if err > 0.5 * t.move else (0 if err < -0.5 * t.move else 1)
            x_r += (a - 1) * t.move
            disp = u + sigma * rng.gauss(0.0, 1.0)
            p += disp
            ydot = disp / t.dt
            if (k + 1) % t.flip_every == 0:
                u = -u
        caught = abs(p - x_r) <= t.robot_radius
        if learner:
            i1, i2, pq = prev
            delta = (1.0 if caught else -1.0) - pq  # terminal: r - Q(s, a)
            q1[i1] += a1 * delta
            q2[i2] += a2 * delta
        out.append(caught)
    if tables is not None:
        tables += [q1, q2]
    return out


def _learner_step(rng, q1, q2, c1: int, c2: int, prev, par) -> tuple[int, tuple]:
    """A learner's step at cells ``c1``, ``c2``: its epsilon-greedy action, with the SARSA
    update of the previous transition ``prev`` (reward 0) in place; returns the action and
    this transition ``(index into q1, index into q2, Q(s, a))``."""
    l1, l2, a1, a2, eps, gamma, bias = par
    q = [l1 * q1[3 * c1 + b] + l2 * q2[3 * c2 + b] + bias for b in range(3)]
    if rng.random() < eps:
        a = rng.randrange(3)
    else:
        best = max(q)
        a = rng.choice([b for b in range(3) if q[b] == best])
    q_sa = q[a]
    if prev is not None:
        i1, i2, pq = prev
        delta = gamma * q_sa - pq
        q1[i1] += a1 * delta
        q2[i2] += a2 * delta
        if i1 == 3 * c1 + a:  # read Q(s, a) again where the update touched it
            q_sa += l1 * a1 * delta
        if i2 == 3 * c2 + a:
            q_sa += l2 * a2 * delta
    return a, (3 * c1 + a, 3 * c2 + a, q_sa)


def run(sets: int, trials: int, *, names: tuple[str, ...] = LEARNERS + REFERENCES,
        cfg: CaptureExperiment | None = None, seed: int = 0) -> tuple:  # fmt: skip
    """``sets`` independent runs of every name, one after the other: ``(success
    [sets][names][trials], names, seconds)``."""
    t0 = time.perf_counter()
    out = [[run_one(n, trials, cfg=cfg, seed=(seed * 1_000_003 + s) * 16 + i)
            for i, n in enumerate(names)] for s in range(sets)]  # fmt: skip
    return out, tuple(names), time.perf_counter() - t0


def throughput(trials: int, seed: int = 0, repeats: int = 1) -> dict:
    """Learner steps/s of one run, for each of the three learners in turn; median of repeats."""
    t = CaptureExperiment().task
    n_steps = int(round(t.start_gap / (t.speed * t.dt)))
    times = []
    for r in range(repeats):
        t0 = time.perf_counter()
        for i, n in enumerate(LEARNERS):
            run_one(n, trials, seed=seed + 10 * r + i)
        times.append(time.perf_counter() - t0)
    steps = len(LEARNERS) * trials * n_steps
    sec = sorted(times)[len(times) // 2]
    return {"runs": 1, "trials": trials * len(LEARNERS), "learner_steps": steps, "run_s": sec,
            "run_s_all": times, "steps_per_s": steps / sec}  # fmt: skip

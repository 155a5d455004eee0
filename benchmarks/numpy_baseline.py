"""Baseline (a): the capture task's learners and references in NumPy, vectorised over runs.

As a careful researcher would write it without JAX: float32 tables of all runs of a layer in one
``[runs, cells, n_actions]`` array, one fancy-index gather and ``+=`` per layer and step (each run
owns its row, so ``+=`` is exact), random numbers drawn in bulk once per trial, and the agent's
path once per set and trial (every run of a set meets the same agent, as in the JAX trainer).
The three learners share one code path (``sarsa1``: ``alpha2 = lam2 = 0``; ``sarsa2``: ``alpha1
= lam1 = 0``): ``Q = lam1*Q1 + lam2*Q2 + b``, epsilon-greedy with uniform random tie-breaking,
SARSA with one TD error shared by both layers, ``r - Q(s, a)`` at the terminal transition.
It shares no random numbers with JAX (agreement is statistical: ``tests/test_bench.py``) and
imports nothing from JAX.
"""

from __future__ import annotations

import time

import numpy as np

from jaxattn.app.config import CaptureExperiment

F = np.float32
LEARNERS = ("sarsa1", "sarsa2", "proposed")
REFERENCES = ("reference1", "reference2")


def learner_params(cfg: CaptureExperiment) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """name -> (alpha [2], lam [2]) of the paper's three systems."""
    a = np.asarray(cfg.learner.alpha, F)
    lam = np.asarray(cfg.learner.lam, F)
    masks = {"sarsa1": (1, 0), "sarsa2": (0, 1), "proposed": (1, 1)}
    return {n: (a * np.asarray(m, F), lam * np.asarray(m, F)) for n, m in masks.items()}


class Geometry:
    """Derived constants of the capture task and its meshes."""

    def __init__(self, cfg: CaptureExperiment):
        t = cfg.task
        self.n_steps = int(round(t.start_gap / (t.speed * t.dt)))
        self.step_gap = F(t.speed * t.dt)
        self.start_gap = F(t.start_gap)
        self.dt = F(t.dt)
        self.low = np.asarray([t.dx_range[0], 0.5 * t.speed * t.dt, t.ydot_range[0]], F)
        self.high = np.asarray([t.dx_range[1], t.start_gap + 0.5 * t.speed * t.dt,
                                t.ydot_range[1]], F)  # fmt: skip
        self.cells = np.asarray([t.dx_cells, t.dy_cells, t.ydot_cells], np.int64)
        self.width = ((self.high - self.low) / self.cells).astype(F)
        self.n1 = int(t.dx_cells * t.dy_cells)
        self.n2 = self.n1 * int(t.ydot_cells)

    def bins(self, x: np.ndarray, d: int) -> np.ndarray:
        """Bin of coordinate ``x`` along dimension ``d`` (clip, then floor)."""
        x = np.clip(x, self.low[d], self.high[d])
        i = np.floor((x - self.low[d]) / self.width[d]).astype(np.int64)
        return np.clip(i, 0, self.cells[d] - 1)


def agent_paths(rng, sets: int, g: Geometry, cfg: CaptureExperiment):
    """One trial's agent for every set: p [T+1, S], u [T+1, S], ydot [T+1, S] (state at each
    decision k = 0..T-1, and p after the last move at index T)."""
    t = cfg.task
    sign = np.where(rng.random(sets) < 0.5, F(-1), F(1)) if t.random_start_sign else np.ones(sets)
    z = rng.standard_normal((g.n_steps, sets), dtype=F)
    T = g.n_steps
    u = np.empty((T + 1, sets), F)
    u[0] = sign * F(t.u0)
    for k in range(1, T + 1):
        u[k] = -u[k - 1] if k % t.flip_every == 0 else u[k - 1]
    disp = (u[:T] + F(np.sqrt(t.sigma2)) * z).astype(F)
    p = np.zeros((T + 1, sets), F)
    p[1:] = np.cumsum(disp, axis=0, dtype=F)
    ydot = np.zeros((T + 1, sets), F)
    ydot[1:] = disp / g.dt
    return p, u, ydot


def run(sets: int, trials: int, *, learners: tuple[str, ...] = LEARNERS, references: bool = True,
        cfg: CaptureExperiment | None = None, seed: int = 0,
        tables: list | None = None) -> tuple[np.ndarray, tuple[str, ...], float]:  # fmt: skip
    """Train ``sets`` x ``learners`` (plus the two references per set) for ``trials`` trials.

    Returns ``(success bool [sets, runs, trials], run names, seconds)``; runs are the learners in
    order, then ``reference1``, ``reference2`` if ``references``. If ``tables`` is a list, the
    final tables ``Q1 [sets * L, cells1, A]``, ``Q2 [sets * L, cells2, A]`` are appended to it.
    """
    cfg = cfg or CaptureExperiment()
    g = Geometry(cfg)
    rng = np.random.default_rng(seed)
    L = len(learners)
    params = learner_params(cfg)
    alpha = np.stack([params[n][0] for n in learners] * sets)  # [R, 2], run = set * L + l
    lam = np.stack([params[n][1] for n in learners] * sets)
    set_of = np.repeat(np.arange(sets), L)
    q1 = np.zeros((sets * L, g.n1, 3), F)
    q2 = np.zeros((sets * L, g.n2, 3), F)
    n_refs = len(REFERENCES) if references else 0
    success = np.zeros((sets, L + n_refs, trials), bool)

    batch = (g, cfg, alpha, lam, set_of, q1, q2)
    t0 = time.perf_counter()
    for trial in range(trials):
        p, u, ydot = agent_paths(rng, sets, g, cfg)
        success[:, :L, trial] = _learner_trial(rng, p, ydot, batch).reshape(sets, L)
        if references:
            success[:, L:, trial] = _references(p, u, g, cfg)
    if tables is not None:
        tables += [q1, q2]
    return success, tuple(learners) + (REFERENCES if references else ()), time.perf_counter() - t0


def _learner_trial(rng, p, ydot, batch) -> np.ndarray:
    """One trial of every learner run against its set's agent (``p``, ``ydot`` of
    :func:`agent_paths`), the tables updated in place: caught bool [runs]."""
    g, cfg, alpha, lam, set_of, q1, q2 = batch
    t, lc = cfg.task, cfg.learner
    R, T, A = len(set_of), g.n_steps, 3
    ar = np.arange(R)
    eps, gamma, bias = F(lc.epsilon), F(lc.gamma), F(lc.bias)
    move = F(t.move)
    explore = rng.random((T, R), dtype=F) < eps
    tie = rng.random((T, R, A), dtype=F)
    xr = np.zeros(R, F)
    prev = None  # (c1, c2, a, q_sa)
    for k in range(T):
        dy = F(g.start_gap - F(k) * g.step_gap)
        by = g.bins(np.asarray(dy, F), 1)
        bx = g.bins(p[k, set_of] - xr, 0)
        bz = g.bins(ydot[k, set_of], 2)
        c1 = bx * g.cells[1] + by
        c2 = c1 * g.cells[2] + bz
        r1, r2 = q1[ar, c1], q2[ar, c2]  # [R, A]
        q = lam[:, :1] * r1 + lam[:, 1:] * r2 + bias
        cand = explore[k][:, None] | (q == q.max(axis=1, keepdims=True))
        a = np.argmax(np.where(cand, tie[k], F(-1)), axis=1)
        q_sa = q[ar, a]
        if prev is not None:  # SARSA update of the previous transition (reward 0)
            pc1, pc2, pa, pq = prev
            delta = gamma * q_sa - pq
            inc = alpha * delta[:, None]
            q1[ar, pc1, pa] += inc[:, 0]
            q2[ar, pc2, pa] += inc[:, 1]
            # Q(s, a) is read again after the update where the cell and action coincide.
            same = a == pa
            q_sa = q_sa + lam[:, 0] * inc[:, 0] * (same & (c1 == pc1))
            q_sa = q_sa + lam[:, 1] * inc[:, 1] * (same & (c2 == pc2))
        prev = (c1, c2, a, q_sa)
        xr = xr + (a.astype(F) - F(1)) * move
    caught = np.abs(p[T, set_of] - xr) <= F(t.robot_radius)
    pc1, pc2, pa, pq = prev
    inc = alpha * (np.where(caught, F(1), F(-1)) - pq)[:, None]  # terminal: delta = r - Q(s, a)
    q1[ar, pc1, pa] += inc[:, 0]
    q2[ar, pc2, pa] += inc[:, 1]
    return caught


def _references(p, u, g: Geometry, cfg: CaptureExperiment) -> np.ndarray:
    """Success of reference 1 (target p) and reference 2 (target p + u) of every set: [S, 2]."""
    move, half = F(cfg.task.move), F(0.5 * cfg.task.move)
    out = []
    for which in (1, 2):
        xr = np.zeros(p.shape[1], F)
        for k in range(g.n_steps):
            err = (p[k] if which == 1 else p[k] + u[k]) - xr
            xr = xr + np.where(err > half, move, np.where(err < -half, -move, F(0)))
        out.append(np.abs(p[g.n_steps] - xr) <= F(cfg.task.robot_radius))
    return np.stack(out, axis=1)


def throughput(sets: int, trials: int, seed: int = 0, repeats: int = 1) -> dict:
    """Learner steps/s of the three learners over ``sets`` sets (runs = 3 x sets), no references
    (the JAX scaling figures count the same work). Median of ``repeats``."""
    times = [run(sets, trials, references=False, seed=seed + r)[2] for r in range(repeats)]
    runs = sets * len(LEARNERS)
    steps = runs * trials * Geometry(CaptureExperiment()).n_steps
    sec = float(np.median(times))
    return {"runs": runs, "sets": sets, "trials": trials, "learner_steps": steps, "run_s": sec,
            "run_s_all": times, "steps_per_s": steps / sec}  # fmt: skip

"""Baseline (c): the capture task's learners and references as a compiled scalar loop (Numba).

As a careful researcher would write a fast loop: ``@njit(parallel=True)``, ``prange`` over the
sets (each thread takes whole sets), and within a set its runs one after another, each run's
trials and steps inside, so that one run's float32 tables (6.3 KB and 37.8 KB) stay in cache for
all its trials. Each set draws its agent for all its trials first (every run of a set meets the
same agent, as in :mod:`benchmarks.numpy_baseline` and the JAX trainer), then its runs draw
their own exploration, all from Numba's ``np.random`` seeded per set (so a set's numbers do not
depend on the thread that runs it). The task and the learners are those of
:mod:`benchmarks.numpy_baseline`: its :class:`Geometry` and :func:`learner_params`, ``Q =
lam1*Q1 + lam2*Q2 + b``, epsilon-greedy with uniform random tie-breaking, SARSA with one TD
error shared by both layers, ``r - Q(s, a)`` at the terminal transition; the references target
``p`` and ``p + u``. Compiling (the first call, on one set and one trial) is timed apart from
running. Numba is optional (``pip install -e '.[bench]'``): without it :func:`unavailable`
says why, and :func:`throughput` returns that in its one field ``unavailable``.
"""

# Inside @njit, np.random's functions are Numba's generator of each thread.
# ruff: noqa: NPY002
from __future__ import annotations

import functools
import os
import time

import numpy as np

from jaxattn.app.config import CaptureExperiment

from .numpy_baseline import LEARNERS, REFERENCES, Geometry, learner_params

F = np.float32
INSTALL = "pip install -e '.[bench]'"


def unavailable() -> str | None:
    """Why the baseline cannot run here (numba does not import), or None if it can."""
    try:
        import numba  # noqa: F401
    except ImportError as err:
        return f"numba does not import ({err}); install it with {INSTALL}"
    return None


@functools.cache
def _compiled():
    """(the compiled kernel, seconds of its first call on one set and one trial)."""
    bin_ = _bin()
    kernel = _kernel(_one_set(_learner_trial(bin_), _reference_trial()))
    cfg = CaptureExperiment()
    args = _arguments(cfg, 1, 1, LEARNERS, True, 0)
    t0 = time.perf_counter()
    kernel(*args)
    return kernel, time.perf_counter() - t0


def _bin():
    from numba import njit

    @njit
    def bin_(x, low, high, width, cells):
        x = min(max(x, low), high)
        return min(max(int(np.floor((x - low) / width)), 0), cells - 1)

    return bin_


def _learner_trial(bin_):
    from numba import njit

    @njit
    def learner_trial(q1, q2, disp, t, g, cells, a2, l2, n_steps):
        """One trial of one run against the set's agent ``disp[t]``, the tables updated in
        place: caught."""
        eps, gamma, bias, move, radius = g[0, 0], g[0, 1], g[0, 2], g[0, 3], g[0, 4]
        start_gap, step_gap, dt = g[0, 5], g[0, 6], g[0, 7]
        lo, hi, wd = g[1], g[2], g[3]
        p = xr = yd = pq = np.float32(0.0)
        pc1 = pc2 = pa = 0
        for k in range(n_steps):
            dy = start_gap - np.float32(k) * step_gap
            c1 = bin_(p - xr, lo[0], hi[0], wd[0], cells[0]) * cells[1] + bin_(
                dy, lo[1], hi[1], wd[1], cells[1]
            )
            c2 = c1 * cells[2] + bin_(yd, lo[2], hi[2], wd[2], cells[2])
            v0 = l2[0] * q1[c1, 0] + l2[1] * q2[c2, 0] + bias
            v1 = l2[0] * q1[c1, 1] + l2[1] * q2[c2, 1] + bias
            v2 = l2[0] * q1[c1, 2] + l2[1] * q2[c2, 2] + bias
            if np.random.random() < eps:
                a = np.random.randint(0, 3)
            else:  # uniform among the greedy actions
                best = max(v0, v1, v2)
                t0, t1, t2 = v0 == best, v1 == best, v2 == best
                ties = int(t0) + int(t1) + int(t2)
                pick = np.random.randint(0, ties) if ties > 1 else 0
                a = 0 if t0 and pick == 0 else (1 if t1 and pick == int(t0) else 2)
            q_sa = v0 if a == 0 else (v1 if a == 1 else v2)
            if k > 0:  # SARSA update of the previous transition (reward 0)
                delta = gamma * q_sa - pq
                i1, i2 = a2[0] * delta, a2[1] * delta
                q1[pc1, pa] += i1
                q2[pc2, pa] += i2
                if a == pa and c1 == pc1:  # Q(s, a) read again where the update touched it
                    q_sa += l2[0] * i1
                if a == pa and c2 == pc2:
                    q_sa += l2[1] * i2
            pc1, pc2, pa, pq = c1, c2, a, q_sa
            xr += np.float32(a - 1) * move
            d = disp[t, k]
            p += d
            yd = d / dt
        caught = abs(p - xr) <= radius
        delta = (np.float32(1.0) if caught else np.float32(-1.0)) - pq  # terminal: r - Q(s, a)
        q1[pc1, pa] += a2[0] * delta
        q2[pc2, pa] += a2[1] * delta
        return caught

    return learner_trial


def _reference_trial():
    from numba import njit

    @njit
    def reference_trial(disp, sign, t, which, g, n_steps, flip_every):
        """Success of reference 1 (target p) or 2 (target p + u) against the agent of trial t."""
        move, radius, u0 = g[0, 3], g[0, 4], g[0, 9]
        half = np.float32(0.5) * move
        p = xr = np.float32(0.0)
        u = sign[t] * u0
        for k in range(n_steps):
            if k > 0 and k % flip_every == 0:
                u = -u
            err = (p if which == 1 else p + u) - xr
            if err > half:
                xr += move
            elif err < -half:
                xr -= move
            p += disp[t, k]
        return abs(p - xr) <= radius

    return reference_trial


def _one_set(learner_trial, reference_trial):
    from numba import njit

    @njit
    def one_set(s, alpha, lam, g, cells, ints, seeds, success, q1_out, q2_out):
        """Set ``s``: its agent for all trials, then each run's trials, then the references."""
        _, n_runs, trials = success.shape
        n_learners = alpha.shape[0]
        n_steps, flip_every, random_sign = ints[0], ints[1], ints[2]
        sigma, u0 = g[0, 8], g[0, 9]
        np.random.seed(seeds[s])
        disp = np.empty((trials, n_steps), np.float32)
        sign = np.empty(trials, np.float32)
        for t in range(trials):  # the set's agent: displacement u_k + sigma * z_k
            sign[t] = -1.0 if random_sign and np.random.random() < 0.5 else 1.0
            u = sign[t] * u0
            for k in range(n_steps):
                if k > 0 and k % flip_every == 0:
                    u = -u
                disp[t, k] = u + sigma * np.float32(np.random.standard_normal())
        for li in range(n_learners):  # one run: its own rows of the (zeroed) tables
            q1, q2 = q1_out[s * n_learners + li], q2_out[s * n_learners + li]
            for t in range(trials):
                success[s, li, t] = learner_trial(
                    q1, q2, disp, t, g, cells, alpha[li], lam[li], n_steps
                )
        for j in range(n_runs - n_learners):
            for t in range(trials):
                success[s, n_learners + j, t] = reference_trial(
                    disp, sign, t, j + 1, g, n_steps, flip_every
                )

    return one_set


def _kernel(one_set):
    from numba import njit, prange

    @njit(parallel=True)
    def kernel(alpha, lam, g, cells, ints, seeds, success, q1_out, q2_out):
        """Every set's runs and references for all trials: success [S, L + refs, trials] and
        the final tables [S * L, cells, 3] written in place."""
        for s in prange(success.shape[0]):
            one_set(s, alpha, lam, g, cells, ints, seeds, success, q1_out, q2_out)

    return kernel


def _arguments(cfg: CaptureExperiment, sets: int, trials: int, learners, references: bool,
               seed: int) -> tuple:  # fmt: skip
    """The kernel's arguments: parameters, geometry, seeds and the zeroed outputs."""
    t, lc, g = cfg.task, cfg.learner, Geometry(cfg)
    params = learner_params(cfg)
    alpha = np.stack([params[n][0] for n in learners]) if learners else np.zeros((0, 2), F)
    lam = np.stack([params[n][1] for n in learners]) if learners else np.zeros((0, 2), F)
    scalars = [lc.epsilon, lc.gamma, lc.bias, t.move, t.robot_radius, g.start_gap, g.step_gap,
               g.dt, np.sqrt(t.sigma2), t.u0]  # fmt: skip
    geo = np.zeros((4, len(scalars)), F)  # row 0: scalars; rows 1-3: low, high, width [3]
    geo[0] = scalars
    geo[1:, :3] = g.low, g.high, g.width
    ints = np.asarray([g.n_steps, t.flip_every, int(t.random_start_sign)], np.int64)
    seeds = np.random.SeedSequence(seed).generate_state(sets, np.uint32).astype(np.int64)
    n_runs = len(learners) + (len(REFERENCES) if references else 0)
    success = np.zeros((sets, n_runs, trials), np.bool_)
    q1 = np.zeros((sets * len(learners), g.n1, 3), F)
    q2 = np.zeros((sets * len(learners), g.n2, 3), F)
    return alpha, lam, geo, g.cells, ints, seeds, success, q1, q2


def threads_here() -> int:
    """The threads the kernel runs on by default: Numba's, at most the cores this process has."""
    import numba

    return min(numba.config.NUMBA_NUM_THREADS, len(os.sched_getaffinity(0)))


def run(sets: int, trials: int, *, learners: tuple[str, ...] = LEARNERS, references: bool = True,
        cfg: CaptureExperiment | None = None, seed: int = 0, tables: list | None = None,
        threads: int | None = None) -> tuple[np.ndarray, tuple[str, ...], float]:  # fmt: skip
    """Train ``sets`` x ``learners`` (plus the two references per set) for ``trials`` trials,
    as :func:`benchmarks.numpy_baseline.run`: ``(success bool [sets, runs, trials], run names,
    seconds)``, the seconds those of the compiled call alone; ``tables`` as there."""
    import numba

    kernel, _ = _compiled()
    numba.set_num_threads(threads or threads_here())
    args = _arguments(cfg or CaptureExperiment(), sets, trials, tuple(learners), references, seed)
    t0 = time.perf_counter()
    kernel(*args)
    sec = time.perf_counter() - t0
    if tables is not None:
        tables += [args[-2], args[-1]]
    names = tuple(learners) + (REFERENCES if references else ())
    return args[-3], names, sec


def throughput(sets: int, trials: int, seed: int = 0, repeats: int = 3,
               threads: int | None = None) -> dict:  # fmt: skip
    """Learner steps/s of the three learners over ``sets`` sets (runs = 3 x sets), no
    references, median of ``repeats`` timed calls; ``compile_s``: the first call of the process
    (one set, one trial). Without numba: ``{"unavailable": why}``."""
    if why := unavailable():
        return {"unavailable": why}
    import numba

    _, compile_s = _compiled()
    threads = threads or threads_here()
    times = [run(sets, trials, references=False, seed=seed + r, threads=threads)[2]
             for r in range(repeats)]  # fmt: skip
    runs = sets * len(LEARNERS)
    steps = runs * trials * Geometry(CaptureExperiment()).n_steps
    sec = float(np.median(times))
    return {"runs": runs, "sets": sets, "trials": trials, "repeats": repeats, "threads": threads,
            "threading_layer": numba.threading_layer(), "numba": numba.__version__,
            "learner_steps": steps, "compile_s": compile_s, "run_s": sec, "run_s_all": times,
            "steps_per_s": steps / sec}  # fmt: skip

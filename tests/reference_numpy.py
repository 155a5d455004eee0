"""A small NumPy reference of docs/spec.md §1-2, written independently of the JAX code.

It is stepped beside the JAX task and trainer in the tests, fed the same random draws, and also
runs on its own random numbers for statistical checks. Plain float32 NumPy, one run at a time.
"""

from __future__ import annotations

import numpy as np

F = np.float32


class Capture:
    """docs/spec.md §2 with the default (paper / chosen) values."""

    def __init__(
        self,
        sigma2=0.15,
        u0=0.2,
        radius=0.1,
        move=0.2,
        flip_every=1,
        n_steps=25,
        step_gap=0.2 * 0.2,
        start_gap=1.0,
        dt=0.2,
        random_start_sign=True,
        n_layers=2,
    ):
        self.sigma2, self.u0, self.radius, self.move = F(sigma2), F(u0), F(radius), F(move)
        self.flip_every, self.n_steps, self.dt = flip_every, n_steps, F(dt)
        self.step_gap, self.start_gap = F(step_gap), F(start_gap)
        self.random_start_sign, self.n_layers = random_start_sign, n_layers

    def reset(self, sign_noise, phase=0):
        """``phase`` in {0, ..., n - 1}: u flips after move k when (k + phase) % n == 0."""
        sign = F(-1.0) if (self.random_start_sign and sign_noise < 0) else F(1.0)
        s = {"p": F(0), "x_r": F(0), "u": sign * self.u0, "ydot": F(0), "k": 0}
        return dict(s, ydot_prev=F(0), phase=int(phase))

    def step(self, s, action, z):
        s = dict(s)
        s["x_r"] = F(s["x_r"] + (F(action) - F(1.0)) * self.move)
        disp = F(s["u"] + F(np.sqrt(self.sigma2)) * F(z))
        s["p"] = F(s["p"] + disp)
        s["ydot_prev"] = s["ydot"]
        s["ydot"] = F(disp * F(1.0 / float(self.dt)))  # as the JAX task: times 1/dt
        s["k"] += 1
        if (s["k"] + s["phase"]) % self.flip_every == 0:
            s["u"] = -s["u"]
        done = s["k"] >= self.n_steps
        success = bool(done and abs(F(s["p"] - s["x_r"])) <= self.radius)
        reward = F((1.0 if success else -1.0) if done else 0.0)
        return s, reward, done, success

    def observe(self, s):
        dy = F(self.start_gap - F(s["k"]) * self.step_gap)
        obs = [s["p"] - s["x_r"], dy, s["ydot"], s["ydot_prev"]]
        return np.array(obs[: self.n_layers + 1], F)

    def reference_action(self, s, which):
        target = s["p"] if which == 1 else F(s["p"] + s["u"])
        err = F(target - s["x_r"])
        half = F(0.5) * self.move
        return 2 if err > half else (0 if err < -half else 1)


def cell(obs, low, high, cells):
    """Row-major mesh cell, clip then bin; NaN -> first cell."""
    idx = 0
    for x, lo, hi, c in zip(obs, low, high, cells, strict=True):
        scale = F(c / (hi - lo))  # as jaxattn.core.mesh: times cells per unit (float64 -> float32)
        lo, hi = F(lo), F(hi)
        x = lo if np.isnan(x) else min(max(F(x), lo), hi)
        i = int(np.floor(F(F(x - lo) * scale)))
        idx = idx * c + min(max(i, 0), c - 1)
    return idx


class Learner:
    """K-layer competitive SARSA (eqs. 4-5), reading the tables directly (no shortcuts)."""

    def __init__(self, sizes, n_actions, alpha, lam, epsilon=0.1, gamma=1.0, bias=0.007):
        self.q = [np.zeros((n, n_actions), F) for n in sizes]
        self.alpha = [F(a) for a in alpha]
        self.lam = [F(x) for x in lam]
        self.epsilon, self.gamma, self.bias = F(epsilon), F(gamma), F(bias)

    def value(self, cells):
        q = self.lam[0] * self.q[0][cells[0]]
        for k in range(1, len(self.q)):
            q = q + self.lam[k] * self.q[k][cells[k]]
        return (q + self.bias).astype(F)

    def act(self, u, q):
        u, eps = F(u), self.epsilon
        explore = u < eps
        if explore:
            v = F(u / max(eps, F(1e-30)))
            cand = list(range(len(q)))
        else:
            v = F((u - eps) / max(F(1.0) - eps, F(1e-30)))
            cand = [a for a in range(len(q)) if q[a] == q.max()]
        j = min(int(np.floor(F(v * F(len(cand))))), len(cand) - 1)
        return cand[j]

    def update(self, cells, a, delta):
        for k in range(len(self.q)):
            self.q[k][cells[k], a] = F(self.q[k][cells[k], a] + F(self.alpha[k] * F(delta)))


def run_trial(env, learner, mesh, dims, reset_noise, z, u, reference=None):
    """One trial; returns success. ``mesh`` = (low, high, cells) of the deepest layer;
    ``reset_noise`` = (sign normal, flip phase)."""
    low, high, cells_ = mesh

    def cells_of(s):
        obs = env.observe(s)
        return [cell(obs[:d], low[:d], high[:d], cells_[:d]) for d in dims]

    s = env.reset(*reset_noise)
    c = cells_of(s)
    a = env.reference_action(s, reference) if reference else learner.act(u[0], learner.value(c))
    for k in range(env.n_steps):
        s2, r, done, success = env.step(s, a, z[k])
        if done:
            if not reference:
                learner.update(c, a, F(r - learner.value(c)[a]))
            return success
        c2 = cells_of(s2)
        if reference:
            a2 = env.reference_action(s2, reference)
        else:
            q2 = learner.value(c2)
            a2 = learner.act(u[k + 1], q2)
            delta = F(F(r + learner.gamma * q2[a2]) - learner.value(c)[a])
            learner.update(c, a, delta)
        s, c, a = s2, c2, a2
    raise AssertionError("trial did not end")


def reference_rates(sigma2, trials, seed):
    """Success rates of references 1 and 2 with NumPy's own random numbers, vectorised over
    trials (float64: an independent implementation for statistical comparison)."""
    rng = np.random.default_rng(seed)
    n_steps, move, radius, u0 = 25, 0.2, 0.1, 0.2
    out = []
    z = rng.standard_normal((trials, n_steps))
    sign = np.where(rng.random(trials) < 0.5, -1.0, 1.0)
    for which in (1, 2):
        p = np.zeros(trials)
        x = np.zeros(trials)
        u = sign * u0
        for k in range(n_steps):
            target = p if which == 1 else p + u
            err = target - x
            x = x + np.where(err > move / 2, move, np.where(err < -move / 2, -move, 0.0))
            p = p + u + np.sqrt(sigma2) * z[:, k]
            u = -u
        out.append(float(np.mean(np.abs(p - x) <= radius)))
    return out

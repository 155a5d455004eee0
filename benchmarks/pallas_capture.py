"""Prototype (GPU proposal, not library code): a whole chunk of capture trials as one Pallas kernel.

The trainer's step is some 30-50 XLA kernels (GPU) or thunks (CPU) per dependent step, and at
paper scale (500 runs) nothing else matters: 500,000 dependent steps x the per-step overhead is
the wall time. Here each GPU program owns ``BLOCK`` runs (one lane each) and runs ``chunk``
trials x 25 steps in registers: per step six gathered table reads, two read-modify-writes, and
a few dozen scalar operations per lane, with no launch between steps.

Semantics are SPEC §1-2 as in the trainer and the baselines (epsilon-greedy with uniform
tie-breaking from one uniform, SARSA with one shared TD error over both layers, terminal
``delta = r - Q``, references 1 and 2 as runs that never learn, common random numbers within a
set). Random numbers come from a counter-based hash (lowbias32 on int32 bit patterns, Box-Muller for
the normals), so
agreement with the trainer is statistical (``agreement`` below, and the bench's z-scores).

Tables are one ``[runs, (cells1 + cells2) * A]`` float32 array; the Pallas Triton lowering uses
64-bit offsets when an array passes 4 GiB, so a million runs (44 GB) index correctly.
``interpret=True`` runs the same kernel through XLA on the CPU (for the tests).
"""

from __future__ import annotations

import functools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pl_triton

from jaxattn import config as C

BLOCK = 128
LEARNERS = ("sarsa1", "sarsa2", "proposed")
REFERENCES = ("reference1", "reference2")
_MASK = {"sarsa1": (1.0, 0.0), "sarsa2": (0.0, 1.0), "proposed": (1.0, 1.0)}
_POLICY = {"reference1": 1.0, "reference2": 2.0}


def _i32(x: int):
    """A 32-bit constant as int32 (bit pattern kept): int32 products wrap like uint32 ones, and
    no constant above 2**31 reaches the Triton lowering."""
    return jnp.int32(x - (1 << 32) if x >= 1 << 31 else x)


def _shr(x, n: int):
    return jax.lax.shift_right_logical(x, jnp.int32(n))


def _hash(x):
    """lowbias32 (C. Wellons), a bijective 32-bit mixer, on int32 bit patterns."""
    x = x ^ _shr(x, 16)
    x = x * _i32(0x7FEB352D)
    x = x ^ _shr(x, 15)
    x = x * _i32(0x846CA68B)
    return x ^ _shr(x, 16)


def _uniform(h):
    """[0, 1) from the top 24 bits."""
    return _shr(h, 8).astype(jnp.float32) * (2.0**-24)


def _normal(h1, h2):
    u1 = (_shr(h1, 8).astype(jnp.float32) + 0.5) * 2.0**-24
    return jnp.sqrt(-2.0 * jnp.log(u1)) * jnp.cos((2.0 * math.pi) * _uniform(h2))


def _counter(trial, step, stream):
    return (trial * 64 + step) * 4 + stream


def _kernel(trial0_ref, params_ref, table_in_ref, table_ref, succ_ref, *, c):
    """One program: runs ``pid * BLOCK + lane``; ``chunk`` trials from ``trial0``."""
    del table_in_ref  # aliased with table_ref
    pid = pl.program_id(0)
    run = pid * BLOCK + jnp.arange(BLOCK, dtype=jnp.int32)
    a1, a2 = params_ref[0, run], params_ref[1, run]
    l1, l2 = params_ref[2, run], params_ref[3, run]
    policy = params_ref[4, run].astype(jnp.int32)
    set_id = params_ref[5, run].astype(jnp.int32)
    seed = _hash(_i32(c["seed"] & 0xFFFFFFFF) ^ _i32(0x9E3779B9))
    key_run = _hash(run * _i32(0x9E3779B1) + seed)
    key_set = _hash(set_id * _i32(0x85EBCA77) + seed)
    trial0 = trial0_ref[0]
    A, T = 3, c["n_steps"]
    zero_f = jnp.zeros((BLOCK,), jnp.float32)
    zero_i = jnp.zeros((BLOCK,), jnp.int32)

    def bins(x, d):
        x = jnp.minimum(jnp.maximum(x, c["low"][d]), c["high"][d])
        i = jnp.floor((x - c["low"][d]) / c["width"][d]).astype(jnp.int32)
        return jnp.minimum(jnp.maximum(i, 0), c["cells"][d] - 1)

    def trial_body(t, carry):
        trial = trial0 + t
        h_sign = _hash(key_set ^ _hash(_counter(trial, 63, 0)))
        sign = jnp.where(h_sign < 0, -1.0, 1.0) if c["random_sign"] else 1.0
        u = sign * c["u0"] + zero_f

        def step_body(k, st):
            p, xr, u, ydot, pi1, pi2, pq = st
            dy = c["start_gap"] - k.astype(jnp.float32) * c["step_gap"] + zero_f
            c1 = bins(p - xr, 0) * c["cells"][1] + bins(dy, 1)
            c2 = c1 * c["cells"][2] + bins(ydot, 2)
            col1, col2 = c1 * A, c["off2"] + c2 * A
            q = [l1 * table_ref[run, col1 + a] + l2 * table_ref[run, col2 + a] + c["bias"]
                 for a in range(A)]  # fmt: skip
            m = jnp.maximum(jnp.maximum(q[0], q[1]), q[2])
            uc = _uniform(_hash(key_run ^ _hash(_counter(trial, k, 2))))
            eps = c["epsilon"]
            explore = uc < eps
            v = jnp.where(explore, uc / max(eps, 1e-30), (uc - eps) / max(1.0 - eps, 1e-30))
            g0, g1, g2 = explore | (q[0] == m), explore | (q[1] == m), explore | (q[2] == m)
            n0 = g0.astype(jnp.int32)
            cnt = n0 + g1.astype(jnp.int32) + g2.astype(jnp.int32)
            j = jnp.minimum(jnp.floor(v * cnt.astype(jnp.float32)).astype(jnp.int32), cnt - 1)
            a_learn = jnp.where(g0 & (j == 0), 0, jnp.where(g1 & (j == n0), 1, 2))
            half = 0.5 * c["move"]
            err = jnp.where(policy == 2, p + u, p) - xr
            a_ref = jnp.where(err > half, 2, jnp.where(err < -half, 0, 1))
            a = jnp.where(policy == 0, a_learn, a_ref)
            q_sa = jnp.where(a == 0, q[0], jnp.where(a == 1, q[1], q[2]))
            # SARSA update of the pending transition (reward 0 before the last step).
            delta = jnp.where(k == 0, 0.0, c["gamma"] * q_sa - pq)
            inc1, inc2 = a1 * delta, a2 * delta
            table_ref[run, pi1] = table_ref[run, pi1] + inc1
            table_ref[run, pi2] = table_ref[run, pi2] + inc2
            n1, n2 = col1 + a, col2 + a
            q_sa = (
                q_sa + jnp.where(n1 == pi1, l1 * inc1, 0.0) + jnp.where(n2 == pi2, l2 * inc2, 0.0)
            )
            xr = xr + (a.astype(jnp.float32) - 1.0) * c["move"]
            z = _normal(
                _hash(key_set ^ _hash(_counter(trial, k, 0))),
                _hash(key_set ^ _hash(_counter(trial, k, 1))),
            )
            disp = u + c["sigma"] * z
            p = p + disp
            u = jnp.where(jax.lax.rem(k + 1, jnp.int32(c["flip_every"])) == 0, -u, u)
            return p, xr, u, disp / c["dt"], n1, n2, q_sa

        p, xr, _, _, pi1, pi2, pq = jax.lax.fori_loop(
            0, T, step_body, (zero_f, zero_f, u, zero_f, zero_i, zero_i, zero_f)
        )
        caught = jnp.abs(p - xr) <= c["radius"]
        delta = jnp.where(caught, 1.0, -1.0) - pq  # terminal: r - Q(s, a)
        table_ref[run, pi1] = table_ref[run, pi1] + a1 * delta
        table_ref[run, pi2] = table_ref[run, pi2] + a2 * delta
        succ_ref[t, run] = caught.astype(jnp.int32)
        return carry

    jax.lax.fori_loop(0, c["chunk"], trial_body, 0)


def _constants(cfg: C.CaptureExperiment, chunk: int) -> dict:
    t, lc = cfg.task, cfg.learner
    step_gap = t.speed * t.dt
    low = (t.dx_range[0], 0.5 * step_gap, t.ydot_range[0])
    high = (t.dx_range[1], t.start_gap + 0.5 * step_gap, t.ydot_range[1])
    cells = (t.dx_cells, t.dy_cells, t.ydot_cells)
    return {
        "low": low,
        "high": high,
        "cells": cells,
        "width": tuple((h - lo) / n for lo, h, n in zip(low, high, cells, strict=True)),
        "off2": t.dx_cells * t.dy_cells * 3,
        "n_steps": int(round(t.start_gap / step_gap)),
        "start_gap": t.start_gap,
        "step_gap": step_gap,
        "dt": t.dt,
        "move": t.move,
        "u0": t.u0,
        "sigma": math.sqrt(t.sigma2),
        "radius": t.robot_radius,
        "flip_every": t.flip_every,
        "random_sign": bool(t.random_start_sign),
        "epsilon": lc.epsilon,
        "gamma": lc.gamma,
        "bias": lc.bias,
        "seed": cfg.run.seed,
        "chunk": chunk,
    }


def layout(sets: int, references: bool, cfg: C.CaptureExperiment) -> tuple[np.ndarray, tuple]:
    """Per-run parameters ``[8, runs padded to BLOCK]`` (alpha1, alpha2, lam1, lam2, policy,
    set) and the run names of one set."""
    names = LEARNERS + (REFERENCES if references else ())
    rows = []
    for s in range(sets):
        for n in names:
            m1, m2 = _MASK.get(n, (0.0, 0.0))
            rows.append(
                (cfg.learner.alpha[0] * m1, cfg.learner.alpha[1] * m2, cfg.learner.lam[0] * m1,
                 cfg.learner.lam[1] * m2, _POLICY.get(n, 0.0), float(s), 0.0, 0.0)
            )  # fmt: skip
    runs = len(rows)
    padded = -(-runs // BLOCK) * BLOCK
    # Padding runs are learners with alpha = 0 in a set of their own; their results are dropped.
    rows += [(0.0, 0.0, 1.0, 1.0, 0.0, float(sets), 0.0, 0.0)] * (padded - runs)
    return np.asarray(rows, np.float32).T.copy(), names


@functools.cache
def _call(padded: int, width: int, chunk: int, cfg: C.CaptureExperiment, interpret: bool):
    kernel = functools.partial(_kernel, c=_constants(cfg, chunk))
    return jax.jit(
        pl.pallas_call(
            kernel,
            grid=(padded // BLOCK,),
            out_shape=(
                jax.ShapeDtypeStruct((padded, width), jnp.float32),
                jax.ShapeDtypeStruct((chunk, padded), jnp.int32),
            ),
            input_output_aliases={2: 0},
            interpret=interpret,
            # The Triton backend, one lane per thread: 128 runs = 4 warps.
            compiler_params=pl_triton.CompilerParams(num_warps=BLOCK // 32, num_stages=1),
        ),
        donate_argnums=2,
    )


class Chunk:
    """``sets`` sets (x 3 learners, + 2 references if asked), ``chunk`` trials per call."""

    def __init__(self, sets, chunk, *, references=False, cfg=None, interpret=False, device=None):
        cfg = cfg or C.CaptureExperiment()
        t = cfg.task
        self.params, self.names = layout(sets, references, cfg)
        self.padded = self.params.shape[1]
        self.runs = sets * len(self.names)
        self.sets, self.chunk = sets, chunk
        width = (t.dx_cells * t.dy_cells * (1 + t.ydot_cells)) * 3
        device = device or jax.local_devices()[0]
        self.fn = _call(self.padded, width, chunk, cfg, interpret)
        self.params = jax.device_put(self.params, device)
        self.tables = jax.jit(
            lambda: jnp.zeros((self.padded, width), jnp.float32),
            out_shardings=jax.sharding.SingleDeviceSharding(device),
        )()
        self.table_bytes = self.padded * width * 4
        t0 = time.perf_counter()
        self.compiled = self.fn.lower(jnp.zeros(1, jnp.int32), self.params, self.tables).compile()
        self.compile_s = time.perf_counter() - t0

    def __call__(self, trial0: int):
        """Success int32 [chunk, padded runs] of trials ``trial0 ..``; tables stay on device."""
        self.tables, succ = self.compiled(
            jnp.asarray([trial0], jnp.int32), self.params, self.tables
        )
        return succ

    def success(self, succ) -> np.ndarray:
        """bool [sets, runs of a set, chunk]."""
        s = np.asarray(succ)[:, : self.runs].astype(bool)
        return s.reshape(self.chunk, self.sets, len(self.names)).transpose(1, 2, 0)


def throughput(runs: int, chunk: int, repeats: int = 3, interpret: bool = False) -> dict:
    """Learner steps/s of ``runs`` learner runs (no references), as :mod:`benchmarks.capture`."""
    sets = max(1, runs // len(LEARNERS))
    k = Chunk(sets, chunk, interpret=interpret)
    jax.block_until_ready(k(0))
    times = []
    for r in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready((k((r + 1) * chunk), k.tables))
        times.append(time.perf_counter() - t0)
    sec = float(np.median(times))
    steps = k.runs * chunk * 25
    return {
        "runs": k.runs,
        "chunk_trials": chunk,
        "compile_s": k.compile_s,
        "run_s": sec,
        "run_s_all": times,
        "steps_per_s": steps / sec,
        "us_per_dependent_step": 1e6 * sec / (chunk * 25),
        "table_bytes": k.table_bytes,
    }


def fig3(sets: int = 100, trials: int = 20_000, chunk: int = 1000, interpret: bool = False):
    """Paper-scale Fig. 3 with this kernel: wall time, compile included, and final success."""
    t0 = time.perf_counter()
    k = Chunk(sets, min(chunk, trials), references=True, interpret=interpret)
    outs = []
    for trial in range(0, trials, k.chunk):
        outs.append(k(trial))
    succ = np.concatenate([k.success(o) for o in outs], axis=-1)[..., :trials]
    wall = time.perf_counter() - t0
    window = min(2000, trials)
    final = succ[..., -window:].mean(axis=(0, 2))
    return {
        "sets": sets,
        "trials": trials,
        "wall_s": wall,
        "compile_s": k.compile_s,
        "learner_steps_per_s_wall": sets * 3 * trials * 25 / wall,
        "final_success": dict(zip(k.names, map(float, final), strict=True)),
        "success": succ,
        "names": k.names,
    }


SIZES = ((300, 1000), (3000, 1000), (30_000, 200), (300_000, 40), (999_999, 16))


def main() -> dict:
    """The GPU measurements (run by ``benchmarks/gpu.sh``): agreement with the trainer, then
    throughput at 300 to 1,000,000 runs and the paper-scale Fig. 3."""
    import json
    import os
    import sys

    from benchmarks.capture import jax_success
    from benchmarks.run import agreement

    smoke = os.environ.get("PALLAS_SMOKE") == "1"  # toy sizes through XLA, for a CPU check
    sizes = ((30, 20),) if smoke else SIZES
    agree = (20, 60) if smoke else (100, 500)
    out = {"device": str(jax.local_devices()[0].device_kind), "block": BLOCK, "smoke": smoke}
    f = fig3(*agree, chunk=agree[1], interpret=smoke)
    js, jn = jax_success(*agree, seed=21)
    out["agreement"] = agreement(js, jn, f["success"], f["names"], "pallas")
    print("agreement:", out["agreement"]["all_agree"], flush=True)
    out["scaling"] = []
    for runs, chunk in sizes:
        try:
            row = throughput(runs, chunk, interpret=smoke)
        except Exception as err:  # an OOM or a lowering error is a result
            row = {"runs": runs, "error": f"{type(err).__name__}: {str(err)[:400]}"}
        out["scaling"].append(row)
        print(json.dumps(row), flush=True)
    f = fig3(6, 40, chunk=20, interpret=True) if smoke else fig3()
    f.pop("success")
    f.pop("names")
    out["fig3"] = f
    print(json.dumps(f), flush=True)
    if len(sys.argv) > 1:
        from experiments.common import write_json

        write_json(sys.argv[1], out)
    return out


if __name__ == "__main__":
    main()

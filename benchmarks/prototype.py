"""A prototype of a leaner trainer step for the capture learners (CPU proposal, not library code).

Same semantics as :class:`jaxattn.train.Trainer` for learner runs (SPEC §1-2: epsilon-greedy
with uniform tie-breaking from one uniform per decision, SARSA with one shared TD error over both
layers, terminal ``delta = r - Q``), different layout, chosen to cut the number of XLA thunks per
dependent step:

* both layers' tables of a run live in one row ``[runs, (cells1 + cells2) * A]``, addressed
  through its flat 1-D view (int32 offsets: fine below 2**31 entries, about 190,000 runs);
* the flat offsets of the cells are materialised once per step (``optimization_barrier``):
  fused into a gather, XLA's CPU emitter recomputes the whole index chain for each gathered
  element, and that, not memory, was most of the trainer's step time;
* the action choice over A = 3 is written out per column (no cumsum / reduce-window);
* the state is a few flat ``[runs]`` arrays; the pending transition is two column indices and
  one value.

Random numbers are drawn per trial with ``fold_in(set key, trial)`` as in the trainer but not the
same streams, so agreement with the trainer is statistical (see ``compare`` and the bench tests).
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxattn import config as C
from jaxattn.runs import build_capture, capture_task

LEARNERS = ("sarsa1", "sarsa2", "proposed")


def make_chunk(sets: int, chunk: int, cfg: C.CaptureExperiment | None = None):
    """``(fn, tables, keys, params)``: ``fn(tables, keys, trial0, params) -> (tables, success
    [chunk, runs])`` advances ``sets x 3`` learner runs by ``chunk`` trials."""
    cfg = cfg or C.CaptureExperiment()
    task = capture_task(cfg.task)
    _, layers, tparams, lparams, names = build_capture(cfg)
    tp = jax.tree.map(lambda x: x[0], tparams)
    mesh = task.mesh
    A = task.n_actions
    T = task.n_steps
    n1, n2 = layers.sizes
    cells = mesh.cells
    low = np.asarray(mesh.low, np.float32)
    width = ((np.asarray(mesh.high) - np.asarray(mesh.low)) / np.asarray(cells)).astype(np.float32)
    R = sets * len(LEARNERS)
    pick = [names.index(n) for n in LEARNERS]
    lp = jax.tree.map(
        lambda x: jnp.tile(x[0][jnp.asarray(pick)], (sets,) + (1,) * (x.ndim - 2)), lparams
    )
    set_of = jnp.repeat(jnp.arange(sets), len(LEARNERS))
    sigma = jnp.sqrt(tp.sigma2)
    a1, a2 = lp.alpha[:, 0], lp.alpha[:, 1]
    l1, l2 = lp.lam[:, 0], lp.lam[:, 1]
    eps, gamma, bias = lp.epsilon, lp.gamma, lp.bias
    off2 = n1 * A
    row0 = jnp.arange(R, dtype=jnp.int32) * ((n1 + n2) * A)  # flat offset of each run's row

    def bins(x, d):
        x = jnp.clip(x, mesh.low[d], mesh.high[d])
        return jnp.clip(jnp.floor((x - low[d]) / width[d]).astype(jnp.int32), 0, cells[d] - 1)

    def trial_fn(tables, keys, trial):
        k = jax.vmap(lambda key: jax.random.fold_in(key, trial))(keys)
        z = jax.vmap(lambda key: jax.random.normal(key, (T + 1,)))(k)  # [S, T+1] agent noise
        u_choice = jax.vmap(
            lambda key: jax.random.uniform(jax.random.fold_in(key, 1), (len(LEARNERS), T))
        )(k)
        u_choice = u_choice.reshape(R, T)
        z_run = z[set_of]  # [R, T+1]
        sign = jnp.where(tp.random_start_sign & (z_run[:, T] < 0), -1.0, 1.0)

        def step(carry, xs):
            flat, p, xr, u, ydot, pi1, pi2, pq = carry
            kk, uc, zk = xs
            dy = task.start_gap - kk.astype(jnp.float32) * task.step_gap
            c1 = bins(p - xr, 0) * cells[1] + bins(dy, 1)
            c2 = c1 * cells[2] + bins(ydot, 2)
            # Materialise the flat row offsets once: fused into the gathers, XLA's CPU emitter
            # recomputes the whole index chain for every gathered element.
            b1, b2 = jax.lax.optimization_barrier((row0 + c1 * A, row0 + off2 + c2 * A))
            g = [flat[b1 + a] for a in range(A)] + [flat[b2 + a] for a in range(A)]
            q0, q1, q2 = (l1 * g[a] + l2 * g[A + a] + bias for a in range(A))
            m = jnp.maximum(jnp.maximum(q0, q1), q2)
            explore = uc < eps
            v = jnp.where(
                explore, uc / jnp.maximum(eps, 1e-30), (uc - eps) / jnp.maximum(1 - eps, 1e-30)
            )
            g0, g1, g2 = explore | (q0 == m), explore | (q1 == m), explore | (q2 == m)
            cnt = g0.astype(jnp.int32) + g1 + g2
            j = jnp.minimum(jnp.floor(v * cnt).astype(jnp.int32), cnt - 1)
            a = jnp.where(g0 & (j == 0), 0, jnp.where(g1 & (j == g0.astype(jnp.int32)), 1, 2))
            q_sa = jnp.where(a == 0, q0, jnp.where(a == 1, q1, q2))
            first = kk == 0
            delta = jnp.where(first, 0.0, gamma * q_sa - pq)  # reward 0 before the last step
            i1, i2 = b1 + a, b2 + a
            flat = flat.at[pi1].add(a1 * delta).at[pi2].add(a2 * delta)
            q_sa = q_sa + jnp.where((i1 == pi1) & ~first, l1 * a1 * delta, 0.0)
            q_sa = q_sa + jnp.where((i2 == pi2) & ~first, l2 * a2 * delta, 0.0)
            xr = xr + (a.astype(jnp.float32) - 1.0) * tp.move
            disp = u + sigma * zk
            p = p + disp
            u = jnp.where((kk + 1) % tp.flip_every == 0, -u, u)
            return (flat, p, xr, u, disp / task.dt, i1, i2, q_sa), None

        zero = jnp.zeros(R, jnp.float32)
        carry = (tables.reshape(-1), zero, zero, sign * tp.u0, zero, row0, row0, zero)
        xs = (jnp.arange(T), u_choice.T, z_run[:, :T].T)
        (flat, p, xr, _, _, pi1, pi2, pq), _ = jax.lax.scan(step, carry, xs)
        caught = jnp.abs(p - xr) <= tp.robot_radius
        delta = jnp.where(caught, 1.0, -1.0) - pq
        flat = flat.at[pi1].add(a1 * delta).at[pi2].add(a2 * delta)
        return flat.reshape(tables.shape), caught

    def fn(tables, keys, trial0):
        return jax.lax.scan(lambda t, i: trial_fn(t, keys, trial0 + i), tables, jnp.arange(chunk))

    tables = jnp.zeros((R, (n1 + n2) * A), jnp.float32)
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(cfg.run.seed), i))(jnp.arange(sets))
    return fn, tables, keys


def throughput(runs: int, chunk: int, repeats: int = 5, device=None) -> dict:
    sets = runs // len(LEARNERS)
    fn, tables, keys = make_chunk(sets, chunk)
    device = device or jax.local_devices()[0]
    tables, keys = jax.device_put((tables, keys), device)
    t0 = time.perf_counter()
    compiled = jax.jit(fn, donate_argnums=0).lower(tables, keys, jnp.int32(0)).compile()
    compile_s = time.perf_counter() - t0
    tables, succ = compiled(tables, keys, jnp.int32(0))
    jax.block_until_ready(tables)
    times, rates = [], []
    for r in range(repeats):
        t0 = time.perf_counter()
        tables, succ = compiled(tables, keys, jnp.int32((r + 1) * chunk))
        jax.block_until_ready((tables, succ))
        times.append(time.perf_counter() - t0)
        rates.append(float(np.asarray(succ).mean()))
    sec = float(np.median(times))
    steps = sets * len(LEARNERS) * chunk * 25
    return {
        "runs": runs,
        "chunk_trials": chunk,
        "compile_s": compile_s,
        "run_s": sec,
        "steps_per_s": steps / sec,
        "us_per_dependent_step": 1e6 * sec / (chunk * 25),
        "success_rate": float(np.mean(rates)),
    }


def success(sets: int, trials: int, seed: int = 0) -> np.ndarray:
    """bool [sets, 3 learners, trials] from zero tables (for the agreement check)."""
    cfg = C.set_field(C.CaptureExperiment(), "run.seed", seed)
    fn, tables, keys = make_chunk(sets, trials, cfg)
    _, succ = jax.jit(fn)(tables, keys, jnp.int32(0))
    return np.asarray(succ).reshape(trials, sets, len(LEARNERS)).transpose(1, 2, 0)


def compare(runs_list=(300, 3000), repeats: int = 5, rounds: int = 2) -> list[dict]:
    """Trainer chunk vs this prototype on one device, interleaved (same load), same chunk."""
    from benchmarks import capture as bc

    dev = jax.local_devices()[:1]
    out = []
    for runs in runs_list:
        for _ in range(rounds):
            a = bc.throughput(runs, dev, target_steps=1e6, repeats=repeats)
            b = throughput(runs, a["chunk_trials"], repeats=repeats, device=dev[0])
            out.append({"runs": runs, "trainer": a, "prototype": b})
            print(
                f"runs {runs:>6}: trainer {a['steps_per_s'] / 1e6:6.2f} M/s "
                f"({a['us_per_dependent_step']:6.1f} us/step), prototype "
                f"{b['steps_per_s'] / 1e6:6.2f} M/s ({b['us_per_dependent_step']:6.1f} us/step), "
                f"success {a['success_rate']:.3f} / {b['success_rate']:.3f}",
                flush=True,
            )
    return out


if __name__ == "__main__":
    import sys

    compare(tuple(int(x) for x in (sys.argv[1] if len(sys.argv) > 1 else "300,3000").split(",")))

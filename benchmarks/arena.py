"""Throughput of the MJX guiding arena per number of worlds W: physics and primitive steps/s.

Each measurement is compiled once (compile time reported apart) and timed over whole calls
ended by ``block_until_ready``, every world in a ``lax.scan`` under ``vmap``:

- physics: ``mjx.step`` with both robots driven by fixed random commands (the raw simulation
  rate; world-seconds/s = steps/s x dt);
- primitives: ``env.step`` with uniformly random primitives, episodes reset when done (sensing,
  both controllers and the guided robot's rules at the control rate); world-seconds/s counts
  each world's own primitive durations (a batch runs as long as its longest primitive);
- asynchronous primitives: ``env.async_step``, one 1 s segment a call, every world taking a new
  random primitive when its own ends; world-seconds/s counts W x segments x 1 s, primitive
  steps/s the primitives that ended. With several local devices, once more with the worlds
  split over all of them by ``shard_map`` (``async_sharded_*``).

``python -m benchmarks.arena [--quick] [--worlds W ...]`` prints the rows as JSON.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

from jaxattn.tasks import guiding
from jaxattn.tasks.guiding.env import _drive_ctrl, _template
from jaxattn.tasks.guiding.model import (
    mjx,  # imported there without its Warp notice
    mjx_model,
)

__all__ = ["run"]


def _timed(fn, *args, repeats: int):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(repeats):
        out = jax.block_until_ready(fn(*args))
    return out, compile_s, (time.perf_counter() - t0) / repeats


def physics_rate(worlds: int, steps: int, params: guiding.GuidingParams, repeats: int) -> dict:
    model = mjx_model(params.geometry, params.physics)
    keys = jax.random.split(jax.random.PRNGKey(0), worlds)
    states = jax.jit(jax.vmap(lambda k: guiding.reset(k, params)))(keys)
    cmds = jax.random.uniform(jax.random.PRNGKey(1), (worlds, 5), minval=-1.0, maxval=1.0)
    cmds = cmds * jnp.array([0.2, 2.0, 1.0, 0.15, 1.5])

    def one_world(data, cmd):
        def body(d, _):
            ctrl = _drive_ctrl(d.qpos, cmd[:3], cmd[3:])
            return mjx.step(model, d.replace(ctrl=ctrl)), None

        return jax.lax.scan(body, data, None, length=steps)[0]

    roll = jax.jit(jax.vmap(one_world))
    out, compile_s, wall = _timed(roll, states.data, cmds, repeats=repeats)
    if bool(jnp.isnan(out.qpos).any()):
        raise FloatingPointError("NaN in the physics benchmark")
    rate = worlds * steps / wall
    return {"physics_steps_per_s": rate, "physics_compile_s": compile_s,
            "physics_world_seconds_per_s": rate * params.physics.timestep}  # fmt: skip


def primitive_rate(worlds: int, primitives: int, params: guiding.GuidingParams, repeats: int):
    def episode_step(carry, key):
        states, sim = carry
        k_act, k_step, k_reset = jax.random.split(key, 3)
        actions = jax.random.randint(k_act, (worlds,), 0, guiding.N_ACTIONS)
        step_keys = jax.random.split(k_step, worlds)
        step = jax.vmap(lambda k, s, a: guiding.step(k, s, a, params))
        states, obs, reward, done, info = step(step_keys, states, actions)
        fresh = jax.vmap(lambda k: guiding.reset(k, params))(jax.random.split(k_reset, worlds))
        states = jax.tree.map(lambda a, b: jnp.where(done.reshape((-1,) + (1,) * (a.ndim - 1)),
                                                     a, b), fresh, states)  # fmt: skip
        return (states, sim + info["duration"].sum()), reward

    @jax.jit
    def roll(states, key):
        keys = jax.random.split(key, primitives)
        (states, sim), rewards = jax.lax.scan(episode_step, (states, jnp.zeros(())), keys)
        return states, sim, rewards

    keys = jax.random.split(jax.random.PRNGKey(2), worlds)
    states = jax.jit(jax.vmap(lambda k: guiding.reset(k, params)))(keys)
    (out, sim, _), compile_s, wall = _timed(roll, states, jax.random.PRNGKey(3), repeats=repeats)
    if bool(jnp.isnan(out.data.qpos).any()):
        raise FloatingPointError("NaN in the primitive benchmark")
    return {"primitive_steps_per_s": worlds * primitives / wall, "primitive_compile_s": compile_s,
            "primitive_world_seconds_per_s": float(sim) / wall}  # fmt: skip


def async_rate(worlds: int, segments: int, params: guiding.GuidingParams, repeats: int, devices=1):
    """Asynchronous primitives, the worlds split over the first ``devices`` local devices."""
    import numpy as np

    def one_world(state, key):
        def segment(carry, key):
            state, ended = carry
            k_act, k_step, k_reset = jax.random.split(key, 3)
            action = jax.random.randint(k_act, (), 0, guiding.N_ACTIONS)
            state, obs, reward, done, info = guiding.async_step(k_step, state, action, params)
            fresh = guiding.async_reset(k_reset, params)
            state = jax.tree.map(lambda a, b: jnp.where(done, a, b), fresh, state)
            return (state, ended + info["ended"]), reward

        (state, ended), _ = jax.lax.scan(
            segment, (state, jnp.zeros((), jnp.int32)), jax.random.split(key, segments)
        )
        return state, ended

    devs = jax.local_devices()[:devices]
    mesh = jax.sharding.Mesh(np.array(devs), ("worlds",))
    spec = jax.sharding.PartitionSpec("worlds")
    shard = jax.sharding.NamedSharding(mesh, spec)
    roll = jax.jit(jax.shard_map(jax.vmap(one_world), mesh=mesh, in_specs=(spec, spec),
                                 out_specs=spec, check_vma=False))  # fmt: skip
    init = jax.jit(jax.vmap(lambda k: guiding.async_reset(k, params)), out_shardings=shard)
    states = init(jax.random.split(jax.random.PRNGKey(2), worlds))
    keys = jax.device_put(jax.random.split(jax.random.PRNGKey(3), worlds), shard)
    (out, ended), compile_s, wall = _timed(roll, states, keys, repeats=repeats)
    if bool(jnp.isnan(out.env.data.qpos).any()):
        raise FloatingPointError("NaN in the asynchronous primitive benchmark")
    return {"async_primitive_steps_per_s": int(ended.sum()) / wall,
            "async_world_seconds_per_s": worlds * segments * guiding.segment_seconds(params) / wall,
            "async_compile_s": compile_s, "async_devices": len(devs)}  # fmt: skip


def run(worlds=(1, 64, 1024), seconds: float = 2.0, quick: bool = False, params=None) -> dict:
    """Measure both rates for each world count; returns ``{W: {name: value}}``.

    ``seconds`` of simulated time per world per timed call for the physics rate; the primitive
    rate runs ``max(1, round(seconds / 1.75))`` primitives per world per call (1.75 s is the
    mean duration of a uniformly random primitive). ``quick`` times one call instead of three.
    """
    params = guiding.GuidingParams() if params is None else params
    _template(params.geometry, params.physics)
    repeats = 1 if quick else 3
    steps = max(1, round(seconds / params.physics.timestep))
    primitives = max(1, round(seconds / 1.75))
    segments = max(1, round(seconds / guiding.segment_seconds(params)))
    results = {}
    for w in worlds:
        row = {"worlds": w}
        row.update(physics_rate(w, steps, params, repeats))
        row.update(primitive_rate(w, primitives, params, repeats))
        row.update(async_rate(w, segments, params, repeats))
        n_dev = len(jax.local_devices())
        if n_dev > 1 and w % n_dev == 0:
            sharded = async_rate(w, segments, params, repeats, devices=n_dev)
            row.update({k.replace("async_", "async_sharded_"): v for k, v in sharded.items()})
        results[w] = row
    return results


if __name__ == "__main__":
    import json

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worlds", type=int, nargs="+", default=[1, 64, 1024])
    parser.add_argument("--seconds", type=float, default=2.0)
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    print(json.dumps(run(tuple(args.worlds), args.seconds, args.quick), indent=1))

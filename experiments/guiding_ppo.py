"""brax's PPO on the registered ``'jaxattn_guiding'`` environment: a deep-RL second
opinion on the guiding task's learnability, not a competitor to tune.

One brax step is one primitive; the policy emits 8 scores whose argmax is the primitive (see
:mod:`jaxattn.tasks.guiding.brax_env`); the arena is the guiding experiment's (its default
config's rewards and time limit), and the episode ends on success or at that time limit
(``episode_length`` primitives cap it too). PPO runs with brax's defaults except the
batch shape and ``discounting`` (given, default 0.97: rewards come once a primitive), and stops
after ``--seconds`` of wall time (checked at each evaluation). ``OUT/ppo.json`` is rewritten
after every evaluation: environment steps, wall time, brax's ``eval/episode_reward`` and
``eval/episode_success`` (the fraction of evaluation episodes that end in success, comparable
with the tabular learners' success rate), so an interrupted run keeps what it measured.

    python -m experiments.guiding_ppo OUT [--seconds 300] [--envs 1024] [--timesteps N]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from jaxattn.files.outputs import versions, write_json


class _OutOfTime(Exception):
    pass


def brax_jax_compat() -> None:
    """brax 0.14.2 (the newest) calls ``jax.device_put_replicated``, which jax 0.10 removed;
    put back an equivalent (one stacked copy per device, for the ``pmap`` that brax applies to
    it) if this jax lacks it."""
    import jax
    import jax.numpy as jnp

    try:
        jax.device_put_replicated  # noqa: B018
        return
    except AttributeError:
        pass

    def device_put_replicated(x, devices):  # pmap, which brax applies next, places the copies
        return jax.tree.map(lambda a: jnp.stack([jnp.asarray(a)] * len(devices)), x)

    jax.device_put_replicated = device_put_replicated


def run(
    out: Path,
    seconds: float = 300.0,
    envs: int = 1024,
    timesteps: int = 20_000_000,
    episode_length: int | None = None,
    evals: int = 40,
    eval_envs: int = 128,
    unroll_length: int = 10,
    batch_size: int = 256,
    minibatches: int = 8,
    discounting: float = 0.97,
    seed: int = 0,
) -> dict:
    """Train brax PPO for at most ``seconds`` (or ``timesteps`` environment steps)."""
    import jax
    from brax.training.agents.ppo import train as ppo

    import jaxattn.tasks.guiding.brax_env as brax_env
    from jaxattn.app import config as C

    from . import guiding

    brax_jax_compat()
    out = Path(out)
    params = guiding.env_params(C.GuidingExperiment())  # the guiding experiment's arena
    env = brax_env.GuidingBraxEnv(params)
    # Build the cached MJX model and data template now, outside brax's pmap: built inside its
    # first trace, their constants carry that trace's mesh and clash with the next trace's.
    from jaxattn.tasks.guiding.env import make_template
    from jaxattn.tasks.guiding.model import mjx_model

    mjx_model(params.geometry, params.physics)
    make_template(params)
    if episode_length is None:  # the most primitives an episode can have (each lasts >= 1 s)
        from jaxattn.tasks import guiding as G

        episode_length = G.max_segments(params)
    record = {
        "env": brax_env.ENV_NAME,
        "time_limit_s": float(params.time_limit),
        "settings": {
            "seconds": seconds,
            "envs": envs,
            "timesteps": timesteps,
            "episode_length": episode_length,
            "evals": evals,
            "eval_envs": eval_envs,
            "unroll_length": unroll_length,
            "batch_size": batch_size,
            "minibatches": minibatches,
            "discounting": discounting,
            "seed": seed,
        },  # fmt: skip
        "device": f"{jax.device_count()} x {jax.devices()[0].device_kind}",
        "evals": [],
        "stopped": "timesteps",
        "versions": versions(),
    }
    t0 = time.perf_counter()

    def progress(steps, metrics):
        row = {"env_steps": int(steps), "wall_s": time.perf_counter() - t0}
        for k in ("eval/episode_reward", "eval/episode_success", "eval/avg_episode_length"):
            if k in metrics:
                row[k.split("/")[1]] = float(metrics[k])
        record["evals"].append(row)
        write_json(out / "ppo.json", record)
        if row["wall_s"] > seconds:
            raise _OutOfTime

    try:
        ppo.train(
            environment=env,
            num_timesteps=timesteps,
            episode_length=episode_length,
            num_envs=envs,
            num_eval_envs=eval_envs,
            num_evals=evals,
            unroll_length=unroll_length,
            batch_size=batch_size,
            num_minibatches=minibatches,
            discounting=discounting,
            normalize_observations=True,
            seed=seed,
            progress_fn=progress,
        )
    except _OutOfTime:
        record["stopped"] = "seconds"
    record["total_s"] = time.perf_counter() - t0
    success = [r["episode_success"] for r in record["evals"] if "episode_success" in r]
    record["final_success"] = success[-1] if success else None
    write_json(out / "ppo.json", record)
    return record


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.guiding_ppo")
    p.add_argument("out", type=Path)
    p.add_argument("--seconds", type=float, default=300.0)
    p.add_argument("--envs", type=int, default=1024)
    p.add_argument("--timesteps", type=int, default=20_000_000)
    p.add_argument("--evals", type=int, default=40)
    args = p.parse_args(argv)
    rec = run(args.out, args.seconds, args.envs, args.timesteps, evals=args.evals)
    print(f"ppo: {rec['evals'][-1] if rec['evals'] else 'no evaluation'}; final success "
          f"{rec['final_success']}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())

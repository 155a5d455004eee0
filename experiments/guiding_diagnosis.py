"""What the guiding learners' tables do: rollouts of frozen tables on fresh episodes.

:func:`rollout` plays whole episodes with fixed tables (no update) or a reference policy, in
vmapped runs, and records per episode what the return is made of: the count of each reward of
the paper (0.1 overlap in the image, 1 moving toward the guided robot from an overlap, 10
success), the seconds the guided robot and the cage overlap in the image, the episode's length,
and per run the layer-1 cells in which it decided and how often it chose each primitive.

:func:`diagnosis` turns a training run (final tables, snapshots, per-episode success) into the
numbers of ``diagnosis.json``: for each learner the reward decomposition of its behaviour
(epsilon-greedy) policy, its time in overlap, the layer-1 cells it visits, the success of its
final tables' greedy policy (epsilon = 0) on fresh episodes, and how much its values and greedy
actions still change between snapshots. Fresh episodes come from a key stream the trainer never
uses; every run of a set meets the same episodes (common random numbers), so differences between
learners are paired.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxattn.core import learners as L
from jaxattn.tasks import guiding as G

REWARD_KINDS = ("overlap", "toward", "success")  # 0.1, 1, 10 (paper)
EVAL_STREAM = 0x5EED  # fold_in tag of the fresh-episode keys (the trainer uses 0 .. L)


def reward_values(env: G.GuidingParams) -> jnp.ndarray:
    """The reward of each kind in :data:`REWARD_KINDS` order: float32 [3]."""
    return jnp.stack(
        [jnp.asarray(x, jnp.float32) for x in (env.reward_overlap, env.reward_toward,
                                                env.reward_success)]
    )  # fmt: skip


def _one_run(task, layers, tparams, tables, lp, policy, task_key, choice_key, episodes):
    refs = tuple(task.references.values())
    seg_s = G.segment_seconds(tparams.env)
    n_cells1 = layers.sizes[0]

    def segment(carry, xs):
        state, alive, acc = carry
        u, z = xs
        obs = task.observe(state, tparams)
        cells = L.layer_cells(layers, obs)
        a = L.act(u, L.total_value(L.layer_rows(tables, cells), lp), lp.epsilon)
        for p, fn in enumerate(refs):
            a = jnp.where(policy == p + 1, fn(state, tparams), a)
        dec = task.decides(state, tparams) & alive
        new, r, done, info = task.step_with_info(state, a, z, tparams)
        state = jax.tree.map(lambda x, y: jnp.where(alive, x, y), new, state)
        ended = info["ended"] & alive
        success = ended & info["success"]
        toward = ended & ~success & new.env.run.overlap0 & info["moved_toward"]
        overlap = ended & ~success & ~toward & info["overlap"]
        in_overlap = G.camera(state.env.env, tparams.env).overlap & alive
        acc = {
            "return": acc["return"] + jnp.where(alive, r, 0.0),
            "counts": acc["counts"] + jnp.stack([overlap, toward, success]).astype(jnp.int32),
            "overlap_s": acc["overlap_s"] + in_overlap.astype(jnp.float32) * seg_s,
            "seconds": acc["seconds"] + alive.astype(jnp.float32) * seg_s,
            "decisions": acc["decisions"] + dec.astype(jnp.int32),
            "visited": acc["visited"].at[cells[0]].max(dec),
            "actions": acc["actions"].at[a].add(dec.astype(jnp.int32)),
        }
        return (state, alive & ~done, acc), None

    def episode(carry, e):
        visited, actions = carry
        reset_noise, step_noise = task.draw_trial(jax.random.fold_in(task_key, e), tparams)
        u = jax.random.uniform(jax.random.fold_in(choice_key, e), (task.max_steps,))
        state = task.reset_from_noise(reset_noise, tparams)
        q = state.env.env.data.qpos
        cage = jnp.asarray(tparams.env.geometry.cage_centre, jnp.float32)
        start = {
            "start_guided_cage_m": jnp.linalg.norm(q[4:6] - cage),
            "start_robots_m": jnp.linalg.norm(q[4:6] - q[0:2]),
        }
        acc = {
            "return": jnp.float32(0.0),
            "counts": jnp.zeros(3, jnp.int32),
            "overlap_s": jnp.float32(0.0),
            "seconds": jnp.float32(0.0),
            "decisions": jnp.int32(0),
            "visited": visited,
            "actions": actions,
        }
        (_, _, acc), _ = jax.lax.scan(segment, (state, jnp.bool_(True), acc), (u, step_noise))
        per_episode = {k: v for k, v in acc.items() if k not in ("visited", "actions")}
        return (acc["visited"], acc["actions"]), dict(per_episode, **start)

    carry = (jnp.zeros(n_cells1, bool), jnp.zeros(task.n_actions, jnp.int32))
    (visited, actions), per_episode = jax.lax.scan(episode, carry, jnp.arange(episodes))
    return dict(per_episode, visited=visited, actions=actions)


def rollout(task, layers, tparams, tables, lparams, policy, task_keys, choice_keys, episodes):
    """Play ``episodes`` fresh episodes in each of N runs without learning.

    Args:
      tables: tuple over layers of float32 [N, cells_k, A], each run's frozen tables.
      lparams: :class:`jaxattn.core.learners.LearnerParams`, leaves [N, ...] (epsilon and the
        weights are used, alpha is not).
      policy: int32 [N]: 0 acts epsilon-greedily on its tables, p >= 1 plays the task's p-th
        reference policy.
      task_keys, choice_keys: typed keys [N]; episode e draws the task noise from
        ``fold_in(task_key, e)`` (give the runs of one set the same key: paired episodes) and
        the choice uniforms from ``fold_in(choice_key, e)``.

    Returns a dict of arrays: per episode [N, episodes] ``return``, ``overlap_s``, ``seconds``,
    ``decisions``, ``start_guided_cage_m``, ``start_robots_m`` and ``counts`` [N, episodes, 3]
    (rewards of each kind, :data:`REWARD_KINDS`); per run ``visited`` bool [N, cells1] (layer-1
    cells where it decided) and ``actions`` int32 [N, A] (decisions per primitive).
    """
    fn = _rollout_fn(task, layers, episodes)
    out = fn(tparams, tables, lparams, jnp.asarray(policy, jnp.int32), task_keys, choice_keys)
    return jax.tree.map(np.asarray, out)


@functools.lru_cache(maxsize=8)
def _rollout_fn(task, layers, episodes: int):
    """The compiled rollout of one static configuration (reused by calls of the same shapes)."""

    def one(tparams, t, lp, pol, tk, ck):
        return _one_run(task, layers, tparams, t, lp, pol, tk, ck, episodes)

    return jax.jit(jax.vmap(one, (None, 0, 0, 0, 0, 0)))


def decomposition(stats: dict, env: G.GuidingParams) -> dict:
    """Return per episode, and its parts from each reward kind, from :func:`rollout`'s counts:
    ``{"return": [..., M], "parts": [..., M, 3]}`` (the parts add up to the return)."""
    values = np.asarray(reward_values(env), np.float64)
    return {"return": stats["return"], "parts": stats["counts"] * values}


# -- the numbers of diagnosis.json ---------------------------------------------------------------


def mean_se(x) -> dict:
    """Mean and standard error across sets of per-set values ``x`` [sets, ...] (averaged over
    the other axes first)."""
    x = np.asarray(x, np.float64)
    per_set = x.reshape(x.shape[0], -1).mean(1) if x.ndim > 1 else x
    n = per_set.shape[0]
    se = float(per_set.std(ddof=1) / math.sqrt(n)) if n > 1 else None
    return {"mean": float(per_set.mean()), "se": se}


def paired(a, b) -> dict:
    """Mean ± SE across sets of the per-set difference ``a - b`` (each [sets, ...])."""
    return mean_se(np.asarray(a, np.float64) - np.asarray(b, np.float64))


def behaviour_summary(stats: dict, env: G.GuidingParams) -> dict:
    """Summary of one policy's rollouts; ``stats`` leaves [sets, ...] (one run per set)."""
    d = decomposition(stats, env)
    total = float(d["return"].sum())
    parts = d["parts"].sum(axis=(0, 1))
    return {
        "success": mean_se(stats["counts"][..., 2] > 0),
        "return_per_episode": mean_se(d["return"]),
        "return_share": {
            k: (float(parts[i] / total) if total > 0 else None) for i, k in enumerate(REWARD_KINDS)
        },
        "rewards_per_episode": {
            k: mean_se(stats["counts"][..., i]) for i, k in enumerate(REWARD_KINDS)
        },  # fmt: skip
        "overlap_s_per_episode": mean_se(stats["overlap_s"]),
        "overlap_fraction": float(stats["overlap_s"].sum() / max(stats["seconds"].sum(), 1e-9)),
        "seconds_per_episode": mean_se(stats["seconds"]),
        "decisions_per_episode": mean_se(stats["decisions"]),
        "layer1_cells_visited": {
            "per_set": mean_se(stats["visited"].sum(-1)),
            "union_over_sets": int(stats["visited"].any(0).sum()),
            "of": int(stats["visited"].shape[-1]),
        },
        "action_share": (stats["actions"].sum(0) / max(stats["actions"].sum(), 1)).tolist(),
    }


def success_by_start(stats: dict, bins=(0.0, 0.4, 0.6, 0.8, 2.0)) -> dict:
    """Success rate binned by the guided robot's starting distance to the cage centre."""
    d = stats["start_guided_cage_m"].reshape(-1)
    s = (stats["counts"][..., 2] > 0).reshape(-1)
    out = {}
    for lo, hi in zip(bins[:-1], bins[1:], strict=True):
        m = (d >= lo) & (d < hi)
        out[f"{lo:g}-{hi:g} m"] = {"episodes": int(m.sum()),
                                   "success": float(s[m].mean()) if m.any() else None}  # fmt: skip
    return out


def table_change(before: tuple, after: tuple, lam) -> dict:
    """How much a learner's tables changed between two snapshots (each a tuple over layers of
    [sets, cells_k, A]), on the finest layer's cells that the later snapshot has touched: the
    fraction of them whose greedy action (argmax of the total value) differs, and the mean
    absolute change of the total value."""
    from jaxattn.core.analysis import _on_cells

    n = after[-1].shape[-2]
    qa = sum(
        float(w) * _on_cells(np.asarray(t, np.float64), n) for w, t in zip(lam, after, strict=True)
    )
    qb = sum(
        float(w) * _on_cells(np.asarray(t, np.float64), n) for w, t in zip(lam, before, strict=True)
    )
    used = [k for k, w in enumerate(lam) if w != 0]
    touched = np.zeros(qa.shape[:-1], bool)
    for k in used:
        touched |= (_on_cells(np.asarray(after[k]), n) != 0).any(-1)
    if not touched.any():
        return {"touched_cells_per_set": 0.0, "greedy_changed": None, "mean_abs_change": None}
    changed = qa.argmax(-1) != qb.argmax(-1)
    return {
        "touched_cells_per_set": float(touched.sum() / touched.shape[0]),
        "greedy_changed": float(changed[touched].mean()),
        "mean_abs_change": float(np.abs(qa - qb)[touched].mean()),
        "mean_abs_value": float(np.abs(qa)[touched].mean()),
    }


def learnability(final_success: dict, success, names) -> float | None:
    """The study's criterion (fixed before any ranking was looked at): the best single-layer
    learner's final success (``final_success``: last 10 % of episodes, mean over sets) as a
    fraction of ``scripted``'s success over all episodes (it never learns). ``success`` bool
    [sets, runs, episodes] named ``names``."""
    scripted = float(np.asarray(success)[:, list(names).index("scripted")].mean())
    best = max(final_success[n] for n in names if n.startswith("sarsa"))
    return best / scripted if scripted > 0 else None


def eval_keys(seed: int, sets: int):
    """Per set, the root of its fresh-episode keys (a stream the trainer never uses)."""
    from jaxattn.core.draws import set_keys

    return jax.vmap(lambda k: jax.random.fold_in(k, EVAL_STREAM))(set_keys(seed, range(sets)))


def diagnosis(task, layers, tparams, lparams, names, result, success, episodes: int, seed: int):
    """The numbers of ``diagnosis.json`` (see the module docstring) for one config.

    ``tparams`` / ``lparams`` as the trainer got them (leading sweep axis of 1; lparams [1, L]),
    ``result`` its :class:`jaxattn.trainer.train.TrainResult` (with snapshots), ``success`` bool
    [sets, runs, episodes] (all episodes, also those before a resume), ``episodes`` fresh
    episodes per set and policy.
    """
    tp = jax.tree.map(lambda x: x[0], tparams)
    n_learners = int(lparams.epsilon.shape[-1])
    lps = {
        n: jax.tree.map(lambda x, i=i: x[0, i], lparams) for i, n in enumerate(names[:n_learners])
    }
    sets = success.shape[0]
    learners = [n for n in names[:n_learners] if n != "random"]
    snaps = sorted(result.snapshots)
    zeros = tuple(np.zeros((sets,) + t.shape[3:], np.float32) for t in result.tables)
    variants = []  # (learner, what, tables per layer [S, cells, A], lparams, policy)
    for n in learners:
        i = names.index(n)
        final = tuple(t[0, :, i] for t in result.tables)
        greedy = lps[n]._replace(epsilon=jnp.float32(0.0))
        variants += [(n, "behaviour", final, lps[n], 0), (n, "greedy", final, greedy, 0)]
        for t in snaps:
            variants.append((n, f"greedy@{t}", tuple(x[0, :, i] for x in result.snapshots[t]),
                             greedy, 0))  # fmt: skip
    refs = list(task.references)
    for p, r in enumerate(refs):
        variants.append((r, "behaviour", zeros, lps[names[0]], p + 1))
    if "random" in names:
        variants.append(("random", "behaviour", zeros, lps["random"], 0))

    roots = eval_keys(seed, sets)
    task_keys = jnp.concatenate([jax.vmap(lambda k: jax.random.fold_in(k, 0))(roots)] *
                                len(variants))  # fmt: skip
    choice_keys = jnp.concatenate(
        [jax.vmap(lambda k, v=v: jax.random.fold_in(k, 1 + v))(roots) for v in range(len(variants))]
    )
    tables = tuple(np.concatenate([v[2][k] for v in variants]) for k in range(len(result.tables)))
    lp = jax.tree.map(lambda *xs: jnp.repeat(jnp.stack(xs), sets, 0), *[v[3] for v in variants])
    policy = np.repeat([v[4] for v in variants], sets)
    stats = rollout(task, layers, tp, tables, lp, policy, task_keys, choice_keys, episodes)
    per = [jax.tree.map(lambda x, v=v: x[v * sets : (v + 1) * sets], stats)
           for v in range(len(variants))]  # fmt: skip

    from jaxattn.core.analysis import success_metrics

    final_success = success_metrics(success, names, 10)["final_success"]
    first = max(1, math.ceil(success.shape[-1] / 10))
    out = {
        "eval_episodes_per_set": episodes,
        "sets": sets,
        "training_episodes": int(success.shape[-1]),
        "snapshots": snaps,
        "learnability": learnability(final_success, success, names),
        "training_success": {
            n: {
                "first_10pct": mean_se(success[:, i, :first]),
                "last_10pct": mean_se(success[:, i, -first:]),
            }
            for i, n in enumerate(names)
        },
        "paired_final_success": {},
        "paired_greedy_success": {},
        "policies": {},
    }
    greedy_success = {}
    for (n, what, *_), s in zip(variants, per, strict=True):
        entry = out["policies"].setdefault(n, {})
        if what.startswith("greedy@"):
            entry.setdefault("greedy_success_at", {})[what[7:]] = mean_se(s["counts"][..., 2] > 0)
            continue
        entry[what] = behaviour_summary(s, tp.env)
        if what == "greedy":
            greedy_success[n] = s["counts"][..., 2] > 0
        if n == "scripted":
            entry["success_by_start"] = success_by_start(s)
    for n in learners:
        i = names.index(n)
        lam = np.asarray(lps[n].lam)
        stages = [(t, result.snapshots[t]) for t in snaps] + [(success.shape[-1], result.tables)]
        out["policies"][n]["table_change"] = {
            f"{t0}->{t1}": table_change(
                tuple(x[0, :, i] for x in a), tuple(x[0, :, i] for x in b), lam
            )
            for (t0, a), (t1, b) in zip(stages[:-1], stages[1:], strict=True)
        }
    for a in learners:
        for b in learners:
            if a < b:
                ia, ib = names.index(a), names.index(b)
                last = slice(-first, None)
                out["paired_final_success"][f"{a}-{b}"] = paired(
                    success[:, ia, last], success[:, ib, last]
                )
                if a in greedy_success and b in greedy_success:
                    out["paired_greedy_success"][f"{a}-{b}"] = paired(
                        greedy_success[a], greedy_success[b]
                    )
    return out

"""What the guiding learners' tables do: final tables and snapshots played without learning.

:func:`play` plays policies (each a set of tables with its learner's params) and the task's
references on fresh episodes with :func:`jaxattn.trainer.evaluate.evaluate`, the project's one
way to play trained tables: trials no training run draws (``EVAL_TRIAL0`` on), the same for every
policy of a set (common random numbers: differences between policies are paired), and the same
algorithm as training with learning off. Per episode it records what the return is made of, as
per-episode sums of the evaluation's measures (:func:`measures`): the count of each reward of
the paper (0.1 overlap in the image, 1 moving toward the guided robot from an overlap, 10
success), the seconds the guided robot and the cage overlap in the image, the episode's length
and its decisions; and the start distances from the episodes' start states
(:func:`jaxattn.trainer.evaluate.start_states`).

The measures multiply the plays (one each), and one compiled evaluation plays at most
:data:`MAX_RUNS` runs (larger ones hung), so at 100 sets the diagnosis is several calls, each a
compile of its own; the snapshots' greedy policies, whose success alone is reported, are played
without measures.

A reward's kind is read from its value (the arena pays the largest kind that applies, so a
primitive's reward is one kind's value or 0): with two kinds of equal value, or a kind of value
0, the counts cannot tell them apart (a kind of value 0 counts 0; its share of the return is 0
anyway). Two statistics of per-run occupancy are not per-episode sums, and the diagnosis leaves
them out: the layer-1 cells a policy decided in and its share of each primitive (each would take
one more play of every table per cell or per primitive); the cells the tables learned in are
``table_change``'s ``touched_cells_per_set``.

:func:`diagnosis` turns a training run (final tables, snapshots, per-episode success) into the
numbers of ``diagnosis.json``: for each learner the reward decomposition of its behaviour
(epsilon-greedy) policy, its time in overlap, the success of its final tables' greedy policy
(epsilon = 0) on fresh episodes and of its snapshots', and how much its values and greedy actions
still change between snapshots.
"""

from __future__ import annotations

import math

import jax
import numpy as np

from jaxattn.core.analysis import final_window, mean_se, success_metrics


def reward_values(env):
    """The reward of each kind in :data:`REWARD_KINDS` order: float64 [3]."""
    return np.array([env.reward_overlap, env.reward_toward, env.reward_success], np.float64)


REWARD_KINDS = ("overlap", "toward", "success")  # 0.1, 1, 10 (paper)


def measures(task, tparams) -> dict:
    """The per-step measures :func:`play` records (``tparams`` the task's, without a sweep
    axis): the reward of each of the first two kinds (success is the episode's success), the
    seconds in overlap, the seconds and the decisions."""
    from jaxattn.tasks import guiding as G

    seg_s = float(G.segment_seconds(tparams.env))

    def kind(name):
        def f(state, action, new, reward, done, success, params):
            value = getattr(params.env, f"reward_{name}")
            return (reward == value) & (reward != 0)

        return f

    def overlap_s(state, action, new, reward, done, success, params):
        return G.camera(new.env.env, params.env).overlap * seg_s

    return {
        "overlap": kind("overlap"),
        "toward": kind("toward"),
        "overlap_s": overlap_s,
        "seconds": lambda *step: seg_s,
        "decisions": lambda state, action, new, r, d, s, params: task.decides(state, params),
    }


def _stats(ev, name: str, w: int) -> dict:
    success = ev.success_of(name)[w]
    out = {"success": success, "return": ev.returns_of(name)[w]}
    if not ev.measures:
        return out
    m = {k: ev.measure_of(k, name)[w] for k in ev.measures}
    counts = np.stack([m["overlap"], m["toward"], success], -1).astype(np.int32)
    return dict(out, counts=counts, overlap_s=m["overlap_s"], seconds=m["seconds"],
                decisions=m["decisions"].astype(np.int32))  # fmt: skip


# The most arena runs (policies x measures' plays x sets) one compiled evaluation plays: with
# jax 0.10.2 an evaluation of 9,600 runs hung on the 2-core CPU after compiling (every thread
# waiting, 0 % CPU, as docs/design.md's MJX note describes) even with its XLA flag; 1,800, the
# size of the diagnosis's former rollout at 100 sets, runs. Larger ones are split by policies and
# sets (each part a compile of its own; the numbers do not depend on the split).
MAX_RUNS = 1_800


def _blocks(n: int, size: int) -> list[range]:
    return [range(i, min(n, i + size)) for i in range(0, n, size)]


def _repeat(tree, n: int):
    """A pytree with a leading axis of ``n`` copies."""
    return jax.tree.map(lambda x: np.repeat(np.asarray(x)[None], n, 0), tree)


def _joined(parts: list[dict]) -> dict:
    """Per-episode stats of blocks of sets, joined along the sets axis."""
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def play(task, layers, tparams, policies, *, seed: int, sets: int, episodes: int,
         references: bool = True, measured: bool = True, **kwargs):  # fmt: skip
    """Play ``episodes`` evaluation episodes of every set with each policy of ``policies`` (a
    list of ``(tables, lparams)``: tables a tuple over layers of float32 [sets, cells_k, A],
    lparams one learner's :class:`jaxattn.core.learners.LearnerParams`, its epsilon used as it
    is, learning off) and, with ``references``, the task's references; in calls of at most
    :data:`MAX_RUNS` runs.

    Returns ``(stats, refs)``: per policy, and per reference name, a dict of per-episode arrays
    [sets, episodes]: ``success``, ``return`` and, ``measured`` (:func:`measures`, each one more
    play), ``overlap_s``, ``seconds``, ``decisions``, ``counts`` [sets, episodes, 3] (rewards of
    each kind, :data:`REWARD_KINDS`), ``start_guided_cage_m`` and ``start_robots_m``.
    ``kwargs`` go to :func:`jaxattn.trainer.evaluate.evaluate` (``trial0``, ...)."""
    from jaxattn.trainer.evaluate import evaluate, evaluate_references, start_states

    ms = measures(task, tparams) if measured else {}
    plays = 1 + len(ms)  # every table is played once per measure, and once for the return
    common = dict(trials=episodes, seed=seed, record_returns=True, measures=ms, **kwargs)
    set_block = max(1, min(sets, MAX_RUNS // plays))
    per_call = max(1, MAX_RUNS // (plays * set_block))
    parts: list[list[dict]] = [[] for _ in policies]
    for sb in _blocks(sets, set_block):
        for group in _blocks(len(policies), per_call):
            chosen = [policies[i] for i in group]
            tables = tuple(np.stack([np.asarray(p[0][k], np.float32)[sb.start:sb.stop]
                                     for p in chosen])[:, :, None]
                           for k in range(layers.n_layers))  # fmt: skip
            lp = jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs])[:, None],
                              *[p[1] for p in chosen])  # fmt: skip
            tp = _repeat(tparams, len(chosen))
            ev = evaluate(task, layers, tp, tables, lp, ("policy",), epsilon=None,
                          sets=len(sb), set_ids=list(sb), **common)  # fmt: skip
            for w, i in enumerate(group):
                parts[i].append(_stats(ev, "policy", w))
    stats = [_joined(p) for p in parts]
    refs = {}
    if references and task.references:
        one = jax.tree.map(lambda x: np.asarray(x)[None], tparams)
        block = max(1, MAX_RUNS // (plays * (1 + len(task.references))))
        got: dict[str, list] = {}
        for sb in _blocks(sets, block):
            er = evaluate_references(task, layers, one, sets=len(sb), set_ids=list(sb), **common)
            for r in er.run_names:
                got.setdefault(r, []).append(_stats(er, r, 0))
        refs = {r: _joined(p) for r, p in got.items()}
    if not measured:
        return stats, refs
    trial0 = {"trial0": kwargs["trial0"]} if "trial0" in kwargs else {}
    start = start_states(task, tparams, seed=seed, set_ids=range(sets), trials=episodes,
                         **trial0)  # fmt: skip
    q = start.env.env.data.qpos  # [sets, episodes, nq]
    cage = np.asarray(tparams.env.geometry.cage_centre, np.float32)
    where = {
        "start_guided_cage_m": np.linalg.norm(q[..., 4:6] - cage, axis=-1),
        "start_robots_m": np.linalg.norm(q[..., 4:6] - q[..., 0:2], axis=-1),
    }
    for s in stats + list(refs.values()):
        s.update(where)
    return stats, refs


def decomposition(stats: dict, env) -> dict:
    """Return per episode, and its parts from each reward kind, from :func:`play`'s counts:
    ``{"return": [..., M], "parts": [..., M, 3]}`` (the parts add up to the return)."""
    return {"return": stats["return"], "parts": stats["counts"] * reward_values(env)}


# -- the numbers of diagnosis.json ---------------------------------------------------------------


def across_sets(x) -> dict:
    """``{"mean", "se"}`` across sets of per-set values ``x`` [sets, ...] (averaged over the
    other axes first; :func:`jaxattn.core.analysis.mean_se`, the SE None with one set)."""
    x = np.asarray(x, np.float64)
    per_set = x.reshape(x.shape[0], -1).mean(1) if x.ndim > 1 else x
    mean, se = mean_se(per_set)
    return {"mean": mean, "se": None if math.isnan(se) else se}


def paired(a, b) -> dict:
    """Mean ± SE across sets of the per-set difference ``a - b`` (each [sets, ...])."""
    return across_sets(np.asarray(a, np.float64) - np.asarray(b, np.float64))


def behaviour_summary(stats: dict, env) -> dict:
    """Summary of one policy's episodes; ``stats`` leaves [sets, episodes, ...]."""
    d = decomposition(stats, env)
    total = float(d["return"].sum())
    parts = d["parts"].sum(axis=(0, 1))
    return {
        "success": across_sets(stats["counts"][..., 2] > 0),
        "return_per_episode": across_sets(d["return"]),
        "return_share": {
            k: (float(parts[i] / total) if total > 0 else None) for i, k in enumerate(REWARD_KINDS)
        },
        "rewards_per_episode": {
            k: across_sets(stats["counts"][..., i]) for i, k in enumerate(REWARD_KINDS)
        },  # fmt: skip
        "overlap_s_per_episode": across_sets(stats["overlap_s"]),
        "overlap_fraction": float(stats["overlap_s"].sum() / max(stats["seconds"].sum(), 1e-9)),
        "seconds_per_episode": across_sets(stats["seconds"]),
        "decisions_per_episode": across_sets(stats["decisions"]),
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


def diagnosis(task, layers, tparams, lparams, names, result, success, episodes: int, seed: int):
    """The numbers of ``diagnosis.json`` (see the module docstring) for one config.

    ``tparams`` / ``lparams`` as the trainer got them (leading sweep axis of 1; lparams [1, L]),
    ``result`` its :class:`jaxattn.trainer.train.TrainResult` (with snapshots), ``success`` bool
    [sets, runs, episodes] (all episodes, also those before a resume), ``episodes`` fresh
    episodes per set and policy; ``seed`` the run's (its sets are ``range(sets)``).
    """
    tp = jax.tree.map(lambda x: np.asarray(x)[0], tparams)
    n_learners = int(lparams.epsilon.shape[-1])
    lps = {
        n: jax.tree.map(lambda x, i=i: np.asarray(x)[0, i], lparams)
        for i, n in enumerate(names[:n_learners])
    }
    sets = success.shape[0]
    learners = [n for n in names[:n_learners] if n != "random"]
    snaps = sorted(result.snapshots)
    variants = []  # (learner, what, tables per layer [S, cells, A], lparams)
    for n in learners:
        i = names.index(n)
        final = tuple(t[0, :, i] for t in result.tables)
        greedy = lps[n]._replace(epsilon=np.float32(0.0))
        variants += [(n, "behaviour", final, lps[n]), (n, "greedy", final, greedy)]
        for t in snaps:
            variants.append((n, f"greedy@{t}", tuple(x[0, :, i] for x in result.snapshots[t]),
                             greedy))  # fmt: skip
    if "random" in names:
        zeros = tuple(np.zeros((sets,) + t.shape[3:], np.float32) for t in result.tables)
        variants.append(("random", "behaviour", zeros, lps["random"]))
    # the policies whose return is decomposed (with measures), then the snapshots' greedy
    # policies, whose success alone is reported (one play each)
    summed = [v for v in variants if not v[1].startswith("greedy@")]
    snapped = [v for v in variants if v[1].startswith("greedy@")]
    per, refs = play(task, layers, tp, [(v[2], v[3]) for v in summed], seed=seed, sets=sets,
                     episodes=episodes)  # fmt: skip
    if snapped:
        per_snap, _ = play(task, layers, tp, [(v[2], v[3]) for v in snapped], seed=seed,
                           sets=sets, episodes=episodes, references=False,
                           measured=False)  # fmt: skip
        per, variants = per + per_snap, summed + snapped
    final_success = success_metrics(success, names, 10)["final_success"]
    first = final_window(success.shape[-1])
    out = {
        "eval_episodes_per_set": episodes,
        "sets": sets,
        "training_episodes": int(success.shape[-1]),
        "snapshots": snaps,
        "learnability": learnability(final_success, success, names),
        "training_success": {
            n: {
                "first_10pct": across_sets(success[:, i, :first]),
                "last_10pct": across_sets(success[:, i, -first:]),
            }
            for i, n in enumerate(names)
        },
        "paired_final_success": {},
        "paired_greedy_success": {},
        "policies": {},
    }
    greedy_success = {}
    played = [(n, what, s) for (n, what, *_), s in zip(variants, per, strict=True)]
    played += [(r, "behaviour", s) for r, s in refs.items()]
    for n, what, s in played:
        entry = out["policies"].setdefault(n, {})
        if what.startswith("greedy@"):
            entry.setdefault("greedy_success_at", {})[what[7:]] = across_sets(s["success"])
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

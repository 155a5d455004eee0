"""``jaxattn show guiding``: pictures of the MJX guiding arena.

``main(out_dir)`` writes three PNGs and returns their paths:

- ``force_field.png``: the guided robot's two force fields, as the paper's Fig. 7: the flow to
  the field centre (guiding robot far) and the flee flow when the guiding robot comes within
  0.15 m from below (the same relative position everywhere; the flow differs by place);
- ``episode.png``: top-down trajectories of both robots, with the walls and the cage, for one
  episode of uniformly random primitives and one scripted "good" episode;
- ``camera.png``: the guiding robot's 7 observation features (Table II) over the scripted
  episode's time, with the primitives and rewards.

The scripted policy is the guiding experiment's ``scripted`` reference
(:func:`jaxattn.tasks.guiding.task.scripted_action`): it sees the true poses (a demonstration,
not a learner), searches when the guided robot is out of sight, orbits it until the guiding
robot is on its far side from the cage, then moves toward it.
"""

from __future__ import annotations

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap, Normalize  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402
from tqdm import tqdm  # noqa: E402

from jaxattn.tasks import guiding  # noqa: E402
from jaxattn.tasks.guiding import guided  # noqa: E402
from jaxattn.tasks.guiding import task as guiding_task  # noqa: E402

__all__ = ["main", "scripted_action", "run_episode"]

FEATURE_LABELS = (
    "neck yaw",
    "guided: image x",
    "guided: (cos θ+1)/2",
    "guided: (sin θ+1)/2",
    "cage: image x",
    "cage: left edge x",
    "cage: right edge x",
)


def _draw_arena(ax, params: guiding.GuidingParams) -> None:
    g = params.geometry
    h = g.field_half
    ax.add_patch(Rectangle((-h, -h), 2 * h, 2 * h, fill=False, lw=3, color="0.3"))
    for a, b in g.cage_walls:
        ax.plot([a[0], b[0]], [a[1], b[1]], color="saddlebrown", lw=2 * g.wall_radius * 200,
                solid_capstyle="round")  # fmt: skip
    x0, x1, y0, y1 = g.cage_interior
    ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color="gold", alpha=0.2, lw=0))
    ax.set_xlim(-h - 0.05, h + 0.05)
    ax.set_ylim(-h - 0.05, h + 0.05)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def _hull(ax, xy, yaw, color, alpha=1.0):
    g = guiding.GuidingParams().geometry
    c, s = math.cos(yaw), math.sin(yaw)
    half, r = g.hull_half_segment, g.hull_radius
    ax.plot([xy[0] - half * c, xy[0] + half * c], [xy[1] - half * s, xy[1] + half * s],
            color=color, lw=r * 2 * 200, alpha=alpha * 0.5, solid_capstyle="round")  # fmt: skip
    ax.annotate("", xy=(xy[0] + 0.12 * c, xy[1] + 0.12 * s), xytext=(xy[0], xy[1]),
                arrowprops={"arrowstyle": "->", "color": color, "alpha": alpha})  # fmt: skip


def force_field_figure(params: guiding.GuidingParams, path: Path) -> Path:
    gp = params.guided
    h = params.geometry.field_half - 0.05
    xs = np.linspace(-h, h, 17)
    px, py = np.meshgrid(xs, xs)
    points = jnp.asarray(np.stack([px.ravel(), py.ravel()], 1), jnp.float32)
    offset = jnp.array([0.0, -0.25])  # guiding robot 0.25 m below: "approaching from below"
    far = jax.vmap(lambda p: guided.force_field(p, p + offset, jnp.bool_(False), gp))(points)
    near = jax.vmap(lambda p: guided.force_field(p, p + offset, jnp.bool_(True), gp))(points)
    fig, axes = plt.subplots(1, 2, figsize=(13, 6.4), layout="constrained")
    titles = (
        f"guiding robot farther than {gp.near_radius} m: flow to the centre",
        f"guiding robot within {gp.near_radius} m (here 0.25 m below): flee flow",
    )
    # One dark-to-green scale for both panels (no pale yellow on white): arrow colour and
    # length are the guided robot's commanded speed |F|.
    cmap = ListedColormap(plt.get_cmap("viridis")(np.linspace(0.0, 0.62, 256)))
    speeds = [np.linalg.norm(np.asarray(f), axis=1) for f in (far, near)]
    norm = Normalize(0.0, max(float(s.max()) for s in speeds))
    quiver = None
    for ax, field, speed, title in zip(axes, (far, near), speeds, titles, strict=True):
        _draw_arena(ax, params)
        f = np.asarray(field)
        quiver = ax.quiver(px.ravel(), py.ravel(), f[:, 0], f[:, 1], speed, cmap=cmap,
                           norm=norm, scale=2.0, width=0.004)  # fmt: skip
        ax.set_title(title, fontsize=10)
    for x, y in ((-0.4, -0.3), (0.4, -0.3)):  # the same relative position in two places
        axes[1].plot([x, x], [y, y - 0.25], "r:", lw=1.2)
        axes[1].plot(
            x, y - 0.25, "rs", ms=7, label="guiding robot (two examples)" if x < 0 else None
        )
        axes[1].plot(x, y, "o", mfc="none", mec="r", ms=9,
                     label="guided robot there" if x < 0 else None)  # fmt: skip
    axes[1].legend(loc="upper center", bbox_to_anchor=(0.5, -0.09), ncol=2, fontsize=8,
                   frameon=False)  # fmt: skip
    bar = fig.colorbar(quiver, ax=list(axes), location="right", shrink=0.75)
    bar.set_label("guided robot's commanded speed |F| [m/s] (arrow colour and length)")
    fig.suptitle(
        "Guided robot's force field, F = v_home (c-p)/max(|c-p|, ρ) far; "
        f"v_flee R(φ(p)) (p-q)/|p-q| near, φ = {gp.flee_max_angle:.2f}·clip(x/{gp.flee_angle_scale}, ±1)",  # noqa: E501
        fontsize=10,
    )
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def scripted_action(state: guiding.GuidingState, params: guiding.GuidingParams) -> int:
    """The guiding experiment's ``scripted`` reference (see the module docstring)."""
    return int(guiding_task.scripted_action(state, params))


def run_episode(params, key, policy, max_primitives: int, step=None, on_primitive=None) -> dict:
    """One episode with the per-tick trace; ``policy(state, key) -> int``. ``step``: a jitted
    ``(key, state, action) -> step_with_trace(...)`` to share between episodes;
    ``on_primitive()`` is called after each primitive (progress)."""
    if step is None:
        step = jax.jit(lambda k, s, a: guiding.step_with_trace(k, s, a, params))
    k_reset, key = jax.random.split(key)
    state = guiding.reset(k_reset, params)
    qpos, obs = [np.asarray(state.data.qpos)], [np.asarray(guiding.observe(state, params))]
    times, actions, rewards = [0.0], [], []
    dt = params.control_dt
    success = False
    for _ in range(max_primitives):
        key, k_act, k_step = jax.random.split(key, 3)
        a = policy(state, k_act)
        t0 = float(state.time)
        state, _, reward, done, info, trace = step(k_step, state, a)
        valid = np.asarray(trace["valid"])
        qpos.extend(np.asarray(trace["qpos"])[valid])
        obs.extend(np.asarray(trace["obs"])[valid])
        times.extend(t0 + dt * (1 + np.arange(valid.sum())))
        actions.append((t0, a))
        rewards.append((float(state.time), float(reward)))
        success = bool(info["success"])
        if on_primitive is not None:
            on_primitive()
        if bool(done):
            break
    return {
        "qpos": np.array(qpos),
        "obs": np.array(obs),
        "time": np.array(times),
        "actions": actions,
        "rewards": rewards,
        "success": success,
    }


def episode_figure(params, episodes: dict, path: Path) -> Path:
    fig, axes = plt.subplots(1, len(episodes), figsize=(6 * len(episodes), 6.4),
                             layout="constrained")  # fmt: skip
    for ax, (name, ep) in zip(np.atleast_1d(axes), episodes.items(), strict=True):
        _draw_arena(ax, params)
        q = ep["qpos"]
        ax.plot(q[:, 0], q[:, 1], color="tab:blue", lw=1.2, label="guiding robot")
        ax.plot(q[:, 4], q[:, 5], color="tab:red", lw=1.2, label="guided robot")
        for k, alpha in ((0, 0.4), (-1, 1.0)):
            _hull(ax, q[k, 0:2], q[k, 2], "tab:blue", alpha)
            _hull(ax, q[k, 4:6], q[k, 6], "tab:red", alpha)
        ret = sum(r for _, r in ep["rewards"])
        outcome = "success" if ep["success"] else "no success"
        ax.set_title(f"{name}: {len(ep['actions'])} primitives, {ep['time'][-1]:.0f} s, "
                     f"return {ret:.1f}, {outcome}", fontsize=10)  # fmt: skip
        ax.legend(loc="lower left", fontsize=8)
    fig.suptitle("Top-down trajectories (faint hull: start, solid: end; arrow = heading)")
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def camera_figure(params, ep: dict, path: Path) -> Path:
    fig, axes = plt.subplots(8, 1, figsize=(11, 11), sharex=True)
    t = ep["time"]
    for k, ax in enumerate(axes[:7]):
        v = ep["obs"][:, k].astype(float)
        seen = np.where(v >= 0, v, np.nan)
        ax.plot(t, seen, color="tab:blue", lw=1.2)
        ax.fill_between(t, 0, 1, where=v < 0, color="0.85", step="mid", lw=0)
        ax.set_ylim(-0.05, 1.05)
        ax.set_ylabel(FEATURE_LABELS[k], rotation=0, ha="right", fontsize=8)
    axes[0].set_title("Observation features (Table II) over the scripted episode; grey: not "
                      "detected (-1)", fontsize=10)  # fmt: skip
    ax = axes[7]
    for t0, a in ep["actions"]:
        for a_ax in axes:
            a_ax.axvline(t0, color="0.7", lw=0.5)
        ax.text(t0 + 0.1, 0.5, f"A{a}", fontsize=7, va="center")
    for t1, r in ep["rewards"]:
        if r > 0:
            ax.plot(t1, 0.15, "v", color="tab:green" if r < 10 else "tab:orange")
            ax.text(t1, 0.0, f"{r:g}", fontsize=7, ha="center", va="top")
    ax.set_ylim(-0.3, 1.0)
    ax.set_yticks([])
    ax.set_ylabel("primitive,\nreward", rotation=0, ha="right", fontsize=8)
    ax.set_xlabel("simulated time [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


PRIMITIVES = {"random primitives": 40, "scripted guiding": 80}  # at most, per episode


def main(out_dir: Path, seed: int = 0, progress: bool = False) -> list[Path]:
    """Write the three pictures into ``out_dir``; ``progress``: a bar on stderr through the
    compiling (most of the first step), the two episodes and the figures."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    params = guiding.GuidingParams()
    key_random, key_good = jax.random.split(jax.random.PRNGKey(seed))
    step = jax.jit(lambda k, s, a: guiding.step_with_trace(k, s, a, params))

    def random_policy(state, key):
        return int(jax.random.randint(key, (), 0, guiding.N_ACTIONS))

    policies = {
        "random primitives": random_policy,
        "scripted guiding": lambda s, k: scripted_action(s, params),
    }
    keys = {"random primitives": key_random, "scripted guiding": key_good}
    total = sum(PRIMITIVES.values()) + 3
    episodes, done = {}, 0
    with tqdm(total=total, desc="show guiding", unit="step", disable=not progress) as bar:
        bar.set_postfix_str("compiling the arena step (about a minute on a CPU)")
        for name, policy in policies.items():

            def tick(name=name):
                bar.set_postfix_str(name)
                bar.update()

            episodes[name] = run_episode(
                params, keys[name], policy, PRIMITIVES[name], step=step, on_primitive=tick
            )
            done += PRIMITIVES[name]
            bar.update(done - bar.n)  # an episode that ended early skips its remaining steps
        paths = []
        for name, draw in (
            ("force_field.png", lambda p: force_field_figure(params, p)),
            ("episode.png", lambda p: episode_figure(params, episodes, p)),
            ("camera.png", lambda p: camera_figure(params, episodes["scripted guiding"], p)),
        ):
            bar.set_postfix_str(name)
            paths.append(draw(out_dir / name))
            bar.update()
    return paths


if __name__ == "__main__":
    import sys

    for p in main(Path(sys.argv[1] if len(sys.argv) > 1 else "results/show_guiding")):
        print(p)

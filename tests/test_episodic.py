"""The trainer on a toy episodic task whose episodes end early (success / failure) or at the
time limit, stepped beside a NumPy reference on the trainer's own draws.

The capture task always runs 25 steps; this checks the trainer's done masking, the terminal
update one step after the end, and the time-limit update, which the guiding task relies on."""

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from reference_numpy import Learner

from jaxattn.core import draws as D
from jaxattn.core import learners as L
from jaxattn.core.mesh import StateMesh
from jaxattn.trainer import train as T

N, START, MAX_STEPS, SLIP = 6, 3, 9, 0.3


@struct.dataclass
class ChainState:
    x: jnp.ndarray
    last: jnp.ndarray  # last move, -1, 0 or +1


@dataclass(frozen=True)
class Chain:
    """Walk on 0..N from START; 0: left, 1: stay, 2: right; a move slips (reverses) with
    probability SLIP. Reaching N: +1, success; reaching 0: -1. Time limit MAX_STEPS."""

    n_actions = 3
    max_steps = MAX_STEPS
    mesh = StateMesh((-0.5, -1.5), (N + 0.5, 1.5), (N + 1, 3))  # x, last move
    layer_dims = (1, 2)
    references = {"always_right": staticmethod(lambda s, p: jnp.int32(2))}

    def draw_trial(self, key, params):
        return jnp.float32(0.0), jax.random.uniform(key, (MAX_STEPS,))

    def reset_from_noise(self, noise, params):
        return ChainState(x=jnp.int32(START), last=jnp.int32(0))

    def step_from_noise(self, state, action, u, params):
        move = action - 1
        move = jnp.where(u < SLIP, -move, move)
        x = jnp.clip(state.x + move, 0, N)
        success, fail = x == N, x == 0
        reward = jnp.where(success, 1.0, jnp.where(fail, -1.0, 0.0)).astype(jnp.float32)
        return ChainState(x=x, last=move), reward, success | fail, success

    def features(self, state, params):  # elementwise: the fused kernel runs this task too
        return (state.x.astype(jnp.float32), state.last.astype(jnp.float32))

    def observe(self, state, params):
        return jnp.stack(self.features(state, params))


def _numpy_episode(learner, cells_of, u_choice, u_step, reference):
    x, last = START, 0
    c = cells_of(x, last)
    a = 2 if reference else learner.act(u_choice[0], learner.value(c))
    for k in range(MAX_STEPS):
        move = -(a - 1) if u_step[k] < SLIP else a - 1
        x, last = min(max(x + move, 0), N), move
        r = 1.0 if x == N else (-1.0 if x == 0 else 0.0)
        done = x in (0, N)
        if done or k == MAX_STEPS - 1:  # terminal, or the time limit (treated as terminal)
            if not reference:
                learner.update(c, a, np.float32(r - learner.value(c)[a]))
            return x == N, k + 1
        c2 = cells_of(x, last)
        if reference:
            a2 = 2
        else:
            q2 = learner.value(c2)
            a2 = learner.act(u_choice[k + 1], q2)
            learner.update(
                c, a, np.float32(np.float32(r + learner.gamma * q2[a2]) - learner.value(c)[a])
            )
        c, a = c2, a2
    raise AssertionError


def _train_beside_numpy(task, epsilon, trials, chunk, episode):
    """Train the three learners and the reference on ``task`` (2 sets), step a NumPy learner of
    every run on the trainer's own draws with ``episode(learner, cells_of, u_choice, u_step,
    reference) -> (success, *extra)``, and check that successes are identical and the tables
    equal to float32 rounding. Returns every episode's ``extra``."""
    layers = L.Layers.of(Chain())
    pre = L.presets(2, [0.2, 0.3], [1.0, 1.0], epsilon, 0.9, 0.007)
    lparams = jax.tree.map(lambda x: x[None], T.stack_learners(pre))
    tparams = {"unused": jnp.zeros((1,))}
    sets = 2
    result = T.train(task, layers, tparams, lparams, list(pre), sets=sets, trials=trials,
                     chunk=chunk)  # fmt: skip
    keys = T.set_keys(0, range(sets))
    cells_of = lambda x, last: [x, x * 3 + last + 1]  # noqa: E731  row-major nesting
    extras = []
    for s in range(sets):
        for i, name in enumerate(result.run_names):
            ref = name == "always_right"
            j = min(i, 2)
            lp = jax.tree.map(lambda v, j=j: np.asarray(v[0, j]), lparams)
            learner = Learner(layers.sizes, 3, lp.alpha, lp.lam, lp.epsilon, lp.gamma, lp.bias)
            succ = []
            for t in range(trials):
                _, u_step = D.task_draws(task, keys[s], t, {"unused": jnp.zeros(())})
                u_choice = np.asarray(D.choice_uniforms(task, keys[s], j, t))
                ok, *extra = episode(learner, cells_of, u_choice, np.asarray(u_step), ref)
                succ.append(ok)
                extras.append(extra)
            np.testing.assert_array_equal(result.success[0, s, i], succ, err_msg=name)
            if not ref:
                for k in range(2):
                    np.testing.assert_allclose(result.tables[k][0, s, i], learner.q[k], atol=1e-6)
    return extras


def test_episodes_of_any_length_match_numpy():
    extras = _train_beside_numpy(Chain(), 0.2, trials=80, chunk=30, episode=_numpy_episode)
    lengths = np.asarray([n for (n,) in extras])
    # both kinds of ending happened: early ends and time-limit ends
    assert (lengths < MAX_STEPS).any() and (lengths == MAX_STEPS).any()


# -- actions that last several steps (the trainer's ``decides`` protocol) -----------------------

DURATION = (1, 1, 3)  # "right" runs for 3 steps; the episode may end in the middle of it
STEP_COST = 0.0625  # every step costs this (exact in float32), so an action's rewards add up


@struct.dataclass
class HopState:
    x: jnp.ndarray
    last: jnp.ndarray
    action: jnp.ndarray  # the running action
    left: jnp.ndarray  # its steps still to run; 0: a decision is due


@dataclass(frozen=True)
class Hop(Chain):
    """Chain whose action 2 lasts 3 steps (one slip draw per step); each step costs STEP_COST."""

    def reset_from_noise(self, noise, params):
        return HopState(x=jnp.int32(START), last=jnp.int32(0), action=jnp.int32(0),
                        left=jnp.int32(0))  # fmt: skip

    def decides(self, state, params):
        return state.left == 0

    def step_from_noise(self, state, action, u, params):
        start = state.left == 0
        action = jnp.where(start, action, state.action)
        left = jnp.where(start, jnp.asarray(DURATION)[action], state.left) - 1
        chain, reward, done, success = Chain.step_from_noise(self, state, action, u, params)
        new = HopState(x=chain.x, last=chain.last, action=action, left=left)
        return new, reward - STEP_COST, done, success


def _numpy_hop_episode(learner, cells_of, u_choice, u_step, reference):
    x, last = START, 0
    c = cells_of(x, last)
    a = 2 if reference else learner.act(u_choice[0], learner.value(c))
    ret, left, decisions = np.float32(0.0), DURATION[a], 1
    for k in range(MAX_STEPS):
        move = -(a - 1) if u_step[k] < SLIP else a - 1
        x, last = min(max(x + move, 0), N), move
        r = np.float32((1.0 if x == N else (-1.0 if x == 0 else 0.0)) - STEP_COST)
        ret = np.float32(ret + r)
        left -= 1
        done = x in (0, N)
        if done or k == MAX_STEPS - 1:
            if not reference:
                learner.update(c, a, np.float32(ret - learner.value(c)[a]))
            return x == N, decisions, left > 0
        if left > 0:
            continue
        c2 = cells_of(x, last)
        if reference:
            a2 = 2
        else:
            q2 = learner.value(c2)
            a2 = learner.act(u_choice[k + 1], q2)
            learner.update(
                c, a, np.float32(np.float32(ret + learner.gamma * q2[a2]) - learner.value(c)[a])
            )
        c, a, ret, left, decisions = c2, a2, np.float32(0.0), DURATION[a2], decisions + 1
    raise AssertionError


def test_actions_lasting_several_steps_match_numpy():
    """Decisions only where the task ``decides``; rewards summed over the running action (one
    semi-Markov TD update per decision); uniforms indexed by the step of the decision."""
    extras = _train_beside_numpy(Hop(), 0.3, trials=60, chunk=25, episode=_numpy_hop_episode)
    decisions = np.asarray([n for n, _ in extras])
    cut = sum(mid for _, mid in extras)
    # episodes ended in the middle of a 3-step action, and decisions were fewer than steps
    assert cut > 0 and decisions.min() < MAX_STEPS and decisions.mean() < MAX_STEPS - 1

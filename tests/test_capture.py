"""The JAX capture task against the NumPy reference (docs/spec.md §2)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from reference_numpy import Capture, reference_rates

from jaxattn.app import config as C
from jaxattn.app.runs import train_capture
from jaxattn.tasks.capture import CaptureParams, CaptureTask, reference1, reference2


@pytest.mark.parametrize("sigma2,flip_every", [(0.15, 1), (0.0225, 3)])
def test_step_matches_numpy_with_same_draws(sigma2, flip_every):
    task = CaptureTask()
    params = CaptureParams(sigma2=sigma2, flip_every=flip_every).as_arrays()
    ref = Capture(sigma2=sigma2, flip_every=flip_every)
    step = jax.jit(task.step_from_noise)
    observe = jax.jit(task.observe)
    rng = np.random.default_rng(3)
    for trial in range(20):
        (sign_noise, phase), z = task.draw_trial(jax.random.key(trial), params)
        state = task.reset_from_noise((sign_noise, phase), params)
        s = ref.reset(float(sign_noise), int(phase))
        for k in range(task.n_steps):
            # float32 both; XLA fuses a + b * c into one FMA where NumPy rounds twice: 1e-6
            np.testing.assert_allclose(
                np.asarray(observe(state, params)), ref.observe(s), rtol=1e-6, atol=1e-6
            )
            for which, fn in ((1, reference1), (2, reference2)):
                assert int(fn(state, params)) == ref.reference_action(s, which)
            a = int(rng.integers(3))
            state, r, done, success = step(state, jnp.int32(a), z[k], params)
            s, r_ref, done_ref, success_ref = ref.step(s, a, float(z[k]))
            assert (float(r), bool(done), bool(success)) == (r_ref, done_ref, success_ref)
            assert float(state.u) == s["u"] and int(state.k) == s["k"]
            assert float(state.p) == pytest.approx(s["p"], abs=1e-6)
        assert bool(done)


def test_flip_and_reward_by_hand():
    task = CaptureTask()
    params = CaptureParams(sigma2=1e-12).as_arrays()
    state = task.reset_from_noise((jnp.float32(1.0), jnp.int32(0)), params)  # sign +1
    assert float(state.u) == pytest.approx(0.2)
    state, r, done, _ = task.step_from_noise(state, jnp.int32(2), jnp.float32(0.0), params)
    # robot moved right 0.2, agent moved +0.2, ydot = 1 m/s, u flipped, gap 0.96
    np.testing.assert_allclose(np.asarray(task.observe(state, params)), [0.0, 0.96, 1.0], atol=1e-6)
    assert float(state.u) == pytest.approx(-0.2) and float(r) == 0.0 and not bool(done)


def _jax_reference_rates(sigma2, sets, trials, seed=11):
    cfg = C.CaptureExperiment(
        task=C.CaptureConfig(sigma2=sigma2),
        run=C.RunConfig(sets=sets, trials=trials, seed=seed, chunk=trials),
        checkpoint=C.CheckpointConfig(trials=(trials,)),
    )
    result = train_capture(cfg)
    i1, i2 = result.run_names.index("reference1"), result.run_names.index("reference2")
    return result.success[0, :, i1].mean(), result.success[0, :, i2].mean()


@pytest.mark.parametrize("sigma2", [0.15, 0.0225])
def test_reference_rates_agree_with_numpy(sigma2):
    """Reference 1 and 2 over 24,000 JAX trials vs 200,000 NumPy trials: within 3 standard
    errors of the difference (the two use independent random numbers)."""
    n_jax, n_np = 4 * 6000, 200_000
    got = _jax_reference_rates(sigma2, 4, 6000)
    want = reference_rates(sigma2, n_np, seed=5)
    for g, w in zip(got, want, strict=True):
        se = np.sqrt(w * (1 - w) * (1 / n_jax + 1 / n_np))
        assert abs(g - w) <= 3 * se, (g, w, se)
    if sigma2 == 0.0225:
        assert want[1] > want[0] + 0.1  # knowing u pays when the noise is small (docs/spec.md §2)

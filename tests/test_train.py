"""The one-call trainer: NumPy reference, compile count, chunking and batch invariance."""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest
from compiles import count_chunk_compiles
from reference_numpy import Capture, Learner, run_trial

from jaxattn.app import config as C
from jaxattn.app.runs import build_capture, train_capture
from jaxattn.core import draws as D
from jaxattn.trainer import train as T


def _cfg(sets=2, trials=40, chunk=1000, seed=0, **task):
    return C.CaptureExperiment(
        task=C.CaptureConfig(**task),
        run=C.RunConfig(sets=sets, trials=trials, seed=seed, chunk=chunk),
        checkpoint=C.CheckpointConfig(trials=(trials,)),
    )


@pytest.mark.parametrize("task", [{}, {"dy_cells": 5, "sigma2": 0.0225}])
def test_trainer_matches_numpy_reference_with_same_draws(task):
    """Every learner and reference of 2 sets, stepped by the NumPy reference on the trainer's
    own random draws: identical successes trial by trial, tables equal to float32 rounding.

    The coarse mesh (5 dy cells) makes consecutive steps share a cell, which exercises the
    trainer's pending-update bookkeeping."""
    trials = 60
    cfg = _cfg(sets=2, trials=trials, **task)
    result = train_capture(cfg, chunk=25)
    tk, layers, tparams, lparams, names = build_capture(cfg)
    tp = jax.tree.map(lambda x: x[0], tparams)
    mesh = (layers.mesh.low, layers.mesh.high, layers.mesh.cells)
    env = Capture(sigma2=cfg.task.sigma2)
    keys = T.set_keys(cfg.run.seed, range(2))
    for s in range(2):
        draws = [D.task_draws(tk, keys[s], t, tp) for t in range(trials)]
        for i, name in enumerate(result.run_names):
            ref = {"reference1": 1, "reference2": 2}.get(name)
            j = min(i, 2)  # references reuse a learner's params (they ignore them)
            lp = jax.tree.map(lambda x, j=j: np.asarray(x[0, j]), lparams)
            learner = Learner(layers.sizes, 3, lp.alpha, lp.lam, lp.epsilon, lp.gamma, lp.bias)
            succ = []
            for t in range(trials):
                u = np.asarray(D.choice_uniforms(tk, keys[s], min(i, 2), t)) if not ref else None
                (sign, phase), z = draws[t]
                noise = (float(sign), int(phase))
                z = np.asarray(z)
                succ.append(run_trial(env, learner, mesh, layers.dims, noise, z, u, ref))
            np.testing.assert_array_equal(result.success[0, s, i], succ, err_msg=name)
            if not ref:
                for k in range(layers.n_layers):
                    np.testing.assert_allclose(
                        result.tables[k][0, s, i], learner.q[k], rtol=1e-5, atol=1e-6
                    )
    assert result.success[0, :, :3].any()  # learners did capture sometimes


def test_one_compile_chunking_and_batch_invariance():
    cfg = _cfg(sets=8, trials=50, seed=3, sigma2=0.0225)
    whole, n_whole = count_chunk_compiles(lambda: train_capture(cfg, chunk=50))
    chunked, n_chunked = count_chunk_compiles(lambda: train_capture(cfg, chunk=7))
    assert n_whole == 1 and n_chunked == 1  # 8 chunks (the last partial) from one compile
    np.testing.assert_array_equal(whole.success, chunked.success)
    for a, b in zip(whole.tables, chunked.tables, strict=True):
        assert a.tobytes() == b.tobytes()
    alone = train_capture(cfg, set_ids=[5], chunk=13)
    np.testing.assert_array_equal(alone.success[:, 0], whole.success[:, 5])
    for a, b in zip(alone.tables, whole.tables, strict=True):
        assert a[:, 0].tobytes() == b[:, 5].tobytes()
    # and the sets do differ from each other
    assert not np.array_equal(whole.success[:, 0], whole.success[:, 1])


def test_a_fresh_train_call_compiles_two_programs():
    """From a cold process, a train call compiles exactly two XLA programs: the set keys with
    the zero tables, and the chunk. Building the parameters compiles nothing (eager
    ``jnp.asarray`` calls had compiled one small program each; each costs more on a GPU)."""
    code = (
        "import logging, jax\n"
        "from jaxattn.app import config as C\n"
        "from jaxattn.app.runs import train_capture\n"
        "seen = []\n"
        "class H(logging.Handler):\n"
        "    def emit(self, r):\n"
        "        m = r.getMessage()\n"
        "        if m.startswith('Finished XLA compilation of'): seen.append(m.split()[4])\n"
        "logging.getLogger('jax').addHandler(H())\n"
        "jax.config.update('jax_log_compiles', True)\n"
        "cfg = C.CaptureExperiment(run=C.RunConfig(sets=2, trials=20),\n"
        "                          checkpoint=C.CheckpointConfig(trials=(20,)))\n"
        "train_capture(cfg)\n"
        "print(' '.join(seen))\n"
    )
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         timeout=300, check=True)  # fmt: skip
    names = out.stdout.split()
    assert len(names) == 2 and "chunk" in names[1], names


def test_two_programs_take_the_draws_dispatched_ahead_only_for_their_trial():
    """The fused chunk's draws dispatched ahead (all at once, or the next chunk's with
    ``next_trial0``) serve the call for their first trial; a call for another trial (or with
    none dispatched) draws its own, and draws for trials before a call's are dropped."""
    from jaxattn.trainer.train import _TwoPrograms

    drawn = []

    def draws(keys, trial0, lp, tp):
        drawn.append(int(trial0))
        return ("draws of", int(trial0))

    def kernel(tables, d, n_valid, lp, tp):
        return tables + 1, d

    run = _TwoPrograms(draws, kernel)
    run.dispatch("k", [0, 10], None, None)
    assert drawn == [0, 10]
    assert run(0, "k", np.int32(0), 10, None, None, next_trial0=10) == (1, ("draws of", 0))
    assert drawn == [0, 10]  # both were dispatched already
    assert run(1, "k", np.int32(10), 5, None, None, next_trial0=15) == (2, ("draws of", 10))
    assert drawn == [0, 10, 15]  # the next one's right after this kernel
    run.dispatch("k", [25], None, None)
    assert run(2, "k", np.int32(20), 5, None, None) == (3, ("draws of", 20))  # not 15's
    assert drawn == [0, 10, 15, 25, 20] and list(run._ahead) == [25]  # 15's dropped
    assert run(3, "k", np.int32(25), 5, None, None) == (4, ("draws of", 25))
    assert run(4, "k", np.int32(30), 5, None, None) == (5, ("draws of", 30))  # none ahead
    assert drawn == [0, 10, 15, 25, 20, 30] and not run._ahead


def test_sweep_value_equals_its_own_run():
    """A sweep trains every value in the same call; each value equals its run alone."""
    cfg = _cfg(sets=3, trials=30)
    sweep = train_capture(cfg, ("task.sigma2", [0.15, 0.0225]))
    alone = train_capture(C.set_field(cfg, "task.sigma2", 0.0225))
    np.testing.assert_array_equal(sweep.success[1], alone.success[0])
    assert sweep.tables[1][1].tobytes() == alone.tables[1][0].tobytes()


SCRIPT = """
import hashlib, json, sys
import numpy as np
from jaxattn.app import config as C
from jaxattn.app.runs import train_capture
cfg = C.CaptureExperiment(run=C.RunConfig(sets=5, trials=40, seed=7),
                          checkpoint=C.CheckpointConfig(trials=(40,)))
r = train_capture(cfg)
h = hashlib.sha256(r.success.tobytes() + b"".join(t.tobytes() for t in r.tables)).hexdigest()
print(json.dumps({"devices": r.device, "hash": h}))
"""


def _run_in_process(devices: int) -> dict:
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.timeout(300)
def test_bit_identical_across_processes_and_device_counts():
    one, two, again = _run_in_process(1), _run_in_process(2), _run_in_process(2)
    assert one["devices"].startswith("1 x") and two["devices"].startswith("2 x")
    assert one["hash"] == two["hash"] == again["hash"]

"""The guiding learning task: meshes, layer-2 refinement, the estimator in the observation.

The experiment's end-to-end run is tests/test_guiding_study.py's."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxattn.core.mesh import cell_index, parent_cell
from jaxattn.tasks import guiding as G
from jaxattn.tasks.guiding.task import GuidingTask, table2_mesh


def test_not_detected_has_its_own_bin():
    mesh = table2_mesh()
    # neck yaw is always detected: 1 bin over [0, 1]; the others get bin 0 for -1
    assert mesh.cells == (1, 4, 2, 2, 4, 2, 2, 4)
    obs = jnp.float32([0.3, -1, -1, -1, -1, -1, -1, -1])
    idx = np.unravel_index(int(cell_index(mesh, obs)), mesh.cells)
    assert idx == (0, 0, 0, 0, 0, 0, 0, 0)
    for v, want in ((0.0, 1), (0.33, 1), (0.34, 2), (0.66, 2), (0.67, 3), (1.0, 3)):
        obs = jnp.float32([0.9, v, 0.0, 1.0, v, 0.0, 1.0, v])
        idx = np.unravel_index(int(cell_index(mesh, obs)), mesh.cells)
        assert idx == (0, want, 1, 1, want, 1, 1, want), (v, idx)


def test_layer2_cells_refine_layer1_cells():
    task = GuidingTask()
    rng = np.random.default_rng(0)
    obs = rng.random((2000, 8)).astype(np.float32)
    obs[rng.random((2000, 8)) < 0.3] = -1.0
    obs[:, 0] = rng.random(2000)
    c1 = np.asarray(jax.vmap(lambda o: cell_index(task.layer1_mesh, o))(obs))
    c2 = np.asarray(jax.vmap(lambda o: cell_index(task.mesh, o))(obs))
    np.testing.assert_array_equal(np.asarray(parent_cell(task.mesh, c2, 7)), c1)
    # and the layer-2 cell does separate different predictions within one layer-1 cell
    o = obs[0].copy()
    a, b = o.copy(), o.copy()
    a[7], b[7] = 0.1, 0.9
    assert int(cell_index(task.mesh, a)) != int(cell_index(task.mesh, b))
    assert int(cell_index(task.layer1_mesh, a)) == int(cell_index(task.layer1_mesh, b))


def test_observe_uses_the_estimator_at_the_previous_action():
    task = GuidingTask()
    env = G.GuidingParams()
    state = G.state_from_poses((0.0, -0.3), np.pi / 2, (0.0, 0.1), 0.0, env)  # target ahead
    obs7 = np.asarray(G.observe(state, env))
    assert obs7[1] >= 0  # in view
    cell = int(cell_index(task.layer1_mesh, jnp.asarray(obs7)))
    table = np.full((task.layer1_mesh.size, task.n_actions), np.nan, np.float32)
    table[cell, 3] = 0.8125
    params = task.params(table, env)
    from jaxattn.tasks.guiding.task import GuidingTaskState

    astate = G.as_async(state, env)
    seen = task.observe(GuidingTaskState(env=astate, prev_action=jnp.int32(3)), params)
    assert float(seen[7]) == 0.8125
    unseen = task.observe(GuidingTaskState(env=astate, prev_action=jnp.int32(2)), params)
    assert float(unseen[7]) == pytest.approx(float(obs7[1]))  # "no change" where never seen
    np.testing.assert_array_equal(np.asarray(seen[:7]), obs7)

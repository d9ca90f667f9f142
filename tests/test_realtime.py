"""The packed real-time step computes what the controller's pytree step computes (to round-off:
baked params are constants XLA may fold differently)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from maic_jax import controllers, kinematics, panda, realtime
from maic_jax.types import Goal, Obs


def _readings(senses, q):
    return kinematics.flange_position(q) if "ee" in senses else None


@pytest.mark.parametrize("name", ["aic", "maic-gp", "mpc"])
def test_packed_step_equals_the_pytree_step(name):
    ctrl = controllers.get(name)
    params = ctrl.default_params()
    if ctrl.validate is not None:
        params = ctrl.validate(params)
    rng = np.random.default_rng(0)
    q = jnp.asarray(panda.HOME)
    obs = Obs(q=q, dq=jnp.zeros(7), ee=_readings(ctrl.senses, q))
    gq = jnp.asarray(panda.GOALS[1])
    goal = Goal(q=gq, ee=_readings(ctrl.senses, gq))
    rt = realtime.make_packed_step(ctrl, params, obs, goal)
    state, x, z = ctrl.init(params, obs), rt.x0, rt.z0
    n_state = rt.x0.shape[0]
    step, slow = jax.jit(ctrl.step), jax.jit(ctrl.slow_step) if ctrl.slow_step else None
    for tick in range(4):
        q = q + jnp.asarray(rng.normal(size=7) * 1e-3)
        o = obs._replace(
            q=q, dq=jnp.asarray(rng.normal(size=7) * 1e-2), ee=_readings(ctrl.senses, q)
        )
        y = rt.pack(o, goal)
        if slow is not None and tick % 2 == 0:
            state, x = slow(params, state, o, goal), rt.slow_step(x, y)
            z = rt.slow_tick(z, np.asarray(y))  # readings straight from numpy, as a loop has
        state, tau = step(params, state, o, goal)
        x, tau_packed = rt.step(x, y)
        z = rt.tick(z, np.asarray(y))
        np.testing.assert_allclose(np.asarray(tau_packed), np.asarray(tau), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(rt.torque(z), np.asarray(tau), rtol=1e-12, atol=1e-12)
        for packed in (x, z[:n_state]):
            leaves = jax.tree.leaves(rt.unpack_state(packed))
            for a, b in zip(leaves, jax.tree.leaves(state), strict=True):
                np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-12)
    assert (rt.slow_step is None) == (ctrl.slow_step is None) == (rt.slow_tick is None)


def test_the_tick_reuses_its_state_and_leaves_the_initial_vector_alone():
    ctrl = controllers.get("aic")
    q = jnp.asarray(panda.HOME)
    obs, goal = Obs(q=q, dq=jnp.zeros(7)), Goal(q=jnp.asarray(panda.GOALS[0]))
    rt = realtime.make_packed_step(ctrl, ctrl.default_params(), obs, goal)
    y = np.asarray(rt.pack(obs, goal))
    z0 = rt.z0.copy()
    first = rt.tick(rt.z0, y)
    np.testing.assert_array_equal(rt.z0, z0)  # numpy: copied in, never donated
    expected = np.array(first)[-7:]
    sent = rt.torque(first)  # held while the next tick runs, as a loop sending it does
    second = rt.tick(first, y)
    assert first.is_deleted()  # its buffer went to the result: the torque is a copy
    np.testing.assert_array_equal(sent, expected)
    assert np.abs(rt.torque(second)).max() > 0  # the goal differs from home: a torque
    np.testing.assert_array_equal(np.asarray(rt.tick(rt.z0, y)), np.asarray(rt.tick(rt.z0, y)))


def test_packed_step_refuses_readings_of_another_layout():
    ctrl = controllers.get("aic")
    q = jnp.asarray(panda.HOME)
    obs, goal = Obs(q=q, dq=jnp.zeros(7)), Goal(q=q)
    rt = realtime.make_packed_step(ctrl, ctrl.default_params(), obs, goal)
    with pytest.raises(ValueError, match="layout"):
        rt.pack(obs._replace(ee=jnp.zeros(3)), goal)

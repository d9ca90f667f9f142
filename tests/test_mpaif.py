"""MPAIF (maic_jax.controllers.mpaif): the plan's objective decreases over its Gauss-Newton steps,
H -> 0 is the AIC's step bit for bit, batched plans equal single-arm ones, bad readings hold
the last plan and the torque stays finite and within the limits."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from maic_jax import controllers, panda
from maic_jax.controllers import aic, mpaif
from maic_jax.types import Goal, Obs

Q0 = jnp.asarray(panda.GOALS[0])
GOAL = Goal(q=jnp.asarray(panda.GOALS[1]))


@pytest.fixture(scope="module")
def params() -> mpaif.Params:
    return mpaif.default_params()


@pytest.fixture(scope="module")
def jitted():
    """One compile each of the plan and the two steps (params traced)."""
    return {
        "plan": jax.jit(mpaif.plan),
        "slow": jax.jit(mpaif.slow_step),
        "step": jax.jit(mpaif.step),
        "aic": jax.jit(aic.step),
    }


def _obs(q, dq=None):
    return Obs(q=q, dq=jnp.zeros_like(q) if dq is None else dq)


def test_the_objective_decreases_over_the_steps(params):
    p = mpaif.make_params(n_steps=3, damping=1e-3)
    u0 = jnp.zeros((p.n_knots, 7))
    dq0 = jnp.full((7,), 0.2)
    u, costs = jax.jit(mpaif.plan)(p, Q0, dq0, GOAL, u0)
    c = np.asarray(costs)
    assert c.shape == (4,) and np.all(np.isfinite(c))
    assert c[1] < c[0] and np.all(np.diff(c) <= 0)
    assert np.isclose(c[-1], float(mpaif.objective(p, Q0, dq0, GOAL, u)))
    # undamped, one step is the exact minimiser of the quadratic G: a second changes nothing
    u1, c1 = jax.jit(mpaif.plan)(mpaif.make_params(n_steps=2), Q0, dq0, GOAL, u0)
    g = jax.grad(lambda v: mpaif.objective(params, Q0, dq0, GOAL, v))(u1)
    assert np.max(np.abs(np.asarray(g))) < 1e-10 and np.isclose(c1[1], c1[2], rtol=1e-12)
    # from rest, the plan pushes toward the goal
    u2, _ = jax.jit(mpaif.plan)(params, Q0, jnp.zeros(7), GOAL, u0)
    assert np.all(np.sign(np.asarray(u2[0])) == np.sign(np.asarray(GOAL.q - Q0)))


def test_a_zero_horizon_is_the_aic_step_bit_for_bit(params, jitted):
    p = mpaif.make_params(horizon=0.0)
    pa = aic.default_params()
    rng = np.random.default_rng(0)
    s = mpaif.init(p, _obs(Q0))
    sa = aic.init(pa, _obs(Q0))
    for k in range(3 * mpaif.SLOW_EVERY):
        obs = _obs(Q0 + 0.01 * k * jnp.asarray(rng.normal(size=7)), jnp.asarray(rng.normal(size=7)))
        if k % mpaif.SLOW_EVERY == 0:
            s = jitted["slow"](p, s, obs, GOAL)
        s, tau = jitted["step"](p, s, obs, GOAL)
        sa, tau_a = jitted["aic"](pa, sa, obs, GOAL)
        np.testing.assert_array_equal(np.asarray(tau), np.asarray(tau_a))
        np.testing.assert_array_equal(np.asarray(s.mu), np.asarray(sa.mu))
    assert not np.any(np.asarray(s.u)) and int(s.n_plans) == 3


def test_batched_plans_equal_single_arm_plans(params, jitted):
    rng = np.random.default_rng(1)
    q = jnp.asarray(panda.GOALS[rng.integers(0, 4, 3)] + rng.normal(0, 0.05, (3, 7)))
    dq = jnp.asarray(rng.normal(0, 0.3, (3, 7)))
    goals = Goal(q=jnp.asarray(panda.GOALS[[1, 2, 3]]))
    states = jax.vmap(lambda o: mpaif.init(params, o))(_obs(q, dq))
    states = states._replace(u=jnp.asarray(rng.normal(0, 1.0, states.u.shape)))
    batched = jax.jit(jax.vmap(mpaif.slow_step, in_axes=(None, 0, 0, 0)))(
        params, states, _obs(q, dq), goals
    )
    for i in range(3):
        one = jitted["slow"](
            params, jax.tree.map(lambda x, i=i: x[i], states), _obs(q[i], dq[i]), Goal(q=goals.q[i])
        )
        np.testing.assert_allclose(
            np.asarray(batched.u[i]), np.asarray(one.u), rtol=1e-9, atol=1e-9
        )
        np.testing.assert_allclose(float(batched.cost[i]), float(one.cost), rtol=1e-9)


def test_bad_readings_hold_the_last_plan_and_the_torque_stays_in_range(params, jitted):
    s = jitted["slow"](params, mpaif.init(params, _obs(Q0)), _obs(Q0), GOAL)
    assert int(s.n_held) == 0 and np.any(np.asarray(s.u))
    bad = _obs(Q0.at[2].set(jnp.nan), jnp.full((7,), jnp.inf))
    held = jitted["slow"](params, s, bad, GOAL)
    np.testing.assert_array_equal(np.asarray(held.u), np.asarray(s.u))
    assert int(held.n_held) == 1 and int(held.n_plans) == 2
    held_goal = jitted["slow"](params, s, _obs(Q0), Goal(q=GOAL.q.at[0].set(jnp.nan)))
    np.testing.assert_array_equal(np.asarray(held_goal.u), np.asarray(s.u))
    tau_max = np.asarray(panda.TAU_MAX)
    # a huge plan and a bad tick: finite, clipped torques
    big = s._replace(u=jnp.full_like(s.u, 1e6), tau=jnp.asarray(0.9 * tau_max))
    for obs in (bad, _obs(Q0)):
        s2, tau = jitted["step"](params, big, obs, GOAL)
        t = np.asarray(tau)
        assert np.all(np.isfinite(t)) and np.all(np.abs(t) <= tau_max)
    assert int(jitted["step"](params, big, bad, GOAL)[0].n_bad) == 1


def test_registry_and_validation():
    ctrl = controllers.get("mpaif")
    assert ctrl.slow_every == mpaif.SLOW_EVERY and ctrl.slow_step is mpaif.slow_step
    assert ctrl.free_energy_model is not None and ctrl.senses == ()
    gp_ctrl = controllers.get("mpaif-gp")
    assert gp_ctrl.senses == ("ee",) and gp_ctrl.name == "mpaif-gp"
    with pytest.raises(ValueError, match="horizon"):
        mpaif.make_params(horizon=-0.1)
    with pytest.raises(ValueError, match="w_u"):
        mpaif.make_params(w_u=0.0)
    with pytest.raises(ValueError, match="unknown parameters"):
        mpaif.make_params(gp=None)  # the GP fields belong to the "gp" preset


def test_the_gp_variant_plans_and_steps():
    p = mpaif.gp_params()
    from maic_jax import kinematics

    goal = Goal(q=GOAL.q, ee=kinematics.flange_position(GOAL.q))
    obs = Obs(q=Q0, dq=jnp.zeros(7), ee=kinematics.flange_position(Q0))
    s = jax.jit(mpaif.slow_step)(p, mpaif.init(p, obs), obs, goal)
    assert int(s.n_held) == 0 and float(s.cost) > 0 and np.any(np.asarray(s.u))
    s, tau = jax.jit(mpaif.step)(p, s, obs, goal)
    assert np.all(np.isfinite(np.asarray(tau)))
    assert np.all(np.abs(np.asarray(tau)) <= panda.TAU_MAX)


@pytest.mark.parametrize("variant", ["mpaif", "mpaif-gp"])
def test_the_gauss_newton_residuals_are_the_objective_and_its_gradient(variant):
    """|r|^2 = G, and 2 J^T r = jax.grad(G) (the GP rows' chain rule through the imagined
    joints included), at a plan that is not the minimiser."""
    from maic_jax import kinematics

    p = mpaif.gp_params() if variant == "mpaif-gp" else mpaif.default_params()
    gp = variant == "mpaif-gp"
    goal = Goal(q=GOAL.q, ee=kinematics.flange_position(GOAL.q) if gp else None)
    u = jnp.asarray(np.random.default_rng(0).normal(0, 2.0, (p.n_knots, 7)))
    dq0 = jnp.full((7,), 0.1)
    r, jac = jax.jit(mpaif._residuals)(p, Q0, dq0, goal, u.reshape(-1))
    g_ref = jax.grad(lambda v: mpaif.objective(p, Q0, dq0, goal, v))(u).reshape(-1)
    g_gn = 2.0 * np.asarray(jac).T @ np.asarray(r)
    assert np.isclose(float(r @ r), float(mpaif.objective(p, Q0, dq0, goal, u)), rtol=1e-10)
    np.testing.assert_allclose(g_gn, np.asarray(g_ref), rtol=1e-8, atol=1e-9)

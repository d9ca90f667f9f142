"""MPC baseline (issue 6): model vs MJX, solver, batching, bad input, closed loop."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from maic_jax import controllers, dynamics, mpc_solver, panda, rollout
from maic_jax import scenarios as scen
from maic_jax.controllers import mpc
from maic_jax.types import Goal, Obs

HOME = jnp.asarray(panda.HOME)
G1, G3 = jnp.asarray(panda.GOALS[0]), jnp.asarray(panda.GOALS[2])


def _x(q, dq=None):
    return jnp.concatenate([jnp.asarray(q), jnp.zeros(7) if dq is None else jnp.asarray(dq)])


@pytest.fixture(scope="module")
def plan_fn():
    """One compiled single-arm planner, parameters as an argument (shared by the tests)."""
    return jax.jit(mpc.plan)


@pytest.fixture(scope="module")
def batched_slow_step():
    """One compiled batched replanning step, everything (parameters included) per arm."""
    return jax.jit(jax.vmap(mpc.slow_step))


def _stack(*trees):
    return jax.tree.map(lambda *a: jnp.stack(a), *trees)


def test_chain_dynamics_match_mjx():
    """Forward dynamics of the model (gravity off) == mjx.forward's qacc on the bare model."""
    m = panda.mj_model()
    m.opt.gravity[:] = 0.0
    model = mjx.put_model(m)
    rng = np.random.default_rng(0)
    # well inside the ranges, so MuJoCo's joint-limit constraints stay inactive
    q = rng.uniform(panda.Q_MIN + 0.2, panda.Q_MAX - 0.2, size=(4, 7))
    dq = rng.normal(0.0, 1.0, size=(4, 7))
    tau = rng.normal(0.0, 5.0, size=(4, 7))

    def mjx_qacc(q, dq, tau):
        d = mjx.make_data(model).replace(qpos=q, qvel=dq, ctrl=tau)
        return mjx.forward(model, d).qacc

    want = jax.jit(jax.vmap(mjx_qacc))(q, dq, tau)
    fd = jax.jit(jax.vmap(dynamics.chain_forward_dynamics))
    got = fd(jnp.asarray(q), jnp.asarray(dq), jnp.asarray(tau))
    assert float(jnp.max(jnp.abs(want))) > 1.0  # a non-trivial comparison
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-9, atol=1e-9)


def test_rk2_jacobians_match_finite_differences():
    x = _x(HOME + 0.1, jnp.linspace(-1.0, 1.0, 7))
    u = jnp.linspace(-3.0, 3.0, 7)
    h = jnp.asarray(0.1)
    a, b = jax.jit(mpc.rk2_jacobians)(x, u, h)
    # central differences over all 21 inputs, one batched call
    eps = 1e-6
    xu = jnp.concatenate([x, u])
    pert = jnp.concatenate([xu + eps * jnp.eye(21), xu - eps * jnp.eye(21)])
    out = jax.jit(jax.vmap(lambda z: mpc.rk2(z[:14], z[14:], h)))(pert)
    jac = np.asarray((out[:21] - out[21:]).T / (2 * eps))
    np.testing.assert_allclose(np.asarray(a), jac[:, :14], atol=1e-7)
    np.testing.assert_allclose(np.asarray(b), jac[:, 14:], atol=1e-7)
    assert np.abs(np.asarray(a) - np.eye(14)).max() > 1e-3  # not a trivial Jacobian


def test_box_qp_matches_projected_gradient():
    """The active-set box QP reaches the optimum of a QP whose bounds bind."""
    rng = np.random.default_rng(1)
    a = rng.normal(size=(7, 7))
    h = a @ a.T + 0.5 * np.eye(7)
    g = rng.normal(size=7) * 5
    lo, hi = -np.full(7, 0.3), np.full(7, 0.3)
    qp = jax.jit(mpc_solver.box_qp, static_argnums=4)
    d, free, _ = qp(jnp.asarray(h), jnp.asarray(g), jnp.asarray(lo), jnp.asarray(hi), 4)
    ref = np.zeros(7)
    step = 1.0 / np.linalg.eigvalsh(h).max()
    for _ in range(20000):
        ref = np.clip(ref - step * (h @ ref + g), lo, hi)
    assert not np.all(np.asarray(free))  # some bound binds
    np.testing.assert_allclose(np.asarray(d), ref, atol=1e-6)


def test_solver_lowers_cost_and_meets_bounds(plan_fn):
    p = mpc.default_params()
    sol = plan_fn(p, _x(HOME), G1, jnp.zeros((p.horizon, 7)))
    assert float(sol.cost) < 0.5 * float(sol.cost0)
    assert int(sol.n_accepted) == p.n_iter
    assert np.all(np.abs(np.asarray(sol.u)) <= panda.TAU_MAX)
    # the plan brings the model to the goal within the 2 s horizon
    assert float(jnp.max(jnp.abs(sol.x[-1, :7] - G1))) < 0.05
    # a second iteration from the first plan changes little (one GN step nearly solves it)
    sol2 = plan_fn(p, _x(HOME), G1, sol.u)
    assert float(sol2.cost) <= float(sol.cost)
    assert float(sol2.cost) > 0.99 * float(sol.cost)

    # tight torque bound (exact): a few warm-started iterations converge onto the bound
    tight = p.replace(tau_max=jnp.full(7, 1.0))
    u, costs = jnp.zeros((p.horizon, 7)), []
    for _ in range(4):
        sol_t = plan_fn(tight, _x(HOME), G1, u)
        u = sol_t.u
        costs.append(float(sol_t.cost))
        assert np.all(np.abs(np.asarray(u)) <= 1.0)
    assert np.isclose(np.abs(np.asarray(u)).max(), 1.0)  # the bound is active
    assert np.all(np.diff(costs) <= 0) and costs[-1] < costs[0]

    # tight velocity bound (soft, a penalty): the plan stays near it (the unconstrained
    # plan above reaches > 1 rad/s); the penalty converges over successive plans
    slow = p.replace(dq_max=jnp.full(7, 0.3))
    u, costs = jnp.zeros((p.horizon, 7)), []
    for _ in range(4):
        sol_v = plan_fn(slow, _x(HOME), G1, u)
        u = sol_v.u
        costs.append(float(sol_v.cost))
    assert np.abs(np.asarray(sol.x[:, 7:])).max() > 1.0
    assert np.abs(np.asarray(sol_v.x[:, 7:])).max() < 0.3 * 1.15
    assert np.all(np.diff(costs) <= 0) and costs[-1] < costs[0]


def test_batched_equals_single_and_bad_input(plan_fn, batched_slow_step):
    p = mpc.default_params()
    bad_bounds = p.replace(q_min=p.q_max + 0.1)  # infeasible (validate_params would refuse)
    params = _stack(p, p, p, p, bad_bounds)
    q = [HOME, G3, HOME.at[2].set(jnp.nan), HOME, HOME]
    goal = [G1, HOME, G1, G1.at[0].set(jnp.inf), G1]
    dq = jnp.zeros(7)
    obs = _stack(*[Obs(q=qi, dq=dq) for qi in q])
    goals = _stack(*[Goal(q=g) for g in goal])
    state0 = _stack(*[mpc.init(p, Obs(q=HOME, dq=dq)) for _ in q])
    st = batched_slow_step(params, state0, obs, goals)

    for i in (0, 1):  # batched == single
        single = plan_fn(p, _x(q[i]), goal[i], jnp.zeros((p.horizon, 7)))
        np.testing.assert_allclose(np.asarray(st.u_plan[i]), np.asarray(single.u), atol=1e-10)
        np.testing.assert_allclose(float(st.cost[i]), float(single.cost), rtol=1e-10)
    np.testing.assert_array_equal(np.asarray(st.failed), [False, False, True, True, True])
    np.testing.assert_array_equal(np.asarray(st.n_fail), [0, 0, 1, 1, 1])
    assert np.all(np.isfinite(np.asarray(st.tau)))
    assert np.all(np.asarray(st.tau[2:]) == 0.0)
    assert np.all(np.asarray(st.u_plan[2:]) == 0.0)  # the warm start is reset too

    ro = jax.vmap(mpc.readout)(params, st, obs)
    np.testing.assert_array_equal(np.asarray(ro["solver_fail"]), [0, 0, 1, 1, 1])
    assert ro["plan_cost"].shape == (5,)
    # the 1 kHz step holds the plan's first torque (zero after a failure)
    _, tau = jax.vmap(mpc.step)(params, st, obs, goals)
    np.testing.assert_array_equal(np.asarray(tau), np.asarray(st.tau))
    assert float(jnp.max(jnp.abs(tau[0]))) > 0.1


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(w_a=jnp.zeros(7)), "w_a must be > 0"),
        (dict(w_goal=-jnp.ones(7)), "w_goal must be >= 0"),
        (dict(w_goal=jnp.full(7, jnp.nan)), "w_goal must be finite"),
        (dict(q_min=jnp.asarray(panda.Q_MAX) + 0.1), "infeasible"),
        (dict(dq_max=jnp.zeros(7)), "dq_max must be > 0"),
        (dict(tau_max=-jnp.ones(7)), "tau_max must be >= 0"),
        (dict(h=jnp.asarray(0.0)), "h must be > 0"),
        (dict(stall_tol=jnp.asarray(0.0)), "stall_tol must be > 0"),
        (dict(w_a=jnp.ones(6)), r"w_a must be an array of shape \(\.\.\., 7\)"),
        (dict(n_iter=0), "n_iter"),
        (dict(alphas=(2.0,)), "step sizes"),
    ],
)
def test_validate_params_rejects_nonsense(change, match):
    with pytest.raises(ValueError, match=match):
        mpc.validate_params(mpc.default_params().replace(**change))


def test_registry_entry():
    ctrl = controllers.get("mpc")
    assert ctrl.slow_every == mpc.SLOW_EVERY == 100
    assert ctrl.slow_step is mpc.slow_step and ctrl.senses == ()


def test_closed_loop_reaches_goal_on_nominal_plant():
    """MJX plant without friction or disturbance, 10 Hz MPC with ZOH: the arm reaches the
    goal (0.2-0.5 rad joint steps from home) to < 2e-3 rad within 3 s, no failed plan."""
    sc = scen.get("vanilla", friction=False, goals=(tuple(panda.GOALS[0]),))
    sc = sc._replace(hold_s=3.0, transient_s=1.5)
    res = rollout.run(controllers.get("mpc"), sc, n_arms=1)
    q = np.asarray(res.logs["q"][0])
    err0 = np.abs(q[0] - panda.GOALS[0]).max()
    err = np.abs(q[-1] - panda.GOALS[0]).max()
    assert err0 > 0.3
    assert err < 2e-3, err
    assert int(res.logs["solver_fail"][0, -1]) == 0
    assert not bool(res.flags["over_limit"][0]) and not bool(res.flags["diverged"][0])
    assert int(res.flags["n_bad_torque"][0]) == 0
    cost = np.asarray(res.logs["plan_cost"][0])
    assert cost[-1] < 1e-2 * cost[10]  # plan cost falls as the arm arrives

"""AIC and uAIC: published update laws, contract, bad input, closed loop on the plant."""

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import maic_jax  # noqa: F401
from maic_jax import controllers, panda, rollout
from maic_jax import scenarios as scen
from maic_jax.controllers import aic, uaic
from maic_jax.types import Controller, Goal, Obs

AIC_SETTINGS = [
    aic.make_params("pezzato"),
    aic.make_params("maic"),
    aic.make_params("maic-code"),
    aic.make_params(
        "pezzato",
        var_q=np.linspace(0.5, 2.0, 7),
        var_dmu=np.linspace(3.0, 12.0, 7),
        k_a=np.linspace(50.0, 900.0, 7),
    ),
]
UAIC_SETTINGS = [uaic.make_params("baioumy"), uaic.make_params("baioumy-later")]


def random_readings(rng, n, q0, dq_scale=0.3):
    """A smooth-ish random sequence of readings around q0."""
    q = q0 + 0.05 * np.cumsum(rng.normal(size=(n, 7)), axis=0)
    dq = dq_scale * rng.normal(size=(n, 7))
    return q, dq


def pezzato_aic(p, q_seq, dq_seq, mu_d):
    """Pezzato et al.'s published AIC (cpezzato/active_inference), transcribed in numpy."""
    Pq, Pdq, Pmu, Pdmu = (1 / np.asarray(v) for v in (p.var_q, p.var_dq, p.var_mu, p.var_dmu))
    k_mu, k_a, h = np.asarray(p.k_mu), np.asarray(p.k_a), float(p.dt)
    mu, mu_p, mu_pp, u = q_seq[0].copy(), dq_seq[0].copy(), np.zeros(7), np.zeros(7)
    out = []
    for q, dq in zip(q_seq, dq_seq, strict=True):
        mu_dot = mu_p - k_mu * (-Pq * (q - mu) + Pmu * (mu_p + mu - mu_d))
        mu_dot_p = mu_pp - k_mu * (
            -Pdq * (dq - mu_p) + Pmu * (mu_p + mu - mu_d) + Pdmu * (mu_pp + mu_p)
        )
        mu_dot_pp = -k_mu * (Pdmu * (mu_pp + mu_p))
        mu, mu_p, mu_pp = mu + h * mu_dot, mu_p + h * mu_dot_p, mu_pp + h * mu_dot_pp
        u = u - h * k_a * (Pdq * (dq - mu_p) + Pq * (q - mu))
        out.append((np.stack([mu, mu_p, mu_pp]), u.copy()))
    return out


def baioumy_uaic(p, q_seq, dq_seq, mu_d):
    """Baioumy et al.'s published uAIC (cpezzato/unbiased_aic, is_unbiased), in numpy."""
    Pq, Pdq, Pmu, Pdmu = (1 / np.asarray(v) for v in (p.var_q, p.var_dq, p.var_mu, p.var_dmu))
    k_mu, h = np.asarray(p.k_mu), float(p.dt)
    mu, mu_p = q_seq[0].copy(), dq_seq[0].copy()
    mu_past, mu_p_past, i_sum = mu.copy(), mu_p.copy(), np.zeros(7)
    out = []
    for q, dq in zip(q_seq, dq_seq, strict=True):
        mu_dot = -k_mu * (-Pq * (q - mu) + Pmu * (mu - (mu_past + h * mu_p_past)))
        mu_dot_p = -k_mu * (-Pdq * (dq - mu_p) + Pdmu * (mu_p - mu_p_past))
        mu_past, mu_p_past = mu, mu_p
        mu, mu_p = mu + h * mu_dot, mu_p + h * mu_dot_p
        i_sum = np.clip(i_sum + mu_d - mu, -np.asarray(p.max_i), np.asarray(p.max_i))
        u = (
            np.asarray(p.kp) * (mu_d - mu)
            + np.asarray(p.kd) * (0 - mu_p)
            + np.asarray(p.ki) * i_sum
        )
        out.append((np.stack([mu, mu_p]), u))
    return out


def run_steps(mod, p, q_seq, dq_seq, mu_d):
    goal = Goal(q=jnp.asarray(mu_d))
    step = jax.jit(mod.step)
    state = mod.init(p, Obs(q=jnp.asarray(q_seq[0]), dq=jnp.asarray(dq_seq[0])))
    out = []
    for q, dq in zip(q_seq, dq_seq, strict=True):
        state, tau = step(p, state, Obs(q=jnp.asarray(q), dq=jnp.asarray(dq)), goal)
        out.append((state, tau))
    return out


@pytest.mark.parametrize("i", range(len(AIC_SETTINGS)))
def test_aic_step_equals_pezzato_published(i):
    p = AIC_SETTINGS[i]
    rng = np.random.default_rng(10 + i)
    q_seq, dq_seq = random_readings(rng, 50, panda.HOME)
    mu_d = panda.GOALS[i % 4] + 0.1 * rng.normal(size=7)
    want = pezzato_aic(p, q_seq, dq_seq, mu_d)
    got = run_steps(aic, p, q_seq, dq_seq, mu_d)
    for (mu_w, u_w), (st, tau) in zip(want, got, strict=True):
        assert np.all(np.abs(u_w) < panda.TAU_MAX)  # the comparison is below the clip
        np.testing.assert_allclose(st.mu, mu_w, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(tau, u_w, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(st.tau, u_w, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("i", range(len(UAIC_SETTINGS)))
def test_uaic_step_equals_baioumy_published(i):
    p = UAIC_SETTINGS[i]
    rng = np.random.default_rng(20 + i)
    q_seq, dq_seq = random_readings(rng, 50, panda.HOME, dq_scale=0.05)
    mu_d = panda.HOME + 0.02 * rng.normal(size=7)  # small: torques stay below the clip
    want = baioumy_uaic(p, q_seq, dq_seq, mu_d)
    got = run_steps(uaic, p, q_seq, dq_seq, mu_d)
    for (mu_w, u_w), (st, tau) in zip(want, got, strict=True):
        assert np.all(np.abs(u_w) < panda.TAU_MAX)
        np.testing.assert_allclose(st.mu, mu_w, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(tau, u_w, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("mod", [aic, uaic])
def test_contract(mod):
    p = mod.default_params()
    q, dq = jnp.asarray(panda.HOME), jnp.linspace(-0.1, 0.1, 7)
    s = mod.init(p, Obs(q=q, dq=dq))
    np.testing.assert_array_equal(s.mu[0], q)
    np.testing.assert_array_equal(s.mu[1], dq)
    np.testing.assert_array_equal(s.tau, np.zeros(7))
    assert s.n_bad == 0
    ro = mod.readout(p, s, Obs(q=q, dq=dq))
    np.testing.assert_array_equal(ro["mu_q"], q)
    assert mod.SENSES == ()
    if mod is aic:
        assert s.mu.shape == (3, 7)
        np.testing.assert_array_equal(s.mu[2], np.zeros(7))
        assert set(aic.Params._fields) == {
            "var_q",
            "var_dq",
            "var_mu",
            "var_dmu",
            "k_mu",
            "k_a",
            "dt",
        }
    ctrl = controllers.get("aic" if mod is aic else "uaic")
    assert ctrl.validate is mod.validate_params and ctrl.step is mod.step


@pytest.mark.parametrize("mod", [aic, uaic])
def test_state_keeps_reading_dtype(mod):
    """float32 readings (the GPU policy) with float64 params keep a float32 state."""
    p = mod.default_params()
    obs = Obs(q=jnp.asarray(panda.HOME, jnp.float32), dq=jnp.zeros(7, jnp.float32))
    s = mod.init(p, obs)
    s2, tau = jax.jit(mod.step)(p, s, obs, Goal(q=jnp.asarray(panda.GOALS[0], jnp.float32)))
    assert s2.mu.dtype == s2.tau.dtype == tau.dtype == jnp.float32
    assert jax.tree.map(lambda a: a.dtype, s2) == jax.tree.map(lambda a: a.dtype, s)


@pytest.mark.parametrize(
    "mod,field,value",
    [
        (aic, "var_q", 0.0),
        (aic, "var_dmu", -1.0),
        (aic, "var_mu", np.nan),
        (aic, "k_a", np.inf),
        (aic, "dt", 0.0),
        (aic, "var_dq", np.array([1.0] * 6 + [-1.0])),
        (aic, "k_mu", np.ones(3)),
        (uaic, "var_q", 0.0),
        (uaic, "var_dmu", np.inf),
        (uaic, "kp", -1.0),
        (uaic, "max_i", np.nan),
    ],
)
def test_bad_params_rejected(mod, field, value):
    with pytest.raises(ValueError, match=field):
        mod.make_params(**{field: value})
    with pytest.raises(ValueError, match=field):
        mod.validate_params(mod.default_params()._replace(**{field: value}))


@pytest.mark.parametrize("mod", [aic, uaic])
def test_unknown_preset_or_field(mod):
    with pytest.raises(ValueError, match="preset"):
        mod.make_params("nope")
    with pytest.raises(ValueError, match="unknown parameters"):
        mod.make_params(k_nope=1.0)


@pytest.mark.parametrize("mod", [aic, uaic])
def test_bad_readings_hold_belief_and_torque(mod):
    p = mod.default_params()
    step = jax.jit(mod.step)
    goal = Goal(q=jnp.asarray(panda.GOALS[0]))
    q, dq = jnp.asarray(panda.HOME), jnp.zeros(7)
    s = mod.init(p, Obs(q=q, dq=dq))
    for _ in range(20):
        s, tau = step(p, s, Obs(q=q, dq=dq), goal)
    held_mu, held_tau = s.mu, s.tau
    bad = [
        Obs(q=q.at[3].set(jnp.nan), dq=dq),
        Obs(q=q, dq=dq.at[0].set(jnp.inf)),
        Obs(q=jnp.full(7, -jnp.inf), dq=jnp.full(7, jnp.nan)),
    ]
    for k, obs in enumerate(bad, start=1):
        s, tau = step(p, s, obs, goal)
        assert np.all(np.isfinite(tau)) and np.all(np.abs(tau) <= panda.TAU_MAX)
        np.testing.assert_array_equal(tau, held_tau)
        np.testing.assert_array_equal(s.mu, held_mu)
        assert int(s.n_bad) == k
    s, tau = step(p, s, Obs(q=q + 0.01, dq=dq), goal)  # a good reading resumes updates
    assert int(s.n_bad) == 3 and not np.array_equal(s.mu, held_mu)


@pytest.mark.parametrize("mod", [aic, uaic])
def test_torque_clipped_to_limits(mod):
    big = dict(k_a=1e9) if mod is aic else dict(kp=1e6)
    p = mod.make_params(**big)
    goal = Goal(q=jnp.asarray(panda.GOALS[2]))
    obs = Obs(q=jnp.asarray(panda.GOALS[0]), dq=jnp.ones(7))
    s = mod.init(p, obs)
    for _ in range(3):
        s, tau = jax.jit(mod.step)(p, s, obs, goal)
        assert np.all(np.abs(tau) <= panda.TAU_MAX) and np.all(np.isfinite(tau))
    assert np.any(np.isclose(np.abs(tau), panda.TAU_MAX))


# --- closed loop on the plant --------------------------------------------------------------

HOLD_S = 4.0
#: Bound on max_j |q_j - q_goal_j| (rad, true joint angles) at the end of each 4 s hold of
#: the vanilla protocol (friction on, seed 0). Measured: AIC 0.007-0.015, uAIC 0.0002-0.0013.
BOUND = {"aic": 0.03, "uaic": 0.005}
NAMES = ("aic", "uaic")


def pair_controller() -> Controller:
    """Arm 0 driven by the AIC, arm 1 by the uAIC, in one compiled rollout.

    Both run their real ``step`` on each arm's readings; ``params.aic_arm`` picks whose
    torque (and belief readout) the arm gets. One compile of the MJX loop instead of two
    keeps this test file inside the suite's time budget.
    """

    class P(NamedTuple):
        aic: aic.Params
        uaic: uaic.Params
        aic_arm: jax.Array

    def init(p, obs):
        return aic.init(p.aic, obs), uaic.init(p.uaic, obs)

    def step(p, s, obs, goal):
        s_a, tau_a = aic.step(p.aic, s[0], obs, goal)
        s_u, tau_u = uaic.step(p.uaic, s[1], obs, goal)
        return (s_a, s_u), jnp.where(p.aic_arm, tau_a, tau_u)

    def readout(p, s, obs):
        return {"mu_q": jnp.where(p.aic_arm, s[0].mu[0], s[1].mu[0])}

    def params():
        two = lambda t: jax.tree.map(lambda v: jnp.stack([v, v]), t)  # noqa: E731
        return P(two(aic.default_params()), two(uaic.default_params()), jnp.asarray([True, False]))

    return Controller("aic|uaic", params, init, step, readout)


@pytest.fixture(scope="module")
def closed_loop():
    sc = scen.get("vanilla", hold_s=HOLD_S, transient_s=HOLD_S / 2)
    plant = scen.build_plant(sc)
    dtype = plant.model.opt.timestep.dtype
    ctrl = pair_controller()
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    dists = jax.vmap(lambda k: scen.sample_disturbance(sc, plant, k, dtype))(keys[:2])
    runner = rollout.make_runner(plant, ctrl, rollout.timing(sc, plant.dt), params_in_axes=0)
    res = runner(
        ctrl.default_params(),
        dists,
        keys[2:],
        plant.model,
        rollout.make_goals(sc, (), dtype),
        jnp.asarray(sc.start, dtype),
    )
    return sc, jax.device_get(res)


@pytest.mark.parametrize("arm", [0, 1], ids=NAMES)
def test_closed_loop_reaches_each_vanilla_goal(closed_loop, arm):
    sc, res = closed_loop
    name = NAMES[arm]
    assert not bool(res.flags["diverged"][arm]) and not bool(res.flags["over_limit"][arm])
    assert int(res.flags["n_bad_torque"][arm]) == 0
    goal_idx, q = np.asarray(res.logs["goal"][arm]), np.asarray(res.logs["q"][arm])
    for k, g in enumerate(sc.goals_array):
        last = np.flatnonzero(goal_idx == k)[-1]
        err = np.max(np.abs(q[last] - g))
        assert err < BOUND[name], f"{name}: goal {k + 1} missed by {err:.4f} rad"
    assert np.all(np.abs(np.asarray(res.logs["tau"][arm])) <= panda.TAU_MAX + 1e-9)
    assert float(res.acc["perception"]["n"][arm][0]) > 0  # the readout reached the metrics


def test_runner_with_the_model_folded_in_equals_the_model_passed():
    # model=None compiles plant.model in as constants (faster); the loop must not change
    sc = scen.get("vanilla", hold_s=0.05, transient_s=0.025)
    plant = scen.build_plant(sc)
    dtype = plant.model.opt.timestep.dtype
    ctrl = controllers.get("aic")
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    dists = jax.vmap(lambda k: scen.sample_disturbance(sc, plant, k, dtype))(keys[:2])
    runner = rollout.make_runner(plant, ctrl, rollout.timing(sc, plant.dt), log=False)
    goals, q0 = rollout.make_goals(sc, (), dtype), jnp.asarray(sc.start, dtype)
    args = (ctrl.default_params(), dists, keys[2:])
    passed = jax.device_get(runner(*args, plant.model, goals, q0))
    folded = jax.device_get(runner(*args, None, goals, q0))
    assert float(passed.acc["goal"]["n"][0][0]) == 200 * 7  # 4 goals x 50 ticks x 7 joints
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-12), passed.acc, folded.acc)
    assert all(np.array_equal(passed.flags[k], folded.flags[k]) for k in passed.flags)
    # the backend's choice (rollout.model_arg): folded on this CPU, the model itself when not folded
    assert rollout.model_arg(plant) is None and rollout.model_arg(plant, fold=False) is plant.model
    batched = rollout.make_runner(
        plant, ctrl, rollout.timing(sc, plant.dt), model_in_axes=scen.model_in_axes(plant.model)
    )
    with pytest.raises(ValueError, match="model_in_axes"):
        batched(*args, None, goals, q0)


def test_runner_in_arm_chunks_equals_one_vmap_over_every_arm():
    # arm_chunk splits the arms inside the one program: 10 arms in chunks of 4
    # are two full chunks and a remainder of 2. A gain sweep's per-arm params are split with
    # the arms; shared params are closed over (the same gains stacked must give the same),
    # here in chunks of 5: no remainder.
    sc = scen.get("vanilla", hold_s=0.05, transient_s=0.025)
    plant = scen.build_plant(sc)
    dtype = plant.model.opt.timestep.dtype
    ctrl = controllers.get("aic")
    tm = rollout.timing(sc, plant.dt, 0.06)
    keys = jax.random.split(jax.random.PRNGKey(1), 10)
    dists = jax.vmap(lambda k: scen.sample_disturbance(sc, plant, k, dtype))(keys)
    base = ctrl.default_params()
    params = jax.tree.map(lambda x: jnp.stack([x * (1 + 0.05 * i) for i in range(10)]), base)
    same = jax.tree.map(lambda x: jnp.stack([x] * 10), base)
    goals, q0 = rollout.make_goals(sc, (), dtype), jnp.asarray(sc.start, dtype)
    whole = rollout.make_runner(plant, ctrl, tm, log=False, params_in_axes=0)
    per_arm = rollout.make_runner(plant, ctrl, tm, log=False, params_in_axes=0, arm_chunk=4)
    shared = rollout.make_runner(plant, ctrl, tm, log=False, arm_chunk=5)
    # the same arithmetic per arm; XLA may fuse a chunk's shapes differently (rounding)
    close = partial(np.testing.assert_allclose, rtol=1e-12, atol=1e-15)
    # (params of the one-vmap run, the chunked runner, its params)
    for p_whole, chunked, p_chunked in ((params, per_arm, params), (same, shared, base)):
        a = jax.device_get(whole(p_whole, dists, keys, None, goals, q0))
        b = jax.device_get(chunked(p_chunked, dists, keys, None, goals, q0))
        assert b.acc["goal"]["sq"].shape[0] == 10
        jax.tree.map(close, (a.acc, a.final_ctrl), (b.acc, b.final_ctrl))
        assert all(np.array_equal(a.flags[k], b.flags[k]) for k in a.flags)
        if chunked is per_arm:  # the sweep's arms differ: a chunk put back out of place shows
            assert not np.allclose(a.acc["goal"]["sq"][0], a.acc["goal"]["sq"][9])
    for bad in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="arm_chunk"):
            rollout.make_runner(plant, ctrl, tm, arm_chunk=bad)
    with pytest.raises(ValueError, match="arm_chunk needs"):
        rollout.make_runner(
            plant, ctrl, tm, arm_chunk=4, model_in_axes=scen.model_in_axes(plant.model)
        )

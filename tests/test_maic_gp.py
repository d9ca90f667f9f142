"""MAIC-GP: the autodiff laws equal the paper's hand-derived MAIC-GP laws (with the
closed-form GP derivative); the ablation is AIC; protocol, validation, registry."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from maic_jax import controllers, kinematics, panda, rollout, scenarios
from maic_jax.controllers import aic, maic_gp
from maic_jax.senses import gp as gp_lib
from maic_jax.types import Goal, Obs


@pytest.fixture(scope="module")
def gp():
    rng = np.random.default_rng(0)
    q = panda.HOME + rng.uniform(-0.3, 0.3, (150, 7))
    ee = np.asarray(jax.vmap(kinematics.flange_position)(jnp.asarray(q)))
    g, _ = gp_lib.fit(q, ee, gp_lib.FitConfig(n_hyper=100, steps=30, method="exact", lr=0.1))
    return g


def closed_form_J(gp, mu):
    """Paper: dg_ee/dmu = -Theta (mu - X)^T [k(mu, X)^T . alpha], Theta = diag(l)^-2."""
    X, ls = np.asarray(gp.X), np.asarray(gp.lengthscale)
    k = float(gp.signal_var) * np.exp(-0.5 * np.sum(((mu - X) / ls) ** 2, axis=1))
    return -((k[:, None] * np.asarray(gp.alpha)).T @ (mu - X)) / ls**2


def g_np(gp, mu):
    X, ls = np.asarray(gp.X), np.asarray(gp.lengthscale)
    k = float(gp.signal_var) * np.exp(-0.5 * np.sum(((mu - X) / ls) ** 2, axis=1))
    return np.asarray(gp.y_mean) + k @ np.asarray(gp.alpha)


def hand_step(p, gp, mu_t, tau, q, dq, ee, qd):
    """eq:up_me_gp, eq:mu'_GP, eq:mu''_GP (Euler), then eq:fin_action_gp at the new belief."""
    f = {k: np.asarray(getattr(p, k), float) for k in maic_gp._SCALARS}
    Pq, Pdq, Pmu, Pdmu, Pee = (1 / f[k] for k in ("var_q", "var_dq", "var_mu", "var_dmu", "var_ee"))
    k_mu, k_ee, k_a, w, dt = f["k_mu"], f["k_ee"], f["k_a"], f["use_ee"], f["dt"]
    mu, mu1, mu2 = mu_t
    e_q, e_dq, e_ee = q - mu, dq - mu1, ee - g_np(gp, mu)
    e_mu, e_dmu = mu1 + mu - qd, mu2 + mu1
    J = closed_form_J(gp, mu)
    d_mu = mu1 + k_mu * Pq * e_q + w * k_ee * Pee * (J.T @ e_ee) - k_mu * Pmu * e_mu
    d_mu1 = mu2 + k_mu * Pdq * e_dq - k_mu * Pmu * e_mu - k_mu * Pdmu * e_dmu
    d_mu2 = -k_mu * Pdmu * e_dmu
    mu, mu1, mu2 = mu + dt * d_mu, mu1 + dt * d_mu1, mu2 + dt * d_mu2
    J = closed_form_J(gp, mu)
    e_q, e_dq, e_ee = q - mu, dq - mu1, ee - g_np(gp, mu)
    tau = tau - dt * k_a * (Pq * e_q + Pdq * e_dq + w * J.T @ (Pee * e_ee))
    return np.stack([mu, mu1, mu2]), np.clip(tau, -panda.TAU_MAX, panda.TAU_MAX)


def random_point(rng):
    mu_t = np.stack(
        [panda.HOME + rng.uniform(-0.2, 0.2, 7), rng.normal(0, 0.3, 7), rng.normal(0, 1.0, 7)]
    )
    q = panda.HOME + rng.uniform(-0.2, 0.2, 7)
    ee = np.asarray(kinematics.flange_position(jnp.asarray(q))) + rng.normal(0, 0.01, 3)
    return mu_t, rng.uniform(-5, 5, 7), q, rng.normal(0, 0.3, 7), ee, panda.GOALS[0]


@pytest.mark.parametrize("preset", ["maic-code", "maic"])
def test_step_equals_hand_derived_maic_gp_laws(gp, preset):
    # large rates make the ee terms visible against the joint ones
    p = maic_gp.make_params(preset, gp=gp, var_ee=1e-3, k_ee=50.0)
    step = jax.jit(maic_gp.step)
    rng = np.random.default_rng(1)
    for _ in range(5):
        mu_t, tau, q, dq, ee, qd = random_point(rng)
        st = maic_gp.State(jnp.asarray(mu_t), jnp.asarray(tau), jnp.zeros((), jnp.int32))
        obs = Obs(q=jnp.asarray(q), dq=jnp.asarray(dq), ee=jnp.asarray(ee))
        new, out = step(p, st, obs, Goal(q=jnp.asarray(qd), ee=jnp.zeros(3)))
        mu_h, tau_h = hand_step(p, gp, mu_t, tau, q, dq, ee, qd)
        np.testing.assert_allclose(new.mu, mu_h, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(out, tau_h, rtol=1e-8, atol=1e-9)
        # the end-effector term matters at these rates (not a vacuous check)
        p0 = p._replace(use_ee=jnp.asarray(0.0))
        assert (
            np.abs(np.asarray(step(p0, st, obs, Goal(q=jnp.asarray(qd)))[0].mu) - mu_h).max() > 1e-4
        )


def test_ablated_is_aic_with_the_same_values(gp):
    p = maic_gp.make_params("maic-code", gp=gp, use_ee=0.0)
    pa = aic.make_params("maic-code")
    rng = np.random.default_rng(2)
    mu_t, tau, q, dq, ee, qd = random_point(rng)
    obs = Obs(q=jnp.asarray(q), dq=jnp.asarray(dq), ee=jnp.asarray(ee))
    goal = Goal(q=jnp.asarray(qd))
    s1, t1 = maic_gp.step(p, maic_gp.State(jnp.asarray(mu_t), jnp.asarray(tau), 0), obs, goal)
    s2, t2 = aic.step(pa, aic.State(jnp.asarray(mu_t), jnp.asarray(tau), 0), obs, goal)
    np.testing.assert_allclose(s1.mu, s2.mu, rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(t1, t2, rtol=1e-13, atol=1e-12)


def test_readout_init_and_bad_readings(gp):
    p = maic_gp.make_params(gp=gp)
    q = jnp.asarray(panda.HOME)
    obs = Obs(q=q, dq=jnp.zeros(7), ee=kinematics.flange_position(q))
    st = maic_gp.init(p, obs)
    ro = maic_gp.readout(p, st, obs)
    np.testing.assert_array_equal(ro["mu_q"], q)
    np.testing.assert_allclose(ro["ee"], gp_lib.predict(gp, q))
    bad = obs._replace(ee=jnp.full(3, jnp.nan))
    new, tau = maic_gp.step(p, st, bad, Goal(q=jnp.asarray(panda.GOALS[0])))
    assert int(new.n_bad) == 1 and np.all(np.isfinite(tau))
    np.testing.assert_array_equal(new.mu, st.mu)
    with pytest.raises(ValueError, match="end-effector reading"):
        maic_gp.step(p, st, obs._replace(ee=None), Goal(q=q))


def test_validation(gp):
    with pytest.raises(ValueError, match="var_ee must be > 0"):
        maic_gp.make_params(gp=gp, var_ee=0.0)
    with pytest.raises(ValueError, match="use_ee must lie in"):
        maic_gp.make_params(gp=gp, use_ee=2.0)
    with pytest.raises(ValueError, match="unknown parameters"):
        maic_gp.make_params(gp=gp, k_q=1.5)
    with pytest.raises(ValueError, match="unknown preset"):
        maic_gp.make_params("nope", gp=gp)
    bad_gp = gp._replace(X=jnp.zeros((len(gp.X), 6)))
    with pytest.raises(ValueError, match="7 joints"):
        maic_gp.make_params(gp=bad_gp)


def test_registry_uses_the_gp_file_and_the_ablation_flag(gp, tmp_path, monkeypatch):
    monkeypatch.setenv("MAIC_JAX_GP", str(gp_lib.save(gp, tmp_path / "gp.npz")))
    full = controllers.get("maic-gp")
    abl = controllers.get("maic-gp-ablated")
    assert full.senses == ("ee",) and abl.senses == ("ee",)
    pf, pa = full.default_params(), abl.default_params()
    assert float(pf.use_ee) == 1.0 and float(pa.use_ee) == 0.0
    assert float(pf.var_ee) == 6.0 and float(pf.k_ee) == 1.4
    assert jax.tree.structure(pf) == jax.tree.structure(pa)
    np.testing.assert_array_equal(pf.gp.alpha, gp.alpha)


def test_closed_loop_runs_and_reports_ee_error(gp):
    ctrl = controllers.get("maic-gp")
    sc = scenarios.quick(scenarios.get("vanilla"))
    res = rollout.run(ctrl, sc, params=maic_gp.make_params(gp=gp), duration_s=0.1, log=False)
    ee = jax.tree.map(lambda x: np.asarray(x)[0, 0], res.acc["ee"])  # arm 0, phase "full"
    assert ee["n"] > 0
    rms = np.sqrt(ee["sq"] / ee["n"])
    # |g_ee(mu) - FK(q)|: GP error plus the belief's designed lead toward the goal
    assert np.isfinite(rms) and 0.0 < rms < 0.1
    assert not bool(res.flags["diverged"][0]) and int(res.flags["n_bad_torque"][0]) == 0


def test_controller_factory_takes_the_gp_and_the_ablation_preset(gp):
    ctrl = maic_gp.controller(preset="ablated", gp=gp, k_a=100.0)
    assert ctrl.name == "maic-gp-ablated" and ctrl.senses == ("ee",)
    p = ctrl.default_params()
    assert p.gp is gp and float(p.use_ee) == 0.0 and float(p.k_a) == 100.0
    assert maic_gp.controller() is controllers.get("maic-gp")
    with pytest.raises(ValueError, match="maic-gp: unknown preset 'nope'; choose from maic-code"):
        maic_gp.controller(preset="nope")

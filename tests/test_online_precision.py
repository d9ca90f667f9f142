"""Online precisions: one tick's change of each log-precision is the closed form
-dt rate 1/2 (Pi eps^2 - 1) at the updated belief; bounds, bad readings and errors."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from maic_jax import controllers, panda
from maic_jax.controllers import aic, uaic
from maic_jax.controllers.online_precision import OnlineState, online_precisions
from maic_jax.types import Goal, Obs

RATE = 50.0  # large enough that one tick's change is well above rounding


def _case():
    rng = np.random.default_rng(0)
    q0 = jnp.asarray(panda.HOME)
    obs = Obs(q=q0 + jnp.asarray(rng.normal(size=7) * 0.05), dq=jnp.asarray(rng.normal(size=7)))
    return Obs(q=q0, dq=jnp.zeros(7)), obs, Goal(q=jnp.asarray(panda.GOALS[0]))


@pytest.fixture(scope="module", params=["aic", "uaic"])
def one_tick(request):
    name = request.param
    online = online_precisions(name, rate=RATE)
    p = controllers.get(name).default_params()
    obs0, obs, goal = _case()
    s0 = online.init(p, obs0)
    s1, tau = jax.jit(online.step)(p, s0, obs, goal)
    return name, online, p, s0, s1, tau, obs, goal


def _errors(name, p, inner, obs, goal):
    """Per-field eps of the free energy at the updated belief, by hand."""
    mu = np.asarray(inner.mu)
    e = {"var_q": np.asarray(obs.q) - mu[0], "var_dq": np.asarray(obs.dq) - mu[1]}
    if name == "aic":  # f = mu_d - mu: eps_mu = mu' + mu - mu_d, eps_mu' = mu'' + mu'
        e["var_mu"] = mu[1] + mu[0] - np.asarray(goal.q)
        e["var_dmu"] = mu[2] + mu[1]
    else:  # one-step prediction from the previous belief
        prev = np.asarray(inner.mu_prev)
        e["var_mu"] = mu[0] - (prev[0] + float(p.dt) * prev[1])
        e["var_dmu"] = mu[1] - prev[1]
    return e


def test_one_tick_is_the_closed_form(one_tick):
    name, online, p, s0, s1, tau, obs, goal = one_tick
    assert isinstance(s1, OnlineState) and online.name == f"{name}+online-prec"
    eps = _errors(name, p, s1.inner, obs, goal)
    assert set(s1.log_prec) == set(eps)
    for f, e in eps.items():
        lp0 = np.asarray(s0.log_prec[f])
        np.testing.assert_allclose(lp0, -np.log(np.broadcast_to(float(getattr(p, f)), (7,))))
        want = lp0 - float(p.dt) * RATE * 0.5 * (np.exp(lp0) * e**2 - 1.0)
        np.testing.assert_allclose(np.asarray(s1.log_prec[f]), want, rtol=0, atol=1e-12)
        assert np.any(np.abs(want - lp0) > 1e-4)  # the check is not vacuous


def test_inner_controller_runs_unchanged_on_the_first_tick(one_tick):
    name, _, p, s0, s1, tau, obs, goal = one_tick
    mod = aic if name == "aic" else uaic
    inner, want_tau = mod.step(p, s0.inner, obs, goal)
    np.testing.assert_allclose(np.asarray(s1.inner.mu), np.asarray(inner.mu), atol=1e-12)
    np.testing.assert_allclose(np.asarray(tau), np.asarray(want_tau), atol=1e-9)


def test_readout_adds_the_learned_variances(one_tick):
    _, online, p, _, s1, _, obs, _ = one_tick
    ro = online.readout(p, s1, obs)
    assert set(ro) == {"mu_q", "var_q", "var_dq", "var_mu", "var_dmu"}
    np.testing.assert_allclose(np.asarray(ro["var_q"]), np.exp(-np.asarray(s1.log_prec["var_q"])))


def test_bounds_and_bad_readings():
    online = online_precisions("aic", rate=1e6, fields=("var_q",), bounds=(0.5, 2.0))
    p = aic.default_params()
    obs0, obs, goal = _case()
    s0 = online.init(p, obs0)
    assert set(s0.log_prec) == {"var_q"}
    step = jax.jit(online.step)
    s1, _ = step(p, s0, obs._replace(q=obs.q + 2.0), goal)
    var = np.exp(-np.asarray(s1.log_prec["var_q"]))
    assert np.all(var >= 0.5 - 1e-12) and np.all(var <= 2.0 + 1e-12)
    assert np.any(np.isclose(var, 2.0))  # large errors push the variance to its bound
    bad, _ = step(p, s1, obs._replace(q=obs.q.at[0].set(jnp.nan)), goal)
    np.testing.assert_array_equal(bad.log_prec["var_q"], s1.log_prec["var_q"])
    assert int(bad.inner.n_bad) == 1


def test_maic_gp_learns_the_ee_variance_per_coordinate():
    ctrl = controllers.get("maic-gp")
    online = online_precisions(ctrl, rate=RATE)
    p = ctrl.default_params()
    q = jnp.asarray(panda.HOME)
    obs = Obs(q=q, dq=jnp.zeros(7), ee=jnp.asarray([0.3, 0.0, 0.5]))
    s0 = online.init(p, obs)
    assert s0.log_prec["var_ee"].shape == (3,) and s0.log_prec["var_q"].shape == (7,)
    s1, tau = jax.jit(online.step)(p, s0, obs, Goal(q=jnp.asarray(panda.GOALS[0])))
    assert np.all(np.isfinite(np.asarray(tau)))
    assert not np.allclose(np.asarray(s1.log_prec["var_ee"]), np.asarray(s0.log_prec["var_ee"]))


def test_errors():
    with pytest.raises(ValueError, match="ic: online precisions need the controller's free_energy"):
        online_precisions("ic")
    with pytest.raises(ValueError, match="maic-vae: online precisions need"):
        online_precisions("maic-vae")
    with pytest.raises(ValueError, match="aic has no parameter 'var_nope'"):
        online_precisions("aic", fields=("var_nope",))
    with pytest.raises(ValueError, match="learning rate must be >= 0"):
        online_precisions("aic", rate=-1.0)
    with pytest.raises(ValueError, match="unknown controller"):
        online_precisions("nope")

"""The free energy and its autodiff flows against the paper's hand-derived laws.

Hand laws (joints only; P = 1/variance, elementwise), from the paper's MAIC-GP section
without the end-effector term, which are also Pezzato et al.'s published AIC laws:

    eps_q = q - mu, eps_dq = dq - mu', eps_mu = mu' + mu - mu_d, eps_mu' = mu'' + mu'
    eq:up_me_gp   mu_dot   = mu'  + k_mu P_q eps_q  - k_mu P_mu eps_mu
    eq:mu'_GP     mu'_dot  = mu'' + k_mu P_dq eps_dq - k_mu P_mu eps_mu - k_mu P_mu' eps_mu'
    eq:mu''_GP    mu''_dot = -k_mu P_mu' eps_mu'
    eq:fin_action_gp  a_dot = -k_a (P_q eps_q + P_dq eps_dq)
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import maic_jax  # noqa: F401
from maic_jax import free_energy as fe
from maic_jax.controllers import aic
from maic_jax.types import Goal

RNG = np.random.default_rng(0)

SETTINGS = {
    "pezzato": aic.make_params("pezzato"),
    "maic": aic.make_params("maic"),
    "maic-code": aic.make_params("maic-code"),
    "per-joint": aic.make_params(
        "pezzato",
        var_q=RNG.uniform(0.2, 5.0, 7),
        var_dq=RNG.uniform(0.2, 5.0, 7),
        var_mu=RNG.uniform(0.5, 10.0, 7),
        var_dmu=RNG.uniform(0.5, 10.0, 7),
        k_mu=RNG.uniform(1.0, 30.0, 7),
        k_a=RNG.uniform(5.0, 1000.0, 7),
    ),
}


def random_case(rng):
    mu = rng.normal(size=(3, 7))
    q, dq, mu_d = rng.normal(size=(3, 7))
    return jnp.asarray(mu), jnp.asarray(q), jnp.asarray(dq), Goal(q=jnp.asarray(mu_d))


def hand_laws(p, mu_t, q, dq, mu_d):
    """The paper's / Pezzato's hand-derived laws (numpy)."""
    P_q, P_dq, P_mu, P_dmu = (1 / np.asarray(v) for v in (p.var_q, p.var_dq, p.var_mu, p.var_dmu))
    k, k_a = np.asarray(p.k_mu), np.asarray(p.k_a)
    mu, dmu, ddmu = np.asarray(mu_t)
    e_q, e_dq = q - mu, dq - dmu
    e_mu, e_dmu = dmu + mu - mu_d, ddmu + dmu
    mu_dot = dmu + k * P_q * e_q - k * P_mu * e_mu
    dmu_dot = ddmu + k * P_dq * e_dq - k * P_mu * e_mu - k * P_dmu * e_dmu
    ddmu_dot = -k * P_dmu * e_dmu
    a_dot = -k_a * (P_q * e_q + P_dq * e_dq)
    F = 0.5 * np.sum(P_q * e_q**2 + P_dq * e_dq**2 + P_mu * e_mu**2 + P_dmu * e_dmu**2)
    return np.stack([mu_dot, dmu_dot, ddmu_dot]), a_dot, F


def log_det(p):
    return 0.5 * sum(
        np.sum(np.log(np.broadcast_to(v, (7,)))) for v in (p.var_q, p.var_dq, p.var_mu, p.var_dmu)
    )


@pytest.mark.parametrize("setting", list(SETTINGS))
def test_autodiff_laws_equal_hand_laws(setting):
    p = SETTINGS[setting]
    mods, priors = aic.model(p)
    belief_flow = jax.jit(lambda m, x, g: fe.belief_flow(m, x, g, mods, priors))
    action_flow = jax.jit(lambda m, x: fe.action_flow(m, x, jnp.zeros(7), mods))
    rng = np.random.default_rng(1)
    for _ in range(20):
        mu_t, q, dq, goal = random_case(rng)
        x = {"q": q, "dq": dq}
        want_mu, want_a, want_F = hand_laws(p, mu_t, np.asarray(q), np.asarray(dq), goal.q)
        np.testing.assert_allclose(belief_flow(mu_t, x, goal), want_mu, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(action_flow(mu_t, x), want_a, rtol=1e-10, atol=1e-9)
        F = fe.free_energy(mu_t, x, goal, mods, priors)
        np.testing.assert_allclose(F, want_F + log_det(p), rtol=1e-12)


def test_per_modality_rates_follow_eq_up_z_m():
    """Distinct k_q, k_dq (sensory) and k_f (prior) weight each gradient, eq:up_z_m."""
    k_q, k_dq, k_f, var = 3.0, 7.0, 0.5, 2.0
    mods = (
        fe.Modality("q", lambda b: b[0], var, rate=k_q),
        fe.Modality("dq", lambda b: b[1], var, rate=k_dq),
    )
    priors = fe.generalised_priors(lambda m, g: g.q - m, (var, var), rate=k_f)
    mu_t, q, dq, goal = random_case(np.random.default_rng(2))
    got = fe.belief_flow(mu_t, {"q": q, "dq": dq}, goal, mods, priors)
    mu, dmu, ddmu = np.asarray(mu_t)
    e_mu, e_dmu = dmu + mu - goal.q, ddmu + dmu
    P = 1 / var
    want = np.stack(
        [
            dmu + k_q * P * (q - mu) - k_f * P * e_mu,
            ddmu + k_dq * P * (dq - dmu) - k_f * P * e_mu - k_f * P * e_dmu,
            -k_f * P * e_dmu,
        ]
    )
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_nonlinear_modality_and_action_map():
    """A modality g(mu) = C sin(mu) (C: 3x7) with dx/da = C: the GP-like case.

    eq:up_z_m: mu_dot gains k_m diag(cos mu) C^T Pi eps; eq:up_a_m: a_dot = -k_a C^T Pi eps.
    A modality without dx_da takes no part in the action.
    """
    rng = np.random.default_rng(3)
    C = jnp.asarray(rng.normal(size=(3, 7)))
    var = jnp.asarray([0.5, 1.0, 2.0])
    k_m, k_am = 1.7, 40.0
    ee = fe.Modality(
        "ee", lambda b: C @ jnp.sin(b[0]), var, rate=k_m, k_a=k_am, dx_da=lambda b, a: C @ a
    )
    blind = fe.Modality("img", lambda b: b[0] ** 2, 1.0, rate=1.0)  # no dx_da
    mu_t = jnp.asarray(rng.normal(size=(3, 7)))
    x = {"ee": jnp.asarray(rng.normal(size=3)), "img": jnp.asarray(rng.normal(size=7))}
    eps = np.asarray(x["ee"] - C @ jnp.sin(mu_t[0]))
    got = fe.belief_flow(mu_t, {"ee": x["ee"]}, None, (ee,), ())
    want = np.array(fe.shift(mu_t))
    want[0] += k_m * np.cos(np.asarray(mu_t[0])) * (np.asarray(C).T @ (eps / np.asarray(var)))
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    a_dot = fe.action_flow(mu_t, x, jnp.zeros(7), (ee, blind))
    np.testing.assert_allclose(a_dot, -k_am * np.asarray(C).T @ (eps / np.asarray(var)), rtol=1e-12)


def test_generalised_prior_uses_the_jacobian_of_f():
    """f^(1) = (df/dmu) mu' for a nonlinear f = s tanh(mu_d - mu)."""
    s = 2.0
    f = lambda m, g: s * jnp.tanh(g.q - m)
    (p0, p1) = fe.generalised_priors(f, (1.0, 1.0))
    mu_t, _, _, goal = random_case(np.random.default_rng(4))
    mu, dmu, ddmu = np.asarray(mu_t)
    th = np.tanh(goal.q - mu)
    np.testing.assert_allclose(p0.residual(mu_t, goal), dmu - s * th, rtol=1e-12)
    np.testing.assert_allclose(p1.residual(mu_t, goal), ddmu + s * (1 - th**2) * dmu, rtol=1e-12)


def test_log_det_term_makes_the_precision_learnable():
    """d/dvar [1/2 e^2/var + 1/2 log var] = 0 at var = e^2 (the optimal variance)."""
    e = jnp.asarray([0.3, -1.2, 2.0])
    g = jax.grad(lambda v: fe.gaussian_energy(e, v))
    np.testing.assert_allclose(g(e**2), 0.0, atol=1e-12)
    v = jnp.asarray([1.0, 1.0, 1.0])
    np.testing.assert_allclose(g(v), -0.5 * e**2 / v**2 + 0.5 / v, rtol=1e-12)


def test_tuple_belief_equals_array_belief():
    """The orders as a tuple (the controllers' fast form) give the same flows."""
    p = SETTINGS["per-joint"]
    mods, priors = aic.model(p)
    mu_t, q, dq, goal = random_case(np.random.default_rng(6))
    x = {"q": q, "dq": dq}
    want = fe.belief_flow(mu_t, x, goal, mods, priors)
    got = fe.belief_flow(tuple(mu_t), x, goal, mods, priors)
    assert isinstance(got, tuple) and len(got) == 3
    np.testing.assert_allclose(jnp.stack(got), want, rtol=1e-12, atol=1e-12)
    a = jnp.linspace(-1.0, 1.0, 7)
    np.testing.assert_allclose(
        fe.action_flow(tuple(mu_t), x, a, mods), fe.action_flow(mu_t, x, a, mods), rtol=1e-12
    )


def test_shift_operator():
    mu_t = jnp.arange(12.0).reshape(3, 4)
    np.testing.assert_array_equal(fe.shift(mu_t), np.stack([mu_t[1], mu_t[2], np.zeros(4)]))
    np.testing.assert_array_equal(jnp.stack(fe.shift(tuple(mu_t))), fe.shift(mu_t))


def euler(flow, mu0, dt, n):
    def body(mu, _):
        new = mu + dt * flow(mu)
        return new, new

    _, path = jax.lax.scan(body, mu0, None, length=n)
    return jnp.concatenate([mu0[None], path])


CASE_P = aic.make_params("pezzato", var_q=0.7, var_dq=1.3, var_mu=4.0)


def fixed_case():
    rng = np.random.default_rng(5)
    q, dq, mu_d = (jnp.asarray(v) for v in rng.normal(size=(3, 7)))
    x = {"q": q, "dq": dq}
    mu0 = jnp.asarray(rng.normal(size=(3, 7)) * 2.0)
    return x, Goal(q=mu_d), mu0


def test_descent_part_decreases_F_to_its_closed_form_minimum():
    """Readings fixed. The gradient part of the flow (no D) is a descent of k F: F falls
    every step and the belief reaches argmin F. Setting grad F = 0 (derived by hand):
    eps_mu' = 0, P_q eps_q = P_dq eps_dq = P_mu eps_mu, so with r = eps_mu,
    r = (q + dq - mu_d) var_mu / (var_mu + var_q + var_dq), mu = q - r var_q / var_mu,
    mu' = dq - r var_dq / var_mu, mu'' = -mu': the observation-goal compromise."""
    p = CASE_P
    mods, priors = aic.model(p)
    x, goal, mu0 = fixed_case()
    flow = lambda m: fe.belief_flow(m, x, goal, mods, priors, shift=None)
    path = jax.jit(lambda m: euler(flow, m, 1e-3, 60_000))(mu0)
    F = jax.vmap(lambda m: fe.free_energy(m, x, goal, mods, priors))(path)
    assert np.all(np.diff(np.asarray(F)) <= 1e-12)
    vq, vdq, vmu = (float(v) for v in (p.var_q, p.var_dq, p.var_mu))
    r = (x["q"] + x["dq"] - goal.q) * vmu / (vmu + vq + vdq)
    mu = x["q"] - r * vq / vmu
    dmu = x["dq"] - r * vdq / vmu
    np.testing.assert_allclose(path[-1], np.stack([mu, dmu, -dmu]), atol=1e-8)


def test_full_flow_converges_to_its_derived_fixed_point():
    """Readings fixed, the full flow D mu - k grad F. Setting the flow to zero (by hand):
    mu''_dot = 0 gives mu'' = -mu'; mu_dot = 0 and mu'_dot = 0 give, per joint, with
    r = mu + mu' - mu_d,
        mu' + k P_q (q - mu) - k P_mu r = 0,     -mu' + k P_dq (dq - mu') - k P_mu r = 0,
    a 2x2 linear system in (mu, mu'). F also falls from a far start (though, with D, not
    to its minimum: the fixed point trades F against the motion D mu)."""
    p = CASE_P
    mods, priors = aic.model(p)
    x, goal, mu0 = fixed_case()
    flow = lambda m: fe.belief_flow(m, x, goal, mods, priors)
    path = jax.jit(lambda m: euler(flow, m, 1e-3, 60_000))(mu0)
    k = float(p.k_mu)
    Pq, Pdq, Pmu = (1 / float(v) for v in (p.var_q, p.var_dq, p.var_mu))
    q, dq, mu_d = (np.asarray(v) for v in (x["q"], x["dq"], goal.q))
    A = np.array([[-k * Pq - k * Pmu, 1 - k * Pmu], [-k * Pmu, -1 - k * Pdq - k * Pmu]])
    rhs = np.stack([-k * Pq * q - k * Pmu * mu_d, -k * Pdq * dq - k * Pmu * mu_d])
    mu, dmu = np.linalg.solve(A, rhs)
    np.testing.assert_allclose(path[-1], np.stack([mu, dmu, -dmu]), atol=1e-8)
    F = lambda m: float(fe.free_energy(m, x, goal, mods, priors))
    assert F(path[-1]) < F(path[0])

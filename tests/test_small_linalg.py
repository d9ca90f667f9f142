"""maic_jax.small_linalg: Cholesky factor and solve against numpy, gradients, bad input, and
no LAPACK call left in the batched MPC step (the CPU thread-pool deadlock it avoids)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from maic_jax import small_linalg
from maic_jax.controllers import mpc
from maic_jax.types import Goal, Obs


def _spd(rng, n):
    x = rng.normal(size=(n, n))
    return x @ x.T + 0.5 * np.eye(n)


@pytest.mark.parametrize("n", [1, 2, 7])
def test_factor_and_solve_match_numpy(n):
    rng = np.random.default_rng(n)
    a = _spd(rng, n)
    chol = small_linalg.cholesky(jnp.asarray(a))
    np.testing.assert_allclose(np.asarray(chol), np.linalg.cholesky(a), rtol=1e-12, atol=1e-12)
    for b in (rng.normal(size=n), rng.normal(size=(n, 3))):
        x = small_linalg.cho_solve(chol, jnp.asarray(b))
        assert x.shape == b.shape
        np.testing.assert_allclose(np.asarray(x), np.linalg.solve(a, b), rtol=1e-10, atol=1e-12)


def test_batched_and_differentiable():
    """vmap over a batch equals the loop; the gradient of a solve equals jax.scipy's."""
    rng = np.random.default_rng(3)
    a = jnp.asarray(np.stack([_spd(rng, 7) for _ in range(5)]))
    b = jnp.asarray(rng.normal(size=(5, 7)))
    solve = lambda a, b: small_linalg.cho_solve(small_linalg.cholesky(a), b)
    got = jax.vmap(solve)(a, b)
    np.testing.assert_allclose(np.asarray(got), np.linalg.solve(a, b[..., None])[..., 0], 1e-10)

    ref = lambda a, b: jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(a), b)
    # through a symmetric parameterisation: off the symmetric matrices the two differ (ours
    # reads the lower triangle only, jax's symmetrises), on them they must agree
    loss = lambda f: lambda a, b: jnp.sum(jnp.sin(f(0.5 * (a + a.T), b)))
    for arg in (0, 1):
        g = jax.grad(loss(solve), argnums=arg)(a[0], b[0])
        g_ref = jax.grad(loss(ref), argnums=arg)(a[0], b[0])
        np.testing.assert_allclose(np.asarray(g), np.asarray(g_ref), rtol=1e-9, atol=1e-12)


def test_not_positive_definite_gives_nan_and_bad_shapes_raise():
    chol = small_linalg.cholesky(jnp.asarray([[1.0, 2.0], [2.0, 1.0]]))
    assert np.isfinite(float(chol[0, 0])) and np.isnan(float(chol[1, 1]))
    with pytest.raises(ValueError, match="square"):
        small_linalg.cholesky(jnp.ones((2, 3)))
    with pytest.raises(ValueError, match="right-hand side"):
        small_linalg.cho_solve(jnp.eye(3), jnp.ones(4))


def test_batched_mpc_step_has_no_lapack_call():
    """jaxlib 0.10's batched LAPACK kernels deadlock XLA:CPU's thread pool when several run
    at once (a 32-arm MPC step never returned on 2 cores); the plan must not contain any."""
    p = mpc.default_params()
    n = 32
    stack = lambda t: jax.tree.map(lambda x: jnp.stack([x] * n), t)
    obs = Obs(q=jnp.zeros(7), dq=jnp.zeros(7))
    args = (stack(p), stack(mpc.init(p, obs)), stack(obs), stack(Goal(q=jnp.zeros(7))))
    hlo = jax.jit(jax.vmap(mpc.slow_step)).lower(*args).as_text()
    assert "func.func" in hlo and "while" in hlo  # the solver's loops are in the text
    for op in ("cholesky", "triangular_solve", "lapack", "custom_call"):
        assert op not in hlo, op

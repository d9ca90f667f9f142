"""A batched box-constrained iterative LQR (Gauss-Newton DDP) for finite-horizon control.

Problem, horizon N, state x (n,), input u (m,)::

    min_{u_0..u_{N-1}}  sum_{k=0}^{N-1} l(x_k, u_k) + l_f(x_N)
    s.t.  x_{k+1} = f(x_k, u_k),  x_0 given,  u_lo <= u_k <= u_hi

State bounds are the caller's business (as penalties inside ``l`` / ``l_f``).

One iteration (Li & Todorov 2004; control limits as in Tassa, Mansard & Todorov 2014):

1. Linearise the dynamics along the current trajectory, A_k = df/dx, B_k = df/du
   (forward-mode AD, batched over k); exact gradients and Hessians of the costs.
2. Backward pass (Gauss-Newton: no second derivatives of f, so Q_uu is positive definite
   whenever l_uu is)::

       Q_x = l_x + A^T V_x          Q_u = l_u + B^T V_x
       Q_xx = l_xx + A^T V_xx A     Q_uu = l_uu + B^T V_xx B + mu I    Q_ux = l_ux + B^T V_xx A
       k = argmin_{u_lo - u <= d <= u_hi - u} 1/2 d^T Q_uu d + Q_u^T d     (box QP)
       K = -(Q_uu)_ff^-1 (Q_ux)_f  on the free inputs, 0 on the clamped ones
       V_x = Q_x + K^T Q_uu k + K^T Q_u + Q_ux^T k
       V_xx = Q_xx + K^T Q_uu K + K^T Q_ux + Q_ux^T K

   The box QP is solved by the clipped Newton step and a fixed number of active-set
   (projected Newton) passes: clamp the inputs at a bound whose gradient pushes outwards,
   solve the Newton system on the free ones, project. A fixed count keeps the solver a
   static graph (vmap-friendly). With 0 passes (clip only, full feedback) the step was seen
   to ascend the QP when a velocity penalty binds; the passes make it a descent step.
3. Forward pass, in parallel over line-search step sizes alpha (vmapped)::

       u_k = clip(u_k + alpha k_k + K_k (x_hat_k - x_k), u_lo, u_hi)

   Keep the cheapest candidate if it lowers the cost, else keep the current plan.

Inputs therefore always satisfy the box exactly. A fixed iteration count (no while loop):
under ``vmap`` a data-dependent loop runs as long as the slowest arm anyway, and in MPC the
shifted warm start makes few iterations enough (a real-time-iteration scheme).

Why hand-written: no maintained JAX library fits. trajax (Google's JAX iLQR) is not on
PyPI (a git-only research package); optimistix solves unconstrained least squares with a
dense Jacobian (no input bounds, no Riccati structure: a 280 x 140 dense Gauss-Newton system
per iteration here); jaxopt is in maintenance mode (merged into optax, which has no
constrained or structured solver).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from maic_jax import small_linalg

Dynamics = Callable[[Array, Array], Array]  # (x (n,), u (m,)) -> x_next (n,)
StageCost = Callable[[Array, Array], Array]  # (x (n,), u (m,)) -> ()
FinalCost = Callable[[Array], Array]  # x (n,) -> ()


class Solution(NamedTuple):
    """Result of :func:`solve`.

    u: (N, m) inputs; x: (N+1, n) states; cost: () final cost; cost0: () cost of the
    (clipped) initial guess; n_accepted: () iterations whose step lowered the cost;
    decrease: () predicted decrease of the last backward pass (>= 0 up to rounding).
    """

    u: Float[Array, "N m"]
    x: Float[Array, "N1 n"]
    cost: Float[Array, ""]
    cost0: Float[Array, ""]
    n_accepted: Array
    decrease: Float[Array, ""]


def rollout(f: Dynamics, x0: Float[Array, " n"], u: Float[Array, "N m"]) -> Float[Array, "N1 n"]:
    """States x_0..x_N under inputs u from x0."""

    def body(x, uk):
        xn = f(x, uk)
        return xn, xn

    _, xs = jax.lax.scan(body, x0, u)
    return jnp.concatenate([x0[None], xs], axis=0)


def total_cost(cost: StageCost, lf: FinalCost, x: Array, u: Array) -> Array:
    """sum_k l(x_k, u_k) + l_f(x_N)."""
    return jnp.sum(jax.vmap(cost)(x[:-1], u)) + lf(x[-1])


def box_qp(
    h: Float[Array, "m m"],
    g: Float[Array, " m"],
    lo: Float[Array, " m"],
    hi: Float[Array, " m"],
    n_pass: int = 1,
) -> tuple[Float[Array, " m"], Bool[Array, " m"], Array]:
    """min 1/2 d^T h d + g^T d s.t. lo <= d <= hi (h positive definite): the clipped Newton
    step, then ``n_pass`` active-set passes (clamp the inputs at a bound whose gradient
    points outwards, Newton on the free ones with the clamped ones fixed, project).
    Returns (d, free mask of the last pass, lower Cholesky factor of h on that free set with
    the identity on the clamped set: the factor for the feedback gains)."""
    m = g.shape[0]
    eye = jnp.eye(m, dtype=h.dtype)

    def factor(free):
        both = free[:, None] & free[None, :]
        hm = jnp.where(both, h, 0.0) + jnp.where(free, 0.0, 1.0) * eye
        return small_linalg.cholesky(hm)

    free = jnp.ones((m,), bool)
    c = factor(free)
    d = jnp.clip(small_linalg.cho_solve(c, -g), lo, hi)
    for _ in range(n_pass):
        grad = g + h @ d
        free = ~(((d <= lo) & (grad > 0)) | ((d >= hi) & (grad < 0)))
        c = factor(free)
        rhs = jnp.where(free, -(g + h @ jnp.where(free, 0.0, d)), d)
        d = jnp.clip(small_linalg.cho_solve(c, rhs), lo, hi)
    return d, free, c


def _backward(cost, lf, x, u, u_lo, u_hi, linearize, mu, n_qp):
    n, m = x.shape[1], u.shape[1]
    a_mat, b_mat = jax.vmap(linearize)(x[:-1], u)
    lx = jax.vmap(jax.grad(cost, argnums=0))(x[:-1], u)
    lu = jax.vmap(jax.grad(cost, argnums=1))(x[:-1], u)
    hess = jax.vmap(jax.hessian(lambda xu: cost(xu[:n], xu[n:])))(jnp.concatenate([x[:-1], u], 1))
    lxx, luu, lux = hess[:, :n, :n], hess[:, n:, n:], hess[:, n:, :n]
    vx = jax.grad(lf)(x[-1])
    vxx = jax.hessian(lf)(x[-1])
    eye_m = jnp.eye(m, dtype=x.dtype)

    def step(carry, k_in):
        vx, vxx = carry
        a, b, lx, lu, lxx, luu, lux, uk, lo, hi = k_in
        qx = lx + a.T @ vx
        qu = lu + b.T @ vx
        qxx = lxx + a.T @ vxx @ a
        quu = luu + b.T @ vxx @ b + mu * eye_m
        qux = lux + b.T @ vxx @ a
        quu = 0.5 * (quu + quu.T)
        kff, free, chol = box_qp(quu, qu, lo - uk, hi - uk, n_qp)
        kfb = small_linalg.cho_solve(chol, jnp.where(free[:, None], -qux, 0.0))
        vx = qx + kfb.T @ quu @ kff + kfb.T @ qu + qux.T @ kff
        vxx = qxx + kfb.T @ quu @ kfb + kfb.T @ qux + qux.T @ kfb
        vxx = 0.5 * (vxx + vxx.T)
        dv = kff @ qu + 0.5 * kff @ quu @ kff  # predicted change (<= 0)
        return (vx, vxx), (kff, kfb, dv)

    lo = jnp.broadcast_to(u_lo, u.shape)
    hi = jnp.broadcast_to(u_hi, u.shape)
    _, (kff, kfb, dv) = jax.lax.scan(
        step, (vx, vxx), (a_mat, b_mat, lx, lu, lxx, luu, lux, u, lo, hi), reverse=True
    )
    return kff, kfb, -jnp.sum(dv)


def _forward(f, x, u, kff, kfb, alpha, u_lo, u_hi):
    def body(xh, k_in):
        xk, uk, kf, kb = k_in
        un = jnp.clip(uk + alpha * kf + kb @ (xh - xk), u_lo, u_hi)
        xn = f(xh, un)
        return xn, (xn, un)

    _, (xs, us) = jax.lax.scan(body, x[0], (x[:-1], u, kff, kfb))
    return jnp.concatenate([x[:1], xs], axis=0), us


def solve(
    f: Dynamics,
    cost: StageCost,
    lf: FinalCost,
    x0: Float[Array, " n"],
    u_init: Float[Array, "N m"],
    u_lo: Float[Array, " m"],
    u_hi: Float[Array, " m"],
    *,
    n_iter: int = 2,
    alphas: tuple[float, ...] = (1.0, 0.5, 0.25, 0.1),
    mu: float = 1e-8,
    n_qp: int = 1,
    linearize: Callable[[Array, Array], tuple[Array, Array]] | None = None,
) -> Solution:
    """Run ``n_iter`` box-constrained iLQR iterations from ``u_init`` (clipped to the box).

    ``f``, ``cost`` (the stage cost l), ``lf`` are pure JAX functions of one trajectory point;
    ``linearize(x, u) -> (A, B)`` defaults to forward-mode AD of ``f`` (pass a cheaper exact
    one if known). The whole solve is jit- and vmap-able (batch over x0, u_init, bounds or
    closed-over parameters).
    """
    linearize = jax.jacfwd(f, argnums=(0, 1)) if linearize is None else linearize
    dtype = x0.dtype
    u = jnp.clip(u_init, u_lo, u_hi)
    x = rollout(f, x0, u)
    cost0 = total_cost(cost, lf, x, u)
    alphas_arr = jnp.asarray(alphas, dtype)

    def iteration(carry, _):
        x, u, j, n_acc, _ = carry
        kff, kfb, decrease = _backward(cost, lf, x, u, u_lo, u_hi, linearize, mu, n_qp)
        xs, us = jax.vmap(lambda a: _forward(f, x, u, kff, kfb, a, u_lo, u_hi))(alphas_arr)
        costs = jax.vmap(lambda xa, ua: total_cost(cost, lf, xa, ua))(xs, us)
        costs = jnp.where(jnp.isfinite(costs), costs, jnp.inf)
        best = jnp.argmin(costs)
        better = costs[best] < j
        x = jnp.where(better, xs[best], x)
        u = jnp.where(better, us[best], u)
        j = jnp.where(better, costs[best], j)
        return (x, u, j, n_acc + better.astype(jnp.int32), decrease), None

    init = (x, u, cost0, jnp.zeros((), jnp.int32), jnp.zeros((), dtype))
    (x, u, j, n_acc, decrease), _ = jax.lax.scan(iteration, init, None, length=n_iter)
    return Solution(u=u, x=x, cost=j, cost0=cost0, n_accepted=n_acc, decrease=decrease)

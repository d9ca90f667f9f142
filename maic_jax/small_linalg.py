"""Cholesky factor and solve of small symmetric positive definite matrices, in plain jnp.

Used for the 7 x 7 matrices of the MPC (the joint-space mass matrix, the iLQR's control
Hessian). Under ``vmap`` every operation is elementwise over the batch. Why not
``jax.scipy.linalg.cho_factor`` / ``cho_solve``:

- On the CPU, jaxlib 0.10's LAPACK kernels (``potrf``, ``trsm``) split a batch over XLA's
  intra-op thread pool and block until the pieces are done. When the thunk executor runs as
  many independent batched LAPACK calls at once as the pool has threads, each one holds a
  thread and waits for pieces queued behind the others: a deadlock. On the 2-core machine a
  ``jit(vmap(mpc.slow_step))`` of 32 or more arms never returned (native stacks: both
  ``tf_XLAEigen`` threads in ``ParallelBatchMap`` -> ``BlockingCounter::Wait`` under
  ``lapack_dtrsm_ffi``).
- A factor of n = 7 is ~n^3/6 = 57 multiply-adds: at that size the library call buys no
  speed (one MPC plan on the CPU takes the same time either way, ``bench/mpc.py``).

Math (Cholesky-Crout, column j of the lower factor L with A = L L^T)::

    v   = A[:, j] - L L[j, :]^T          (columns >= j of L still zero: = L[:, :j] L[j, :j]^T)
    L[j, j] = sqrt(v[j]),   L[i, j] = v[i] / L[j, j]  (i > j),   L[i, j] = 0  (i < j)

and ``A x = b`` by forward substitution ``L y = b`` then back substitution ``L^T x = y``,
each row from the full product with the part not yet solved still zero. The loops are
``lax.fori_loop`` over one uniform body: unrolled at trace time they compiled the MPC's
plan 5 s slower on the CPU (14.0 s against 11.2 s, 64 arms 19.4 against 14.4 s) for a 5%
faster batched plan (9.6 s with jax.scipy). The full products do
twice the multiply-adds of the triangular ones: a few hundred for n = 7.
A matrix that is not positive definite gives NaN from the first failing column on, as
``jax.scipy.linalg.cho_factor`` does.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Float


def cholesky(a: Float[Array, "n n"]) -> Float[Array, "n n"]:
    """Lower Cholesky factor L of a symmetric positive definite ``a`` (only its lower
    triangle is read), ``a = L L^T``; zeros above the diagonal."""
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise ValueError(f"cholesky: expected a square matrix, got shape {a.shape}")
    rows = jnp.arange(a.shape[0])

    def column(j, chol):
        v = a[:, j] - chol @ chol[j]
        return chol.at[:, j].set(jnp.where(rows >= j, v / jnp.sqrt(v[j]), 0.0))

    return lax.fori_loop(0, a.shape[0], column, jnp.zeros_like(a))


def cho_solve(
    chol: Float[Array, "n n"], b: Float[Array, " n"] | Float[Array, "n k"]
) -> Float[Array, " n"] | Float[Array, "n k"]:
    """x with ``L L^T x = b`` for the lower factor ``chol`` = L of :func:`cholesky`;
    ``b`` a vector or a matrix of right-hand sides (columns)."""
    n = chol.shape[0]
    if chol.shape != (n, n) or b.shape[0] != n or b.ndim not in (1, 2):
        raise ValueError(f"cho_solve: factor {chol.shape} and right-hand side {b.shape}")

    def forward(i, y):  # L y = b, row i (rows > i of y still zero)
        return y.at[i].set((b[i] - chol[i] @ y) / chol[i, i])

    y = lax.fori_loop(0, n, forward, jnp.zeros_like(b))

    def backward(k, x):  # L^T x = y, row n-1-k (rows <= it of x still zero)
        i = n - 1 - k
        return x.at[i].set((y[i] - chol[:, i] @ x) / chol[i, i])

    return lax.fori_loop(0, n, backward, jnp.zeros_like(b))

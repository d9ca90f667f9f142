"""The benchmarks' own helpers (the benchmarks themselves run in bench/, not here)."""

import jax
import jax.numpy as jnp

from bench.common import kernels_per_run


def _scan_hlo(n: int) -> str:
    def body(x, _):
        # a sort is never fused with its neighbours: at least one kernel per iteration
        return jnp.sort(jnp.sin(x) * 1.5 + x[::-1]), None

    f = jax.jit(lambda x: jax.lax.scan(body, x, None, length=n)[0])
    return f.lower(jnp.arange(16.0)).compile().as_text()


def test_kernels_per_run_counts_a_loop_body_once_per_trip():
    a, b = kernels_per_run(_scan_hlo(7)), kernels_per_run(_scan_hlo(14))
    per_trip = (b - a) / 7
    assert per_trip >= 1 and per_trip == int(per_trip)
    assert a - 7 * per_trip >= 0  # what runs once, outside the loop

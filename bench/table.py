"""Wall time of the paper table: every available controller x 5 experiments x 80 s.

``quick`` runs the ``--quick`` protocol (goals held 5 s) instead of the full 80 s one.
Rollouts are built (traced, compiled) and run two at a time in background threads, the
image controllers first (:func:`maic_jax.experiments.run_table`); ``per_controller_s`` is
each controller's own tracing + compile + run time, so these add up to more than
``table_wall_s``.
"""

from __future__ import annotations

from bench.common import call_times
from maic_jax import cli, experiments
from maic_jax import controllers as registry
from maic_jax import scenarios as scen


def run(quick: bool = False) -> dict:
    present = registry.names()
    ctrls = [c for c in cli.TABLE_CONTROLLERS if c in present]
    calls = call_times(
        lambda: experiments.run_table(ctrls, list(scen.SCENARIOS), quick=quick), warm=0
    )
    table, wall = calls.carry, float(calls.seconds[0])
    return {
        "controllers": ",".join(ctrls),
        "protocol_s": 20.0 if quick else 80.0,
        "table_wall_s": wall,
        "per_controller_s": table.seconds,
        "workers": 2,
    }

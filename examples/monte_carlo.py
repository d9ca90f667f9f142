"""A disturbance Monte Carlo: one controller in many randomly drawn worlds, one batch.

What you learn: the library side of ``sweeps/monte_carlo.py``. Each trial draws its own
world from its own key (`maic_jax.sweep.draw_scenarios` with the ranges of
`maic_jax.sweep.MCRanges`): a payload (bottle and sloshing water), an elastic band, a push
per goal, joint reading noise, friction, link masses and armature. The draws come back as
a batched disturbance, a batched MJX model and the drawn values, and
`maic_jax.sweep.evaluate` runs every trial as one arm of a single batched rollout (the model
fields on the arm axis). Trial ``i`` is the same world for every controller, so two
controllers' tables compare trial by trial.

    python examples/monte_carlo.py                          # AIC, 16 worlds, first goal (5 s)
    python examples/monte_carlo.py --controller ic --n 64 --duration 20
    python examples/monte_carlo.py --n 4 --duration 0.1 --no-payload
"""

from __future__ import annotations

import argparse

import maic_jax  # noqa: F401  (sets the XLA CPU flag before jax starts)


def main(argv: list[str] | None = None) -> dict[str, float]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--controller", default="aic", help="any controller without images")
    ap.add_argument("--n", type=int, default=16, help="worlds drawn (trials)")
    ap.add_argument("--duration", type=float, default=5.0, help="seconds (quick protocol: 20)")
    ap.add_argument("--no-payload", action="store_true", help="no bottle (a lighter plant)")
    a = ap.parse_args(argv)

    import numpy as np

    from maic_jax import precision, sweep

    precision.configure()
    sc = sweep.MC_SCENARIO  # the paper's goals with the bottle, the band and pushes
    if a.no_payload:
        sc = sc._replace(bottle=None)
    # common_noise=False: every trial its own draws (a gain search shares one draw)
    problem = sweep.make_problem(
        a.controller, sc, quick=True, duration_s=a.duration, common_noise=False
    )
    ids = np.arange(a.n)
    dist, model, drawn = sweep.draw_scenarios(problem, ids, sweep.MCRanges())
    table = sweep.evaluate(problem, ids, dists=dist, model=model)

    ok = ~table["failed"]
    rmse = np.where(ok, table["goal_rmse_full"], np.nan)  # rad, per trial
    q = np.nanquantile(rmse, [0.05, 0.5, 0.95]) if ok.any() else [np.nan] * 3
    print(
        f"{problem.controller.name}, {a.n} worlds, {a.duration} s: {int(ok.sum())} ran "
        f"without failing; goal RMSE p05 {q[0]:.4f}, median {q[1]:.4f}, p95 {q[2]:.4f} rad"
    )
    # the worlds behind the largest errors, with what was drawn for them
    shown = ("push_force_mean", "band_k", "noise_std", "friction", "arm_mass_scale")
    print("worst trials: " + "  ".join(f"{k:>15}" for k in ("goal_rmse_full", *shown)))
    for i in np.argsort(-np.nan_to_num(rmse, nan=np.inf))[:3]:
        cells = [table["goal_rmse_full"][i]] + [drawn[k][i] for k in shown]
        failed = " (failed)" if table["failed"][i] else ""
        print(f"  trial {i:4d}: " + "  ".join(f"{v:15.4g}" for v in cells) + failed)
    return {"success_rate": float(ok.mean()), "median_rmse": float(q[1])}


if __name__ == "__main__":
    main()

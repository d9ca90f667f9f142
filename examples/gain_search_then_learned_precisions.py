"""Tune a controller in two stages: a Sobol gain search, then precisions learned online.

What you learn: the library side of ``sweeps/gain_search.py`` and
``sweeps/learn_precisions.py``.

1. A search space (`maic_jax.search_space.space_for`: the AIC's declared box of four
   variances, ``k_mu`` and ``k_a``, log-scaled), a few scrambled Sobol points in it, and
   one batched rollout of them all (`maic_jax.sweep.evaluate`: every point is one arm,
   only the searched fields carry the arm axis). The best trial that did not fail
   (`maic_jax.sweep.best_trial`) gives the tuned params.
2. `maic_jax.controllers.online_precision.online_precisions` wraps the controller so that
   its state also carries the log-precisions of its variances, which descend the free
   energy F every tick. Started from the tuned params, it runs on the experiments with
   `maic_jax.sweep.evaluate_experiments`, which also returns the learned variances.

The loss is the mean squared joint goal error over the protocol (rad^2). The learning rate
matters: from the default run's tuned point, rate 0.05/s lowers the loss, while at 0.2/s the
precisions grow until a joint leaves its range (the run reports it failed); a long run needs
a small rate or bounds on the variances (``online_precisions(..., bounds=...)``).

    python examples/gain_search_then_learned_precisions.py            # 8 points, 20 s
    python examples/gain_search_then_learned_precisions.py --n 32 --rate 0.02
    python examples/gain_search_then_learned_precisions.py --n 4 --duration 0.1
"""

from __future__ import annotations

import argparse

import maic_jax  # noqa: F401  (sets the XLA CPU flag before jax starts)


def main(argv: list[str] | None = None) -> dict[str, float]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--controller", default="aic", help="aic, uaic or maic-gp")
    ap.add_argument("--n", type=int, default=8, help="Sobol points")
    ap.add_argument("--rate", type=float, default=0.05, help="precision learning rate (1/s)")
    ap.add_argument("--duration", type=float, default=None, help="seconds (default: 20)")
    a = ap.parse_args(argv)

    import numpy as np

    from maic_jax import precision, sweep
    from maic_jax import search_space as ss
    from maic_jax.controllers.online_precision import online_precisions

    precision.configure()
    # the quick protocol: each of the four goals held 5 s (20 s), or cut to --duration
    problem = sweep.make_problem(a.controller, "vanilla", quick=True, duration_s=a.duration)
    base = problem.base_params  # the controller's defaults, validated
    space = ss.validate(ss.space_for(a.controller, base), base, a.controller)

    # 1. the gain search: n points of the unit cube mapped into the box, one arm each
    values = ss.from_unit(space, ss.points(space, "sobol", a.n, seed=0))  # (n, d)
    ids = np.arange(a.n)
    params = ss.to_params(space, base, values, broadcast=False)
    table = sweep.evaluate(problem, ids, params=params, batched_fields=[d.name for d in space])
    best = sweep.best_trial(table)  # raises if every trial failed
    tuned = ss.at(space, base, values[best])
    print(f"{int(table['failed'].sum())} of {a.n} trials failed; best trial {best}:")
    print("  " + ", ".join(f"{d.column}={v:.3g}" for d, v in zip(space, values[best], strict=True)))

    # 2. the same controller learning its precisions online, from the tuned params
    online = online_precisions(problem.controller, rate=a.rate)
    res = sweep.evaluate_experiments(
        online, {"tuned": tuned}, scenarios=("vanilla",), quick=True, duration_s=a.duration
    )
    learned = res["tuned"]["vanilla"]
    out = {"search_loss": float(table["loss"][best]), "online_loss": float(learned["loss"][0])}
    failed = " (failed: a joint left its range)" if learned["failed"][0] else ""
    print(
        f"loss: tuned {out['search_loss']:.4e} rad^2, tuned + online precisions "
        f"{out['online_loss']:.4e} rad^2 (rate {a.rate}/s){failed}"
    )
    for f in (k for k in learned if k.startswith("learned_")):
        v = np.asarray(learned[f][0])
        print(f"  {f[8:]}: {np.asarray(getattr(tuned, f[8:])).mean():.3g} -> {v.mean():.3g}")
    return out


if __name__ == "__main__":
    main()

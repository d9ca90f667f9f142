"""How far a controller drives each joint past its range, with and without limit rows.

The plant stops an arm whose joint leaves its range by ``plant.LIMIT_TOLERANCE`` (a reflex
stop, as the Franka's). A MuJoCo model with the arm's joint limits as constraint rows
instead pushes a joint back once it is past its range, so an arm pressed against a limit
can stay within the tolerance there and not fail. This script runs one arm of ``maic table``
(the same seeded disturbance and key) on both and prints, per plant, the largest excursion
past the range at any tick, its joint and time, and whether the arm failed::

    python scripts/joint_limit_excursion.py --controller mpc --scenarios constraint,noisy --quick
"""

from __future__ import annotations

import argparse
import dataclasses
import functools

import maic_jax  # noqa: F401  (XLA flags before jax initialises)
from maic_jax import precision


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", default="mpc")
    ap.add_argument("--scenarios", default="constraint,noisy")
    ap.add_argument("--quick", action="store_true", help="goals held 5 s, as maic table --quick")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    precision.configure()

    import jax
    import jax.numpy as jnp
    import numpy as np
    from mujoco import mjx

    from maic_jax import controllers, panda, rollout
    from maic_jax import scenarios as scen

    ctrl = controllers.get(args.controller)
    params = ctrl.default_params()
    for name in args.scenarios.split(","):
        sc = scen.get(name)
        sc = scen.quick(sc) if args.quick else sc
        plant = scen.build_plant(sc)
        limited_mj = scen.build_mj_model(sc)  # the arm's limits still constraint rows
        limited = dataclasses.replace(plant, mj_model=limited_mj, model=mjx.put_model(limited_mj))
        dtype = plant.model.opt.timestep.dtype
        # arm 0 of maic table: experiments.prepare_group's seeding
        k = jax.random.fold_in(jax.random.PRNGKey(args.seed), scen.SCENARIO_IDS[name])
        k_dist, k_arm = jax.random.split(k)
        draw = functools.partial(scen.sample_disturbance, sc, plant, dtype=dtype)
        dist = jax.vmap(draw)(jax.random.split(k_dist, 1))
        keys = jax.random.split(k_arm, 1)
        tm = rollout.timing(sc, plant.dt, block=ctrl.slow_every, log_every=1)
        goals = rollout.make_goals(sc, ctrl.senses, dtype)
        q0 = jnp.asarray(sc.start, dtype)
        for label, p in (("reflex stop (the plant)", plant), ("limit rows", limited)):
            res = rollout.make_runner(p, ctrl, tm)(params, dist, keys, p.model, goals, q0)
            q, t = np.asarray(res.logs["q"])[0], np.asarray(res.logs["t"])[0]
            past = np.maximum(q - panda.Q_MAX, panda.Q_MIN - q)
            j = int(past.max(0).argmax())
            i = int(past[:, j].argmax())
            failed = bool(np.asarray(res.flags["over_limit"])[0])
            print(
                f"{args.controller} {name} {label}: {past.max():.4f} rad past the range, "
                f"joint {j + 1}, t = {t[i]:.3f} s; failed: {failed}"
            )


if __name__ == "__main__":
    main()

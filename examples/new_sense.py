"""A new controller from the free energy: the AIC plus an end-effector sense.

What you learn: how a controller is built on `maic_jax.free_energy`. The AIC's generative
model (`maic_jax.controllers.aic.model`: the joint modalities q, dq and the prior
dynamics that pull the belief to the goal) gets one more `Modality`: the flange position
`ee` read by an external sensor, predicted from the belief by the exact forward
kinematics (`maic_jax.kinematics.flange_position`; MAIC-GP learns this map as a GP). The
belief and action laws are not written by hand: `belief_flow` and `action_flow` are
autodiff of the one scalar F, which here is::

    F = 1/2 P_q |q - mu|^2 + 1/2 P_dq |dq - mu'|^2 + 1/2 P_ee |ee - FK(mu)|^2
      + 1/2 P_mu |mu' + mu - q_goal|^2 + 1/2 P_mu' |mu'' + mu'|^2

The new controller is a `maic_jax.types.Controller` (pure functions), so
`maic_jax.rollout.make_runner` runs it like any registered one, batched over arms.

    python examples/new_sense.py                     # 4 goals x 5 s, 2 arms
    python examples/new_sense.py --var-ee 0.2        # trust the ee reading more
    python examples/new_sense.py --duration 0.1      # a smoke run: compile + 100 ticks
"""

from __future__ import annotations

import argparse
from typing import NamedTuple

import jax
import jax.numpy as jnp

from maic_jax import free_energy as fe
from maic_jax import kinematics, panda
from maic_jax.controllers import aic
from maic_jax.types import Controller


class Params(NamedTuple):
    base: aic.Params  # the AIC's variances, rates and Euler step
    var_ee: jax.Array  # Sigma_ee (m^2), variance of the end-effector reading
    k_ee: jax.Array  # rate of the end-effector term in the belief flow (1/s)


def model(p: Params):
    """The AIC's terms plus the ee modality; its reading moves with the action by J a."""
    modalities, priors = aic.model(p.base)
    fk = kinematics.flange_position
    ee = fe.Modality(
        "ee",
        g=lambda b: fk(b[0]),  # the predicted reading from the belief's order 0 (7,)
        var=p.var_ee,
        rate=p.k_ee,
        k_a=p.base.k_a,
        dx_da=lambda b, a: jax.jvp(fk, (b[0],), (a,))[1],  # J(mu) a, a linear map of a
    )
    return (*modalities, ee), priors


def step(p: Params, state: aic.State, obs, goal):
    """One 1 kHz tick: the belief flow, then the action flow at the new belief (Euler)."""
    modalities, priors = model(p)
    x = {"q": obs.q, "dq": obs.dq, "ee": obs.ee}
    b = tuple(state.mu)  # [mu, mu', mu''], each (7,)
    b_dot = fe.belief_flow(b, x, goal, modalities, priors)
    b = tuple(bi + p.base.dt * di for bi, di in zip(b, b_dot, strict=True))
    tau = state.tau + p.base.dt * fe.action_flow(b, x, state.tau, modalities)
    tau = jnp.clip(tau, -panda.TAU_MAX, panda.TAU_MAX)
    return aic.State(jnp.stack(b), tau, state.n_bad), tau


def make_controller(var_ee: float = 0.5, k_ee: float = 1.0) -> Controller:
    params = Params(aic.default_params(), jnp.asarray(var_ee), jnp.asarray(k_ee))
    return Controller(
        name="aic+fk-ee",
        default_params=lambda: params,
        init=lambda p, obs: aic.init(p.base, obs),  # mu = q, mu' = dq, mu'' = 0, tau = 0
        step=step,
        readout=lambda p, s, obs: {"mu_q": s.mu[0], "ee": kinematics.flange_position(s.mu[0])},
        senses=("ee",),  # the rollout then fills Obs.ee and Goal.ee
    )


def main(argv: list[str] | None = None) -> dict[str, float]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--var-ee", type=float, default=0.5, help="Sigma_ee (m^2)")
    ap.add_argument("--hold", type=float, default=5.0, help="seconds each goal is held")
    ap.add_argument("--duration", type=float, default=None, help="seconds (default: 4 holds)")
    ap.add_argument("--arms", type=int, default=2)
    a = ap.parse_args(argv)

    from maic_jax import metrics, precision, rollout, scenarios

    precision.configure()
    ctrl = make_controller(a.var_ee)
    sc = scenarios.get("vanilla", hold_s=a.hold, transient_s=a.hold / 2)
    plant = scenarios.build_plant(sc)
    dtype = plant.model.opt.timestep.dtype
    tm = rollout.timing(sc, plant.dt, a.duration)
    keys = jax.random.split(jax.random.PRNGKey(0), 2 * a.arms)  # disturbance, sensor noise
    dists = jax.vmap(lambda k: scenarios.sample_disturbance(sc, plant, k, dtype))(keys[: a.arms])
    goals = rollout.make_goals(sc, ctrl.senses, dtype)  # (4, 7) joint goals, (4, 3) their ee
    runner = rollout.make_runner(plant, ctrl, tm, log=False)
    params = jax.tree.map(lambda v: jnp.asarray(v, dtype), ctrl.default_params())
    q0 = jnp.asarray(sc.start, dtype)
    res = runner(params, dists, keys[a.arms :], rollout.model_arg(plant), goals, q0)
    m = metrics.aggregate(metrics.arm_metrics(res.acc, res.flags))
    print(
        f"{ctrl.name}: goal RMSE {m['goal_rmse_full']:.4f} rad, perception RMSE "
        f"{m['perception_rmse_full']:.4f} rad, |ee - FK(mu)| {m['ee_mean_full'] * 1e3:.2f} mm, "
        f"{m['n_failed']} of {a.arms} arms failed"
    )
    return m


if __name__ == "__main__":
    main()

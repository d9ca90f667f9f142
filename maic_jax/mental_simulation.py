"""Mental simulation with the MVAE (paper appendix "Mental simulation"): an imagined rollout.

With no sensory data the belief moves only under the goal terms of the free energy (the
paper's imagined latent update)::

    z' = - gamma grad_z [k_mu 1/2 P_mu |q_d - g_q(z)|^2 + k_v 1/2 sum_p Pi_d,p (x_vd - g_v(z))_p^2]

(the goal prior of :mod:`maic_jax.controllers.maic_vae` without mu', since there is no
velocity reading to infer it from, and the goal-image term; ``gamma`` the latent gain).
Integrating and decoding z gives the imagined joints g_q(z) and images g_v(z); their errors
against the goal are what the paper plots. The flow is :func:`maic_jax.free_energy.belief_flow`
of priors only (no modality), so it is again autodiff of one F.

    python -m maic_jax.mental_simulation       # docs/img/mental_strip.png, mental_joint_errors.png
"""

from __future__ import annotations

import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from maic_jax import free_energy as fe
from maic_jax.controllers import maic_vae as mv
from maic_jax.senses import mvae
from maic_jax.types import Goal


def imagined_priors(p: mv.Params) -> tuple[fe.Prior, ...]:
    """The goal terms of the imagined latent update as free-energy priors on the belief {"z"}."""
    g_q = lambda b: mvae.decode_joints(p.model, b["z"])  # noqa: E731
    priors = [fe.Prior("goal_q", lambda b, g: g.q - g_q(b), p.var_mu, p.k_mu)]
    if float(np.asarray(p.use_image)) > 0:
        priors.append(mv.image_terms(p)[1])
    return tuple(priors)


def imagine(
    params: mv.Params,
    goals: Goal,
    z0: Array,
    hold_s: float = 2.0,
    dt: float = 0.002,
    record_every: int = 10,
) -> dict:
    """Imagined rollout through ``goals`` (leading goal axis G), each held ``hold_s`` s.

    Returns numpy arrays: ``t`` (T,), ``mu_q`` (T, 7) = g_q(z), ``joint_err`` (T, 7) =
    g_q(z) - q_d, ``image_err`` (T,) = ||g_v(z) - x_vd||_F (NaN without goal images),
    ``frames`` (T, H, W) = g_v(z), ``goal`` (T,) index.
    """
    if hold_s <= 0 or dt <= 0 or record_every < 1:
        raise ValueError("hold_s and dt must be > 0 and record_every >= 1")
    n_goals = goals.q.shape[0]
    n_rec = int(round(hold_s / dt)) // record_every
    priors = imagined_priors(params)

    def tick(z, goal):
        flow = fe.belief_flow({"z": z}, {}, goal, (), priors, shift=None)
        return z + dt * params.latent_gain * flow["z"], None

    def record(z, goal):
        z, _ = jax.lax.scan(lambda z, _: tick(z, goal), z, None, length=record_every)
        img = mvae.decode_image(params.model, z)
        mu = mvae.decode_joints(params.model, z)
        err = (
            jnp.sqrt(jnp.sum((img - goal.image) ** 2))
            if goal.image is not None
            else jnp.asarray(jnp.nan, z.dtype)
        )
        return z, (mu, mu - goal.q, err, img)

    def segment(z, goal):
        return jax.lax.scan(lambda z, _: record(z, goal), z, None, length=n_rec)

    run = jax.jit(lambda z0, goals: jax.lax.scan(segment, z0, goals)[1])
    mu, jerr, ierr, frames = (np.asarray(a).reshape((-1,) + a.shape[2:]) for a in run(z0, goals))
    t = (np.arange(n_goals * n_rec) + 1) * record_every * dt
    return {
        "t": t,
        "mu_q": mu,
        "joint_err": jerr,
        "image_err": ierr,
        "frames": frames,
        "goal": np.repeat(np.arange(n_goals), n_rec),
    }


def save_figures(res: dict, out_dir: str | Path, n_frames: int = 8, prefix: str = "mental"):
    """A strip of decoded images and a plot of the imagined joint (and image) errors."""
    from maic_jax.plots import plt  # the file-only Agg backend

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    idx = np.linspace(0, len(res["t"]) - 1, n_frames).round().astype(int)
    fig, axes = plt.subplots(1, n_frames, figsize=(1.6 * n_frames, 2.0))
    for ax, i in zip(axes, idx, strict=True):
        ax.imshow(res["frames"][i], cmap="gray", vmin=0, vmax=1)
        ax.set_title(f"t={res['t'][i]:.1f}s g{res['goal'][i] + 1}", fontsize=8)
        ax.axis("off")
    fig.suptitle("imagined images g_v(z) (no sensors)", fontsize=9)
    fig.tight_layout()
    strip = out_dir / f"{prefix}_strip.png"
    fig.savefig(strip, dpi=120)
    plt.close(fig)

    has_img = np.all(np.isfinite(res["image_err"]))
    fig, axes = plt.subplots(1, 2 if has_img else 1, figsize=(10 if has_img else 6, 3.2))
    axes = np.atleast_1d(axes)
    for j in range(res["joint_err"].shape[1]):
        axes[0].plot(res["t"], res["joint_err"][:, j], lw=1, label=f"j{j + 1}")
    axes[0].set(
        xlabel="imagined time (s)", ylabel="g_q(z) - q_goal (rad)", title="imagined joint errors"
    )
    axes[0].legend(fontsize=7, ncol=4)
    if has_img:
        axes[1].plot(res["t"], res["image_err"], lw=1)
        axes[1].set(
            xlabel="imagined time (s)", ylabel="||g_v(z) - x_goal||_F", title="imagined image error"
        )
    fig.tight_layout()
    plot = out_dir / f"{prefix}_joint_errors.png"
    fig.savefig(plot, dpi=120)
    plt.close(fig)
    return strip, plot


def main() -> None:
    import maic_jax  # noqa: F401
    from maic_jax import panda, precision
    from maic_jax.senses import camera as camera_lib

    precision.configure()
    params = mv.default_params()
    dtype = precision.float_dtype()
    cam = camera_lib.make_camera(size=params.model.cfg.image_size)
    q_goals = jnp.asarray(panda.GOALS, dtype)
    goals = Goal(q=q_goals, image=jax.vmap(cam)(q_goals))
    z0 = mvae.encode(params.model, None, jnp.asarray(panda.HOME, dtype), dtype)
    res = imagine(params, goals, z0)
    out = Path(os.environ.get("MAIC_JAX_IMG", Path(__file__).resolve().parents[1] / "docs" / "img"))
    strip, plot = save_figures(res, out)
    final = np.abs(res["joint_err"][res["goal"] == 3][-1]).max()
    print(f"wrote {strip} and {plot}; final imagined joint error {final:.4f} rad")


if __name__ == "__main__":
    main()

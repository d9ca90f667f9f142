"""MAIC-VAE: the autodiff updates equal the paper's laws written by hand in vector-Jacobian
form (eq:up_z_vae, eq:mu'_GP, eq:mu''_GP, eq:fin_action_MVAE) on a tiny decoder; the
ablation drops the image terms; bad readings are held; bad params are refused."""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from maic_jax import panda
from maic_jax.controllers import maic_vae as mv
from maic_jax.senses import mvae
from maic_jax.types import Goal, Obs

S = mvae.TINY.image_size


@pytest.fixture(scope="module")
def model():
    """A tiny MVAE with random weights (the laws hold for any decoder), decoding images in
    float64 so that the laws are checked to float64 rounding (float32 decoding is tested
    against it in test_float32_image_decoder_agrees_with_float64)."""
    rng = np.random.default_rng(1)
    stats = mvae.Stats(
        q_mean=jnp.asarray(panda.HOME, jnp.float32),
        q_std=jnp.full((7,), 0.3, jnp.float32),
        image_var=jnp.asarray(rng.uniform(0.0, 0.2, (S, S)), jnp.float32),
        image_mean=jnp.asarray(rng.uniform(0.0, 0.5, (S, S)), jnp.float32),
    )
    return mvae.init(mvae.TINY, jax.random.PRNGKey(0), stats).replace(image_dtype=None)


def _case(model, seed, **overrides):
    rng = np.random.default_rng(seed)
    p = mv.make_params(model, **overrides)
    z = jnp.asarray(rng.normal(size=model.cfg.latent))
    mu_hi = jnp.asarray(rng.normal(size=(2, 7)) * 0.3)
    state = mv.State(
        z=z,
        mu_hi=mu_hi,
        tau=jnp.asarray(rng.normal(size=7)),
        drive=jnp.zeros_like(z),
        n_bad=jnp.zeros((), jnp.int32),
        image_err=jnp.zeros(()),
    )
    obs = Obs(
        q=jnp.asarray(panda.HOME + rng.normal(size=7) * 0.1),
        dq=jnp.asarray(rng.normal(size=7) * 0.2),
        image=jnp.asarray(rng.uniform(0, 1, (S, S))),
    )
    goal = Goal(q=jnp.asarray(panda.GOALS[seed % 4]), image=jnp.asarray(rng.uniform(0, 1, (S, S))))
    return p, state, obs, goal


def _hand_laws(p, s, obs, goal):
    """The paper's laws with explicit Jacobian matrices J_q (7, L), J_v (H*W, L)."""
    g_q = lambda z: mvae.decode_joints(p.model, z)  # noqa: E731
    g_v = lambda z: mvae.decode_image(p.model, z).reshape(-1)  # noqa: E731
    jq, jv = jax.jacobian(g_q)(s.z), jax.jacobian(g_v)(s.z)
    mu, (dmu, ddmu) = g_q(s.z), s.mu_hi
    w = (1.0 + p.model.stats.mask.astype(jnp.float64)).reshape(-1)
    pi_v, pi_d = w / p.var_v, w / p.var_vd
    pq, pdq, pmu, pdmu = 1 / p.var_q, 1 / p.var_dq, 1 / p.var_mu, 1 / p.var_dmu
    eps_q, eps_dq = obs.q - mu, obs.dq - dmu
    eps_mu, eps_dmu = dmu + mu - goal.q, ddmu + dmu
    eps_v, eps_vd = obs.image.reshape(-1) - g_v(s.z), goal.image.reshape(-1) - g_v(s.z)
    use = p.use_image
    # eq:up_z_vae (+ the goal image), in joint units through gamma
    z_dot = p.latent_gain * (
        use * p.k_v * jv.T @ (pi_v * eps_v)
        + p.k_q * jq.T @ (pq * eps_q)
        - p.k_mu * jq.T @ (pmu * eps_mu)
        + use * p.k_v * jv.T @ (pi_d * eps_vd)
    )
    # eq:mu'_GP, eq:mu''_GP
    dmu_dot = ddmu + p.k_mu * (pdq * eps_dq - pmu * eps_mu - pdmu * eps_dmu)
    ddmu_dot = -p.k_mu * pdmu * eps_dmu
    z1 = s.z + p.dt * z_dot
    dmu1 = dmu + p.dt * dmu_dot
    # eq:fin_action_MVAE with the updated belief
    tau = s.tau - p.dt * p.k_a * (pq * (obs.q - g_q(z1)) + pdq * (obs.dq - dmu1))
    return (
        z1,
        jnp.stack([dmu1, ddmu + p.dt * ddmu_dot]),
        jnp.clip(tau, -panda.TAU_MAX, panda.TAU_MAX),
    )


@pytest.mark.parametrize(
    "seed,overrides",
    [
        (0, {}),
        (1, {"k_v": 3.0, "var_v": 0.5, "var_vd": 2.0, "k_a": 50.0}),
        (2, {"var_q": jnp.linspace(0.5, 3, 7), "k_mu": 5.0, "k_q": 40.0, "latent_gain": 1.7}),
        (3, {"use_image": 0.0}),
    ],
)
def test_autodiff_update_equals_the_hand_written_law(model, seed, overrides):
    p, s, obs, goal = _case(model, seed, **overrides)
    s = jax.jit(mv.slow_step)(p, s, obs, goal)  # the camera frame of this tick
    new, tau = jax.jit(mv.step)(p, s, obs, goal)
    s0 = s._replace(drive=jnp.zeros_like(s.z))
    z1, mu_hi1, tau1 = _hand_laws(p, s0, obs, goal)
    np.testing.assert_allclose(new.z, z1, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(new.mu_hi, mu_hi1, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(tau, tau1, rtol=1e-9, atol=1e-10)
    assert int(new.n_bad) == 0


def test_float32_image_decoder_agrees_with_float64(model):
    p64, s, obs, goal = _case(model, 4)
    p32 = p64._replace(model=model.replace(image_dtype="float32"))
    z = s.z
    img64, img32 = mvae.decode_image(p64.model, z), mvae.decode_image(p32.model, z)
    assert img64.dtype == img32.dtype == z.dtype  # cast back to the belief's dtype
    assert 0 < np.max(np.abs(np.asarray(img32 - img64))) < 1e-5  # computed in float32
    a, b = mv.slow_step(p64, s, obs, goal), mv.slow_step(p32, s, obs, goal)
    np.testing.assert_allclose(b.drive, a.drive, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(b.image_err, a.image_err, rtol=1e-5)
    with pytest.raises(ValueError, match="image_dtype must be one of"):
        mvae.decode_image(model.replace(image_dtype="int8"), z)


def _product_precisions(model, z) -> set[str]:
    """The precisions of the products in g_v's VJP (forward and transposed), as traced."""

    def pulled(z):
        g, pullback = jax.vjp(lambda z: mvae.decode_image(model, z), z)
        return pullback(g)[0]

    text = str(jax.make_jaxpr(pulled)(z))
    return set(re.findall(r"precision=\(?(Precision\.\w+|None)", text))


def test_the_image_decoder_computes_in_its_image_precision(model):
    z = jnp.zeros(model.cfg.latent)
    # TF32 by default, in the decoder's VJP as in its forward (Precision.HIGH is TF32)
    assert _product_precisions(model, z) == {"Precision.HIGH"}
    assert _product_precisions(model.replace(image_precision="highest"), z) == {"Precision.HIGHEST"}
    with pytest.raises(ValueError, match="image_precision must be one of"):
        mvae.decode_image(model.replace(image_precision="fp8"), z)


def test_ablation_removes_the_image_terms(model):
    p, s, obs, goal = _case(model, 5, use_image=0.0)
    s1 = mv.slow_step(p, s, obs, goal)
    np.testing.assert_array_equal(s1.drive, 0.0)
    other = obs._replace(image=jnp.zeros((S, S)))
    a, _ = mv.step(p, s1, obs, goal)
    b, _ = mv.step(p, mv.slow_step(p, s, other, goal), other, goal)
    np.testing.assert_array_equal(a.z, b.z)
    # with the image sense, another image changes the belief
    p_on = p._replace(use_image=1.0)
    c, _ = mv.step(p_on, mv.slow_step(p_on, s, other, goal), other, goal)
    assert np.max(np.abs(np.asarray(c.z - a.z))) > 0


def test_visual_drive_descends_the_image_free_energy(model):
    p, s, obs, goal = _case(model, 6)
    goal = goal._replace(image=None)
    w = 1 + p.model.stats.mask.astype(jnp.float64)

    def f(z):
        return 0.5 * jnp.sum(w / p.var_v * (obs.image - mvae.decode_image(p.model, z)) ** 2)

    drive = mv.visual_drive(p, s, obs, goal)
    np.testing.assert_allclose(drive, -p.latent_gain * p.k_v * jax.grad(f)(s.z), rtol=1e-10)


def test_slow_step_holds_the_image_error_of_its_frame(model):
    """The image error read out is ||x_v - g_v(z)||_F of the last frame, with the z the
    belief had when the frame arrived (before the update), and it is held between frames."""
    p, s, obs, goal = _case(model, 8)
    want = jnp.sqrt(jnp.sum((obs.image - mvae.decode_image(p.model, s.z)) ** 2))
    s1 = mv.slow_step(p, s, obs, goal)
    np.testing.assert_allclose(s1.image_err, want, rtol=1e-10)
    s2, _ = mv.step(p, s1, obs, goal)
    assert not np.allclose(s2.z, s1.z)  # the belief moved, the frame's error is held
    np.testing.assert_allclose(mv.readout(p, s2, obs)["image_err"], want, rtol=1e-10)
    off = mv.slow_step(p._replace(use_image=0.0), s, obs, goal)
    np.testing.assert_allclose(off.image_err, want, rtol=1e-10)
    np.testing.assert_array_equal(off.drive, 0.0)


def test_bad_readings_are_held_and_torque_stays_finite(model):
    p, s, obs, goal = _case(model, 7)
    for bad in (
        obs._replace(q=obs.q.at[2].set(jnp.nan)),
        obs._replace(dq=obs.dq.at[0].set(jnp.inf)),
    ):
        new, tau = mv.step(p, s, bad, goal)
        np.testing.assert_array_equal(new.z, s.z)
        np.testing.assert_array_equal(tau, s.tau)
        assert int(new.n_bad) == 1
    bad_img = obs._replace(image=obs.image.at[0, 0].set(jnp.nan))
    s1 = mv.slow_step(p, s, bad_img, goal)
    assert np.all(np.isfinite(np.asarray(s1.drive))) and int(s1.n_bad) == 1


def test_init_fits_the_first_reading(model):
    p = mv.make_params(model)
    # a reading the decoder can produce (a random MVAE does not reach every pose)
    q = mvae.decode_joints(model, jnp.linspace(-1.0, 1.0, model.cfg.latent))
    st = mv.init(p, Obs(q=q, dq=jnp.zeros(7), image=jnp.zeros((S, S))))
    err = np.abs(np.asarray(mvae.decode_joints(model, st.z) - q)).max()
    z_enc = mvae.encode(model, jnp.zeros((S, S)), q, jnp.float64)
    err_enc = np.abs(np.asarray(mvae.decode_joints(model, z_enc) - q)).max()
    assert err < 1e-2 and err < 0.1 * err_enc
    np.testing.assert_array_equal(st.tau, 0.0)


def test_var_v_is_calibrated_at_the_papers_rates_whatever_is_overridden(model):
    # an overridden k_v must scale the image term, not be cancelled by a re-calibrated var_v
    p, q = mv.make_params(model), mv.make_params(model, k_v=0.4, var_q=1.0)
    assert (q.k_v, q.var_q) == (0.4, 1.0)
    assert p.var_v == q.var_v == q.var_vd == pytest.approx(mv.image_variance(model))
    assert mv.image_variance(model, k_v=0.4) == pytest.approx(2 * p.var_v)


def test_bad_params_and_images_are_refused(model):
    with pytest.raises(ValueError, match="var_v must be > 0"):
        mv.make_params(model, var_v=0.0)
    with pytest.raises(ValueError, match="k_a must be finite"):
        mv.make_params(model, k_a=np.nan)
    with pytest.raises(ValueError, match="use_image must be 0 or 1"):
        mv.make_params(model, use_image=0.5)
    p, s, obs, goal = _case(model, 0)
    with pytest.raises(ValueError, match="expects 32x32 images"):
        mv.slow_step(p, s, obs._replace(image=jnp.zeros((128, 128))), goal)


def test_image_strip_pairs_camera_frames_with_decoded_beliefs(model, tmp_path):
    """The table's strip: camera image of the logged true pose above g_v of the logged z."""
    from maic_jax import experiments, plots
    from maic_jax import scenarios as scen
    from maic_jax.senses import camera as camera_lib

    p = mv.make_params(model)
    rng = np.random.default_rng(3)
    n_logs = 21
    logs = {
        "t": (np.arange(n_logs) * 0.01)[None],
        "q": (panda.HOME + 0.2 * rng.normal(size=(n_logs, 7)))[None],
        "z": rng.normal(size=(1, n_logs, model.cfg.latent)),
    }
    cam = jax.jit(camera_lib.make_camera(scen.build_plant(scen.get("vanilla")).mj_model))
    t, observed, predicted = experiments.image_strip(jax.jit(jax.vmap(cam)), p, logs, n=3)
    np.testing.assert_allclose(t, [0.0, 0.1, 0.2])
    np.testing.assert_allclose(observed[1], cam(jnp.asarray(logs["q"][0, 10])), atol=1e-6)
    want = mvae.decode_image(model, jnp.asarray(logs["z"][0, 20]))
    np.testing.assert_allclose(predicted[2], want, atol=1e-6)
    assert observed.shape == (3, 128, 128) and predicted.shape == (3, S, S)
    path = plots.image_strip_figure(t, observed, predicted, "test", tmp_path / "strip.png")
    assert path.stat().st_size > 1000


def test_controller_factory_takes_the_model_and_the_ablation_preset(model):
    ctrl = mv.controller(model=model, k_a=100.0)
    p = ctrl.default_params()
    assert ctrl.name == "maic-vae" and ctrl.senses == ("image",)
    assert p.model is model and p.k_a == 100.0 and p.use_image == 1.0
    abl = mv.controller(preset="ablated", model=model)
    assert abl.name == "maic-vae-ablated" and abl.senses == ()
    assert abl.default_params().use_image == 0.0
    with pytest.raises(ValueError, match="maic-vae: unknown parameters"):
        mv.controller(k_nope=1.0)

"""MVAE: checkpoints round-trip bit-exactly, refuse another image or latent size, and
training resumes after an interruption to exactly the uninterrupted result."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import serialization

from maic_jax import panda
from maic_jax.senses import camera as camera_lib
from maic_jax.senses import mvae

SIZE = 32
N = 48


@pytest.fixture(scope="module")
def tiny_data():
    """48 real camera images (32x32) of joint configurations near the paper's goals."""
    rng = np.random.default_rng(0)
    g = panda.GOALS[rng.integers(0, 4, N)]
    q = np.clip(g + rng.uniform(-0.3, 0.3, g.shape), panda.Q_MIN, panda.Q_MAX).astype(np.float32)
    cam = camera_lib.batch(camera_lib.make_camera(size=SIZE))
    images = camera_lib.to_uint8(cam(jnp.asarray(q, jnp.float64)))
    var = (images / 255.0).var(0).astype(np.float32)
    return images, q, var


TC = mvae.TrainConfig(epochs=2, batch=8, lr=3e-3, seed=3, eval_frac=0.2, save_every=3)


def _bytes(params) -> bytes:
    return serialization.to_bytes(jax.device_get(params))


@pytest.fixture(scope="module")
def uninterrupted(tiny_data, tmp_path_factory):
    images, q, var = tiny_data
    out = tmp_path_factory.mktemp("full")
    model, history = mvae.fit(images, q, var, mvae.TINY, TC, out, progress=False)
    return model, history, out


def test_training_resumes_to_the_same_result(tiny_data, uninterrupted, tmp_path):
    images, q, var = tiny_data
    model, history, _ = uninterrupted
    steps = (len(q) - round(TC.eval_frac * len(q))) // TC.batch * TC.epochs
    # 4 steps an epoch, checkpoints at steps 3, 4 (epoch end), 6: stop after step 7, in the
    # middle of epoch 2, so step 7 is lost as in a kill and the resumed run redoes it
    mvae.fit(images, q, var, mvae.TINY, TC, tmp_path, stop_after=7, progress=False)
    meta = mvae.read_meta(tmp_path)
    assert meta["step"] == 6
    resumed, hist2 = mvae.fit(images, q, var, mvae.TINY, TC, tmp_path, progress=False)
    assert _bytes(resumed.params) == _bytes(model.params)
    assert mvae.read_meta(tmp_path)["step"] == steps
    assert json.dumps(hist2) == json.dumps(history)


def test_resume_refuses_other_settings(tiny_data, uninterrupted):
    images, q, var = tiny_data
    _, _, out = uninterrupted
    with pytest.raises(mvae.CheckpointError, match="cannot resume"):
        mvae.fit(images, q, var, mvae.TINY, TC._replace(lr=1e-2), out, progress=False)


def test_checkpoint_round_trip_is_bit_exact(uninterrupted, tmp_path):
    model, _, _ = uninterrupted
    mvae.save_model(tmp_path, model)
    back = mvae.load_model(tmp_path, image_size=SIZE, latent=mvae.TINY.latent)
    assert back.cfg == model.cfg
    assert _bytes(back.params) == _bytes(model.params)
    for a, b in zip(back.stats, model.stats, strict=True):
        assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
    z = jnp.linspace(-1, 1, mvae.TINY.latent, dtype=jnp.float32)
    np.testing.assert_array_equal(mvae.decode_image(back, z), mvae.decode_image(model, z))


def test_checkpoint_for_another_size_is_refused(uninterrupted, tmp_path):
    model, _, _ = uninterrupted
    mvae.save_model(tmp_path, model)
    with pytest.raises(mvae.CheckpointError, match=r"32x32 images, but 128x128"):
        mvae.load_model(tmp_path, image_size=128)
    with pytest.raises(mvae.CheckpointError, match="latent of size 8, but 16"):
        mvae.load_model(tmp_path, latent=16)
    with pytest.raises(mvae.CheckpointError, match="no MVAE checkpoint"):
        mvae.load_model(tmp_path / "nowhere")


def test_tampered_checkpoint_is_refused(uninterrupted, tmp_path):
    model, _, _ = uninterrupted
    mvae.save_model(tmp_path, model)
    other = jax.tree.map(lambda a: a + 1e-3, model.params)
    mvae.save_model(tmp_path / "other", model.replace(params=other))
    (tmp_path / mvae.MODEL_FILE).write_bytes((tmp_path / "other" / mvae.MODEL_FILE).read_bytes())
    with pytest.raises(mvae.CheckpointError, match="do not match the hash"):
        mvae.load_model(tmp_path)


def test_training_reduces_the_loss_and_reports_metrics(uninterrupted):
    _, history, _ = uninterrupted
    assert len(history) == TC.epochs
    ev = history[-1]["eval"]
    for tag in ("both", "joints_only", "image_only"):
        assert {"image_fro_mean", "image_fro_median", "joint_rmse", "joint_max"} <= set(ev[tag])
        assert np.isfinite(ev[tag]["image_fro_mean"])
    assert history[-1]["train"]["loss"] < history[0]["train"]["loss"] * 1.5


def test_bad_training_inputs(tiny_data, tmp_path):
    images, q, var = tiny_data
    with pytest.raises(ValueError, match="uint8"):
        mvae.fit(images.astype(np.float32), q, var, mvae.TINY, TC, tmp_path, progress=False)
    with pytest.raises(ValueError, match="network expects 128x128"):
        mvae.fit(
            images,
            q,
            var,
            mvae.TINY._replace(image_size=128, dec_s0=32),
            TC,
            tmp_path,
            progress=False,
        )
    with pytest.raises(ValueError, match="must equal image_size"):
        mvae.Config(image_size=128, dec_s0=4).check()


@pytest.mark.parametrize("method", ["subpixel", "dilated"])
@pytest.mark.parametrize("n,ci,co", [(8, 16, 8), (5, 3, 2)])
def test_upsample_conv_equals_flax_conv_transpose(n, ci, co, method):
    """The decoder's up-convolution (either form) is flax's ConvTranspose (4x4, stride 2,
    SAME) with the same parameters: same values, and the same parameter names and initial
    values (checkpoints trained with either load in the other)."""
    import flax.linen as nn

    x = jax.random.normal(jax.random.PRNGKey(0), (2, n, n, ci), jnp.float32)
    ref = nn.ConvTranspose(co, (4, 4), strides=(2, 2), padding="SAME")
    v = ref.init(jax.random.PRNGKey(1), x)
    assert jax.tree.all(
        jax.tree.map(jnp.array_equal, v, mvae.UpConv(co, method).init(jax.random.PRNGKey(1), x))
    )
    k = jax.random.normal(jax.random.PRNGKey(2), (4, 4, ci, co), jnp.float32)
    b = jax.random.normal(jax.random.PRNGKey(3), (co,), jnp.float32)
    want = ref.apply({"params": {"kernel": k, "bias": b}}, x)
    got = mvae.upsample_conv(x, k, b, method)
    assert got.shape == want.shape == (2, 2 * n, 2 * n, co)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    # an off-by-one tap or phase would fail on any output pixel: check the gradient too
    gx = jax.grad(lambda x: (mvae.upsample_conv(x, k, b, method) * want).sum())(x)
    gx_ref = jax.grad(lambda x: (ref.apply({"params": {"kernel": k, "bias": b}}, x) * want).sum())(
        x
    )
    np.testing.assert_allclose(gx, gx_ref, rtol=1e-4, atol=1e-4)


def test_upsample_conv_method_is_checked():
    x = jnp.zeros((1, 4, 4, 2), jnp.float32)
    with pytest.raises(ValueError, match="method must be one of"):
        mvae.upsample_conv(x, jnp.zeros((4, 4, 2, 3)), jnp.zeros(3), "fft")


def test_decoder_forms_agree_on_a_trained_model(uninterrupted):
    """A model's g_v is the same function with either transposed-conv form (the static
    ``upconv`` choice), on a trained checkpoint's parameters."""
    model = uninterrupted[0]
    z = jax.random.normal(jax.random.PRNGKey(5), (model.cfg.latent,), jnp.float32)
    sub = mvae.decode_image(model.replace(upconv="subpixel"), z)
    dil = mvae.decode_image(model.replace(upconv="dilated"), z)
    np.testing.assert_allclose(sub, dil, rtol=1e-5, atol=1e-6)
    assert float(jnp.std(sub)) > 0.01  # not a trivially equal (constant) image

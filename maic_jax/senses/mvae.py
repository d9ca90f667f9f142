"""The multimodal VAE (paper section "MAIC-VAE", appendix "Multimodal VAE training") in flax.

Two encoders into one shared latent z (sum fusion, as the authors), two decoders::

    h = m_v E_v(x_v) + m_q E_q(x_q)          (m_v, m_q in {0, 1}: a missing sense adds 0)
    [z_mean, z_logvar] = W h + b,   z = z_mean + exp(z_logvar / 2) eps,   eps ~ N(0, I)
    g_v(z): Dense -> (s0, s0, C) -> transposed convs (stride 2) -> sigmoid
    g_q(z): MLP -> 7 joint angles (rad), de-normalised by the data's mean and std

Loss, the paper's MVAE loss plus a KL term (the authors' code had none; ``beta = 0`` is
theirs)::

    L = mean_p (1 + Pi_p) (g_v(z) - x_v)_p^2  +  w_q mean_j (g_q(z) - x_q)_j^2
        + beta mean_l KL(N(z_mean, diag exp(z_logvar)) || N(0, I))_l

The precision mask. The paper writes ``MSE((1 + Pi) g_v(z), x_v)`` with Pi "computed by the
variance of all images and highlighting the pixels with more information". Read literally
(Pi = 1 / variance) it would be infinite on the always-black background, which carries no
information, and it would scale the prediction rather than weight the error. We take the
reading that matches the words: Pi is the per-pixel variance of the training images scaled
to [0, 1] (``mask = var / max(var)``, large where the arm moves), used as a per-pixel weight
of the squared error. The controller's visual precision uses the same variance image.

Modality dropout during training (each sample drops the image or the joints with
probability ``drop / 2`` each) keeps the encoder usable with one sense, which the ablated
controller's initial belief needs (encode from joints only).

Everything numeric is a pure function of ``(MVAE, variables)``: :class:`Model` bundles the
static :class:`Config`, the flax ``params`` and the data statistics; ``decode_image``,
``decode_joints`` and ``encode`` are what the controller differentiates through.

One module for one learned sense: the network, its checkpoint format and its training loop
all read and write the same :class:`Config`, :class:`Stats` and :class:`Model`, and a
checkpoint is only valid for the loss and data fingerprint it was trained with.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization, struct
from jaxtyping import Array, Float
from tqdm.auto import tqdm

from maic_jax import panda
from maic_jax.files import write_bytes_atomic


class Config(NamedTuple):
    """Static architecture. ``image_size`` must be ``s0 * 2**len(dec_channels)``."""

    image_size: int = 128
    latent: int = 32
    enc_channels: tuple[int, ...] = (16, 32, 64, 64)
    dec_channels: tuple[int, ...] = (64, 32, 16, 8)
    dec_s0: int = 8
    hidden: int = 256

    def check(self) -> Config:
        """Check that the decoder and encoder sizes fit ``image_size``.

        Returns:
            ``self``.

        Raises:
            ValueError: sizes that do not fit, or a latent or hidden size < 1.
        """
        n_up = len(self.dec_channels)
        if self.dec_s0 * 2**n_up != self.image_size:
            raise ValueError(
                f"decoder start size {self.dec_s0} x 2^{n_up} must equal image_size "
                f"{self.image_size}"
            )
        if self.latent < 1 or self.hidden < 1:
            raise ValueError(f"latent and hidden must be >= 1, got {self.latent}, {self.hidden}")
        if self.image_size % 2 ** len(self.enc_channels):
            raise ValueError("image_size must be divisible by 2^len(enc_channels)")
        return self

    def to_json(self) -> dict:
        """The config as a JSON-able dict (tuples as lists).

        Returns:
            The dict.
        """
        d = self._asdict()
        d["enc_channels"] = list(self.enc_channels)
        d["dec_channels"] = list(self.dec_channels)
        return d

    @classmethod
    def from_json(cls, d: dict) -> Config:
        """The config of a :meth:`to_json` dict, checked.

        Args:
            d: the dict.

        Returns:
            The Config.

        Raises:
            ValueError: see :meth:`check`.
        """
        d = dict(d)
        d["enc_channels"] = tuple(d["enc_channels"])
        d["dec_channels"] = tuple(d["dec_channels"])
        return cls(**d).check()


#: Small networks for tests and quick CPU runs (32x32 images).
TINY = Config(
    image_size=32, latent=8, enc_channels=(8, 16), dec_channels=(16, 8), dec_s0=8, hidden=32
)


class ImageEncoder(nn.Module):
    cfg: Config

    @nn.compact
    def __call__(self, x: Float[Array, "B H W"]) -> Float[Array, "B D"]:
        h = x[..., None]
        for c in self.cfg.enc_channels:
            h = nn.relu(nn.Conv(c, (4, 4), strides=(2, 2), padding="SAME")(h))
        h = h.reshape(h.shape[0], -1)
        return nn.Dense(self.cfg.hidden)(h)


class JointEncoder(nn.Module):
    cfg: Config

    @nn.compact
    def __call__(self, q: Float[Array, "B 7"]) -> Float[Array, "B D"]:
        h = nn.relu(nn.Dense(self.cfg.hidden)(q))
        return nn.Dense(self.cfg.hidden)(h)


#: Per output phase ``a`` of a 4-tap, stride-2 transposed conv: (first kernel tap, input
#: padding); the phase uses taps ``a`` and ``a + 2``. Per axis,
#: ``y[2i] = K[0] x[i-1] + K[2] x[i]`` and ``y[2i+1] = K[1] x[i] + K[3] x[i+1]``.
_PHASES = ((0, (1, 0)), (1, (0, 1)))


#: How :func:`upsample_conv` computes the transposed conv: ``"subpixel"`` (four 2x2 convs),
#: ``"dilated"`` (``lax.conv_transpose``, as flax's ConvTranspose) or ``"auto"``: sub-pixel
#: on a CPU, dilated on other backends. On the H100 the visual update took 0.53 ms with the
#: dilated form and 0.86 ms with the sub-pixel one in the same run: the four small convs
#: and the interleave cost more kernel launches than they save; on the 2-core CPU the
#: sub-pixel form is the faster (``bench/results/vae-gpu.json``, ``vae-cpu.json``).
UPCONV_METHODS = ("auto", "subpixel", "dilated")
IMAGE_DTYPES = ("float32", "float64", None)  # Model.image_dtype; None: follow z
#: Model.image_precision: the products of g_v (and of its VJP) on an NVIDIA card:
#: ``"tensorfloat32"``, their float32 inputs rounded to TF32 (10-bit mantissa) with float32
#: sums, or ``"highest"``, full float32; None: JAX's default in force (the precision policy's,
#: :mod:`maic_jax.precision`). A CPU computes every float32 product in full whatever is asked.
IMAGE_PRECISIONS = ("tensorfloat32", "highest", None)
DEFAULT_IMAGE_PRECISION = "tensorfloat32"


def upsample_conv(
    x: Float[Array, "B n n Ci"],
    kernel: Float[Array, "4 4 Ci Co"],
    bias: Float[Array, " Co"],
    method: str = "subpixel",
) -> Float[Array, "B 2n 2n Co"]:
    """``flax.linen.ConvTranspose(Co, (4, 4), strides=(2, 2), padding="SAME")`` computed as
    four stride-1 2x2 convolutions at the input resolution, one per output phase (a, b),
    interleaved (the sub-pixel form; ``method="dilated"``: ``lax.conv_transpose``, flax's
    own lowering, ``"auto"``: see :data:`UPCONV_METHODS`).

    The transposed conv is a conv over the input dilated by 2 (``lhs_dilation``): per output
    axis, ``y[2i + a]`` sums two kernel taps against two neighbouring inputs (``_PHASES``).
    Computed per phase as a plain 2x2 convolution, the same sums (equal to the flax layer:
    ``tests/test_mvae.py``) skip the products with the dilation's zeros (a quarter of the
    multiply-adds) and run on XLA:CPU's convolution fast path, which a dilated input does
    not (on the 2-core CPU the visual update takes 4.66 ms in this form against 5.16 ms
    dilated, ``bench/results/vae-cpu.json``). A single 3x3 convolution with 4 Co outputs
    (one op instead of four) is about 2x slower in the same update.

    Args:
        x: (B, n, n, Ci) input.
        kernel: (4, 4, Ci, Co) the transposed conv's kernel.
        bias: (Co,) bias.
        method: one of :data:`UPCONV_METHODS`.

    Returns:
        (B, 2n, 2n, Co) the upsampled output.

    Raises:
        ValueError: an unknown method.
    """
    if method not in UPCONV_METHODS:
        raise ValueError(f"upsample_conv: method must be one of {UPCONV_METHODS}, got {method!r}")
    if method == "auto":
        method = "subpixel" if jax.default_backend() == "cpu" else "dilated"
    if method == "dilated":
        dn = ("NHWC", "HWIO", "NHWC")
        return jax.lax.conv_transpose(x, kernel, (2, 2), "SAME", dimension_numbers=dn) + bias
    rows = []
    for ta, pa in _PHASES:
        cols = []
        for tb, pb in _PHASES:
            k = kernel[ta::2, tb::2]  # (2, 2, Ci, Co): taps (ta, ta + 2) x (tb, tb + 2)
            cols.append(
                jax.lax.conv_general_dilated(
                    x, k, (1, 1), (pa, pb), dimension_numbers=("NHWC", "HWIO", "NHWC")
                )
            )
        rows.append(jnp.stack(cols, axis=3))  # (B, i, j, b, Co)
    y = jnp.stack(rows, axis=2)  # (B, i, a, j, b, Co)
    b, n = x.shape[0], x.shape[1]
    return y.reshape(b, 2 * n, 2 * n, kernel.shape[-1]) + bias


class UpConv(nn.Module):
    """A 4x4, stride-2, "SAME" transposed conv with the parameters of ``nn.ConvTranspose``
    (same names, shapes and initialisers, so checkpoints of either load in both), computed
    by :func:`upsample_conv` (``method``: :data:`UPCONV_METHODS`)."""

    features: int
    method: str = "auto"

    @nn.compact
    def __call__(self, x: Float[Array, "B n n Ci"]) -> Float[Array, "B 2n 2n Co"]:
        shape = (4, 4, x.shape[-1], self.features)
        # flax's default param dtype (float32 also under x64), as nn.ConvTranspose
        kernel = self.param("kernel", nn.initializers.lecun_normal(), shape, jnp.float32)
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
        return upsample_conv(x, kernel.astype(x.dtype), bias.astype(x.dtype), self.method)


class ImageDecoder(nn.Module):
    """g_v(z): Dense -> (s0, s0, C0) -> [ConvTranspose 4x4 s2, relu]* -> Conv 3x3 -> sigmoid.

    The transposed convs are :class:`UpConv` (named as flax names ``nn.ConvTranspose``)."""

    cfg: Config
    upconv: str = "auto"

    @nn.compact
    def __call__(
        self, z: Float[Array, "B L"], offset: Float[Array, "H W"]
    ) -> Float[Array, "B H W"]:
        c = self.cfg
        h = nn.relu(nn.Dense(c.dec_s0 * c.dec_s0 * c.dec_channels[0])(z))
        h = h.reshape(z.shape[0], c.dec_s0, c.dec_s0, c.dec_channels[0])
        for i, ch in enumerate(c.dec_channels):
            h = nn.relu(UpConv(ch, self.upconv, name=f"ConvTranspose_{i}")(h))
        h = nn.Conv(1, (3, 3), padding="SAME")(h)
        return nn.sigmoid(h[..., 0] + offset)


class JointDecoder(nn.Module):
    """g_q(z) in normalised units (de-normalised by :class:`Model`)."""

    cfg: Config

    @nn.compact
    def __call__(self, z: Float[Array, "B L"]) -> Float[Array, "B 7"]:
        h = nn.relu(nn.Dense(self.cfg.hidden)(z))
        h = nn.relu(nn.Dense(self.cfg.hidden)(h))
        return nn.Dense(panda.N_JOINTS)(h)


class MVAE(nn.Module):
    """The network: image and joint encoders into one latent (sum fusion), image and joint decoders.

    Attributes:
        cfg: the architecture.
        upconv: how the image decoder's transposed convs run (:data:`UPCONV_METHODS`).
    """

    cfg: Config
    upconv: str = "auto"  # how the image decoder's transposed convs run (UPCONV_METHODS)

    def setup(self):
        """The two encoders, the latent head and the two decoders."""
        self.enc_v = ImageEncoder(self.cfg)
        self.enc_q = JointEncoder(self.cfg)
        self.head = nn.Dense(2 * self.cfg.latent)
        self.dec_v = ImageDecoder(self.cfg, self.upconv)
        self.dec_q = JointDecoder(self.cfg)

    def encode(self, x_v, x_q_norm, m_v, m_q):
        """Sum fusion; m_v, m_q (B,) in {0, 1} say which senses are present.

        Args:
            x_v: (B, H, W) images in [0, 1].
            x_q_norm: (B, 7) normalised joint angles.
            m_v: (B,) 1 where the image is present, else 0.
            m_q: (B,) 1 where the joints are present, else 0.

        Returns:
            ``(z_mean, z_logvar)``, each (B, L).
        """
        h = m_v[:, None] * self.enc_v(x_v) + m_q[:, None] * self.enc_q(x_q_norm)
        out = self.head(nn.relu(h))
        return out[:, : self.cfg.latent], out[:, self.cfg.latent :]

    def decode_image(self, z, offset):
        """g_v(z) for a batch of latents.

        Args:
            z: (B, L) latents.
            offset: (H, W) logit of the mean image, added before the sigmoid.

        Returns:
            (B, H, W) images in [0, 1].
        """
        return self.dec_v(z, offset)

    def decode_joints(self, z):
        """g_q(z) for a batch of latents, in normalised units.

        Args:
            z: (B, L) latents.

        Returns:
            (B, 7) normalised joint angles.
        """
        return self.dec_q(z)

    def __call__(self, x_v, x_q_norm, m_v, m_q, eps, offset):
        mean, logvar = self.encode(x_v, x_q_norm, m_v, m_q)
        z = mean + jnp.exp(0.5 * logvar) * eps
        return self.dec_v(z, offset), self.dec_q(z), mean, logvar


class Stats(NamedTuple):
    """Data statistics kept with a model: joint mean and std (7,), image variance and mean
    (H, W). The decoder adds logit(mean image) before its sigmoid (``offset``), so an
    untrained g_v already draws the average arm and training learns the deviations."""

    q_mean: Array
    q_std: Array
    image_var: Array
    image_mean: Array

    @property
    def offset(self) -> Array:
        m = jnp.clip(self.image_mean, 0.01, 0.99)
        return jnp.log(m) - jnp.log1p(-m)

    @property
    def mask(self) -> Array:
        """The precision mask Pi in [0, 1]: image variance / its maximum (see module doc)."""
        return self.image_var / jnp.maximum(jnp.max(self.image_var), 1e-12)


@struct.dataclass
class Model:
    """A trained (or freshly initialised) MVAE: static config + params + data stats.

    A pytree whose leaves are the params and the stats (``cfg`` is static), so it can sit
    inside a controller's params and cross ``jit``. Static fields, set with
    ``model.replace(...)``:

    - ``upconv``: how the image decoder computes its transposed convs
      (:data:`UPCONV_METHODS`; the same function and parameters either way);
    - ``image_dtype``: the float dtype g_v computes in (:data:`IMAGE_DTYPES`), its input cast
      to it and its image cast back to z's dtype; ``None``: z's dtype. The default,
      float32, is the precision the weights were trained in. Under x64 on a CPU it makes
      the camera-rate update 1.5x faster than float64 (4.6 against 6.9 ms on the 2-core CPU);
      the image differs from a float64 decode by about 1e-7.
    - ``image_precision``: the matrix products' precision in g_v and its VJP
      (:data:`IMAGE_PRECISIONS`). The default, TF32, makes MAIC-VAE's camera-rate update
      2.5x faster on an H100 (12.95 against 32.4 ms for 1,024 arms,
      ``bench/results/vae_full_batched-gpu.json``), while the visual drive it computes
      differs from full float32 by a median 0.2 % over those arms (the largest 15 %);
      in closed loop an arm's goal RMSE moved by at most 0.1 %
      (MAIC-VAE, 4 arms on vanilla and human, the quick protocol, TF32 emulated on the CPU:
      ``python -m bench --only vae_tf32``). The GP's products, which TF32 breaks, stay full
      float32 (:mod:`maic_jax.precision`).
    """

    cfg: Config = struct.field(pytree_node=False)
    params: dict
    stats: Stats
    upconv: str = struct.field(pytree_node=False, default="auto")
    image_dtype: str | None = struct.field(pytree_node=False, default="float32")
    image_precision: str | None = struct.field(pytree_node=False, default=DEFAULT_IMAGE_PRECISION)

    @property
    def net(self) -> MVAE:
        return MVAE(self.cfg, self.upconv)


def init(cfg: Config, key: Array, stats: Stats) -> Model:
    """Fresh parameters (float32) for ``cfg``.

    Args:
        cfg: the architecture (checked).
        key: the PRNG key of the initialisation.
        stats: the data statistics kept with the model.

    Returns:
        The :class:`Model`.
    """
    cfg = cfg.check()
    s = cfg.image_size
    b = 1
    f32 = jnp.float32
    variables = MVAE(cfg).init(
        key,
        jnp.zeros((b, s, s), f32),
        jnp.zeros((b, panda.N_JOINTS), f32),
        jnp.ones((b,), f32),
        jnp.ones((b,), f32),
        jnp.zeros((b, cfg.latent), f32),
        jnp.zeros((s, s), f32),
    )
    return Model(cfg, variables["params"], stats)


def _cast(tree, dtype):
    return jax.tree.map(
        lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, tree
    )


def decode_image(model: Model, z: Float[Array, " latent"]) -> Float[Array, "H W"]:
    """g_v(z) for one latent: (H, W) grey in [0, 1], of ``z``'s dtype, computed in
    ``model.image_dtype`` (see :class:`Model`).

    Args:
        model: the MVAE.
        z: (L,) latent.

    Returns:
        (H, W) grey image in [0, 1].

    Raises:
        ValueError: an unknown ``model.image_dtype`` or ``model.image_precision``.
    """
    if model.image_dtype not in IMAGE_DTYPES:
        raise ValueError(
            f"mvae: image_dtype must be one of {IMAGE_DTYPES}, got {model.image_dtype!r}"
        )
    if model.image_precision not in IMAGE_PRECISIONS:
        raise ValueError(
            f"mvae: image_precision must be one of {IMAGE_PRECISIONS}, got "
            f"{model.image_precision!r}"
        )
    dt = z.dtype if model.image_dtype is None else jnp.dtype(model.image_dtype)
    params = _cast(model.params, dt)
    off = model.stats.offset.astype(dt)
    # the precision is set on each product as it is traced, and a VJP's transposed products
    # keep their forward's: the decoder's backward pass computes in it too
    with (
        contextlib.nullcontext()
        if model.image_precision is None
        else (jax.default_matmul_precision(model.image_precision))
    ):
        img = model.net.apply({"params": params}, z[None].astype(dt), off, method=MVAE.decode_image)
    return img[0].astype(z.dtype)


def decode_joints(model: Model, z: Float[Array, " latent"]) -> Float[Array, "7"]:
    """g_q(z) for one latent: (7,) joint angles in rad.

    Args:
        model: the MVAE.
        z: (L,) latent.

    Returns:
        (7,) joint angles, rad.
    """
    params = _cast(model.params, z.dtype)
    out = model.net.apply({"params": params}, z[None], method=MVAE.decode_joints)[0]
    return model.stats.q_mean.astype(z.dtype) + model.stats.q_std.astype(z.dtype) * out


def encode(
    model: Model,
    image: Float[Array, "H W"] | None,
    q: Float[Array, "7"] | None,
    dtype=None,
) -> Float[Array, " latent"]:
    """Mean latent of one sample from the senses that are present (None: missing).

    Args:
        model: the MVAE.
        image: (H, W) grey image in [0, 1], or None.
        q: (7,) joint angles in rad, or None.
        dtype: the dtype to compute in (default: that of ``q``, else of ``image``).

    Returns:
        (L,) the mean latent.

    Raises:
        ValueError: neither sense given, or an image of the wrong size.
    """
    if image is None and q is None:
        raise ValueError("encode needs an image or joint angles")
    ref = q if q is not None else image
    dtype = jnp.asarray(ref).dtype if dtype is None else dtype
    s = model.cfg.image_size
    if image is not None and jnp.shape(image) != (s, s):
        raise ValueError(f"image must be ({s}, {s}) for this model, got {jnp.shape(image)}")
    x_v = jnp.zeros((1, s, s), dtype) if image is None else jnp.asarray(image, dtype)[None]
    qn = jnp.zeros((1, panda.N_JOINTS), dtype)
    if q is not None:
        qn = ((jnp.asarray(q, dtype) - model.stats.q_mean) / model.stats.q_std)[None].astype(dtype)
    m_v = jnp.full((1,), 0.0 if image is None else 1.0, dtype)
    m_q = jnp.full((1,), 0.0 if q is None else 1.0, dtype)
    params = _cast(model.params, dtype)
    mean, _ = model.net.apply({"params": params}, x_v, qn, m_v, m_q, method=MVAE.encode)
    return mean[0]


class LossWeights(NamedTuple):
    """Weights of the loss terms: joints MSE ``w_q``, KL ``beta``; modality dropout ``drop``."""

    w_q: float = 1.0
    beta: float = 0.0
    drop: float = 0.3


def loss_fn(
    params: dict,
    cfg: Config,
    stats: Stats,
    images: Float[Array, "B H W"],
    q: Float[Array, "B 7"],
    key: Array,
    weights: LossWeights,
):
    """The training loss (module docstring) on a batch; returns (loss, metrics dict).

    Args:
        params: the flax params.
        cfg: the architecture.
        stats: the data statistics (normalisation, mask, offset).
        images: (B, H, W) images in [0, 1].
        q: (B, 7) joint angles, rad.
        key: the PRNG key of the batch (sampling, modality dropout).
        weights: the loss weights and dropout.

    Returns:
        ``(loss, metrics)``: the () loss and ``loss``, ``image_mse``, ``joint_mse``, ``kl``.
    """
    f32 = jnp.float32
    images, q = images.astype(f32), q.astype(f32)
    b = images.shape[0]
    k_eps, k_drop, k_which = jax.random.split(key, 3)
    drop = jax.random.uniform(k_drop, (b,), f32) < weights.drop
    drop_image = jax.random.uniform(k_which, (b,), f32) < 0.5
    m_v = jnp.where(drop & drop_image, 0.0, 1.0).astype(f32)
    m_q = jnp.where(drop & ~drop_image, 0.0, 1.0).astype(f32)
    qn = (q - stats.q_mean) / stats.q_std
    eps = jax.random.normal(k_eps, (b, cfg.latent), f32)
    img_hat, qn_hat, mean, logvar = MVAE(cfg).apply(
        {"params": params}, images, qn, m_v, m_q, eps, stats.offset
    )
    q_hat = stats.q_mean + stats.q_std * qn_hat
    w = 1.0 + stats.mask
    image_mse = jnp.mean(w[None] * (img_hat - images) ** 2)
    joint_mse = jnp.mean((q_hat - q) ** 2)
    kl = jnp.mean(0.5 * (jnp.exp(logvar) + mean**2 - 1.0 - logvar))
    loss = image_mse + weights.w_q * joint_mse + weights.beta * kl
    return loss, {"loss": loss, "image_mse": image_mse, "joint_mse": joint_mse, "kl": kl}


def reconstruct(model: Model, images: Array, q: Array, use_image=True, use_joints=True):
    """Decoded (images, joints) from the mean latent of a batch (float32).

    Args:
        model: the MVAE.
        images: (B, H, W) images in [0, 1].
        q: (B, 7) joint angles, rad.
        use_image: encode from the images.
        use_joints: encode from the joints.

    Returns:
        ``(images, joints)``: (B, H, W) decoded images and (B, 7) decoded joint angles (rad).
    """
    f32 = jnp.float32
    images, q = jnp.asarray(images, f32), jnp.asarray(q, f32)
    b = images.shape[0]
    qn = (q - model.stats.q_mean) / model.stats.q_std
    m_v = jnp.full((b,), float(use_image), f32)
    m_q = jnp.full((b,), float(use_joints), f32)
    mean, _ = model.net.apply({"params": model.params}, images, qn, m_v, m_q, method=MVAE.encode)
    off = model.stats.offset
    img = model.net.apply({"params": model.params}, mean, off, method=MVAE.decode_image)
    qh = model.net.apply({"params": model.params}, mean, method=MVAE.decode_joints)
    return img, model.stats.q_mean + model.stats.q_std * qh


_reconstruct_jit = jax.jit(reconstruct, static_argnums=(3, 4))


def param_count(tree) -> int:
    """The number of parameters in a pytree.

    Args:
        tree: a pytree of arrays.

    Returns:
        The total size of its leaves.
    """
    return int(sum(np.size(a) for a in jax.tree.leaves(tree)))


def params_hash(params: dict) -> str:
    """SHA-256 of the serialised parameters (identifies a trained model).

    Args:
        params: the flax params.

    Returns:
        The hex digest.
    """
    return hashlib.sha256(serialization.to_bytes(params)).hexdigest()


# ----------------------------------------------------------------------------- checkpoints
#: Files of a checkpoint directory. ``model.msgpack``: flax-serialised {params, stats};
#: ``train_state.msgpack``: optimizer state, step and RNG key (resuming); ``meta.json``:
#: format, image size, latent size, architecture, hashes, training config and history.
MODEL_FILE, TRAIN_FILE, META_FILE = "model.msgpack", "train_state.msgpack", "meta.json"
FORMAT = "maic-jax-mvae/1"


class CheckpointError(ValueError):
    """A checkpoint that does not fit what is asked of it."""


def _stats_dict(stats: Stats) -> dict:
    return {k: np.asarray(v, np.float32) for k, v in stats._asdict().items()}


def save_model(path: str | Path, model: Model, extra_meta: dict | None = None) -> dict:
    """Write ``model.msgpack`` + ``meta.json`` into directory ``path`` (atomic per file).

    Args:
        path: the checkpoint directory (created).
        model: the MVAE.
        extra_meta: more entries of ``meta.json``.

    Returns:
        The metadata written.
    """
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    blob = serialization.msgpack_serialize(
        {
            "params": serialization.to_state_dict(jax.device_get(model.params)),
            "stats": _stats_dict(model.stats),
        }
    )
    meta = {
        "format": FORMAT,
        "image_size": model.cfg.image_size,
        "latent": model.cfg.latent,
        "config": model.cfg.to_json(),
        "mjcf_sha256": panda.model_hash(),
        "params_sha256": params_hash(model.params),
        "n_params": param_count(model.params),
        **(extra_meta or {}),
    }
    write_bytes_atomic(path / MODEL_FILE, blob)
    write_bytes_atomic(path / META_FILE, json.dumps(meta, indent=1).encode())
    return meta


def read_meta(path: str | Path) -> dict:
    """The ``meta.json`` of a checkpoint, checked for the format.

    Args:
        path: the checkpoint directory.

    Returns:
        The metadata.

    Raises:
        CheckpointError: no ``meta.json``, or another format.
    """
    path = Path(path)
    f = path / META_FILE
    if not f.exists():
        raise CheckpointError(
            f"no MVAE checkpoint at {path} (missing {META_FILE}); train one with "
            "`python train/train_mvae.py` (see docs/vae.md)"
        )
    meta = json.loads(f.read_text())
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{f}: unknown checkpoint format {meta.get('format')!r}")
    return meta


def load_model(path: str | Path, image_size: int | None = None, latent: int | None = None) -> Model:
    """Read a checkpoint; refuse one made for another image size or latent size.

    Args:
        path: the checkpoint directory.
        image_size: the image side the model must take (None: any).
        latent: the latent size it must have (None: any).

    Returns:
        The :class:`Model`.

    Raises:
        CheckpointError: no checkpoint, another size, bad shapes, or parameters that do not match
            the recorded hash.
    """
    path = Path(path)
    meta = read_meta(path)
    if image_size is not None and meta["image_size"] != image_size:
        raise CheckpointError(
            f"checkpoint {path} is for {meta['image_size']}x{meta['image_size']} images, "
            f"but {image_size}x{image_size} images were asked for: retrain it for this size "
            f"(`python train/train_mvae.py --image-size {image_size}`) or use a matching camera"
        )
    if latent is not None and meta["latent"] != latent:
        raise CheckpointError(
            f"checkpoint {path} has a latent of size {meta['latent']}, but {latent} was asked "
            "for: a belief of another size cannot use these decoders"
        )
    cfg = Config.from_json(meta["config"])
    # the params' structure only: eval_shape, as running flax's init op by op took ~20 s
    target = jax.eval_shape(
        lambda: init(cfg, jax.random.PRNGKey(0), Stats(*(jnp.zeros(()),) * 4)).params
    )
    raw = serialization.msgpack_restore((path / MODEL_FILE).read_bytes())
    params = serialization.from_state_dict(target, raw["params"])
    params = jax.tree.map(jnp.asarray, params)
    stats = Stats(**{k: jnp.asarray(v) for k, v in raw["stats"].items()})
    if stats.image_var.shape != (cfg.image_size, cfg.image_size):
        raise CheckpointError(f"{path}: image variance has shape {stats.image_var.shape}")
    if params_hash(params) != meta["params_sha256"]:
        raise CheckpointError(f"{path}: parameters do not match the hash in {META_FILE}")
    return Model(cfg, params, stats)


# ----------------------------------------------------------------------------- training
class TrainConfig(NamedTuple):
    """Training settings. ``save_every``: steps between checkpoints (also at every epoch end)."""

    epochs: int = 10
    batch: int = 64
    lr: float = 1e-3
    seed: int = 0
    eval_frac: float = 0.1
    weights: LossWeights = LossWeights()
    save_every: int = 200

    def to_json(self) -> dict:
        """The settings as a JSON-able dict.

        Returns:
            The dict (the loss weights nested).
        """
        d = self._asdict()
        d["weights"] = self.weights._asdict()
        return d


def data_fingerprint(images: np.ndarray, q: np.ndarray) -> str:
    """A short hash of a data set (images and joints), kept with a checkpoint.

    Args:
        images: (N, H, W) uint8 images.
        q: (N, 7) joint angles.

    Returns:
        16 hex digits.
    """
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(images).tobytes())
    h.update(np.ascontiguousarray(q, np.float32).tobytes())
    return h.hexdigest()[:16]


def split(n: int, eval_frac: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Seeded (train, eval) index split.

    Args:
        n: the number of samples.
        eval_frac: the evaluation fraction (at least one sample).
        seed: the permutation's seed.

    Returns:
        ``(train, eval)`` sorted index arrays.
    """
    perm = np.random.default_rng(seed).permutation(n)
    n_eval = max(1, int(round(eval_frac * n)))
    return np.sort(perm[n_eval:]), np.sort(perm[:n_eval])


def evaluate(model: Model, images_u8: np.ndarray, q: np.ndarray, batch: int = 256) -> dict:
    """Reconstruction metrics on a set (both senses, joints only, image only).

    image_fro: Frobenius norm ||x_v - g_v(z)||_F per image (the paper's measure), mean and
    median; image_mse: mean squared pixel error; joint_rmse: RMS joint error (rad);
    joint_max: largest joint error (rad).

    Args:
        model: the MVAE.
        images_u8: (N, H, W) uint8 images.
        q: (N, 7) joint angles, rad.
        batch: samples per call.

    Returns:
        Per tag (``both``, ``joints_only``, ``image_only``): ``image_fro_mean``,
        ``image_fro_median``, ``image_mse``, ``joint_rmse``, ``joint_max``.
    """
    rec = _reconstruct_jit
    out = {}
    for tag, uv, uq in (
        ("both", True, True),
        ("joints_only", False, True),
        ("image_only", True, False),
    ):
        fro, mse, qerr = [], [], []
        for i in range(0, len(q), batch):
            x = jnp.asarray(images_u8[i : i + batch], jnp.float32) / 255.0
            qq = jnp.asarray(q[i : i + batch], jnp.float32)
            img, qh = rec(model, x, qq, uv, uq)
            d = np.asarray(img - x)
            fro.append(np.sqrt(np.sum(d**2, axis=(1, 2))))
            mse.append(np.mean(d**2, axis=(1, 2)))
            qerr.append(np.asarray(qh - qq))
        fro, mse, qerr = np.concatenate(fro), np.concatenate(mse), np.concatenate(qerr)
        out[tag] = {
            "image_fro_mean": float(fro.mean()),
            "image_fro_median": float(np.median(fro)),
            "image_mse": float(mse.mean()),
            "joint_rmse": float(np.sqrt(np.mean(qerr**2))),
            "joint_max": float(np.abs(qerr).max()),
        }
    return out


def _train_state_target(model: Model, opt_state) -> dict:
    return {
        "params": model.params,
        "opt_state": opt_state,
        "step": np.zeros((), np.int64),
        "key": np.zeros((2,), np.uint32),
    }


@functools.partial(jax.jit, static_argnames=("cfg", "tc", "spe"))
def _train_step(params, opt_state, step, data_v, data_q, stats, k_train, cfg, tc, spe):
    """One Adam step on the batch of global step ``step``: the epoch's data order is a
    permutation keyed by (seed, epoch), the step's noise by (key, step). Module-level so
    that runs with the same settings share one compiled step."""
    import optax

    epoch, pos = step // spe, step % spe
    n = data_v.shape[0]
    order = jax.random.permutation(jax.random.fold_in(jax.random.PRNGKey(tc.seed + 1), epoch), n)
    idx = jax.lax.dynamic_slice(order, (pos * tc.batch,), (tc.batch,))
    x = data_v[idx].astype(jnp.float32) / 255.0
    (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(
        params, cfg, stats, x, data_q[idx], jax.random.fold_in(k_train, step), tc.weights
    )
    updates, opt_state = optax.adam(tc.lr).update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, metrics


def fit(
    images_u8: np.ndarray,
    q: np.ndarray,
    image_var: np.ndarray,
    cfg: Config,
    tc: TrainConfig,
    ckpt_dir: str | Path,
    *,
    stop_after: int | None = None,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> tuple[Model, list[dict]]:
    """Train (or resume) an MVAE; checkpoints into ``ckpt_dir``. Returns (model, history).

    Resuming loses nothing: the optimizer state, the step, the RNG key and the epoch are
    saved, and the data order of an epoch is a pure function of (seed, epoch), so a resumed
    run repeats the uninterrupted run's steps exactly. ``stop_after``: stop after that many
    steps in all without a final save (as a kill would); for tests.

    Args:
        images_u8: (N, H, W) uint8 images.
        q: (N, 7) joint angles, rad.
        image_var: (H, W) per-pixel variance of the training images (the mask).
        cfg: the architecture.
        tc: the training settings.
        ckpt_dir: the checkpoint directory (resumed from when it holds a matching run).
        stop_after: stop after that many steps in all, without a final save.
        progress: show a progress bar.
        log: called with one line per epoch.

    Returns:
        ``(model, history)``: the trained :class:`Model` and one dict of metrics per epoch.

    Raises:
        ValueError: data of the wrong dtype or shape.
    """
    import optax

    cfg = cfg.check()
    images_u8 = np.asarray(images_u8)
    if images_u8.dtype != np.uint8 or images_u8.ndim != 3:
        raise ValueError(f"images must be uint8 (N, H, W), got {images_u8.dtype} {images_u8.shape}")
    if images_u8.shape[1:] != (cfg.image_size, cfg.image_size):
        raise ValueError(
            f"images are {images_u8.shape[1]}x{images_u8.shape[2]}, the network expects "
            f"{cfg.image_size}x{cfg.image_size}"
        )
    q = np.asarray(q, np.float32)
    if q.shape != (len(images_u8), panda.N_JOINTS):
        raise ValueError(f"joints must be (N, 7) matching the images, got {q.shape}")
    ckpt_dir = Path(ckpt_dir)
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    tr, ev = split(len(q), tc.eval_frac, tc.seed)
    if len(tr) < tc.batch:
        raise ValueError(f"{len(tr)} training samples are fewer than one batch of {tc.batch}")
    mean_img = np.zeros(images_u8.shape[1:])
    for i in range(0, len(tr), 4096):
        mean_img += images_u8[tr[i : i + 4096]].sum(0) / 255.0
    stats = Stats(
        q_mean=jnp.asarray(q[tr].mean(0)),
        q_std=jnp.asarray(np.maximum(q[tr].std(0), 1e-3)),
        image_var=jnp.asarray(image_var, jnp.float32),
        image_mean=jnp.asarray(mean_img / len(tr), jnp.float32),
    )
    key = jax.random.PRNGKey(tc.seed)
    k_init, k_train = jax.random.split(key)
    model = init(cfg, k_init, stats)
    tx = optax.adam(tc.lr)
    opt_state = tx.init(model.params)
    step0, history = 0, []
    fingerprint = data_fingerprint(images_u8, q)
    if (ckpt_dir / TRAIN_FILE).exists():
        meta = read_meta(ckpt_dir)
        for name, want in (
            ("config", cfg.to_json()),
            ("train", tc.to_json()),
            ("data", fingerprint),
        ):
            if meta.get(name) != want:
                raise CheckpointError(
                    f"cannot resume from {ckpt_dir}: its {name} {meta.get(name)} differs from "
                    f"this run's {want}; use another --out or the same settings"
                )
        target = _train_state_target(model, opt_state)
        raw = serialization.msgpack_restore((ckpt_dir / TRAIN_FILE).read_bytes())
        st = serialization.from_state_dict(target, raw)
        model = model.replace(params=jax.tree.map(jnp.asarray, st["params"]))
        opt_state = jax.tree.map(jnp.asarray, st["opt_state"])
        step0 = int(st["step"])
        k_train = jnp.asarray(st["key"], jnp.uint32)
        history = meta.get("history", [])
        log(f"resuming from {ckpt_dir} at step {step0}")

    data_v = jnp.asarray(images_u8[tr])
    data_q = jnp.asarray(q[tr])
    spe = len(tr) // tc.batch
    total = spe * tc.epochs

    def train_step(params, opt_state, step):
        return _train_step(params, opt_state, step, data_v, data_q, stats, k_train, cfg, tc, spe)

    def save(step: int) -> None:
        state = {
            "params": jax.device_get(model.params),
            "opt_state": jax.device_get(opt_state),
            "step": np.asarray(step, np.int64),
            "key": np.asarray(k_train, np.uint32),
        }
        blob = serialization.msgpack_serialize(serialization.to_state_dict(state))
        write_bytes_atomic(ckpt_dir / TRAIN_FILE, blob)
        save_model(
            ckpt_dir,
            model,
            {
                "config": cfg.to_json(),
                "train": tc.to_json(),
                "data": fingerprint,
                "step": step,
                "epoch": step / spe,
                "steps_per_epoch": spe,
                "n_train": len(tr),
                "n_eval": len(ev),
                "history": history,
            },
        )

    bar = tqdm(total=total, initial=step0, disable=not progress, desc="mvae", unit="step")
    params = model.params
    running = None
    for step in range(step0, total):
        if stop_after is not None and step >= stop_after:
            bar.close()
            return model.replace(params=params), history
        params, opt_state, metrics = train_step(params, opt_state, jnp.asarray(step))
        model = model.replace(params=params)
        done = step + 1
        if done % 20 == 0 or done % spe == 0 or done == total:
            running = {k: float(v) for k, v in metrics.items()}
            bar.set_postfix(loss=f"{running['loss']:.4g}", q=f"{running['joint_mse']:.2g}")
        bar.update(1)
        if done % spe == 0:
            ev_metrics = evaluate(model, images_u8[ev], q[ev])
            history.append(
                {"epoch": done // spe, "step": done, "train": running, "eval": ev_metrics}
            )
            log(
                f"epoch {done // spe}: eval image_fro {ev_metrics['both']['image_fro_mean']:.3f} "
                f"joint_rmse {ev_metrics['both']['joint_rmse']:.4f} rad"
            )
        if done % tc.save_every == 0 or done % spe == 0 or done == total:
            save(done)
    bar.close()
    return model, history

"""The fixed front camera: 128x128 grey images of the arm on a black background.

Two paths that agree on the robot's silhouette (``tests/test_camera.py``: IoU >= 0.95):

- **in the loop** (:func:`make_camera`): a pure JAX function ``q (7,) -> image (H, W)`` that
  runs inside ``jit``/``vmap``/``scan`` on CPU and GPU with no host round trip. It casts the
  camera's pixel rays analytically against the model's own primitive geoms (capsules,
  cylinders, spheres: the bundled Panda is capsules only). We write the ray-primitive
  intersection ourselves rather than call ``mjx.ray`` because for our few primitives the
  closed forms are a handful of fused vector ops over (pixels, geoms), several times cheaper
  than ``mjx.ray``'s general per-geom-type dispatch (measured in ``bench/vae.py``), and they
  also give the surface normal needed for shading. Each closed form's distance and geom
  equal C MuJoCo's ``mj_ray`` (``tests/test_camera.py``).
- **the MuJoCo renderer** (:func:`render`): OpenGL offscreen through ``mujoco.Renderer``,
  for data sets and pictures. Needs an OpenGL backend chosen *before* ``mujoco`` is
  imported: ``MUJOCO_GL=egl`` (Mesa's libEGL; Debian: ``libegl1``) or ``MUJOCO_GL=osmesa``
  (Debian: ``libosmesa6``). Without one, :class:`GLBackendError` says what to install;
  the in-loop path needs no OpenGL at all.

Camera model (MuJoCo's pinhole): camera frame axes x (right), y (up), camera looks along
-z; vertical field of view ``fovy``. Pixel (i, j) (row i from the top) at the pixel centre::

    u = (2 (j + 1/2) / W - 1) tan(fovy / 2) W / H,    v = (1 - 2 (i + 1/2) / H) tan(fovy / 2)
    d_ij = normalize(u x_cam + v y_cam - z_cam)

Shading imitates MuJoCo's headlight (a directional light along the view axis ``-z_cam``,
no specular, as the model's materials): ``grey = clip(rgb (ambient + diffuse max(0, n . z_cam)),
0, 1)`` converted to luminance, 0 (black) where a ray hits nothing.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jaxtyping import Array, Float
from mujoco import mjx

from maic_jax import panda

#: Image side in pixels (the paper's 128x128 grey images).
IMAGE_SIZE = 128
#: Pixels brighter than this are the robot. The background is exactly 0; the darkest lit
#: surface is ~0.4, and MuJoCo's renderer antialiases edges (partial coverage), so 0.25
#: counts a renderer edge pixel as robot when about half of it is covered.
SILHOUETTE_THRESHOLD = 0.25
#: ITU-R BT.601 luminance weights (RGB -> grey).
LUMA = np.array([0.299, 0.587, 0.114])

_CAPSULE = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
_CYLINDER = int(mujoco.mjtGeom.mjGEOM_CYLINDER)
_SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
_SUPPORTED = (_CAPSULE, _CYLINDER, _SPHERE)

GL_HELP = (
    "MuJoCo offscreen rendering needs an OpenGL backend, chosen before `mujoco` is imported: "
    "set MUJOCO_GL=egl (needs libEGL, e.g. Debian/Ubuntu `apt-get install libegl1`; Mesa "
    "works without a GPU) or MUJOCO_GL=osmesa (needs `apt-get install libosmesa6`). "
    "The in-loop camera (maic_jax.senses.camera.make_camera) needs no OpenGL: with "
    "MUJOCO_GL=disable, or with no backend at all, it still works."
)


class GLBackendError(RuntimeError):
    """No usable OpenGL backend for the MuJoCo renderer."""


class CameraGeometry(NamedTuple):
    """Static description of the camera and the visible geoms (numpy arrays).

    ray_dirs: (H*W, 3) unit ray directions in the world frame, row-major from the top-left.
    origin: (3,) camera position. forward: (3,) view axis -z_cam.
    geom_ids: (G,) ids of the drawn geoms, sorted by type (capsules, cylinders, spheres;
    ``type_slices`` maps a type to its slice); geom_type: (G,) MuJoCo type; radius, half: (G,)
    radius and half-length (0 for spheres). albedo: (G,) grey level of each geom's colour.
    ambient, diffuse: () headlight terms. height, width: image size.
    """

    ray_dirs: np.ndarray
    origin: np.ndarray
    forward: np.ndarray
    geom_ids: np.ndarray
    geom_type: np.ndarray
    radius: np.ndarray
    half: np.ndarray
    albedo: np.ndarray
    ambient: float
    diffuse: float
    height: int
    width: int
    type_slices: dict


def camera_geometry(
    mj_model: mujoco.MjModel, size: int = IMAGE_SIZE, camera: str = panda.CAMERA_NAME
) -> CameraGeometry:
    """Pixel rays of a fixed camera of ``mj_model`` and the primitives it sees.

    Args:
        mj_model: the C model.
        size: the image side, pixels.
        camera: the camera's name in the model.

    Returns:
        The :class:`CameraGeometry`.
    """
    if size < 8:
        raise ValueError(f"image size must be >= 8 pixels, got {size}")
    try:
        cam = mj_model.camera(camera)
    except KeyError as e:
        raise ValueError(f"model has no camera named {camera!r}") from e
    if int(cam.mode[0]) != int(mujoco.mjtCamLight.mjCAMLIGHT_FIXED) or int(cam.bodyid[0]) != 0:
        raise ValueError(f"camera {camera!r} must be fixed to the world body")
    d = mujoco.MjData(mj_model)
    mujoco.mj_forward(mj_model, d)
    xmat = d.cam_xmat[cam.id].reshape(3, 3)  # columns: camera x, y, z axes in world
    origin = d.cam_xpos[cam.id].copy()
    h = w = size
    t = np.tan(np.deg2rad(float(cam.fovy[0])) / 2)
    u = (2 * (np.arange(w) + 0.5) / w - 1) * t * (w / h)
    v = (1 - 2 * (np.arange(h) + 0.5) / h) * t
    uu, vv = np.meshgrid(u, v)  # (H, W), row i = image row from the top
    dirs = uu[..., None] * xmat[:, 0] + vv[..., None] * xmat[:, 1] - xmat[:, 2]
    dirs = (dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)).reshape(-1, 3)

    ids = [g for g in range(mj_model.ngeom) if int(mj_model.geom_type[g]) in _SUPPORTED]
    ids = [g for g in ids if mj_model.geom_rgba[g, 3] > 0 or mj_model.geom_matid[g] >= 0]
    others = [
        g
        for g in range(mj_model.ngeom)
        if int(mj_model.geom_type[g]) not in _SUPPORTED and int(mj_model.geom_group[g]) < 3
    ]
    if others:
        names = [mj_model.geom(g).name for g in others]
        raise ValueError(f"the in-loop camera draws capsules, cylinders and spheres; got {names}")
    rgb = []
    for g in ids:
        mat = int(mj_model.geom_matid[g])
        rgb.append(mj_model.mat_rgba[mat, :3] if mat >= 0 else mj_model.geom_rgba[g, :3])
    order = {_CAPSULE: 0, _CYLINDER: 1, _SPHERE: 2}
    perm = sorted(range(len(ids)), key=lambda i: order[int(mj_model.geom_type[ids[i]])])
    ids_a = np.asarray([ids[i] for i in perm], dtype=np.int32)
    rgb = [rgb[i] for i in perm]
    gtype = mj_model.geom_type[ids_a].astype(np.int32)
    slices = {}
    for gt in _SUPPORTED:
        where = np.flatnonzero(gtype == gt)
        slices[gt] = slice(int(where[0]), int(where[-1]) + 1) if where.size else slice(0, 0)
    size_a = mj_model.geom_size[ids_a]
    half = np.where(gtype == _SPHERE, 0.0, size_a[:, 1])
    light = mj_model.vis.headlight
    return CameraGeometry(
        ray_dirs=dirs,
        origin=origin,
        forward=-xmat[:, 2].copy(),
        geom_ids=ids_a,
        geom_type=gtype,
        radius=size_a[:, 0].copy(),
        half=half,
        albedo=np.asarray(rgb) @ LUMA,
        ambient=float(np.mean(light.ambient)),
        diffuse=float(np.mean(light.diffuse)),
        height=h,
        width=w,
        type_slices=slices,
    )


class _Body(NamedTuple):
    """The side of the finite cylinder about segment ab, for each (ray, geom) pair (P, G)."""

    t: Array  # nearest ray parameter on the infinite cylinder
    hit: Array  # that hit lies between the end planes
    h: Array  # the quadratic's discriminant (>= 0: the ray meets the infinite cylinder)
    y: Array  # (p - a).ba at the hit: < 0 past a, > |ba|^2 past b
    sh: Array  # sqrt(max(h, 0))
    qa: Array
    qb: Array
    baba: Array  # (G,) |ba|^2
    baoa: Array  # (G,) (o - a).ba
    bard: Array  # d.ba
    rdoa: Array  # d.(o - a)
    oaoa: Array  # (G,) |o - a|^2


def _cylinder_body(o, d, a, b, r) -> _Body:
    """The infinite cylinder ``|(p - a) x ba|^2 = r^2 |ba|^2`` hit by ``p = o + t d``, kept
    where ``0 < (p - a).ba < |ba|^2``: the quadratic ``qa t^2 + 2 qb t + qc = 0``. Shared
    by capsules and closed cylinders, which differ only at their ends. Every (P, G) quantity
    is a matmul with ``d`` or an elementwise op: no (P, G, 3) arrays."""
    ba = b - a
    oa = o - a
    baba = jnp.sum(ba * ba, -1)
    baoa = jnp.sum(oa * ba, -1)
    oaoa = jnp.sum(oa * oa, -1)
    bard = d @ ba.T
    rdoa = d @ oa.T
    qa = baba - bard**2
    qb = baba * rdoa - baoa * bard
    qc = baba * oaoa - baoa**2 - r**2 * baba
    h = qb**2 - qa * qc
    sh = jnp.sqrt(jnp.maximum(h, 0.0))
    t = (-qb - sh) / jnp.where(qa > 1e-12, qa, 1.0)
    y = baoa + t * bard
    hit = (h >= 0) & (qa > 1e-12) & (y > 0) & (y < baba)
    return _Body(t, hit, h, y, sh, qa, qb, baba, baoa, bard, rdoa, oaoa)


def _hit_capsules(o, d, a, b, r):
    """Nearest ray parameter of each (ray, capsule) pair, closed form.

    o: (3,) ray origin; d: (P, 3) unit rays; a, b: (G, 3) axis end points; r: (G,).
    Returns t (P, G) (inf: miss). The body (:func:`_cylinder_body`) where the ray meets it
    between the end planes, else the end sphere on the side of the infinite-cylinder hit.
    """
    body = _cylinder_body(o, d, a, b, r)
    ob = o - b
    at_a = body.y <= 0
    b2 = jnp.where(at_a, body.rdoa, d @ ob.T)
    h2 = b2**2 - (jnp.where(at_a, body.oaoa, jnp.sum(ob * ob, -1)) - r**2)
    t_cap = -b2 - jnp.sqrt(jnp.maximum(h2, 0.0))
    cap = (body.h >= 0) & ~body.hit & (h2 >= 0)
    t = jnp.where(body.hit, body.t, jnp.where(cap, t_cap, jnp.inf))
    return jnp.where(t > 0, t, jnp.inf)


def _hit_cylinders(o, d, a, b, r):
    """Nearest ray parameter of each (ray, closed cylinder) pair; shapes as capsules.

    The body as for a capsule; the flat caps are the planes ``(p - a).ba = 0`` and
    ``|ba|^2``, hit inside the radius where the quadratic there is below the discriminant.
    """
    body = _cylinder_body(o, d, a, b, r)
    safe_bard = jnp.where(jnp.abs(body.bard) > 1e-12, body.bard, 1e-12)
    t_cap = (jnp.where(body.y < 0, 0.0, body.baba) - body.baoa) / safe_bard
    cap = (body.h >= 0) & ~body.hit & (jnp.abs(body.qb + body.qa * t_cap) < body.sh)
    t = jnp.where(body.hit, body.t, jnp.where(cap, t_cap, jnp.inf))
    return jnp.where(t > 0, t, jnp.inf)


def _hit_spheres(o, d, c, r):
    """Nearest ray parameter of each (ray, sphere) pair; c: (G, 3) centres, r: (G,)."""
    oc = o - c
    b = d @ oc.T
    h = b**2 - (jnp.sum(oc * oc, -1) - r**2)
    t = -b - jnp.sqrt(jnp.maximum(h, 0.0))
    return jnp.where((h >= 0) & (t > 0), t, jnp.inf)


def _normals(p, gtype, a, b, r):
    """Outward unit normal at hit points p (P, 3) of the hit geoms (per-pixel a, b, r, type).

    Capsule and sphere (a = b): from the nearest point of the axis segment. Cylinder: the
    same on the body, the axis direction on a flat cap (projection outside (0, 1) - eps).
    """
    ba = b - a
    baba = jnp.maximum(jnp.sum(ba * ba, -1), 1e-12)
    s = jnp.sum((p - a) * ba, -1) / baba
    radial = p - (a + jnp.clip(s, 0.0, 1.0)[:, None] * ba)
    n_round = radial / r[:, None]
    axis = ba / jnp.sqrt(baba)[:, None]
    radial_len = jnp.sqrt(jnp.sum(radial * radial, -1))
    on_cap = (gtype == _CYLINDER) & (radial_len < r * (1 - 1e-3))
    n_cap = jnp.where((s < 0.5)[:, None], -axis, axis)
    return jnp.where(on_cap[:, None], n_cap, n_round)


def make_camera(
    mj_model: mujoco.MjModel | None = None,
    size: int = IMAGE_SIZE,
    camera: str = panda.CAMERA_NAME,
) -> Callable[[Float[Array, "7"]], Float[Array, "H W"]]:
    """The in-loop camera ``q (7,) -> image (size, size)`` grey in [0, 1], pure JAX.

    Geom poses come from ``mjx.kinematics`` at ``qpos = qpos0`` with the first 7 entries set
    to ``q`` (extra DOFs, e.g. a payload's, at their reference). Each pixel ray is
    intersected with every drawn primitive in closed form; the nearest hit gives depth
    and normal; shading as in the module docstring. Output dtype follows ``q``.

    Args:
        mj_model: the C model (default: the bundled Panda).
        size: the image side, pixels.
        camera: the camera's name in the model.

    Returns:
        The camera function (jit- and vmap-able).
    """
    mj_model = panda.mj_model() if mj_model is None else mj_model
    geo = camera_geometry(mj_model, size, camera)
    model = mjx.put_model(mj_model)
    qpos0 = np.asarray(mj_model.qpos0)
    n = panda.N_JOINTS

    def render_q(q: Float[Array, "7"]) -> Float[Array, "H W"]:
        q = jnp.asarray(q)
        if q.shape != (n,):
            raise ValueError(f"camera: q must have shape (7,), got {q.shape}")
        dtype = q.dtype if jnp.issubdtype(q.dtype, jnp.floating) else jnp.float32
        data = mjx.make_data(model).replace(qpos=jnp.asarray(qpos0, dtype).at[:n].set(q))
        data = mjx.kinematics(model, data)
        xpos = data.geom_xpos[geo.geom_ids].astype(dtype)
        axis = data.geom_xmat[geo.geom_ids][:, :, 2].astype(dtype)
        o = jnp.asarray(geo.origin, dtype)
        d = jnp.asarray(geo.ray_dirs, dtype)
        hl = jnp.asarray(geo.half, dtype)[:, None]
        ends_a, ends_b = xpos - hl * axis, xpos + hl * axis  # (G, 3); a = b for spheres
        radius = jnp.asarray(geo.radius, dtype)
        ts = []
        for gt, hit_fn in ((_CAPSULE, _hit_capsules), (_CYLINDER, _hit_cylinders)):
            sel = geo.type_slices[gt]
            if sel.stop > sel.start:
                ts.append(hit_fn(o, d, ends_a[sel], ends_b[sel], radius[sel]))
        sel = geo.type_slices[_SPHERE]
        if sel.stop > sel.start:
            ts.append(_hit_spheres(o, d, xpos[sel], radius[sel]))
        t = jnp.concatenate(ts, axis=1)  # (P, G): geoms sorted by type
        k = jnp.argmin(t, axis=1)
        t_min = jnp.min(t, axis=1)
        hit = jnp.isfinite(t_min)
        p = o + jnp.where(hit, t_min, 0.0)[:, None] * d
        gtype = jnp.asarray(geo.geom_type)[k]
        nrm = _normals(p, gtype, ends_a[k], ends_b[k], radius[k])
        cos = jnp.maximum(-(nrm @ jnp.asarray(geo.forward, dtype)), 0.0)
        albedo = jnp.asarray(geo.albedo, dtype)[k]
        grey = jnp.clip(albedo * (geo.ambient + geo.diffuse * cos), 0.0, 1.0)
        return jnp.where(hit, grey, 0.0).reshape(geo.height, geo.width)

    return render_q


def silhouette(image: np.ndarray | Array, threshold: float = SILHOUETTE_THRESHOLD):
    """Boolean mask of robot pixels of a grey image in [0, 1] (or uint8 in [0, 255]).

    Args:
        image: (H, W) grey image.
        threshold: the grey level in [0, 1] above which a pixel is the robot.

    Returns:
        (H, W) bool mask.
    """
    image = np.asarray(image)
    if image.dtype == np.uint8:
        image = image / 255.0
    return image > threshold


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two boolean masks (1 when both are empty).

    Args:
        a: a boolean mask.
        b: a boolean mask of the same shape.

    Returns:
        The IoU in [0, 1].
    """
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    union = np.logical_or(a, b).sum()
    return 1.0 if union == 0 else float(np.logical_and(a, b).sum() / union)


def to_uint8(image: np.ndarray | Array) -> np.ndarray:
    """Grey [0, 1] -> uint8 [0, 255] (rounded).

    Args:
        image: grey image(s) in [0, 1].

    Returns:
        The uint8 image(s), clipped to [0, 255].
    """
    return np.clip(np.rint(np.asarray(image) * 255.0), 0, 255).astype(np.uint8)


class Renderer:
    """MuJoCo OpenGL renderer of the fixed camera, grey images in [0, 1] (numpy).

    Usage: ``with Renderer(mj_model) as r: img = r(q)``. Raises :class:`GLBackendError`
    (with what to install) when no OpenGL backend is usable.
    """

    def __init__(
        self,
        mj_model: mujoco.MjModel | None = None,
        size: int = IMAGE_SIZE,
        camera: str = panda.CAMERA_NAME,
    ):
        self.mj_model = panda.mj_model() if mj_model is None else mj_model
        self.camera = camera
        self.data = mujoco.MjData(self.mj_model)
        try:
            self._r = mujoco.Renderer(self.mj_model, size, size)
        except Exception as e:  # any backend failure: missing library, no display, ...
            raise GLBackendError(f"{GL_HELP} (backend error: {type(e).__name__}: {e})") from e

    def __call__(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.shape != (panda.N_JOINTS,):
            raise ValueError(f"renderer: q must have shape (7,), got {q.shape}")
        self.data.qpos[:] = self.mj_model.qpos0
        self.data.qpos[: panda.N_JOINTS] = q
        mujoco.mj_kinematics(self.mj_model, self.data)
        mujoco.mj_camlight(self.mj_model, self.data)
        self._r.update_scene(self.data, camera=self.camera)
        self._r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        rgb = self._r.render()
        return (rgb @ LUMA) / 255.0

    def close(self) -> None:
        """Release the MuJoCo renderer (its OpenGL context); calling it again does nothing."""
        r, self._r = getattr(self, "_r", None), None
        if r is not None:
            r.close()

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def render(
    qs: np.ndarray, mj_model: mujoco.MjModel | None = None, size: int = IMAGE_SIZE
) -> np.ndarray:
    """Render joint configurations ``qs`` (N, 7) with MuJoCo's renderer: (N, H, W) in [0, 1].

    Args:
        qs: (N, 7) joint configurations, rad.
        mj_model: the C model (default: the bundled Panda).
        size: the image side, pixels.

    Returns:
        (N, size, size) grey images in [0, 1].

    Raises:
        GLBackendError: no usable OpenGL backend.
    """
    qs = np.asarray(qs, dtype=float)
    if qs.ndim != 2 or qs.shape[1] != panda.N_JOINTS:
        raise ValueError(f"qs must have shape (N, 7), got {qs.shape}")
    with Renderer(mj_model, size) as r:
        return np.stack([r(q) for q in qs])


def batch(camera: Callable) -> Callable:
    """A jitted, vmapped camera: (N, 7) -> (N, H, W).

    Args:
        camera: a camera ``q (7,) -> (H, W)`` (:func:`make_camera`).

    Returns:
        The batched camera.
    """
    return jax.jit(jax.vmap(camera))

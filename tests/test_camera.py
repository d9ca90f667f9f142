"""The two image paths agree on the robot's silhouette; each ray-primitive closed form
equals C MuJoCo's mj_ray; the in-loop camera runs under jit/vmap; a missing OpenGL backend
gives a clear message and the in-loop path still works."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from maic_jax import panda
from maic_jax.senses import camera as camera_lib

N_POSES = 8


def _poses() -> np.ndarray:
    rng = np.random.default_rng(7)
    g = panda.GOALS[rng.integers(0, 4, N_POSES)]
    return np.clip(g + rng.uniform(-0.6, 0.6, g.shape), panda.Q_MIN, panda.Q_MAX)


def _subprocess(code: str, gl: str | None, tmp_path) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY")}
    env["PYTHONPATH"] = os.getcwd()
    if gl is not None:
        env["MUJOCO_GL"] = gl
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        env=env,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )


@pytest.fixture(scope="module")
def in_loop():
    return jax.jit(jax.vmap(camera_lib.make_camera()))


def test_paths_agree_on_the_silhouette(in_loop, tmp_path):
    """IoU >= 0.95 between MuJoCo's OpenGL renderer (EGL, in a subprocess: the backend is
    chosen when mujoco is imported) and the in-loop ray caster, over random poses."""
    qs = _poses()
    np.save(tmp_path / "qs.npy", qs)
    code = """
        import numpy as np
        import maic_jax
        from maic_jax.senses import camera
        qs = np.load("qs.npy")
        np.save("ref.npy", camera.render(qs))
    """
    r = _subprocess(code, "egl", tmp_path)
    if "GLBackendError" in r.stderr:
        pytest.skip("no EGL on this machine: " + r.stderr.strip().splitlines()[-1])
    assert r.returncode == 0, r.stderr
    ref = np.load(tmp_path / "ref.npy")
    ours = np.asarray(in_loop(jnp.asarray(qs)))
    assert ours.shape == ref.shape == (N_POSES, 128, 128)
    ious = [
        camera_lib.iou(camera_lib.silhouette(a), camera_lib.silhouette(b))
        for a, b in zip(ours, ref, strict=True)
    ]
    assert min(ious) >= 0.95, ious
    # the robot fills a real part of the frame, and the grey levels agree on it
    both = camera_lib.silhouette(ours) & camera_lib.silhouette(ref)
    assert both.sum(axis=(1, 2)).min() > 500
    assert np.abs(ours - ref)[both].mean() < 0.05


def test_missing_gl_backend_message_and_in_loop_still_works(tmp_path):
    code = """
        import maic_jax, jax.numpy as jnp, numpy as np
        from maic_jax import panda
        from maic_jax.senses import camera
        try:
            camera.Renderer()
            print("RENDERED")
        except camera.GLBackendError as e:
            print("MESSAGE:", e)
        img = camera.make_camera()(jnp.asarray(panda.HOME))
        print("INLOOP", img.shape, float(img.max()), bool(np.isfinite(np.asarray(img)).all()))
    """
    # no MUJOCO_GL and no display: MuJoCo falls back to GLFW, which has nothing to open
    r = _subprocess(code, None, tmp_path)
    assert r.returncode == 0, r.stderr
    if "RENDERED" in r.stdout:
        pytest.skip("GLFW found a display here: no missing backend to report")
    msg = r.stdout
    assert "MUJOCO_GL=egl" in msg and "libegl1" in msg and "libosmesa6" in msg
    assert "INLOOP (128, 128) 1.0 True" in msg


def test_in_loop_camera_properties(in_loop):
    qs = jnp.asarray(_poses()[:2])
    imgs = np.asarray(in_loop(qs))
    assert imgs.dtype == np.float64
    assert imgs.min() == 0.0 and imgs.max() <= 1.0
    assert imgs[:, 0, :].max() == 0.0  # black background at the top edge
    assert not np.array_equal(imgs[0], imgs[1])  # the image follows the pose
    f32 = camera_lib.make_camera(size=32)(jnp.asarray(panda.HOME, jnp.float32))
    assert f32.shape == (32, 32) and f32.dtype == jnp.float32


def test_bad_camera_inputs():
    cam = camera_lib.make_camera(size=16)
    with pytest.raises(ValueError, match=r"shape \(7,\)"):
        cam(jnp.zeros(6))
    with pytest.raises(ValueError, match="no camera named"):
        camera_lib.make_camera(camera="nope")
    with pytest.raises(ValueError, match=">= 8 pixels"):
        camera_lib.make_camera(size=4)


@pytest.mark.parametrize("kind", ["capsule", "cylinder", "sphere"])
def test_ray_hits_equal_c_mujocos_mj_ray(kind):
    # the in-loop camera's closed forms against C MuJoCo's own ray caster, for each
    # primitive it draws (the bundled Panda has only capsules): distance and geom per ray,
    # rays aimed at the geoms so that bodies, ends and misses all occur
    import mujoco

    rng = np.random.default_rng({"capsule": 0, "cylinder": 1, "sphere": 2}[kind])
    size = '"0.1"' if kind == "sphere" else '"0.08 0.15"'
    angles = rng.uniform(-90, 90, (3, 2))
    geoms = "".join(
        f'<geom type="{kind}" size={size} pos="{x} 0 0" euler="{a} {b} 0"/>'
        for x, (a, b) in zip((-0.3, 0.0, 0.3), angles, strict=True)
    )
    m = mujoco.MjModel.from_xml_string(f"<mujoco><worldbody>{geoms}</worldbody></mujoco>")
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    origin = np.array([0.1, -1.2, 0.3])
    aims = rng.uniform([-0.5, -0.2, -0.3], [0.5, 0.2, 0.3], (400, 3))
    rays = aims - origin
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)

    axis = d.geom_xmat.reshape(-1, 3, 3)[:, :, 2]
    half = m.geom_size[:, 1] if kind != "sphere" else np.zeros(m.ngeom)
    ends_a, ends_b = d.geom_xpos - half[:, None] * axis, d.geom_xpos + half[:, None] * axis
    o, r = jnp.asarray(origin), jnp.asarray(m.geom_size[:, 0])
    if kind == "sphere":
        t = camera_lib._hit_spheres(o, jnp.asarray(rays), jnp.asarray(d.geom_xpos), r)
    else:
        hit = camera_lib._hit_capsules if kind == "capsule" else camera_lib._hit_cylinders
        t = hit(o, jnp.asarray(rays), jnp.asarray(ends_a), jnp.asarray(ends_b), r)
    t = np.asarray(t)

    geom_id = np.zeros(1, np.int32)
    ref_t, ref_g = [], []
    for ray in rays:
        ref_t.append(mujoco.mj_ray(m, d, origin, ray, None, 1, -1, geom_id))
        ref_g.append(geom_id[0])
    ref_t, ref_g = np.asarray(ref_t), np.asarray(ref_g)
    hit_ref = ref_t >= 0
    assert 0.1 < hit_ref.mean() < 0.9  # both hits and misses are compared
    np.testing.assert_array_equal(np.isfinite(t.min(1)), hit_ref)
    np.testing.assert_allclose(t.min(1)[hit_ref], ref_t[hit_ref], rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(t.argmin(1)[hit_ref], ref_g[hit_ref])

"""The bundled model and the FCI-like plant: kinematics, MJX vs C MuJoCo, torque interface."""

import dataclasses
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from maic_jax import kinematics, panda
from maic_jax import plant as P
from maic_jax import scenarios as S


def test_flange_matches_dh_table_at_random_configurations():
    m = panda.mj_model()
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    fk = jax.jit(kinematics.flange_position)
    for _ in range(50):
        q = rng.uniform(panda.Q_MIN, panda.Q_MAX)
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        dh = panda.dh_flange_pose(q)[:3, 3]
        assert np.abs(d.site("flange").xpos - dh).max() < 1e-6
        assert np.abs(np.asarray(fk(jnp.asarray(q))) - dh).max() < 1e-6
    d.qpos[:] = 0
    mujoco.mj_kinematics(m, d)
    np.testing.assert_allclose(d.site("flange").xpos, [0.088, 0.0, 0.926], atol=1e-9)


def test_model_constants():
    m = panda.mj_model()
    assert m.opt.timestep == 0.001 and m.nu == 7 and m.nv == 7
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    np.testing.assert_allclose(m.actuator_ctrlrange[:, 1], panda.TAU_MAX)
    np.testing.assert_allclose(m.jnt_range[:, 0], panda.Q_MIN)
    np.testing.assert_allclose(m.jnt_range[:, 1], panda.Q_MAX)
    allowed = {int(mujoco.mjtGeom.mjGEOM_CAPSULE), int(mujoco.mjtGeom.mjGEOM_CYLINDER)}
    assert {int(t) for t in m.geom_type} <= allowed
    assert m.camera("front").id >= 0 and m.site("flange").id >= 0
    published = [0.629769, 4.970684, 0.646926, 3.228604, 3.587895, 1.225946, 1.666555, 0.735522]
    np.testing.assert_allclose(m.body_mass[1:9], published, atol=1e-9)


MJX_VS_C = textwrap.dedent(
    """
    import maic_jax, jax, jax.numpy as jnp, mujoco, numpy as np
    from mujoco import mjx
    from maic_jax import panda
    assert not jax.config.jax_enable_x64
    m = panda.mj_model(); d = mujoco.MjData(m)
    d.qpos[:] = panda.HOME
    mx = mjx.put_model(m); dx = mjx.make_data(mx).replace(qpos=jnp.asarray(panda.HOME, jnp.float32))
    t = np.arange(2000) * 1e-3
    taus = (np.array([3.0, 3.0, 2.0, 2.0, 0.5, 0.5, 0.2])[None] * np.sin(2 * np.pi * t[:, None]
            * np.array([0.5, 0.7, 0.9, 1.1, 1.3, 1.5, 1.7])[None]))
    ref = []
    for tau in taus:
        d.ctrl[:] = tau; mujoco.mj_step(m, d); ref.append(d.qpos.copy())
    def body(dx, tau):
        dx = mjx.step(mx, dx.replace(ctrl=tau)); return dx, dx.qpos
    _, qs = jax.jit(lambda dx, u: jax.lax.scan(body, dx, u))(dx, jnp.asarray(taus, jnp.float32))
    assert qs.dtype == jnp.float32
    err = np.abs(np.asarray(qs) - np.asarray(ref)).max()
    moved = np.abs(np.asarray(ref)[-1] - panda.HOME).max()
    print(err, moved)
    assert moved > 0.05, moved
    assert err < 1e-3, err
    """
)


def test_mjx_rollout_equals_c_mujoco_in_float32():
    env = dict(os.environ, MAIC_JAX_X64="0", JAX_ENABLE_X64="0")
    out = subprocess.run([sys.executable, "-c", MJX_VS_C], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]


def test_package_sets_the_cpu_fusion_flag():
    code = "import os, maic_jax; print(os.environ.get('XLA_FLAGS', ''))"
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert "--xla_cpu_use_fusion_emitters=false" in out.stdout


@pytest.fixture(scope="module")
def vanilla_plant():
    return S.build_plant(S.get("vanilla"))


def _run_plant(plant, dist, taus, q0=panda.HOME):
    model = plant.model
    dtype = model.opt.timestep.dtype
    st = P.init(plant, model, jnp.asarray(q0, dtype), jax.random.PRNGKey(0))

    def body(s, tau):
        s = P.step(plant, model, dist, s, tau)
        return s, (s.tau, s.data.qpos)

    return jax.jit(lambda s, u: jax.lax.scan(body, s, u))(st, jnp.asarray(taus, dtype))


def test_torque_interface_clips_rate_limits_and_rejects_nan(vanilla_plant):
    dist = P.no_disturbance(dtype=jnp.float64)
    taus = np.zeros((120, 7))
    taus[:40] = 1000.0  # far over the limits (short enough to stay inside the joint ranges)
    taus[40:45] = np.nan
    final, (applied, _) = _run_plant(vanilla_plant, dist, taus)
    assert not bool(final.over_limit)  # a stopped arm's torque is cut, not rate-limited
    applied = np.asarray(applied)
    steps = np.diff(np.vstack([np.zeros(7), applied]), axis=0)
    assert np.abs(steps).max() <= 1000.0 * 1e-3 + 1e-9  # 1000 Nm/s at 1 kHz
    assert np.all(np.abs(applied) <= panda.TAU_MAX + 1e-9)
    np.testing.assert_allclose(applied[39, 4:], panda.TAU_MAX[4:])  # wrist saturated
    assert np.all(np.isfinite(applied))
    assert int(final.n_bad_torque) == 5
    # after NaN commands the torque ramps towards zero, never jumps
    assert np.all(np.abs(applied[40] - applied[39]) <= 1.0 + 1e-9)


def test_failed_arm_is_held_at_rest(vanilla_plant):
    plant, model = vanilla_plant, vanilla_plant.model
    dtype = model.opt.timestep.dtype
    dist = P.no_disturbance(dtype=dtype)
    q0 = np.array(panda.HOME)
    q0[6] = panda.Q_MAX[6] + 0.05  # past its range, moving, already flagged
    st = P.init(plant, model, jnp.asarray(q0, dtype), jax.random.PRNGKey(0))
    st = st.replace(
        over_limit=jnp.asarray(True), data=st.data.replace(qvel=jnp.ones(plant.nv, dtype))
    )
    step = jax.jit(lambda s, u: P.step(plant, model, dist, s, u))
    tau = jnp.full((7,), 5.0, dtype)
    s1 = step(st, tau)
    s2 = step(s1, tau)
    q1 = np.asarray(s1.data.qpos[:7])
    assert q1[6] == pytest.approx(panda.Q_MAX[6] - P.STOP_MARGIN)  # just inside its range
    np.testing.assert_array_equal(q1[:6], q0[:6])
    assert np.all(np.asarray(s1.data.qvel) == 0) and np.all(np.asarray(s1.tau) == 0)
    np.testing.assert_array_equal(np.asarray(s2.data.qpos), np.asarray(s1.data.qpos))
    assert bool(s2.over_limit) and not bool(s2.diverged)  # the flag stays, no divergence
    # an arm that has not failed moves under the same command
    st_ok = st.replace(over_limit=jnp.asarray(False))
    st_ok = st_ok.replace(data=st_ok.data.replace(qpos=st_ok.data.qpos.at[6].set(0.0)))
    moved = step(st_ok, tau)
    assert np.abs(np.asarray(moved.data.qpos[:7] - st_ok.data.qpos[:7])).max() > 1e-4
    assert np.all(np.asarray(moved.tau) > 0)


def test_the_plant_has_no_arm_limit_rows_and_stops_an_arm_past_its_range(vanilla_plant):
    # reference: the same plant with the arm's limit rows put back (MuJoCo's soft limit)
    limited_mj = panda.mj_model()
    assert limited_mj.jnt_limited[:7].all()
    assert not vanilla_plant.mj_model.jnt_limited[:7].any()
    limited = dataclasses.replace(
        vanilla_plant, mj_model=limited_mj, model=mjx.put_model(limited_mj)
    )
    taus = np.zeros((1500, 7))
    taus[:, 6] = 2.0  # drives joint 7 into its upper limit
    dist = P.no_disturbance(dtype=jnp.float64)
    _, (_, q_lim) = _run_plant(limited, dist, taus)
    s_ours, (_, q_ours) = _run_plant(vanilla_plant, dist, taus)
    q_lim, q_ours = np.asarray(q_lim)[:, 6], np.asarray(q_ours)[:, 6]
    inside = np.flatnonzero(q_lim < panda.Q_MAX[6])  # ticks before the limit is reached
    assert 100 < len(inside) < len(taus)
    np.testing.assert_array_equal(q_ours[inside], q_lim[inside])  # same physics inside
    # the soft limit pushes the arm back into its range; ours stops it (a reflex): it is
    # flagged once past the tolerance and held just inside its range from then on
    assert abs(q_lim[-1] - panda.Q_MAX[6]) < P.LIMIT_TOLERANCE
    assert bool(s_ours.over_limit) and not bool(s_ours.diverged)
    assert q_ours.max() < panda.Q_MAX[6] + P.LIMIT_TOLERANCE + 0.01  # at most a tick past
    assert q_ours[-1] == pytest.approx(panda.Q_MAX[6] - P.STOP_MARGIN)
    # a payload's own limits (the water's travel in the bottle) stay constraints
    bottle = S.build_plant(S.get("inertial"))
    assert not bottle.mj_model.jnt_limited[:7].any() and bottle.mj_model.jnt_limited[7:].all()
    # the plant has one form: the old switch fails with a message that says so
    with pytest.raises(TypeError, match="one form"):
        S.build_plant(S.get("vanilla"), limit_constraint=True)


def test_gravity_is_compensated_from_the_nominal_model(vanilla_plant):
    dist = P.no_disturbance(dtype=jnp.float64)
    _, (_, qpos) = _run_plant(vanilla_plant, dist, np.zeros((500, 7)))
    assert np.abs(np.asarray(qpos)[-1, :7] - panda.HOME).max() < 1e-9


def test_bottle_changes_holding_torque_and_moves_by_itself():
    sc = S.get("inertial")
    mj = S.build_mj_model(sc)
    bare = panda.mj_model()
    g_bare = P.gravity_torque(bare, panda.HOME)
    g_bottle = P.gravity_torque(mj, np.concatenate([panda.HOME, np.zeros(3)]))
    assert np.abs(g_bottle - g_bare).max() > 0.3  # Nm: the payload weighs on the arm
    plant = P.make_plant(mj)
    dist = P.no_disturbance(dtype=jnp.float64)
    # the robot does not compensate the payload: under zero command the arm sags and the
    # water sloshes inside the bottle
    _, (_, qpos) = _run_plant(plant, dist, np.zeros((1000, 7)))
    qpos = np.asarray(qpos)
    assert np.abs(qpos[-1, :7] - panda.HOME).max() > 1e-3
    water = qpos[:, 7:]
    assert np.abs(water).max() > 1e-4 and np.std(water[:, 2]) > 1e-5


def test_band_tension_is_nonzero_and_bounded():
    sc = S.get("constraint")
    plant = S.build_plant(sc)
    dist = S.sample_disturbance(sc, plant, jax.random.PRNGKey(0), jnp.float64)
    rng = np.random.default_rng(1)
    tension = jax.jit(lambda d: P.band_force(plant, dist, d)[1])
    from mujoco import mjx

    ts = []
    for _ in range(20):
        q = rng.uniform(panda.Q_MIN, panda.Q_MAX)
        d = mjx.kinematics(plant.model, mjx.make_data(plant.model).replace(qpos=jnp.asarray(q)))
        ts.append(float(tension(d)))
    ts = np.array(ts)
    assert np.all(ts >= 0) and np.all(ts <= sc.band.max_tension + 1e-9)
    assert np.mean(ts > 0) > 0.5 and ts.max() == pytest.approx(sc.band.max_tension)


def test_pushes_only_inside_their_windows():
    sc = S.get("human")
    plant = S.build_plant(sc)
    for seed in range(3):
        dist = S.sample_disturbance(sc, plant, jax.random.PRNGKey(seed), jnp.float64)
        t = jnp.arange(0.0, sc.duration_s, 0.01)
        force = lambda tt, dist=dist: P.push_force(dist, tt, plant.mj_model.nbody, jnp.float64)
        f = jax.vmap(force)(t)
        active = np.abs(np.asarray(f)).sum(axis=(1, 2)) > 0
        wins = sc.push_windows()
        inside = np.zeros_like(active)
        for a, b in wins:
            inside |= (np.asarray(t) >= a) & (np.asarray(t) < b)
        assert active.any()
        assert not np.any(active & ~inside)
        mags = np.linalg.norm(np.asarray(dist.push_force), axis=1)
        assert np.all((mags >= sc.pushes.force_range[0]) & (mags <= sc.pushes.force_range[1]))


def test_noise_statistics_match_the_setting():
    sc = S.get("noisy")
    plant = S.build_plant(sc)
    dist = S.sample_disturbance(sc, plant, jax.random.PRNGKey(0), jnp.float64)
    st = P.init(plant, plant.model, jnp.asarray(panda.HOME), jax.random.PRNGKey(3))
    ticks = jnp.arange(4000)
    qs = jax.vmap(lambda k: P.observe(dist, st.replace(tick=k)).q)(ticks)
    noise = np.asarray(qs) - panda.HOME
    assert abs(noise.mean()) < 0.02
    assert np.var(noise) == pytest.approx(0.1, rel=0.05)
    # independent across joints and ticks
    assert abs(np.corrcoef(noise[:-1, 0], noise[1:, 0])[0, 1]) < 0.05


@pytest.mark.parametrize(
    "bottle",
    [
        S.Bottle(),
        # corners of the reproduction's draw ranges (maic_jax/reproduce/draws.py)
        S.Bottle(bottle_mass=0.2, water_mass=0.35, stiffness=10.0, damping=0.2),
        S.Bottle(bottle_mass=0.1, water_mass=0.15, stiffness=40.0, damping=0.8),
        S.Bottle(bottle_mass=0.2, water_mass=0.35, stiffness=40.0, damping=0.2),
    ],
)
def test_bottle_solver_cap_leaves_the_trajectory_unchanged(bottle):
    """The capped constraint solve gives MuJoCo's default trajectory while the water presses
    on its travel limits, through two goal switches; one iteration does not, so the check
    can fail."""
    kp = np.array([600.0, 600, 600, 600, 250, 150, 50])
    kd = np.array([50.0, 50, 50, 20, 20, 20, 10])
    sc = S.get("inertial")._replace(bottle=bottle)

    def rollout(iterations=None, ls_iterations=None):
        m = S.build_mj_model(sc)
        if iterations is not None:
            m.opt.iterations, m.opt.ls_iterations = iterations, ls_iterations
        d = mujoco.MjData(m)
        d.qpos[:7] = panda.HOME
        qs, rows, niter = [], 0, 0
        for k in range(1500):
            d.ctrl[:] = kp * (panda.GOALS[k // 500] - d.qpos[:7]) - kd * d.qvel[:7]
            mujoco.mj_step(m, d)
            qs.append(d.qpos.copy())
            rows, niter = max(rows, d.nefc), max(niter, int(d.solver_niter[0]))
        return np.array(qs), rows, niter

    capped, rows, _ = rollout()
    assert rows >= 1  # the travel limits are active rows
    assert np.abs(capped[:, 7:]).max() > bottle.travel
    default, _, niter = rollout(100, 50)
    assert niter <= S.BOTTLE_SOLVER_ITERATIONS  # MuJoCo's own solve stops within the cap
    once, _, _ = rollout(1, 1)
    assert np.abs(capped - default).max() < 1e-12
    assert np.abs(once - default).max() > 1e-3

"""Inverse kinematics and the GP data set (tiny grids; IK solutions checked with the
independent DH forward kinematics of maic_jax.kinematics)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from maic_jax import ik, kinematics, panda

#: IK settings for the tests: fewer iterations than the default, same algorithm.
CFG = ik.IKConfig(n_iter=120, n_polish=30)
#: Stated tolerance: solutions reproduce their targets to 1e-5 m (the success tolerance).
TOL = 1e-5


@pytest.fixture(scope="module")
def tiny():
    return ik.make_dataset(3, cfg=CFG)


def test_fast_fk_and_jacobian_equal_kinematics():
    q = jnp.asarray(np.random.default_rng(0).uniform(panda.Q_MIN, panda.Q_MAX, (20, 7)))
    p, J = jax.vmap(ik.fk_and_jacobian)(q)
    np.testing.assert_allclose(p, jax.vmap(kinematics.flange_position)(q), atol=1e-12)
    np.testing.assert_allclose(J, jax.vmap(kinematics.flange_jacobian)(q), atol=1e-12)


def test_solutions_reproduce_targets_and_respect_limits(tiny):
    assert tiny.ok.all(), "every point of the tiny grid in WORKSPACE is reachable"
    fk = np.asarray(jax.vmap(kinematics.flange_position)(jnp.asarray(tiny.q)))
    assert np.max(np.linalg.norm(fk - tiny.target, axis=1)) <= TOL
    np.testing.assert_allclose(tiny.ee, fk, atol=1e-12)  # labels are FK of the joints
    assert np.all(tiny.q >= panda.Q_MIN) and np.all(tiny.q <= panda.Q_MAX)
    assert np.all(tiny.q >= panda.Q_MIN + CFG.limit_margin - 1e-12)
    assert np.all(tiny.q <= panda.Q_MAX - CFG.limit_margin + 1e-12)


def test_goal_positions_give_goal_postures():
    p = np.stack([panda.dh_flange_pose(g)[:3, 3] for g in panda.GOALS])
    np.testing.assert_allclose(ik.goal_posture(p), panda.GOALS, atol=1e-12)
    res = ik.solve(p, CFG)
    assert res.ok.all()
    np.testing.assert_allclose(res.q, panda.GOALS, atol=1e-6)


def test_goals_lie_inside_the_workspace_with_margin():
    p = np.stack([panda.dh_flange_pose(g)[:3, 3] for g in panda.GOALS])
    lo = np.array([b[0] for b in ik.WORKSPACE])
    hi = np.array([b[1] for b in ik.WORKSPACE])
    assert np.all(p - lo >= 0.09) and np.all(hi - p >= 0.09)


def test_unreachable_target_is_flagged():
    res = ik.solve(np.array([[0.35, 0.1, 0.45], [1.5, 0.0, 0.5]]), CFG)
    assert res.ok.tolist() == [True, False]
    assert res.residual[1] > 0.5
    assert np.all(res.q >= panda.Q_MIN) and np.all(res.q <= panda.Q_MAX)


def test_neighbouring_points_get_neighbouring_solutions(tiny):
    # grid spacing 0.125-0.3 m at n = 3: joints move smoothly (no branch flips)
    Q = tiny.q.reshape(3, 3, 3, 7)
    assert max(np.abs(np.diff(Q, axis=a)).max() for a in range(3)) < 1.0


def test_split_and_roundtrip(tiny, tmp_path):
    assert len(tiny.train) + len(tiny.test) == tiny.ok.sum()
    assert not set(tiny.train) & set(tiny.test)
    assert abs(len(tiny.train) - 0.8 * tiny.ok.sum()) <= 1
    path = ik.save_dataset(tiny, tmp_path)
    back = ik.load_dataset(path)
    np.testing.assert_array_equal(back.q, tiny.q)
    np.testing.assert_array_equal(back.test, tiny.test)
    assert back.meta["model_hash"] == panda.model_hash()
    assert (tmp_path / "gp_data.json").is_file()


def test_bad_input(tmp_path):
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        ik.solve(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="finite"):
        ik.solve(np.array([[np.nan, 0.0, 0.5]]))
    with pytest.raises(ValueError, match="n >= 2"):
        ik.grid(1)
    with pytest.raises(ValueError, match="make_gp_data.py"):
        ik.load_dataset(tmp_path / "missing.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="unreadable"):
        ik.load_dataset(bad)

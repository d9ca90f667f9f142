"""The bundled Franka Emika Panda: model file, constants and a DH forward kinematics.

Everything here is static (numpy / mujoco), no JAX state. Angles in rad, lengths in m,
torques in Nm.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import mujoco
import numpy as np

N_JOINTS = 7

#: Modified (Craig) DH parameters (a_{i-1}, d_i, alpha_{i-1}) per joint, then the flange.
DH_TABLE = np.array(
    [
        [0.0, 0.333, 0.0],
        [0.0, 0.0, -np.pi / 2],
        [0.0, 0.316, np.pi / 2],
        [0.0825, 0.0, np.pi / 2],
        [-0.0825, 0.384, -np.pi / 2],
        [0.0, 0.0, np.pi / 2],
        [0.088, 0.0, np.pi / 2],
    ]
)
FLANGE_DH = np.array([0.0, 0.107, 0.0])

Q_MIN = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
Q_MAX = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
TAU_MAX = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
#: Franka FCI torque-rate limit, Nm/s.
TAU_RATE_MAX = 1000.0
#: Franka's documented joint velocity limits (rad/s), used to flag runaway arms.
DQ_MAX = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])

#: The paper's four goals (section "Qualitative analysis"), rad. Home = goal 4.
GOALS = np.array(
    [
        [0.45, -0.38, 0.32, -2.45, 0.14, 2.06, 1.26],
        [0.70, -0.15, 0.10, -2.65, 0.31, 2.55, 1.23],
        [-0.03, -0.73, -0.25, -2.69, -0.18, 1.83, 0.79],
        [0.31, -0.47, 0.38, -2.16, 0.14, 1.71, 1.28],
    ]
)
HOME = GOALS[3].copy()

#: Gaz et al. 2019 joint friction coefficients (identified on a real Panda).
FRICTION_FI1 = np.array([0.54615, 0.87224, 0.64068, 1.2794, 0.83904, 0.30301, 0.56489])
FRICTION_FI2 = np.array([5.1181, 9.0657, 10.136, 5.5903, 8.3469, 17.133, 10.336])
FRICTION_FI3 = np.array([0.039533, 0.025882, -0.04607, 0.036194, 0.026226, -0.021047, 0.0035526])

LINK_NAMES = tuple(f"link{i}" for i in range(8))
CAMERA_NAME = "front"
FLANGE_SITE = "flange"


def model_path() -> Path:
    """Path of the bundled MJCF file."""
    return Path(str(resources.files("maic_jax") / "assets" / "panda.xml"))


def mj_model() -> mujoco.MjModel:
    """The bundled Panda as a `mujoco.MjModel` (1 ms, contacts off, 7 torque motors)."""
    return mujoco.MjModel.from_xml_path(str(model_path()))


def mj_spec() -> mujoco.MjSpec:
    """The bundled Panda as an editable `mujoco.MjSpec` (scenarios add bodies to it)."""
    return mujoco.MjSpec.from_file(str(model_path()))


def model_hash() -> str:
    """SHA-256 of the bundled MJCF file: identifies the model learned senses were made for."""
    import hashlib

    return hashlib.sha256(model_path().read_bytes()).hexdigest()


def dh_transform(a: float, d: float, alpha: float, theta: float) -> np.ndarray:
    """Craig's modified DH link transform RotX(alpha) TransX(a) RotZ(theta) TransZ(d)."""
    ca, sa, ct, st = np.cos(alpha), np.sin(alpha), np.cos(theta), np.sin(theta)
    return np.array(
        [
            [ct, -st, 0.0, a],
            [st * ca, ct * ca, -sa, -d * sa],
            [st * sa, ct * sa, ca, d * ca],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def dh_flange_pose(q: np.ndarray) -> np.ndarray:
    """4x4 base-to-flange transform from the DH table (independent of the MJCF)."""
    T = np.eye(4)
    for (a, d, alpha), qi in zip(DH_TABLE, np.asarray(q, dtype=float), strict=True):
        T = T @ dh_transform(a, d, alpha, qi)
    return T @ dh_transform(*FLANGE_DH, 0.0)


def check_joint_goal(q: np.ndarray, name: str = "goal") -> np.ndarray:
    """Validate a joint goal: shape (7,) or (n, 7), finite, inside the joint limits."""
    q = np.asarray(q, dtype=float)
    if q.shape[-1:] != (N_JOINTS,) or q.ndim > 2:
        raise ValueError(f"{name} must have shape (7,) or (n, 7), got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError(f"{name} contains NaN or Inf: {q}")
    if np.any(q < Q_MIN) or np.any(q > Q_MAX):
        raise ValueError(f"{name} lies outside the Panda joint limits: {q}")
    return q


FRICTION_FI = (FRICTION_FI1, FRICTION_FI2, FRICTION_FI3)

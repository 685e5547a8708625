"""Rigid transforms as 4x4 homogeneous matrices, named ``T_a_b``.

``T_a_b`` is the pose of frame b in frame a: it maps b-coordinates to a-coordinates, so
``T_world_tool = T_world_base @ T_base_flange @ T_flange_tool`` reads by eye. Twists are
xi = (v, w): linear part first (mm), angular part second (rad), the order Pinocchio uses
for its ``Motion`` vectors. ``exp(xi)`` acts by left multiplication: a point p of frame a
moves to ``apply(exp(xi), p)`` ~ p + v + w x p for small xi.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "adjoint",
    "apply",
    "exp_se3",
    "exp_se3_many",
    "from_rotation_translation",
    "hat",
    "invert",
    "log_se3",
    "log_se3_many",
    "relative_twists",
    "rotation_angle",
]


def from_rotation_translation(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 transform from R : (3, 3) and t : (3,) (mm)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """T_b_a from T_a_b (4, 4), using the orthogonality of the rotation."""
    R, t = T[:3, :3], T[:3, 3]
    return from_rotation_translation(R.T, -R.T @ t)


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Map points (n, 3) given in frame b to frame a with T_a_b (4, 4)."""
    P = np.asarray(points, dtype=float)
    return P @ T[:3, :3].T + T[:3, 3]


def hat(w: np.ndarray) -> np.ndarray:
    """Skew matrix (3, 3) with hat(w) @ x = w x x."""
    return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]], dtype=float)


def exp_se3(xi: np.ndarray) -> np.ndarray:
    """4x4 transform of the twist xi = (v, w) : (6,) (mm, rad)."""
    return exp_se3_many(np.asarray(xi, dtype=float)[None])[0]


def log_se3(T: np.ndarray) -> np.ndarray:
    """Twist (6,) with exp_se3(log_se3(T)) == T, rotation angle in [0, pi]."""
    return log_se3_many(np.asarray(T, dtype=float)[None])[0]


def _left_jacobians(w: np.ndarray) -> np.ndarray:
    """Left Jacobians (N, 3, 3) of SO(3) at the rotation vectors w (N, 3)."""
    th = np.linalg.norm(w, axis=1)
    W = np.zeros((len(w), 3, 3))
    W[:, 0, 1], W[:, 0, 2], W[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    W -= np.transpose(W, (0, 2, 1))
    small = th < 1e-8
    ts = np.where(small, 1.0, th)
    a = np.where(small, 0.5, (1 - np.cos(ts)) / ts**2)
    b = np.where(small, 1 / 6.0, (ts - np.sin(ts)) / ts**3)
    return np.eye(3) + a[:, None, None] * W + b[:, None, None] * (W @ W)


def exp_se3_many(xi: np.ndarray) -> np.ndarray:
    """Transforms (N, 4, 4) of twists xi (N, 6) = (v mm, w rad): exp of each row."""
    xi = np.asarray(xi, dtype=float).reshape(-1, 6)
    w = xi[:, 3:]
    T = np.zeros((len(xi), 4, 4))
    T[:, :3, :3] = Rotation.from_rotvec(w).as_matrix()
    T[:, :3, 3] = (_left_jacobians(w) @ xi[:, :3, None])[..., 0]
    T[:, 3, 3] = 1.0
    return T


def log_se3_many(T: np.ndarray) -> np.ndarray:
    """Twists (N, 6) of transforms T (N, 4, 4), rotation angles in [0, pi]: log of each row
    (the kinematic effects take one per program sample, thousands per evaluation)."""
    T = np.asarray(T, dtype=float)
    w = Rotation.from_matrix(T[:, :3, :3]).as_rotvec()
    v = np.linalg.solve(_left_jacobians(w), T[:, :3, 3, None])[..., 0]
    return np.concatenate([v, w], axis=1)


def relative_twists(Ta: np.ndarray, Tb: np.ndarray) -> np.ndarray:
    """Twists (N, 6) of Ta Tb^-1 for transforms Ta, Tb (N, 4, 4): the left twist from each
    pose of Tb to the same row of Ta."""
    Ra, Rb = Ta[:, :3, :3], Tb[:, :3, :3]
    R = Ra @ np.transpose(Rb, (0, 2, 1))
    T = np.zeros_like(Ta, dtype=float)
    T[:, :3, :3] = R
    T[:, :3, 3] = Ta[:, :3, 3] - (R @ Tb[:, :3, 3, None])[..., 0]
    T[:, 3, 3] = 1.0
    return log_se3_many(T)


def adjoint(T: np.ndarray) -> np.ndarray:
    """6x6 adjoint: a twist xi_b in frame b is Ad(T_a_b) @ xi_b in frame a."""
    R, t = T[:3, :3], T[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[:3, 3:] = hat(t) @ R
    A[3:, 3:] = R
    return A


def rotation_angle(T: np.ndarray) -> float:
    """Rotation angle of a transform (rad, in [0, pi])."""
    return float(np.linalg.norm(Rotation.from_matrix(T[:3, :3]).as_rotvec()))

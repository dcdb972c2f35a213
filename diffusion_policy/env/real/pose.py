"""Rotation-vector pose arithmetic for the real cell (UR convention: ``[x, y, z, rx, ry, rz]``).

Pure functions on numpy arrays, shared by the UR10e controller (orientation checks, the slew of the
commanded orientation) and the ur_rtde fake (flange/TCP transforms). Angles in radians.
"""
from __future__ import annotations

import math

import numpy as np


def rotvec_to_matrix(rv) -> np.ndarray:
    """Rodrigues: a rotation vector (axis * angle) to its 3x3 rotation matrix."""
    x, y, z = (float(v) for v in np.asarray(rv, dtype=np.float64).reshape(3))
    angle = math.sqrt(x * x + y * y + z * z)
    if angle < 1e-12:
        return np.eye(3)
    x, y, z = x / angle, y / angle, z / angle
    s, c = math.sin(angle), math.cos(angle)
    v = 1.0 - c  # scalar Rodrigues: this runs several times per 4 ms servo cycle
    return np.array([[c + x * x * v, x * y * v - z * s, x * z * v + y * s],
                     [y * x * v + z * s, c + y * y * v, y * z * v - x * s],
                     [z * x * v - y * s, z * y * v + x * s, c + z * z * v]])


def matrix_to_rotvec(r) -> np.ndarray:
    """The rotation vector of a 3x3 rotation matrix (angle in [0, pi])."""
    r = np.asarray(r, dtype=np.float64).reshape(3, 3)
    cos = max(-1.0, min(1.0, 0.5 * (float(r[0, 0] + r[1, 1] + r[2, 2]) - 1.0)))
    angle = math.acos(cos)
    if angle < 1e-9:
        return np.zeros(3)
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])  # 2 sin(angle) k
    if angle > 0.5 * math.pi:
        # sin(angle) -> 0 near a half turn: take the axis from k k^T = (sym(R) - cos I)/(1 - cos)
        kk = (0.5 * (r + r.T) - cos * np.eye(3)) / (1.0 - cos)
        i = int(np.argmax(np.diag(kk)))
        axis = kk[:, i] / math.sqrt(max(kk[i, i], 1e-15))
        axis /= np.linalg.norm(axis)
        if float(axis @ w) < 0:
            axis = -axis
        return axis * angle
    return w / (2.0 * math.sin(angle)) * angle


def rotation_angle_between(rv_a, rv_b) -> float:
    """The angle (rad, [0, pi]) of the rotation taking orientation ``rv_a`` to ``rv_b``."""
    rel = rotvec_to_matrix(rv_a).T @ rotvec_to_matrix(rv_b)
    return math.acos(max(-1.0, min(1.0, 0.5 * (float(np.trace(rel)) - 1.0))))


def rotate_toward(rv_from, rv_to, max_angle: float) -> np.ndarray:
    """Orientation ``rv_from`` turned toward ``rv_to`` by at most ``max_angle`` (geodesic)."""
    ra = rotvec_to_matrix(rv_from)
    rel = matrix_to_rotvec(ra.T @ rotvec_to_matrix(rv_to))
    angle = float(np.linalg.norm(rel))
    if angle <= max_angle:
        return np.asarray(rv_to, dtype=np.float64).reshape(3).copy()
    return matrix_to_rotvec(ra @ rotvec_to_matrix(rel * (max_angle / angle)))


def pose_to_matrix(pose) -> np.ndarray:
    pose = np.asarray(pose, dtype=np.float64).reshape(6)
    m = np.eye(4)
    m[:3, :3] = rotvec_to_matrix(pose[3:])
    m[:3, 3] = pose[:3]
    return m


def matrix_to_pose(m) -> np.ndarray:
    m = np.asarray(m, dtype=np.float64).reshape(4, 4)
    return np.concatenate([m[:3, 3], matrix_to_rotvec(m[:3, :3])])


def pose_trans(a, b) -> np.ndarray:
    """UR's ``pose_trans(a, b)``: pose ``b`` expressed in frame ``a`` (``a * b``)."""
    return matrix_to_pose(pose_to_matrix(a) @ pose_to_matrix(b))


def pose_inv(a) -> np.ndarray:
    """UR's ``pose_inv``."""
    m = pose_to_matrix(a)
    rt = m[:3, :3].T  # a rigid transform's inverse: (R^T, -R^T t)
    return np.concatenate([-(rt @ m[:3, 3]), matrix_to_rotvec(rt)])

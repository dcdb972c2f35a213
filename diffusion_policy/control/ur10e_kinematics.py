"""UR10e kinematics from Universal Robots' published DH parameters, and its joint limits.

Pure numpy, no simulator and no device: the simulated arm is built from these parameters
(``env/sim/ur10e.py``), and trajectories for the real and simulated cells are checked against the
joint limits through them (``control/trajectory.py``).
"""
from __future__ import annotations

import numpy as np

# Universal Robots UR10e DH parameters (metres, radians), joints 1..6.
DH_D = np.array([0.1807, 0.0, 0.0, 0.17415, 0.11985, 0.11655])
DH_A = np.array([0.0, -0.6127, -0.57155, 0.0, 0.0, 0.0])
DH_ALPHA = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])
JOINT_NAMES = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint",
               "wrist_1_joint", "wrist_2_joint", "wrist_3_joint")
# Limits as in UR's description package (elbow +-180 deg, others +-360 deg), rad.
JOINT_LIMITS = np.array([[-2 * np.pi, 2 * np.pi], [-2 * np.pi, 2 * np.pi], [-np.pi, np.pi],
                         [-2 * np.pi, 2 * np.pi], [-2 * np.pi, 2 * np.pi], [-2 * np.pi, 2 * np.pi]])
# UR10e joint speed limits (UR datasheet): base and shoulder 120 deg/s, elbow and wrists 180 deg/s.
JOINT_SPEED_LIMITS_RAD_S = np.radians([120.0, 120.0, 180.0, 180.0, 180.0, 180.0])
# Tool frame pointing down with jaw pairs along the base y axis: tool x = -X, y = +Y, z = -Z.
TOOL_DOWN_R = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])


def dh_transform(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array([[ct, -st * ca, st * sa, a * ct],
                     [st, ct * ca, -ct * sa, a * st],
                     [0.0, sa, ca, d],
                     [0.0, 0.0, 0.0, 1.0]])


def forward_kinematics(q, tool=np.eye(4)) -> np.ndarray:
    """Base -> flange (times ``tool``) homogeneous transform for joint angles ``q`` (6,)."""
    T = np.eye(4)
    for i in range(6):
        T = T @ dh_transform(q[i], DH_D[i], DH_A[i], DH_ALPHA[i])
    return T @ tool


def forward_kinematics_batch(q, tool=np.eye(4)) -> np.ndarray:
    """:func:`forward_kinematics` for many joint vectors at once: ``q`` (n, 6) -> (n, 4, 4)."""
    q = np.atleast_2d(np.asarray(q, dtype=np.float64))
    n = len(q)
    T = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    for i in range(6):
        ct, st = np.cos(q[:, i]), np.sin(q[:, i])
        ca, sa = np.cos(DH_ALPHA[i]), np.sin(DH_ALPHA[i])
        A = np.zeros((n, 4, 4))
        A[:, 0, 0], A[:, 0, 1], A[:, 0, 2], A[:, 0, 3] = ct, -st * ca, st * sa, DH_A[i] * ct
        A[:, 1, 0], A[:, 1, 1], A[:, 1, 2], A[:, 1, 3] = st, ct * ca, -ct * sa, DH_A[i] * st
        A[:, 2, 1], A[:, 2, 2], A[:, 2, 3] = sa, ca, DH_D[i]
        A[:, 3, 3] = 1.0
        T = T @ A
    return T @ tool


def solve_ik(target_pos, target_R, q0, tool=np.eye(4), iters: int = 200,
             tol: float = 1e-10) -> np.ndarray:
    """Damped least-squares IK (numerical Jacobian) for a tool pose in the base frame; stops once
    the pose error (m and rad) is below ``tol``. The Jacobian's seven forward-kinematics
    evaluations go in one batch."""
    q = np.asarray(q0, dtype=np.float64).copy()
    target_pos = np.asarray(target_pos, dtype=np.float64)
    h = 1e-6
    for _ in range(iters):
        Ts = forward_kinematics_batch(np.vstack([q, q + h * np.eye(6)]), tool)
        dp = target_pos - Ts[:, :3, 3]
        Re = target_R @ np.transpose(Ts[:, :3, :3], (0, 2, 1))
        dr = 0.5 * np.stack([Re[:, 2, 1] - Re[:, 1, 2], Re[:, 0, 2] - Re[:, 2, 0],
                             Re[:, 1, 0] - Re[:, 0, 1]], axis=1)
        e_all = np.hstack([dp, dr])
        e = e_all[0]
        if np.linalg.norm(e) < tol:
            break
        J = (e_all[1:] - e).T / -h
        q = q + np.linalg.solve(J.T @ J + 1e-6 * np.eye(6), J.T @ e)
    return q


def solve_ik_batch(target_pos, target_R, q0, tool=np.eye(4), iters: int = 30,
                   tol: float = 1e-10) -> tuple[np.ndarray, np.ndarray]:
    """:func:`solve_ik` for many tool positions at once (one orientation): ``target_pos`` (n, 3)
    from seeds ``q0`` (n, 6), every Newton step of all of them in one forward-kinematics batch.
    Returns ``(q (n, 6), pose error (n,))``; a seed near its solution converges in a few steps."""
    tp = np.atleast_2d(np.asarray(target_pos, dtype=np.float64))
    q = np.atleast_2d(np.asarray(q0, dtype=np.float64)).copy()
    n = len(q)
    h = 1e-6
    err = np.full(n, np.inf)
    todo = np.arange(n)
    for _ in range(iters):
        qs = q[todo]
        m = len(qs)
        probe = np.concatenate([qs[:, None, :], qs[:, None, :] + h * np.eye(6)[None]], axis=1)
        Ts = forward_kinematics_batch(probe.reshape(-1, 6), tool).reshape(m, 7, 4, 4)
        dp = tp[todo, None, :] - Ts[:, :, :3, 3]
        Re = target_R @ np.swapaxes(Ts[:, :, :3, :3], -1, -2)
        dr = 0.5 * np.stack([Re[..., 2, 1] - Re[..., 1, 2], Re[..., 0, 2] - Re[..., 2, 0],
                             Re[..., 1, 0] - Re[..., 0, 1]], axis=-1)
        e_all = np.concatenate([dp, dr], axis=-1)  # (m, 7, 6)
        e = e_all[:, 0]
        err[todo] = np.linalg.norm(e, axis=1)
        going = err[todo] >= tol
        if not going.any():
            break
        todo, e, e_all = todo[going], e[going], e_all[going]
        J = np.swapaxes(e_all[:, 1:] - e[:, None, :], 1, 2) / -h  # (k, 6 errors, 6 joints)
        JT = np.swapaxes(J, 1, 2)
        step = np.linalg.solve(JT @ J + 1e-6 * np.eye(6), (JT @ e[..., None]))[..., 0]
        q[todo] = q[todo] + step
    else:  # the last step's error, for the points that were still going
        T = forward_kinematics_batch(q[todo], tool)
        dp = tp[todo] - T[:, :3, 3]
        Re = target_R @ np.swapaxes(T[:, :3, :3], -1, -2)
        dr = 0.5 * np.stack([Re[:, 2, 1] - Re[:, 1, 2], Re[:, 0, 2] - Re[:, 2, 0],
                             Re[:, 1, 0] - Re[:, 0, 1]], axis=-1)
        err[todo] = np.linalg.norm(np.concatenate([dp, dr], axis=-1), axis=1)
    return q, err


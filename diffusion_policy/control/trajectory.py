"""Time-parameterized tool paths for the rehang: corners blended, timed time-optimally under the
UR10e's joint speed and acceleration limits and the TCP's speed and acceleration limits (toppra),
and shaped against the hanging carcass's swing (a zero-vibration input shaper).

Pure: no simulator and no device. The path is checked in joint space through the arm's
kinematics (``ur10e_kinematics``): every sample is solved for the tool-down pose, and the limits
apply to those joint angles' derivatives, not only to the TCP. Usage::

    from diffusion_policy.control.trajectory import MotionLimits, timed_path
    times_s, pos_m = timed_path(waypoints_m, MotionLimits(), blend_m=0.05, dt_s=0.01)
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from diffusion_policy.action import trapezoid_duration, trapezoid_progress
from diffusion_policy.control.ur10e_kinematics import (JOINT_SPEED_LIMITS_RAD_S, TOOL_DOWN_R,
                                                       forward_kinematics, solve_ik,
                                                       solve_ik_batch)

# a tool-down elbow-up seed over the table (the simulated cell's home shape)
Q_SEED = np.array([np.pi, -2.0, 2.0, -1.5708, -1.5708, np.pi / 2])
TCP_OFFSET_M = 0.20  # flange -> jaw centre of the dual-jaw gripper (the cells' tcp_offset)


@dataclass
class MotionLimits:
    """What a rehang may ask of the arm. ``speed_scale`` scales every speed (accelerations by its
    square): 1 is the fastest the limits allow, smaller is the same path slower."""

    tcp_speed_mps: float = 1.0  # the UR10e's TCP is rated about 1 m/s
    tcp_accel_mps2: float = 2.0  # per base axis, corners' centripetal part included
    joint_speed_rad_s: Sequence[float] = tuple(JOINT_SPEED_LIMITS_RAD_S)
    joint_accel_rad_s2: Sequence[float] = (4.0,) * 6  # well inside what the arm can do loaded
    speed_scale: float = 1.0
    tcp_offset_m: float = TCP_OFFSET_M

    def __post_init__(self):
        if not 0 < self.speed_scale <= 1:
            raise ValueError(f"speed_scale={self.speed_scale}: use (0, 1]")
        for name in ("tcp_speed_mps", "tcp_accel_mps2"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if len(self.joint_speed_rad_s) != 6 or len(self.joint_accel_rad_s2) != 6:
            raise ValueError("joint_speed_rad_s and joint_accel_rad_s2 need 6 values each")

    def scaled(self) -> tuple[float, float, np.ndarray, np.ndarray]:
        k = self.speed_scale
        return (self.tcp_speed_mps * k, self.tcp_accel_mps2 * k * k,
                np.asarray(self.joint_speed_rad_s, float) * k,
                np.asarray(self.joint_accel_rad_s2, float) * k * k)

    def tool(self) -> np.ndarray:
        t = np.eye(4)
        t[2, 3] = self.tcp_offset_m
        return t


def blended_path(waypoints_m, blend_m: float | Sequence[float], step_m: float = 0.005) -> np.ndarray:
    """Dense points along straight segments between ``waypoints_m`` (N, 3), each interior corner
    replaced by a quadratic Bezier blend starting and ending ``r`` from it (``r`` = ``blend_m`` for
    that corner, at most 45 % of either adjacent segment). The blend stays inside the corner's
    triangle, so it never leaves the convex hull of the waypoints."""
    w = np.asarray(waypoints_m, dtype=np.float64).reshape(-1, 3)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(w, axis=0), axis=1) > 1e-9])
    w = w[keep]
    if len(w) < 2:
        return w.copy()
    n_corner = len(w) - 2
    radii = np.broadcast_to(np.asarray(blend_m, dtype=np.float64), (max(n_corner, 1),))
    pieces = [w[:1]]
    start = w[0]
    for i in range(1, len(w) - 1):
        a, c, b = w[i - 1], w[i], w[i + 1]
        la, lb = np.linalg.norm(c - a), np.linalg.norm(b - c)
        r = min(float(radii[i - 1]), 0.45 * la, 0.45 * lb)
        p_in = c - (c - a) / la * r
        p_out = c + (b - c) / lb * r
        pieces.append(_line(start, p_in, step_m)[1:])
        if r > 0:
            u = np.linspace(0.0, 1.0, max(3, int(np.ceil(2 * r / step_m)) + 1))[:, None]
            pieces.append(((1 - u) ** 2 * p_in + 2 * u * (1 - u) * c + u ** 2 * p_out)[1:])
        start = p_out
    pieces.append(_line(start, w[-1], step_m)[1:])
    out = np.concatenate(pieces)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(out, axis=0), axis=1) > 1e-9])
    return out[keep]


def _line(a, b, step_m: float) -> np.ndarray:
    n = max(1, int(np.ceil(np.linalg.norm(b - a) / step_m)))
    return a + (b - a) * np.linspace(0.0, 1.0, n + 1)[:, None]


def joint_path(points_m: np.ndarray, limits: MotionLimits, q_seed=Q_SEED,
               stride: int = 8) -> np.ndarray:
    """Tool-down joint angles (len, 6) along ``points_m``, on one branch: every ``stride``-th point
    is solved from the one before it, the points between them from the joint-space interpolation
    of those two, all at once (``solve_ik_batch``); a stretch that does not converge, or whose
    joints jump, is solved point by point instead. Raises if a point cannot be reached."""
    tool = limits.tool()
    pts = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    n = len(pts)
    out = np.empty((n, 6))
    knots = sorted(set(range(0, n, max(1, int(stride)))) | {n - 1})
    q = np.asarray(q_seed, dtype=np.float64)
    for k, i in enumerate(knots):  # the knots, each from the previous: the branch is kept
        q = solve_ik(pts[i], TOOL_DOWN_R, q, tool, iters=200 if k == 0 else 30, tol=1e-9)
        _check_reached(forward_kinematics(q, tool)[:3, 3], pts[i])
        out[i] = q
    inner = np.setdiff1d(np.arange(n), knots)
    if len(inner):
        lo = np.asarray(knots)[np.searchsorted(knots, inner) - 1]
        hi = np.asarray(knots)[np.searchsorted(knots, inner)]
        w = ((inner - lo) / (hi - lo))[:, None]
        seed = (1 - w) * out[lo] + w * out[hi]
        q_in, err = solve_ik_batch(pts[inner], TOOL_DOWN_R, seed, tool, iters=30, tol=1e-9)
        out[inner] = q_in
        # a seed that slid onto another branch shows as a jump from its knot: redo those stretches
        step = np.abs(out[inner] - seed).max(axis=1)
        bad = np.unique(lo[(err > 1e-7) | (step > 0.2)])
        for a in bad:
            b = knots[knots.index(a) + 1]
            q = out[a]
            for i in range(a + 1, b):
                q = solve_ik(pts[i], TOOL_DOWN_R, q, tool, iters=30, tol=1e-9)
                _check_reached(forward_kinematics(q, tool)[:3, 3], pts[i])
                out[i] = q
    return out


def _check_reached(reached, p) -> None:
    err = float(np.linalg.norm(reached - p))
    if err > 1e-5:
        raise ValueError(f"rehang path point {np.round(p, 3).tolist()} is out of the UR10e's "
                         f"reach with the tool down ({err * 1e3:.1f} mm off)")


def time_optimal(points_m: np.ndarray, limits: MotionLimits, q_seed=Q_SEED):
    """Time-optimal timing of a dense path, rest to rest, under ``limits`` (toppra, TOPP-RA).

    The path is parameterized by its arc length ``s`` and carries, as one 10-D path, the joint
    angles (joint speed and acceleration limits), the TCP position (per-axis TCP acceleration)
    and ``s`` itself (TCP speed: ``ds/dt``). Returns ``(duration_s, f)`` with ``f(t)`` the
    (len(t), 3) TCP positions."""
    import toppra
    import toppra.algorithm
    import toppra.constraint

    toppra.setup_logging("WARNING")
    pts = np.asarray(points_m, dtype=np.float64)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    q = joint_path(pts, limits, q_seed)
    v_tcp, a_tcp, qd, qdd = limits.scaled()
    big = 1e3  # no separate speed limit per axis: the arc-length dimension carries the TCP speed
    vlim = np.concatenate([qd, [big] * 3, [v_tcp]])
    alim = np.concatenate([qdd, [a_tcp] * 3, [a_tcp]])
    path = toppra.SplineInterpolator(s, np.hstack([q, pts, s[:, None]]))
    # constraints hold at the grid points: every path point is one, so a tight blend is not skipped
    grid = np.unique(np.concatenate([s, np.linspace(0.0, s[-1], 100)]))
    algo = toppra.algorithm.TOPPRA(
        [toppra.constraint.JointVelocityConstraint(np.stack([-vlim, vlim], 1)),
         toppra.constraint.JointAccelerationConstraint(np.stack([-alim, alim], 1))],
        path, gridpoints=grid, parametrizer="ParametrizeConstAccel")
    traj = algo.compute_trajectory(0.0, 0.0)
    if traj is None:
        raise RuntimeError("toppra found no feasible timing for the rehang path; lower its speed")

    def f(t):
        return np.asarray(traj(np.clip(np.atleast_1d(t), 0.0, traj.duration)))[:, 6:9]

    return float(traj.duration), f


def zv_shaper(period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-vibration input shaper (two equal impulses half a period apart) for an undamped swing
    of ``period_s``: a path convolved with it leaves the pendulum at rest when the path stops."""
    return np.array([0.0, 0.5 * period_s]), np.array([0.5, 0.5])


def box_shaper(smooth_s: float, n: int = 11) -> tuple[np.ndarray, np.ndarray]:
    """A moving average over ``smooth_s`` as ``n`` equal impulses: a path convolved with it ramps
    each acceleration step over ``smooth_s`` (jerk <= the acceleration limit / ``smooth_s``)."""
    return np.linspace(0.0, smooth_s, n), np.full(n, 1.0 / n)


def shaper(period_s: float | None = None, smooth_s: float | None = None):
    """The impulses ``(delays_s, amplitudes)`` of the ZV shaper for ``period_s`` convolved with the
    moving average over ``smooth_s`` (either may be None or 0: left out)."""
    delays, amps = np.zeros(1), np.ones(1)
    parts = ([zv_shaper(period_s)] if period_s else []) + ([box_shaper(smooth_s)] if smooth_s else [])
    for d, a in parts:
        delays = (delays[:, None] + d[None, :]).ravel()
        amps = (amps[:, None] * a[None, :]).ravel()
    return delays, amps


SHAPE_AXES = {"xyz": (0, 1, 2), "xy": (0, 1)}


def shaped(f, duration_s: float, period_s: float | None, smooth_s: float | None = None,
           axes: str = "xyz"):
    """``f`` convolved with the ZV shaper for ``period_s`` and a moving average over
    ``smooth_s`` (None or 0: left out), on the base-frame ``axes`` (``SHAPE_AXES``). Each shaped
    coordinate is a weighted average of the path's, so no axis's speed or acceleration exceeds
    the unshaped path's; the motion takes half a period plus ``smooth_s`` longer.

    ``axes="xy"`` shapes only the horizontal motion, which is what swings a hanging load (a crane
    shapes its trolley, not its hoist): the height keeps the unshaped timing, so the load rises
    first and goes sideways later, never lower at a given horizontal distance than the path
    itself. The three axes' speeds then peak at different times, so the TCP's speed may reach
    the vector sum: ``plan_move`` checks it."""
    if not period_s and not smooth_s:
        return duration_s, f
    if axes not in SHAPE_AXES:
        raise ValueError(f"shaped axes={axes!r}: use one of {', '.join(SHAPE_AXES)}")
    delays, amps = shaper(period_s, smooth_s)
    keep = [i for i in range(3) if i not in SHAPE_AXES[axes]]

    def g(t):
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        out = sum(a * f(t - d) for d, a in zip(delays, amps))
        if keep:
            out[:, keep] = f(t)[:, keep]
        return out

    return duration_s + float(delays.max()), g


@dataclass
class JointCheck:
    """Largest joint speed and acceleration of a sampled tool path, as fractions of the limits."""

    max_speed_frac: float
    max_accel_frac: float
    max_speed_rad_s: list = field(default_factory=list)
    max_accel_rad_s2: list = field(default_factory=list)
    q_end: np.ndarray | None = None  # joint angles at the last sample

    @property
    def within(self) -> bool:
        return self.max_speed_frac <= 1.0 + 1e-6 and self.max_accel_frac <= 1.0 + 1e-6


def check_joint_limits(times_s, pos_m, limits: MotionLimits, q_seed=Q_SEED) -> JointCheck:
    """Solve the sampled path in joint space and compare finite-difference speeds and
    accelerations with the UR10e limits (unscaled: what the arm may do at all)."""
    t = np.asarray(times_s, dtype=np.float64)
    q = joint_path(np.asarray(pos_m, dtype=np.float64), limits, q_seed)
    qd = np.gradient(q, t, axis=0)
    qdd = np.gradient(qd, t, axis=0)
    vmax = np.abs(qd).max(axis=0)
    amax = np.abs(qdd).max(axis=0)
    return JointCheck(float(np.max(vmax / np.asarray(limits.joint_speed_rad_s))),
                      float(np.max(amax / np.asarray(limits.joint_accel_rad_s2))),
                      vmax.tolist(), amax.tolist(), q[-1].copy())


@dataclass
class TimedMove:
    """One rest-to-rest move of a rehang: ``f(t)`` for ``t`` in ``[0, duration_s]``."""

    duration_s: float
    f: object
    points_m: np.ndarray  # the dense geometric path it follows
    q_end: np.ndarray | None = None  # joint angles at its end (the next move's IK seed)

    def at(self, t) -> np.ndarray:
        return self.f(np.clip(np.atleast_1d(np.asarray(t, dtype=np.float64)), 0.0,
                              self.duration_s))


def _excess(t, p, limits: MotionLimits, q_seed) -> tuple[float, JointCheck]:
    """How far a sampled move goes past ``limits`` (joint speed, joint acceleration as the speed
    it implies, TCP speed; <= 1: within), with its joint check: the re-plan test of
    ``plan_move`` and ``straight_move``."""
    chk = check_joint_limits(t, p, limits, q_seed)
    tcp_speed = float(np.linalg.norm(np.gradient(p, t, axis=0), axis=1).max())
    k = limits.speed_scale
    return max(chk.max_speed_frac / k, np.sqrt(chk.max_accel_frac) / k,
               tcp_speed / (limits.tcp_speed_mps * k)), chk


def plan_move(waypoints_m, limits: MotionLimits, blend_m=0.0, swing_period_s: float | None = None,
              q_seed=Q_SEED, smooth_s: float | None = None, margin: float = 0.9, tries: int = 4,
              step_m: float = 0.01, check_dt_s: float = 0.02, shape_axes: str = "xyz") -> TimedMove:
    """A blended, time-optimal, optionally swing-shaped (on ``shape_axes``, see ``shaped``) and
    jerk-limited (``smooth_s``) move through ``waypoints_m``, checked in joint space: planned at
    ``margin`` of the limits on a path sampled every ``step_m``, sampled every ``check_dt_s``,
    solved for the joint angles and, if a finite-difference joint speed or acceleration or the
    TCP's speed still exceeds a limit (between toppra's grid points, or where partial shaping
    adds the axes' speeds up), planned again slower until it does not."""
    pts = blended_path(waypoints_m, blend_m, step_m)
    if len(pts) < 2:
        p = np.asarray(waypoints_m, dtype=np.float64).reshape(-1, 3)[-1]
        return TimedMove(0.0, lambda t: np.tile(p, (len(np.atleast_1d(t)), 1)), pts,
                         np.asarray(q_seed, dtype=np.float64))
    scale = margin
    for _ in range(tries):
        lim = dataclasses.replace(limits, speed_scale=limits.speed_scale * scale)
        duration, f = time_optimal(pts, lim, q_seed)
        duration, f = shaped(f, duration, swing_period_s, smooth_s, shape_axes)
        t = np.linspace(0.0, duration, max(3, int(np.ceil(duration / check_dt_s)) + 1))
        over, chk = _excess(t, f(t), limits, q_seed)
        if over <= 1.0 + 1e-6:
            return TimedMove(duration, f, pts, chk.q_end)
        scale *= 0.97 / over
    raise RuntimeError(f"rehang move through {np.round(waypoints_m, 3).tolist()} still exceeds the "
                       f"UR10e limits after {tries} plans; lower the speed")


def straight_move(a_m, b_m, limits: MotionLimits, start_accel_mps2: float, q_seed=Q_SEED,
                  margin: float = 0.9, tries: int = 4, check_dt_s: float = 0.01) -> TimedMove:
    """A rest-to-rest straight move from ``a_m`` to ``b_m`` at ``limits.tcp_speed_mps``, that
    speeds up at ``start_accel_mps2`` and brakes at ``limits.tcp_accel_mps2`` (both times the
    scale squared), so a slide that must stop gently can still leave briskly. Planned at
    ``margin`` of the limits and checked in joint space as ``plan_move`` is."""
    a = np.asarray(a_m, dtype=np.float64).reshape(3)
    b = np.asarray(b_m, dtype=np.float64).reshape(3)
    if not start_accel_mps2 > 0:
        raise ValueError(f"straight_move start_accel_mps2={start_accel_mps2}: must be positive")
    d = float(np.linalg.norm(b - a))
    if d < 1e-9:
        return TimedMove(0.0, lambda t: np.tile(b, (len(np.atleast_1d(t)), 1)), np.stack([a, b]),
                         np.asarray(q_seed, dtype=np.float64))
    u = (b - a) / d
    scale = margin
    for _ in range(tries):
        k = limits.speed_scale * scale
        v, a1, a2 = limits.tcp_speed_mps * k, start_accel_mps2 * k * k, limits.tcp_accel_mps2 * k * k
        duration = trapezoid_duration(d, v, a1, a2)

        def f(t, v=v, a1=a1, a2=a2):
            return a + trapezoid_progress(np.atleast_1d(t), d, v, a1, a2)[:, None] * u

        t = np.linspace(0.0, duration, max(3, int(np.ceil(duration / check_dt_s)) + 1))
        over, chk = _excess(t, f(t), limits, q_seed)
        if over <= 1.0 + 1e-6:
            return TimedMove(duration, f, np.stack([a, b]), chk.q_end)
        scale *= 0.97 / over
    raise RuntimeError(f"straight move {np.round(a, 3).tolist()} -> {np.round(b, 3).tolist()} still "
                       f"exceeds the UR10e limits after {tries} plans; lower the speed")


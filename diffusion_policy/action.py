"""The one action interface of ChicGrasp: ``[x, y, z, g_L, g_R]``.

Position is the end-effector (TCP) position in the robot base frame, metres; ``g_L``/``g_R`` are
the left/right jaw bits, 1 = closed. Datasets store it, policies predict it, both cells execute it.
This module owns the layout, jaw thresholding, stable-grasp detection, the workspace clamp and the
scripted rehang trajectory; it must stay pure (no I/O, no device or simulator imports).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

ACTION_DIM = 5
POS = slice(0, 3)  # x, y, z in the robot base frame, metres
JAWS = slice(3, 5)  # g_L, g_R
JAW_LEFT = 3
JAW_RIGHT = 4
ACTION_NAMES = ("x", "y", "z", "g_L", "g_R")

JAW_FORMS = ("logit", "normalized", "prob", "bit")


def _xp(a):
    """numpy or torch namespace for ``a`` (torch imported lazily: the real stack may not need it)."""
    if isinstance(a, np.ndarray) or np.isscalar(a):
        return np
    import torch

    if isinstance(a, torch.Tensor):
        return torch
    raise TypeError(f"expected a numpy array or torch tensor, got {type(a).__name__}")


def split_action(action):
    """``(..., 5) -> (pos (..., 3), jaws (..., 2))``; works on numpy arrays and torch tensors."""
    if action.shape[-1] != ACTION_DIM:
        raise ValueError(f"action has last dimension {action.shape[-1]}, expected {ACTION_DIM} "
                         f"({', '.join(ACTION_NAMES)})")
    return action[..., POS], action[..., JAWS]


def merge_action(pos, jaws):
    """Inverse of :func:`split_action`."""
    xp = _xp(pos)
    if pos.shape[-1] != 3 or jaws.shape[-1] != 2:
        raise ValueError(f"merge_action needs pos (...,3) and jaws (...,2), got {tuple(pos.shape)}"
                         f" and {tuple(jaws.shape)}")
    if xp is np:
        return np.concatenate([pos, np.asarray(jaws, dtype=pos.dtype)], axis=-1)
    return xp.cat([pos, jaws.to(pos.dtype)], dim=-1)


def binarize_jaws(jaws, form: str = "logit"):
    """Jaw values -> {0., 1.} of the same type and dtype (1 = closed).

    ``logit``: the paper's rule ``sigmoid(g) > 0.5``, i.e. ``g > 0``. ``normalized``: the
    LinearNormalizer maps bit 0 -> -1 and 1 -> +1, so the rule is again ``g > 0``. ``prob``:
    ``g > 0.5``. ``bit``: raw 0/1 values (e.g. from a teleop device), thresholded at 0.5.
    """
    if form not in JAW_FORMS:
        raise ValueError(f"unknown jaw form {form!r}; use one of {JAW_FORMS}")
    threshold = 0.0 if form in ("logit", "normalized") else 0.5
    closed = jaws > threshold
    xp = _xp(jaws)
    if xp is np:
        dtype = jaws.dtype if np.issubdtype(np.asarray(jaws).dtype, np.floating) else np.float32
        return np.asarray(closed, dtype=dtype)
    return closed.to(jaws.dtype if jaws.is_floating_point() else xp.float32)


def binarize_action(action, form: str = "logit"):
    """Copy of ``action`` with its jaw dimensions binarized (position untouched)."""
    xp = _xp(action)
    out = action.copy() if xp is np else action.clone()
    out[..., JAWS] = binarize_jaws(action[..., JAWS], form)
    return out


class StableGraspDetector:
    """Fires once both jaws have been commanded closed for ``k`` consecutive control steps.

    The paper's switch from the learned pick to the scripted rehang (k = 3). Any step with either
    jaw open resets the count. Feed it binarized commands, one control step at a time.
    """

    def __init__(self, k: int = 3):
        if k < 1:
            raise ValueError(f"StableGraspDetector needs k >= 1, got {k}")
        self.k = int(k)
        self.count = 0

    def reset(self) -> None:
        self.count = 0

    @property
    def fired(self) -> bool:
        return self.count >= self.k

    def update(self, jaws: Sequence[float]) -> bool:
        """Register one step's commanded jaw bits ``(g_L, g_R)``; True once stable."""
        both_closed = bool(jaws[0] > 0.5 and jaws[1] > 0.5)
        self.count = self.count + 1 if both_closed else 0
        return self.fired

    def first_fire_index(self, actions: np.ndarray) -> int | None:
        """Feed a chunk of (binarized) actions; index of the step at which it fires, else None.

        The state carries over, so a chunk boundary does not restart the count.
        """
        for i, a in enumerate(np.asarray(actions)):
            if self.update(a[JAWS]):
                return i
        return None


@dataclass
class ClampReport:
    """What :meth:`WorkspaceBox.clamp` changed, cumulative over calls."""

    n_calls: int = 0
    n_box_clamped: int = 0  # targets moved back inside the box
    n_step_limited: int = 0  # targets shortened to the maximum step
    n_rejected: int = 0  # non-finite targets replaced by the previous position

    def as_dict(self) -> dict:
        return dict(n_calls=self.n_calls, n_box_clamped=self.n_box_clamped,
                    n_step_limited=self.n_step_limited, n_rejected=self.n_rejected)


class WorkspaceBox:
    """Axis-aligned workspace box (base frame, metres) and maximum step per control cycle.

    ``clamp(target, previous)`` returns a safe position target: non-finite targets hold
    ``previous``; the step from ``previous`` is limited to ``max_step_m`` (Euclidean); the result
    is clipped into the box. Counts of what was changed accumulate in ``report``.
    """

    def __init__(self, low_m: Sequence[float], high_m: Sequence[float],
                 max_step_m: float | None = None):
        self.low = np.asarray(low_m, dtype=np.float64).reshape(3)
        self.high = np.asarray(high_m, dtype=np.float64).reshape(3)
        if not np.all(self.low < self.high):
            raise ValueError(f"workspace box needs low < high on every axis, got low={self.low}, "
                             f"high={self.high}")
        if max_step_m is not None and max_step_m <= 0:
            raise ValueError(f"max_step_m must be positive, got {max_step_m}")
        self.max_step_m = max_step_m
        self.report = ClampReport()

    def contains(self, pos, tol: float = 1e-9) -> bool:
        pos = np.asarray(pos, dtype=np.float64)
        return bool(np.all(pos >= self.low - tol) and np.all(pos <= self.high + tol))

    def clamp(self, target, previous=None) -> np.ndarray:
        target = np.asarray(target, dtype=np.float64).reshape(3)
        self.report.n_calls += 1
        if not np.all(np.isfinite(target)):
            self.report.n_rejected += 1
            if previous is None:
                return np.clip(np.where(np.isfinite(target), target, self.low), self.low, self.high)
            return np.clip(np.asarray(previous, dtype=np.float64).reshape(3), self.low, self.high)
        out = target
        if previous is not None and self.max_step_m is not None:
            prev = np.asarray(previous, dtype=np.float64).reshape(3)
            step = out - prev
            dist = float(np.linalg.norm(step))
            if dist > self.max_step_m:
                out = prev + step * (self.max_step_m / dist)
                self.report.n_step_limited += 1
        clipped = np.clip(out, self.low, self.high)
        if not np.array_equal(clipped, out):
            self.report.n_box_clamped += 1
        return clipped

    def clamp_action(self, action, previous_pos=None) -> np.ndarray:
        """Clamp the position part of one 5-D action; jaws are binarized as bits."""
        action = np.asarray(action, dtype=np.float64).reshape(ACTION_DIM)
        out = action.copy()
        out[POS] = self.clamp(action[POS], previous_pos)
        jaws = np.where(np.isfinite(action[JAWS]), action[JAWS], 0.0)
        out[JAWS] = binarize_jaws(jaws, "bit")
        return out


# ----------------------------------------------------------------------------------------------
# Scripted rehang
# ----------------------------------------------------------------------------------------------

REHANG_WAYPOINT_NAMES = ("lift", "retreat", "transfer", "approach", "hook", "release", "withdraw")


@dataclass
class RehangConfig:
    """Geometry and limits of the scripted lift-and-rehang segment (base frame, metres, seconds).

    Waypoints, with ``g`` the grasp position and ``s`` the shackle hook position (where the
    TCP holds the legs when they sit in the shackle slots):

    1. ``lift``      g + (0, 0, lift_m): straight up, clear of the table (>= 50 mm, the paper's
                     success height), slow, so a slip shows here and not mid-transfer.
    2. ``retreat``   up to ``transfer_z_m`` above the grasp: the hanging bird clears the table edge
                     (or up to ``clear_z_m``, lower: the bird off the table, the rest of the
                     rise joined to the transfer as one diagonal).
    3. ``transfer``  across at ``transfer_z_m`` to ``approach_offset_m`` before the shackle.
    4. ``approach``  to the same offset at hook height + ``hook_clearance_m``: legs above slots.
    5. ``hook``      onto ``s``: the legs drop into the shackle slots. The arm then holds ``s``
                     for ``hook_dwell_s``, jaws still closed, so it has caught up with the target
                     and the bird has stopped swinging before it is let go.
    6. ``release``   at ``s``, both jaws open; held for ``release_dwell_s`` so the valves vent.
    7. ``withdraw``  back along the approach offset and up by ``withdraw_up_m``, jaws open.

    With ``entry="side"`` (slots that open sideways, towards ``approach_offset_m``) the legs go in
    horizontally and are then set down, so the hocks rest on the slot plates before the jaws open
    instead of falling onto them: ``transfer`` ends at the offset at hook height +
    ``hook_clearance_m``, ``approach`` slides in to ``s + (0, 0, hook_clearance_m)`` (legs in
    the slots, above the plates) and ``hook`` lowers onto ``s``.

    ``profile="segments"`` (cell v2): each segment is a straight line with a rest-to-rest
    trapezoidal speed profile under ``max_speed_mps`` / ``max_accel_mps2`` (the lift uses
    ``lift_speed_mps``). ``profile="timed"``: lift, retreat and transfer are one move with a
    blended corner (``blend_m``), timed time-optimally under the UR10e's joint speed and
    acceleration limits and the TCP's (``tcp_speed_mps``, ``tcp_accel_mps2``,
    ``joint_accel_rad_s2``, all times ``speed_scale``; checked in joint space,
    ``control/trajectory.py``) and shaped against the carcass's swing (``swing_period_s``: a
    zero-vibration shaper, so the bird stops in front of the slots at rest; each move planned at
    ``plan_margin`` of the limits and then checked at the full ones); the legs then slide
    into the slots at ``entry_speed_mps`` and are set down, and the dwells and the withdraw follow
    as in ``segments``.
    """

    shackle_pos_m: Sequence[float] = (0.35, -0.45, 0.75)
    lift_m: float = 0.12
    transfer_z_m: float = 0.75
    approach_offset_m: Sequence[float] = (0.0, 0.12, 0.0)
    hook_clearance_m: float = 0.06
    withdraw_up_m: float = 0.08
    release_dwell_s: float = 0.6
    hook_dwell_s: float = 0.5
    max_speed_mps: float = 0.25
    lift_speed_mps: float = 0.08
    max_accel_mps2: float = 0.5
    entry: str = "above"  # "above": legs dropped in from above; "side": slid in, then set down
    profile: str = "segments"  # segments | timed (see the class docstring)
    blend_m: float = 0.15  # timed: corner blend at the transfer corner
    entry_speed_mps: float = 0.25  # timed: the slide into the slots and the set-down (not scaled) ...
    entry_accel_mps2: float = 0.3  # ... gently, so the arm does not overrun into the shackle bar
    # timed: the slide's acceleration from rest in front of the slots (None: entry_accel_mps2);
    # entry_accel_mps2 stays its braking into them, where the gripper stops near the shackle bar
    entry_start_accel_mps2: float | None = None
    tcp_speed_mps: float = 1.0  # timed: TCP speed limit (the UR10e's is about 1 m/s)
    tcp_accel_mps2: float = 2.0  # timed: per base axis
    joint_accel_rad_s2: float = 4.0  # timed: every joint (speeds: the UR10e's published limits)
    speed_scale: float = 1.0  # timed: (0, 1], every speed (accelerations by its square)
    swing_period_s: float | None = None  # timed: the hanging carcass's swing period; None: unshaped
    smooth_s: float | None = None  # timed: accelerations ramp over this (jerk-limited); None: bang-bang
    # timed: each move is planned at this fraction of the limits, then checked in joint space at
    # the full limits (and re-planned slower if a sample between the planner's grid points exceeds)
    plan_margin: float = 0.9
    # the retreat waypoint's height: straight up from the grasp to here, then on towards the
    # transfer waypoint (a diagonal when lower than transfer_z_m); None: transfer_z_m, so the whole
    # rise is vertical. High enough that the hanging bird is off the table before it goes sideways
    clear_z_m: float | None = None
    # timed: the base axes the swing shaper acts on: "xyz" (all) or "xy" (the horizontal motion
    # only, which is what swings a hanging bird; the rise keeps its unshaped timing, so the bird
    # goes up first and sideways later: control/trajectory.py, shaped)
    swing_axes: str = "xyz"

    def __post_init__(self):
        if self.profile not in ("segments", "timed"):
            raise ValueError(f"rehang profile={self.profile!r} is not one of 'segments', 'timed'; "
                             "set rehang.profile")
        if not 0 < self.speed_scale <= 1:
            raise ValueError(f"rehang speed_scale={self.speed_scale}: use (0, 1]")
        for name in ("entry_speed_mps", "entry_accel_mps2", "tcp_speed_mps", "tcp_accel_mps2",
                     "joint_accel_rad_s2"):
            if getattr(self, name) <= 0:
                raise ValueError(f"rehang.{name} must be positive, got {getattr(self, name)}")
        if self.entry not in ("above", "side"):
            raise ValueError(f"rehang entry={self.entry!r} is not one of 'above', 'side'; set rehang.entry")
        if self.lift_m < 0.05:
            raise ValueError(f"rehang lift_m={self.lift_m} is below the 50 mm success lift; "
                             "set rehang.lift_m >= 0.05")
        for name in ("max_speed_mps", "lift_speed_mps", "max_accel_mps2"):
            if getattr(self, name) <= 0:
                raise ValueError(f"rehang.{name} must be positive, got {getattr(self, name)}")
        if not 0 < self.plan_margin <= 1:
            raise ValueError(f"rehang plan_margin={self.plan_margin}: use (0, 1], the fraction of the "
                             "limits a move is planned at")
        if self.entry_start_accel_mps2 is not None and not self.entry_start_accel_mps2 > 0:
            raise ValueError(f"rehang entry_start_accel_mps2={self.entry_start_accel_mps2}: must be "
                             "positive (or null: entry_accel_mps2)")
        if self.clear_z_m is not None and not self.clear_z_m > 0:
            raise ValueError(f"rehang clear_z_m={self.clear_z_m}: use a height above the table "
                             "(> 0 m) or null (straight up to transfer_z_m)")
        if self.swing_axes not in ("xyz", "xy"):
            raise ValueError(f"rehang swing_axes={self.swing_axes!r}: use 'xyz' or 'xy'")
        if self.smooth_s is not None and self.smooth_s < 0:
            raise ValueError(f"rehang.smooth_s must be >= 0 (or null), got {self.smooth_s}")
        for name in ("hook_dwell_s", "release_dwell_s"):
            if getattr(self, name) < 0:
                raise ValueError(f"rehang.{name} must be >= 0, got {getattr(self, name)}")


def _trapezoid(dist_m: float, v_max: float, a_max: float, a_stop: float | None):
    """Peak speed, the three phase times and the braking rate of a rest-to-rest move (speed up at
    ``a_max``, brake at ``a_stop``, default the same; triangular when too short for ``v_max``)."""
    a_stop = a_max if a_stop is None else a_stop
    v_peak = min(v_max, float(np.sqrt(2.0 * dist_m * a_max * a_stop / (a_max + a_stop))))
    t_acc, t_dec = v_peak / a_max, v_peak / a_stop
    return v_peak, t_acc, (dist_m - 0.5 * v_peak * (t_acc + t_dec)) / v_peak, t_dec, a_stop


def trapezoid_duration(dist_m: float, v_max: float, a_max: float,
                       a_stop: float | None = None) -> float:
    """Rest-to-rest time over ``dist_m`` with a speed limit, starting at ``a_max`` and braking at
    ``a_stop`` (default ``a_max``); triangular if short."""
    if dist_m <= 0:
        return 0.0
    _, t_acc, t_cruise, t_dec, _ = _trapezoid(dist_m, v_max, a_max, a_stop)
    return t_acc + t_cruise + t_dec


def trapezoid_progress(t: np.ndarray, dist_m: float, v_max: float, a_max: float,
                       a_stop: float | None = None) -> np.ndarray:
    """Distance covered at times ``t`` (s, from the segment start) under the same profile."""
    t = np.asarray(t, dtype=np.float64)
    if dist_m <= 0:
        return np.zeros_like(t)
    v_peak, t_acc, t_cruise, t_dec, a_stop = _trapezoid(dist_m, v_max, a_max, a_stop)
    T = t_acc + t_cruise + t_dec
    t = np.clip(t, 0.0, T)
    s = np.where(
        t < t_acc, 0.5 * a_max * t * t,
        np.where(t <= t_acc + t_cruise, 0.5 * a_max * t_acc ** 2 + v_peak * (t - t_acc),
                 dist_m - 0.5 * a_stop * (T - t) ** 2))
    return np.minimum(s, dist_m)


class RehangTrajectory:
    """The paper's scripted 7-waypoint lift-and-rehang, as timed 5-D targets.

    ``waypoints`` is (7, 5): position + jaw bits per waypoint (closed through ``hook``, open from
    ``release``). ``sample(dt_s)`` gives ``(times_s, actions)`` starting after ``t = 0`` (the grasp
    pose is where the robot already is) and ending exactly on the last waypoint.
    """

    def __init__(self, grasp_pos_m: Sequence[float], config: RehangConfig | None = None,
                 start_jaws: Sequence[float] = (1.0, 1.0)):
        self.config = cfg = config or RehangConfig()
        g = np.asarray(grasp_pos_m, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(g)):
            raise ValueError(f"rehang grasp position is not finite: {g}")
        s = np.asarray(cfg.shackle_pos_m, dtype=np.float64).reshape(3)
        off = np.asarray(cfg.approach_offset_m, dtype=np.float64).reshape(3)
        lift = g + np.array([0.0, 0.0, cfg.lift_m])
        up = np.array([0.0, 0.0, cfg.hook_clearance_m])
        z_transfer = max(cfg.transfer_z_m, lift[2])
        z_retreat = z_transfer if cfg.clear_z_m is None else min(z_transfer, max(cfg.clear_z_m, lift[2]))
        retreat = np.array([g[0], g[1], z_retreat])
        if cfg.entry == "side":  # across in front of the slots at entry height, in, then down
            transfer = s + off + up
            approach = s + up
        else:
            transfer = np.array([s[0] + off[0], s[1] + off[1], z_transfer])
            approach = s + off + up
        hook = s.copy()
        release = s.copy()
        withdraw = s + off + np.array([0.0, 0.0, cfg.withdraw_up_m])
        pos = np.stack([lift, retreat, transfer, approach, hook, release, withdraw])
        jaws = np.array([[1, 1]] * 5 + [[0, 0]] * 2, dtype=np.float64)
        self.grasp_pos = g
        self.start_jaws = np.asarray(start_jaws, dtype=np.float64)
        self.waypoints = np.concatenate([pos, jaws], axis=1)
        self.names = REHANG_WAYPOINT_NAMES
        self._timed = self._plan_timed() if cfg.profile == "timed" else None
        self._segments = self._time_segments() if self._timed is None else None

    def _plan_timed(self):
        """Dense (10 ms) samples of the timed profile: (times, positions, jaws, waypoint times)."""
        from diffusion_policy.control.trajectory import MotionLimits, plan_move, straight_move
        from diffusion_policy.control.ur10e_kinematics import JOINT_SPEED_LIMITS_RAD_S

        cfg, w = self.config, self.waypoints[:, :3]
        lim = MotionLimits(cfg.tcp_speed_mps, cfg.tcp_accel_mps2, tuple(JOINT_SPEED_LIMITS_RAD_S),
                           (cfg.joint_accel_rad_s2,) * 6, cfg.speed_scale)
        # the slide-in and set-down keep their gentle limits whatever the speed_scale
        slow = MotionLimits(min(cfg.entry_speed_mps, cfg.tcp_speed_mps),
                            min(cfg.entry_accel_mps2, cfg.tcp_accel_mps2),
                            lim.joint_speed_rad_s, lim.joint_accel_rad_s2)
        # grasp -> lift -> retreat -> transfer in one move (lift and retreat are on one vertical
        # line: the blend is at the transfer corner), shaped to stop swing-free before the slots
        m = cfg.plan_margin
        main = plan_move(np.concatenate([self.grasp_pos[None], w[:3]]), lim, [0.0, cfg.blend_m],
                         cfg.swing_period_s, smooth_s=cfg.smooth_s, margin=m,
                         shape_axes=cfg.swing_axes)
        if cfg.entry_start_accel_mps2 is None:
            entry = plan_move(w[2:4], slow, q_seed=main.q_end, margin=m)
        else:
            entry = straight_move(w[2], w[3], slow, cfg.entry_start_accel_mps2, main.q_end, m)
        hook = plan_move(w[3:5], slow, q_seed=entry.q_end, margin=m)
        withdraw = plan_move(w[5:7], lim, q_seed=hook.q_end, margin=m)
        dt = 0.01
        parts_t, parts_p, parts_j = [], [], []
        t0 = 0.0

        def add(move, jaws, hold_s=0.0):
            nonlocal t0
            n = max(1, int(np.ceil(move.duration_s / dt)))
            t = np.linspace(0.0, move.duration_s, n + 1)[1:]
            parts_t.append(t0 + t)
            parts_p.append(move.at(t))
            parts_j.append(np.tile(jaws, (n, 1)))
            t0 += move.duration_s
            if hold_s > 0:
                parts_t.append([t0 + hold_s])
                parts_p.append(parts_p[-1][-1:])
                parts_j.append(np.array([jaws]))
                t0 += hold_s

        closed, opened = [1.0, 1.0], [0.0, 0.0]
        add(main, closed)
        add(entry, closed)
        t_main = t0
        add(hook, closed, cfg.hook_dwell_s)
        t_hook = t0
        parts_t.append([t0 + cfg.release_dwell_s])  # release: jaws open, held while they vent
        parts_p.append(w[5:6])
        parts_j.append(np.array([opened]))
        t0 += cfg.release_dwell_s
        t_release = t0
        add(withdraw, opened)
        times = np.concatenate([[0.0], *[np.asarray(x, float) for x in parts_t]])
        pos = np.concatenate([self.grasp_pos[None], *parts_p])
        jaws = np.concatenate([[self.start_jaws], *parts_j])
        # lift / retreat / transfer: when the path passes closest to them (the blends cut corners)
        main_t = times[(times > 0) & (times <= t_main + 1e-9)]
        main_p = pos[1:len(main_t) + 1]
        wp_t = []
        lo = 0
        for k in range(3):
            d = np.linalg.norm(main_p[lo:] - w[k], axis=1)
            lo += int(np.argmin(d))
            wp_t.append(float(main_t[lo]))
        wp_t += [t_main, t_hook, t_release, t0]
        return times, pos, jaws, np.array(wp_t)

    def _time_segments(self):
        cfg = self.config
        segs, t0, prev = [], 0.0, self.grasp_pos
        for i, wp in enumerate(self.waypoints):
            dist = float(np.linalg.norm(wp[POS] - prev))
            v = cfg.lift_speed_mps if i == 0 else cfg.max_speed_mps
            dur = trapezoid_duration(dist, v, cfg.max_accel_mps2)
            if self.names[i] == "hook":
                dur += cfg.hook_dwell_s
            if self.names[i] == "release":
                dur = max(dur, cfg.release_dwell_s)
            segs.append((t0, dur, prev.copy(), wp, dist, v))
            t0 += dur
            prev = wp[POS]
        return segs

    @property
    def duration_s(self) -> float:
        if self._timed is not None:
            return float(self._timed[0][-1])
        t0, dur = self._segments[-1][:2]
        return t0 + dur

    @property
    def waypoint_times_s(self) -> np.ndarray:
        if self._timed is not None:
            return self._timed[3].copy()
        return np.array([t0 + dur for t0, dur, *_ in self._segments])

    def at(self, t_s) -> np.ndarray:
        """Targets ``(len(t), 5)`` at times ``t_s`` (s since the grasp); clamps past the end."""
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        out = np.empty((t.size, ACTION_DIM))
        if self._timed is not None:
            times, pos, jaws, _ = self._timed
            for i in range(3):
                out[:, i] = np.interp(t, times, pos[:, i])
            # a jaw command holds from its sample on (no half-open interpolation)
            k = np.clip(np.searchsorted(times, t, side="left"), 0, len(times) - 1)
            out[:, JAWS] = jaws[k]
            return out
        out[:, POS] = self.grasp_pos
        out[:, JAWS] = self.start_jaws
        for t0, dur, p0, wp, dist, v in self._segments:
            m = t >= t0
            if not m.any():
                continue
            if dist > 0:
                s = trapezoid_progress(t[m] - t0, dist, v, self.config.max_accel_mps2)
                out[m, POS] = p0 + (wp[POS] - p0) * (s / dist)[:, None]
            else:
                out[m, POS] = wp[POS]
            out[m, JAWS] = wp[JAWS]
        return out

    def sample(self, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """``(times_s (N,), actions (N, 5))`` every ``dt_s`` after the grasp, last on the end."""
        if dt_s <= 0:
            raise ValueError(f"rehang sample dt_s must be positive, got {dt_s}")
        n = int(np.ceil(self.duration_s / dt_s - 1e-9))
        times = dt_s * np.arange(1, max(n, 1) + 1)
        times[-1] = max(times[-1], self.duration_s)
        return times, self.at(times)


@dataclass
class ActionSpaceConfig:
    """Workspace and rate limits of one cell (sim or real), from the task config."""

    workspace_low_m: Sequence[float] = (0.2, -0.7, 0.0)
    workspace_high_m: Sequence[float] = (1.0, 0.7, 1.0)
    max_step_m: float = 0.05
    rehang: RehangConfig = field(default_factory=RehangConfig)

    def box(self) -> WorkspaceBox:
        return WorkspaceBox(self.workspace_low_m, self.workspace_high_m, self.max_step_m)

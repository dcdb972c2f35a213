"""UR10e servo controller in its own process: timestamped xyz waypoints in, servoL at 250/500 Hz out.

Every target passes the same gate before it reaches a backend: non-finite or huge targets are
rejected (hold, logged), targets are clamped into the workspace box, speed and acceleration are
limited; no fresh command within the watchdog timeout holds position. The arm never jumps:

- **Start-up cannot jump.** On connect the actual 6-D TCP pose is read; an orientation more than
  ``orientation_tolerance_deg`` from the configured tool orientation, or a TCP outside the box,
  refuses servoing (``STATUS_NEEDS_HOME``) until an explicit, slow ``moveJ`` to the configured
  joint-space home (``CMD_HOME``, confirmed by the operator in the scripts). The interpolator
  starts from the actual pose and the commanded orientation turns toward the configured one at a
  bounded rate.
- **Faults are seen and latched.** Every cycle reads the safety status bits, the robot mode and
  whether the control script runs. Any loss of control latches a named fault (``FAULTS``): targets
  stop being integrated, new ones are dropped, and only an operator's ``CMD_RECOVER`` clears it,
  after the unlock delay of a protective stop, once the cell is safe again: the script is
  re-uploaded, TCP offset and payload are set again and read back, and the interpolator resyncs
  to the actual pose.

The loop never blocks on its callers: commands arrive through a shared-memory queue and state
leaves through a shared-memory ring. All times are on the monotonic clock (``clock.now_s``).
"""
from __future__ import annotations

import logging
import math
import multiprocessing as mp
import os
import queue
import threading
import time
import traceback
from dataclasses import dataclass, field
from typing import Any, Protocol, Sequence

import numpy as np

from diffusion_policy.action import WorkspaceBox
from diffusion_policy.common.config import dataclass_from_dict
from diffusion_policy.common.shm_ring import (QueueFull, RingHandle, SharedCommandQueue,
                                              SharedRing, make_specs)
from diffusion_policy.env.real.clock import now_s
from diffusion_policy.env.real.pose import rotate_toward, rotation_angle_between
from diffusion_policy.env.real.process_utils import (Pacer, ParentWatch, RateLimitedLog,
                                                     StopOnSignal, die_with_parent,
                                                     set_realtime_priority)

log = logging.getLogger("chicgrasp.ur10e")

# command codes
CMD_STOP, CMD_SCHEDULE, CMD_HOLD, CMD_RECOVER, CMD_KEEPALIVE, CMD_HOME = 0, 1, 2, 3, 4, 5
CMD_SCHEDULE_PATH = 6  # a waypoint of a planned, limit-checked path (RobotConfig.path_*)
# status bits published in the state ring
STATUS_PROTECTIVE_STOP = 1 << 0
STATUS_WATCHDOG_HOLD = 1 << 1
STATUS_BACKEND_FAULT = 1 << 2
STATUS_RECOVERING = 1 << 3
STATUS_FAULT = 1 << 4  # a robot fault is latched (``fault_bits`` names it): no servoing
STATUS_NEEDS_HOME = 1 << 5  # start-up check failed (``home_reason``): no servoing until homed
STATUS_HOMING = 1 << 6  # the slow moveJ to the home pose is running
# why homing is needed / failed (``home_reason`` bits)
HOME_ORIENTATION = 1 << 0
HOME_OUTSIDE_BOX = 1 << 1
HOME_NOT_CONFIGURED = 1 << 2
HOME_MOVE_FAILED = 1 << 3
HOME_REASONS = {HOME_ORIENTATION: "orientation", HOME_OUTSIDE_BOX: "outside_workspace",
                HOME_NOT_CONFIGURED: "no_home_joints", HOME_MOVE_FAILED: "move_failed"}
# UR safety status bits (RTDEReceiveInterface.getSafetyStatusBits; the RTDE guide's table)
SAFETY_PROTECTIVE_STOPPED = 1 << 2
SAFETY_RECOVERY_MODE = 1 << 3
SAFETY_SAFEGUARD_STOPPED = 1 << 4
SAFETY_EMERGENCY_STOPPED = (1 << 5) | (1 << 6) | (1 << 7)  # system / robot / e-stop button
SAFETY_VIOLATION = 1 << 8
SAFETY_FAULT = 1 << 9
SAFETY_STOPPED_DUE_TO_SAFETY = 1 << 10
ROBOT_MODE_RUNNING = 7
# latched faults: a name a person reads, one bit each in ``fault_bits``
FAULTS = ("protective_stop", "emergency_stop", "safeguard_stop", "violation", "safety_fault",
          "stopped_due_to_safety", "recovery_mode", "program_stopped", "robot_not_running",
          "connection_lost")
FAULT_BIT = {name: 1 << i for i, name in enumerate(FAULTS)}
_SAFETY_FAULTS = ((SAFETY_PROTECTIVE_STOPPED, "protective_stop"),
                  (SAFETY_EMERGENCY_STOPPED, "emergency_stop"),
                  (SAFETY_SAFEGUARD_STOPPED, "safeguard_stop"), (SAFETY_VIOLATION, "violation"),
                  (SAFETY_FAULT, "safety_fault"),
                  (SAFETY_STOPPED_DUE_TO_SAFETY, "stopped_due_to_safety"),
                  (SAFETY_RECOVERY_MODE, "recovery_mode"))
# what the operator has to do before recovery can succeed, per fault
FAULT_HELP = {
    "protective_stop": "clear the cell; recovery unlocks it after the UR's 5 s delay",
    "emergency_stop": "release the e-stop, then power on and release the brakes on the pendant",
    "safeguard_stop": "close the guard / reset the safeguard input",
    "violation": "check the safety configuration on the pendant",
    "safety_fault": "read the fault on the pendant and restart the safety system",
    "stopped_due_to_safety": "read the safety message on the pendant",
    "recovery_mode": "move the arm back inside its safety limits with the pendant",
    "program_stopped": "the control script stopped (pendant stop, or the host stalled past the "
                       "RTDE watchdog); recovery re-uploads it",
    "robot_not_running": "power on and release the brakes on the pendant",
    "connection_lost": "check the network cable to the robot",
}


def fault_names(bits: int) -> list[str]:
    """The latched faults in a ``fault_bits`` value."""
    return [n for n in FAULTS if int(bits) & FAULT_BIT[n]]


def home_reason_names(bits: int) -> list[str]:
    return [n for b, n in HOME_REASONS.items() if int(bits) & b]


TOP_DOWN_ROTVEC = (math.pi, 0.0, 0.0)

CMD_SPECS = make_specs({"cmd": np.int64(0), "pos": np.zeros(3), "t": 0.0})
STATE_SPECS = make_specs({
    "robot_joint_pos": np.zeros(6), "robot_tcp_pose": np.zeros(6), "robot_eef_pos": np.zeros(3),
    "servo_target": np.zeros(3), "robot_time_s": 0.0, "timestamp": 0.0, "status": np.int64(0),
    "n_rejected": np.int64(0), "n_step_limited": np.int64(0), "n_box_clamped": np.int64(0),
    "n_stale": np.int64(0), "n_protective_stops": np.int64(0), "n_commands": np.int64(0),
    "safety_bits": np.int64(0), "last_waypoint_t": 0.0, "cycle_start_s": 0.0,
    "fault_bits": np.int64(0), "home_reason": np.int64(0), "orientation_error_deg": 0.0,
    "n_dropped_faulted": np.int64(0), "n_recoveries": np.int64(0),
})


@dataclass
class RobotConfig:
    """The UR10e controller's settings (config group ``robot``). Positions: base frame, metres."""

    backend: str = "rtde"  # rtde | fake_rtde | sim
    ip: str = "192.168.1.102"
    frequency_hz: float = 250.0  # 500 is allowed on e-Series
    lookahead_s: float = 0.1  # servoL lookahead, [0.03, 0.2]
    gain: float = 300.0  # servoL gain, [100, 2000]
    max_speed_mps: float = 0.3
    max_accel_mps2: float = 1.5
    workspace_low_m: Sequence[float] = (0.2, -0.7, 0.0)
    workspace_high_m: Sequence[float] = (1.0, 0.7, 1.0)
    reject_beyond_m: float = 3.0  # |coordinate| above this is a corrupt target, not a far one
    tool_rotvec: Sequence[float] = TOP_DOWN_ROTVEC  # commanded tool orientation (rotation vector)
    orientation_tolerance_deg: float = 5.0  # start-up: further off than this needs homing
    max_rot_speed_rad_s: float = 0.3  # the commanded orientation turns toward tool_rotvec at most this fast
    home_joints_rad: Sequence[float] | None = None  # joint-space home (read it off the pendant)
    home_speed_rad_s: float = 0.35  # moveJ to home: leading joint speed (20 deg/s)
    home_accel_rad_s2: float = 0.5
    recover_timeout_s: float = 30.0  # a recovery request gives up after this long (fault stays)
    rt_priority: int = 0  # SCHED_FIFO priority of the controller process (1..99; 0: normal)
    log_interval_s: float = 2.0  # repeated warnings of one kind at most this often
    tcp_offset: Sequence[float] = (0.0, 0.0, 0.20, 0.0, 0.0, 0.0)  # flange -> TCP pose
    payload_kg: float = 4.0
    payload_cog_m: Sequence[float] = (0.0, 0.0, 0.08)
    blend_window_s: float | None = None  # path smoothing; None: 2 max_speed / max_accel
    # A planned path whose every sample was checked against the UR10e's joint and TCP limits
    # (the rehang, control/trajectory.py; ``schedule_path_waypoint``) is played under this
    # envelope instead, with only its sample knots smoothed, so that the arm does not cut its
    # corners (a 0.4 s average cut the slide into the shackle's slots). Its speed and
    # acceleration caps default to the ones above: raising them (e.g. 1.0 m/s, 4 m/s^2 for the
    # timed full-speed rehang, the UR10e's TCP rating) is a decision for the cell's risk
    # assessment, and a first contact at max_speed_mps=0.05 stays at 0.05 everywhere.
    # Any ordinary target (a policy's, a teleoperator's) ends the path: those keep the caps above.
    path_max_speed_mps: float | None = None  # None: max_speed_mps
    path_max_accel_mps2: float | None = None  # None: max_accel_mps2
    path_blend_window_s: float = 0.04  # two of the path's 20 ms samples; 0: none
    watchdog_timeout_s: float = 0.5
    rtde_watchdog_hz: float = 10.0  # robot-side: the UR stops the script if servo cycles stop (0: off)
    protective_stop_unlock_delay_s: float = 5.0
    state_history_s: float = 4.0
    fake: dict = field(default_factory=dict)  # FakeURConfig fields, backend=fake_rtde only
    sim_link: Any = None  # SimRobotLink handles, backend=sim only (set by the sim hardware)

    @classmethod
    def from_dict(cls, d: dict | None) -> "RobotConfig":
        cfg = dataclass_from_dict(cls, d, "robot config")
        cfg.validate()
        return cfg

    def validate(self) -> None:
        if self.backend not in ("rtde", "fake_rtde", "sim"):
            raise ValueError(f"robot.backend={self.backend!r}: use rtde, fake_rtde or sim")
        if not 1.0 <= self.frequency_hz <= 500.0:
            raise ValueError(f"robot.frequency_hz={self.frequency_hz}: use 1..500 (250 default, "
                             "500 on e-Series)")
        if not 0.03 <= self.lookahead_s <= 0.2:
            raise ValueError(f"robot.lookahead_s={self.lookahead_s}: ur_rtde needs [0.03, 0.2]")
        if not 100 <= self.gain <= 2000:
            raise ValueError(f"robot.gain={self.gain}: ur_rtde needs [100, 2000]")
        if len(self.payload_cog_m) != 3 or len(self.tcp_offset) != 6:
            raise ValueError("robot.payload_cog_m needs 3 values and robot.tcp_offset 6")
        if self.home_joints_rad is not None and len(self.home_joints_rad) != 6:
            raise ValueError(f"robot.home_joints_rad needs 6 joint angles (rad), got "
                             f"{list(self.home_joints_rad)}")
        if not 0 < self.home_speed_rad_s <= 1.05 or not 0 < self.home_accel_rad_s2 <= 1.4:
            raise ValueError(f"robot.home_speed_rad_s={self.home_speed_rad_s} / home_accel_rad_s2="
                             f"{self.home_accel_rad_s2}: homing is a slow move, use speed in "
                             "(0, 1.05] rad/s and acceleration in (0, 1.4] rad/s^2")
        if not 0 < self.orientation_tolerance_deg <= 30:
            raise ValueError(f"robot.orientation_tolerance_deg={self.orientation_tolerance_deg}: use "
                             "(0, 30] degrees")
        if not 0 <= int(self.rt_priority) <= 99:
            raise ValueError(f"robot.rt_priority={self.rt_priority}: use 1..99 (SCHED_FIFO) or 0 (off)")
        if len(self.tool_rotvec) != 3:
            raise ValueError("robot.tool_rotvec needs 3 values (a rotation vector, rad)")
        for name in ("max_speed_mps", "max_accel_mps2", "watchdog_timeout_s", "payload_kg",
                     "max_rot_speed_rad_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"robot.{name} must be positive, got {getattr(self, name)}")
        for name in ("path_max_speed_mps", "path_max_accel_mps2"):
            if getattr(self, name) is not None and not getattr(self, name) > 0:
                raise ValueError(f"robot.{name} must be positive (or null: the ordinary cap), "
                                 f"got {getattr(self, name)}")
        if self.path_blend_window_s < 0:
            raise ValueError(f"robot.path_blend_window_s={self.path_blend_window_s}: use >= 0 s")
        WorkspaceBox(self.workspace_low_m, self.workspace_high_m)  # raises on a bad box

    @property
    def dt_s(self) -> float:
        return 1.0 / self.frequency_hz

    @property
    def path_speed_mps(self) -> float:
        return float(self.max_speed_mps if self.path_max_speed_mps is None else self.path_max_speed_mps)

    @property
    def path_accel_mps2(self) -> float:
        return float(self.max_accel_mps2 if self.path_max_accel_mps2 is None
                     else self.path_max_accel_mps2)

    @property
    def blend_s(self) -> float:
        if self.blend_window_s is not None:
            return float(self.blend_window_s)
        # a full stop from max speed then needs only half the acceleration limit
        return 2.0 * self.max_speed_mps / self.max_accel_mps2


# ----------------------------------------------------------------------------------------------
# Pure pieces: waypoint interpolation and the per-cycle motion limiter
# ----------------------------------------------------------------------------------------------

class WaypointInterpolator:
    """Piecewise-linear xyz path through timestamped waypoints; holds at both ends."""

    def __init__(self, t_s: float, pos):
        self.times = np.array([t_s], dtype=np.float64)
        self.positions = np.asarray(pos, dtype=np.float64).reshape(1, 3).copy()

    def __call__(self, t_s: float) -> np.ndarray:
        return self.at(np.asarray([t_s], dtype=np.float64))[0]

    def at(self, t_s: np.ndarray) -> np.ndarray:
        """Positions ``(len(t), 3)`` on the piecewise-linear path."""
        return np.stack([np.interp(t_s, self.times, self.positions[:, i]) for i in range(3)], 1)

    def smoothed(self, t_s: float, window_s: float) -> np.ndarray:
        """Trailing moving average of the path over ``[t - window_s, t]`` (exact integral).

        It only looks at the past, so re-planning the future never makes it jump; its velocity
        is continuous and its acceleration at most the path's largest speed change divided by
        ``window_s``; as a convex combination of path points it never overshoots the path. It
        lags the path by ``window_s / 2``, which :meth:`ControlLoop` compensates by scheduling
        that much earlier. Corners become blends.
        """
        if window_s <= 0:
            return self(t_s)
        a, b = t_s - window_s, t_s
        inner = self.times[(self.times > a) & (self.times < b)]
        ts = np.concatenate([[a], inner, [b]])
        ps = self.at(ts)
        area = 0.5 * ((ps[1:] + ps[:-1]) * np.diff(ts)[:, None]).sum(axis=0)
        return area / window_s

    @property
    def end_time_s(self) -> float:
        return float(self.times[-1])

    def schedule(self, pos, t_s: float, now_s: float, max_speed_mps: float,
                 keep_past_s: float = 0.0) -> float:
        """Insert a waypoint at ``t_s``: the path from now is kept up to ``t_s``, later points go.

        The waypoint is pushed later if reaching it would exceed ``max_speed_mps``; returns the
        time it was given.
        """
        pos = np.asarray(pos, dtype=np.float64).reshape(3)
        current = self(now_s)
        # keep the recent past (so a smoothing window over it does not jump) and the future up to t
        t_keep = now_s - keep_past_s
        past = (self.times > t_keep) & (self.times < now_s)
        keep = (self.times > now_s) & (self.times < t_s)
        times = np.concatenate([[t_keep] if keep_past_s > 0 else [], self.times[past], [now_s],
                                self.times[keep]])
        head = [self(t_keep)[None]] if keep_past_s > 0 else []
        positions = np.concatenate(head + [self.positions[past], current[None],
                                           self.positions[keep]])
        dist = float(np.linalg.norm(pos - positions[-1]))
        t_s = max(t_s, times[-1] + dist / max_speed_mps, times[-1] + 1e-6)
        self.times = np.concatenate([times, [t_s]])
        self.positions = np.concatenate([positions, pos[None]])
        return t_s


class MotionLimiter:
    """One servo step toward a commanded point under speed, acceleration and workspace limits.

    The commanded point's own motion is fed forward; any lag behind it is closed no faster than
    the robot could still brake relative to it (``sqrt(a d)``); the total speed is capped at
    ``v_max`` and its change per cycle at ``a_max dt``; the result is clamped into the box. A jump
    in the commanded point therefore becomes a smooth ramp, never a step.
    """

    def __init__(self, pos, v_max: float, a_max: float, dt_s: float, box: WorkspaceBox):
        self.pos = np.asarray(pos, dtype=np.float64).reshape(3).copy()
        self.vel = np.zeros(3)
        self.prev_cmd = self.pos.copy()
        self.v_max, self.a_max, self.dt = v_max, a_max, dt_s
        self.box = box
        self.n_step_limited = 0

    def reset(self, pos) -> None:
        self.pos = np.asarray(pos, dtype=np.float64).reshape(3).copy()
        self.prev_cmd = self.pos.copy()
        self.vel = np.zeros(3)

    def step(self, cmd) -> np.ndarray:
        cmd = np.asarray(cmd, dtype=np.float64).reshape(3)
        dt = self.dt
        feed = (cmd - self.prev_cmd) / dt
        lag = self.prev_cmd - self.pos
        self.prev_cmd = cmd.copy()
        lag_m = float(np.linalg.norm(lag))
        v_des = feed.copy()
        if lag_m > 0:
            close_speed = min(lag_m / dt, math.sqrt(self.a_max * lag_m))
            v_des += lag * (close_speed / lag_m)
        speed = float(np.linalg.norm(v_des))
        limited = False
        if speed > self.v_max:
            v_des *= self.v_max / speed
            limited = True
        dv = v_des - self.vel
        dv_norm = float(np.linalg.norm(dv))
        if dv_norm > self.a_max * dt:
            dv *= self.a_max * dt / dv_norm
            limited = True
        self.n_step_limited += limited
        new = self.box.clamp(self.pos + (self.vel + dv) * dt)
        self.vel = (new - self.pos) / dt
        self.pos = new
        return new.copy()


def target_is_sane(pos, reject_beyond_m: float) -> bool:
    pos = np.asarray(pos, dtype=np.float64)
    return pos.shape == (3,) and bool(np.all(np.isfinite(pos))) and bool(
        np.all(np.abs(pos) <= reject_beyond_m))


# ----------------------------------------------------------------------------------------------
# Backends
# ----------------------------------------------------------------------------------------------

@dataclass
class RobotReading:
    joint_pos: np.ndarray
    tcp_pose: np.ndarray  # [x, y, z, rx, ry, rz], base frame
    robot_time_s: float
    protective_stopped: bool  # protective or emergency stop: the arm will not move
    safety_bits: int = 0
    program_running: bool = True  # the control script runs (servo commands are executed)
    robot_mode: int = ROBOT_MODE_RUNNING


def reading_faults(reading: RobotReading) -> set[str]:
    """The named faults a reading shows (empty: the arm is under this controller's control)."""
    out = {name for bit, name in _SAFETY_FAULTS if reading.safety_bits & bit}
    if reading.protective_stopped:
        out.add("protective_stop")
    if not reading.program_running:
        out.add("program_stopped")
    if reading.robot_mode != ROBOT_MODE_RUNNING:
        out.add("robot_not_running")
    return out


class RobotBackend(Protocol):
    """What the controller loop needs from a robot (real arm through ur_rtde, or the sim cell)."""

    def connect(self) -> None: ...

    def read(self) -> RobotReading: ...

    def start_period(self) -> Any: ...

    def wait_period(self, token: Any) -> None: ...

    def servo(self, tcp_pose: Sequence[float]) -> bool: ...

    def keepalive(self) -> None: ...  # feed the robot-side watchdog without moving

    def stop_motion(self) -> None: ...

    def start_home(self, joints_rad: Sequence[float], speed: float, accel: float) -> bool: ...

    def home_finished(self) -> bool: ...

    def unlock_protective_stop(self) -> bool: ...

    def restore_program(self) -> str | None: ...  # None when the arm is ready to servo again

    def close(self) -> None: ...


class RTDEBackend:
    """The UR10e over ur_rtde 1.6 (``rtde_control``, ``rtde_receive``, ``dashboard_client``)."""

    def __init__(self, cfg: RobotConfig, control_cls=None, receive_cls=None, dashboard_cls=None):
        if control_cls is None:
            import dashboard_client
            import rtde_control
            import rtde_receive
            control_cls = rtde_control.RTDEControlInterface
            receive_cls = rtde_receive.RTDEReceiveInterface
            dashboard_cls = dashboard_client.DashboardClient
        self.cfg = cfg
        self._classes = (control_cls, receive_cls, dashboard_cls)
        self.ctrl = self.recv = self.dash = None

    def connect(self) -> None:
        control_cls, receive_cls, dashboard_cls = self._classes
        cfg = self.cfg
        # frequency -1 means 500 Hz on e-Series; pass the configured rate explicitly
        try:
            ctrl = control_cls(cfg.ip, float(cfg.frequency_hz))
        except RuntimeError as e:
            raise RuntimeError(f"cannot reach the UR10e at robot.ip={cfg.ip} ({e}); check the "
                               "network cable/IP and that the robot is in Remote Control") from e
        self.ctrl = ctrl
        self.recv = receive_cls(cfg.ip)
        self.dash = dashboard_cls(cfg.ip)
        self.dash.connect()
        problem = self._set_tool_and_watchdog()
        if problem:
            raise RuntimeError(f"UR10e at {cfg.ip}: {problem}")

    def _set_tool_and_watchdog(self) -> str | None:
        """TCP offset and payload for the control script now running, read back; the watchdog."""
        cfg = self.cfg
        tcp = [float(v) for v in cfg.tcp_offset]
        if not self.ctrl.setTcp(tcp):
            return f"refused setTcp({tcp})"
        if not self.ctrl.setPayload(float(cfg.payload_kg), [float(v) for v in cfg.payload_cog_m]):
            return f"refused setPayload({cfg.payload_kg}, {list(cfg.payload_cog_m)})"
        got = np.asarray(self.ctrl.getTCPOffset(), dtype=np.float64)
        if got.shape != (6,) or not np.allclose(got, tcp, atol=1e-6):
            return (f"TCP offset reads back as {np.round(got, 4).tolist()}, not robot.tcp_offset="
                    f"{tcp}: check the installation's TCP on the pendant")
        # the RTDE receive stream shows the new payload a few cycles after the script set it
        deadline = time.monotonic() + 1.0
        mass = float(self.recv.getPayload())
        while abs(mass - float(cfg.payload_kg)) > 1e-3 and time.monotonic() < deadline:
            time.sleep(0.01)
            mass = float(self.recv.getPayload())
        if abs(mass - float(cfg.payload_kg)) > 1e-3:
            return (f"payload reads back as {mass} kg, not robot.payload_kg={cfg.payload_kg}: "
                    "check the installation's payload on the pendant")
        if cfg.rtde_watchdog_hz > 0:
            # if this process freezes (or dies without closing), the robot itself stops
            self.ctrl.setWatchdog(float(cfg.rtde_watchdog_hz))
        return None

    def read(self) -> RobotReading:
        bits = int(self.recv.getSafetyStatusBits())
        stopped = bool(self.recv.isProtectiveStopped()) or bool(
            bits & (SAFETY_PROTECTIVE_STOPPED | SAFETY_EMERGENCY_STOPPED))
        return RobotReading(np.asarray(self.recv.getActualQ(), dtype=np.float64),
                            np.asarray(self.recv.getActualTCPPose(), dtype=np.float64),
                            float(self.recv.getTimestamp()), stopped, bits,
                            program_running=bool(self.ctrl.isProgramRunning()),
                            robot_mode=int(self.recv.getRobotMode()))

    def start_period(self):
        return self.ctrl.initPeriod()

    def wait_period(self, token) -> None:
        self.ctrl.waitPeriod(token)

    def keepalive(self) -> None:
        if self.cfg.rtde_watchdog_hz > 0:
            self.ctrl.kickWatchdog()

    def servo(self, tcp_pose) -> bool:
        cfg = self.cfg
        self.keepalive()
        # speed and acceleration are unused by servoL in ur_rtde 1.6 but must be passed
        return bool(self.ctrl.servoL([float(v) for v in tcp_pose], 0.5, 0.5, cfg.dt_s,
                                     cfg.lookahead_s, cfg.gain))

    def stop_motion(self) -> None:
        if self.ctrl is not None:
            self.ctrl.servoStop(10.0)

    def start_home(self, joints_rad, speed: float, accel: float) -> bool:
        """Asynchronous moveJ (the loop keeps cycling, publishing and kicking the watchdog)."""
        self.ctrl.servoStop(10.0)
        return bool(self.ctrl.moveJ([float(q) for q in joints_rad], float(speed), float(accel),
                                    True))

    def home_finished(self) -> bool:
        return int(self.ctrl.getAsyncOperationProgress()) < 0

    def unlock_protective_stop(self) -> bool:
        """Dashboard unlock (refused by the UR before 5 s after the stop)."""
        self.dash.closeSafetyPopup()
        self.dash.unlockProtectiveStop()
        return not self.recv.isProtectiveStopped()

    def restore_program(self) -> str | None:
        """A stopped script is uploaded again; a fresh script runs with the installation's TCP and
        payload, so both are set again and read back, and the watchdog is re-armed."""
        if not self.ctrl.isProgramRunning() and not self.ctrl.reuploadScript():
            return "the UR refused to re-upload the control script"
        return self._set_tool_and_watchdog()

    def close(self) -> None:
        if self.ctrl is None:
            return
        for fn in (lambda: self.ctrl.servoStop(10.0), lambda: self.ctrl.stopScript(),
                   lambda: self.ctrl.disconnect(), lambda: self.recv.disconnect(),
                   lambda: self.dash.disconnect()):
            try:
                fn()
            except Exception as e:  # best effort while shutting down
                log.warning("ur10e: error while closing: %s", e)


SIM_TARGET_SPECS = make_specs({"pos": np.zeros(3), "timestamp": 0.0, "unlock_seq": np.int64(0),
                               "restart_seq": np.int64(0)})
SIM_STATE_SPECS = make_specs({"robot_joint_pos": np.zeros(6), "robot_eef_pos": np.zeros(3),
                              "sim_time_s": 0.0, "timestamp": 0.0,
                              "protective_stopped": np.int64(0), "program_running": np.int64(1)})


@dataclass(frozen=True)
class SimRobotLink:
    """Rings between the controller (writes servo targets) and the sim hardware (writes state)."""

    targets: RingHandle
    state: RingHandle


class SimBackend:
    """The simulated cell's robot: servo targets go to the sim hardware process, state comes back.

    The sim hardware advances its physics to the clock; this backend only paces the loop. The
    simulated arm always carries the configured tool orientation and starts inside the box, so
    it never needs homing (``start_home`` is refused: the scripts home it with a slow servo move).
    """

    def __init__(self, cfg: RobotConfig):
        if not isinstance(cfg.sim_link, SimRobotLink):
            raise ValueError("robot.backend=sim needs the sim hardware's link (start the sim "
                             "hardware first; real_cell does this for robot=sim)")
        self.cfg = cfg
        self.targets = self.state = None
        self.unlock_seq = self.restart_seq = 0
        self._last_pos = None
        self._pacer = None

    def connect(self) -> None:
        self.targets = SharedRing.attach(self.cfg.sim_link.targets)
        self.state = SharedRing.attach(self.cfg.sim_link.state)
        if not self.state.wait_for_count(1, timeout_s=60.0):
            raise RuntimeError("sim hardware published no robot state within 60 s")

    def read(self) -> RobotReading:
        s = self.state.get_last()
        tcp = np.concatenate([s["robot_eef_pos"], np.asarray(self.cfg.tool_rotvec, np.float64)])
        stopped = bool(s["protective_stopped"])
        return RobotReading(s["robot_joint_pos"].astype(np.float64), tcp, float(s["sim_time_s"]),
                            stopped, SAFETY_PROTECTIVE_STOPPED if stopped else 1,
                            program_running=stopped or bool(s["program_running"]))

    def start_period(self):
        return None

    def wait_period(self, token) -> None:
        # absolute period edges (no drift), unlike initPeriod/waitPeriod's relative ones
        if self._pacer is None:
            self._pacer = Pacer(self.cfg.dt_s)
        self._pacer.wait()

    def keepalive(self) -> None:
        pass  # the sim hardware has no robot-side watchdog

    def servo(self, tcp_pose) -> bool:
        self._last_pos = np.asarray(tcp_pose[:3], dtype=np.float64)
        self._put(self._last_pos)
        return bool(self.state.get_last()["program_running"])

    def _put(self, pos) -> None:
        self.targets.put({"pos": pos, "timestamp": now_s(), "unlock_seq": self.unlock_seq,
                          "restart_seq": self.restart_seq})

    def stop_motion(self) -> None:
        pass  # the sim robot holds its last target

    def start_home(self, joints_rad, speed: float, accel: float) -> bool:
        return False

    def home_finished(self) -> bool:
        return True

    def unlock_protective_stop(self) -> bool:
        self.unlock_seq += 1
        self._put(self._last_pos if self._last_pos is not None else self.read().tcp_pose[:3])
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            if not self.read().protective_stopped:
                return True
            time.sleep(0.01)
        return False

    def restore_program(self) -> str | None:
        """Restart the sim arm's program (its TCP and payload never change)."""
        if bool(self.state.get_last()["program_running"]):
            return None
        self.restart_seq += 1
        self._put(self.read().tcp_pose[:3])
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            if bool(self.state.get_last()["program_running"]):
                return None
            time.sleep(0.01)
        return "the simulated arm's program did not restart"

    def close(self) -> None:
        for r in (self.targets, self.state):
            if r is not None:
                r.close()


def make_backend(cfg: RobotConfig) -> RobotBackend:
    if cfg.backend == "rtde":
        return RTDEBackend(cfg)
    if cfg.backend == "fake_rtde":
        from diffusion_policy.env.real import fake_rtde
        fake_rtde.install_fake_robot(cfg.ip, fake_rtde.FakeURConfig(**cfg.fake))
        return RTDEBackend(cfg, fake_rtde.RTDEControlInterface, fake_rtde.RTDEReceiveInterface,
                           fake_rtde.DashboardClient)
    return SimBackend(cfg)


# ----------------------------------------------------------------------------------------------
# The control loop (runs in the controller process)
# ----------------------------------------------------------------------------------------------

class ControlLoop:
    """The controller's state machine, one :meth:`cycle` per servo period (testable in-process)."""

    def __init__(self, cfg: RobotConfig, backend: RobotBackend, state_ring: SharedRing):
        self.cfg = cfg
        self.backend = backend
        self.ring = state_ring
        self.box = WorkspaceBox(cfg.workspace_low_m, cfg.workspace_high_m)
        self.tool_rotvec = np.asarray(cfg.tool_rotvec, dtype=np.float64)
        self.n_rejected = self.n_stale = self.n_protective_stops = self.n_commands = 0
        self.n_dropped_faulted = self.n_recoveries = 0
        self.last_waypoint_t = 0.0  # requested time of the last waypoint taken (latency probes)
        self.status = 0
        self.faults: set[str] = set()  # latched until an operator's recovery succeeds
        self.home_reason = 0
        self.orientation_error_deg = 0.0
        self.last_command_s = now_s()
        self.protective_since_s: float | None = None
        self.recover_requested_s: float | None = None
        self._homing = False
        self._logs = RateLimitedLog(log, cfg.log_interval_s)
        self.path_until_s: float | None = None  # playing a checked path up to this waypoint time
        self.n_path_waypoints = 0
        self.last_was_path = False  # the last waypoint scheduled was a path sample
        reading = backend.read()
        now = now_s()
        self.interp = WaypointInterpolator(now, reading.tcp_pose[:3])
        self.limiter = MotionLimiter(reading.tcp_pose[:3], cfg.max_speed_mps, cfg.max_accel_mps2,
                                     cfg.dt_s, self.box)
        self._resync_to(reading, now)  # the commanded orientation starts at the actual one
        self._check_start_pose(reading)
        self._latch(reading_faults(reading), reading)

    # ------------------------------------------------------------------ helpers
    @property
    def can_servo(self) -> bool:
        return not self.faults and not self._homing and not self.status & STATUS_NEEDS_HOME

    def _check_start_pose(self, reading: RobotReading) -> None:
        """Refuse to servo from a pose the first servo cycles could not reach without a jump."""
        pos, rot = reading.tcp_pose[:3], reading.tcp_pose[3:6]
        self.orientation_error_deg = math.degrees(rotation_angle_between(rot, self.tool_rotvec))
        reason = 0
        if self.orientation_error_deg > self.cfg.orientation_tolerance_deg:
            reason |= HOME_ORIENTATION
        if not self.box.contains(pos):
            reason |= HOME_OUTSIDE_BOX
        if reason:  # keep why an earlier home attempt failed, next to why one is needed
            self.home_reason = reason | (self.home_reason & (HOME_NOT_CONFIGURED | HOME_MOVE_FAILED))
        else:
            self.home_reason = 0
        if reason:
            if not self.status & STATUS_NEEDS_HOME:
                log.error("ur10e: servoing REFUSED until homed: %s (TCP %s, orientation %.1f deg "
                          "from robot.tool_rotvec=%s); home with a slow moveJ to "
                          "robot.home_joints_rad", ", ".join(home_reason_names(reason)),
                          np.round(pos, 3).tolist(), self.orientation_error_deg,
                          np.round(self.tool_rotvec, 3).tolist())
            self.status |= STATUS_NEEDS_HOME
        else:
            self.status &= ~STATUS_NEEDS_HOME

    @property
    def window_s(self) -> float:
        """The servo path's smoothing window now: a checked path's, else the targets' own."""
        return self.cfg.path_blend_window_s if self.path_until_s is not None else self.cfg.blend_s

    def _path_mode(self, on: bool, until_s: float = 0.0) -> None:
        """Enter (or extend) the checked-path envelope, or leave it for the ordinary one."""
        cfg, lim = self.cfg, self.limiter
        if on:
            self.path_until_s = max(until_s, self.path_until_s or until_s)
            lim.v_max, lim.a_max = cfg.path_speed_mps, cfg.path_accel_mps2
        elif self.path_until_s is not None:
            self.path_until_s = None
            self.last_was_path = False
            # the limiter brakes from the path's speed to the cap at max_accel: it never jumps
            lim.v_max, lim.a_max = cfg.max_speed_mps, cfg.max_accel_mps2

    def _hold_here(self, now: float) -> None:
        """Stop as fast as the acceleration limit allows: hold at the braking point."""
        self._path_mode(False)
        lim = self.limiter
        speed = float(np.linalg.norm(lim.vel))
        stop_at = lim.pos + lim.vel * (speed / (2.0 * lim.a_max))
        stop_at = self.box.clamp(stop_at) if self.box.contains(lim.pos) else lim.pos.copy()
        lim.prev_cmd = stop_at.copy()
        self.interp = WaypointInterpolator(now, stop_at)

    def _resync_to(self, reading: RobotReading, now: float) -> None:
        """Path, limiter and commanded orientation restart from where the arm actually is."""
        self._path_mode(False)
        pos = reading.tcp_pose[:3]
        self.limiter.reset(pos)
        self.interp = WaypointInterpolator(now, pos)
        self.rotvec = reading.tcp_pose[3:6].copy()

    def _latch(self, new: set[str], reading: RobotReading) -> None:
        fresh = new - self.faults
        if not fresh:
            return
        self.faults |= fresh
        self.status |= STATUS_FAULT
        if "protective_stop" in fresh or "emergency_stop" in fresh:
            self.status |= STATUS_PROTECTIVE_STOP
        if "protective_stop" in fresh and self.protective_since_s is None:
            self.protective_since_s = now_s()
            self.n_protective_stops += 1
        for name in sorted(fresh):
            log.error("ur10e: FAULT %s at TCP %s: servoing halted, targets dropped until "
                      "recovery (%s)", name, np.round(reading.tcp_pose[:3], 3).tolist(),
                      FAULT_HELP[name])
        self._homing = False
        self.status &= ~STATUS_HOMING
        try:
            self.backend.stop_motion()
        except Exception as e:
            self._logs.warn("stop", "ur10e: stop after fault failed: %s", e)
        # never resume toward a target planned before the fault
        self._resync_to(reading, now_s())

    # ------------------------------------------------------------------ commands
    def handle_commands(self, cmds: dict, now: float) -> bool:
        """Apply queued commands; False when a stop was requested."""
        for code, pos, t in zip(cmds["cmd"], cmds["pos"], cmds["t"]):
            self.last_command_s = now_s()
            self.n_commands += 1
            self.status &= ~STATUS_WATCHDOG_HOLD
            if code == CMD_STOP:
                return False
            if code == CMD_KEEPALIVE:
                continue
            if code == CMD_HOLD:
                self._hold_here(now)
            elif code == CMD_RECOVER:
                if self.faults:
                    self.recover_requested_s = now_s()
            elif code == CMD_HOME:
                self._start_home(now)
            elif code in (CMD_SCHEDULE, CMD_SCHEDULE_PATH):
                if not self.can_servo:
                    self.n_dropped_faulted += 1  # never queue motion behind a fault or homing
                    continue
                if not target_is_sane(pos, self.cfg.reject_beyond_m):
                    self.n_rejected += 1
                    self._logs.warn("reject", "ur10e: rejected target %s (non-finite or beyond "
                                    "%.1f m); holding", pos, self.cfg.reject_beyond_m)
                    self._hold_here(now)
                    continue
                if t < now:
                    self.n_stale += 1
                    self._logs.warn("stale", "ur10e: dropped a target %.3f s stale", now - t)
                    continue
                # the target, not the servo output, is clamped: the path stays continuous
                pos = self.box.clamp(pos)
                path = code == CMD_SCHEDULE_PATH
                self._path_mode(path, float(t))  # an ordinary target ends a checked path
                self.n_path_waypoints += path
                window = self.window_s
                # the blend lags the path by half its window: plan that much earlier
                t_plan = max(float(t) - 0.5 * window, now + self.cfg.dt_s)
                if path and self.last_was_path:
                    # a path's samples follow one another: held back by the cap, a sample must
                    # not replace the ones before it (an ordinary target replaces the future),
                    # or the path would cut from its last kept point straight to this one
                    t_plan = max(t_plan, self.interp.end_time_s + 1e-6)
                self.last_was_path = path
                t_given = self.interp.schedule(pos, t_plan, now, self.limiter.v_max,
                                               keep_past_s=window)
                if path:  # held to the cap, the path ends later than asked: so does its envelope
                    self.path_until_s = max(self.path_until_s, t_given)
                self.last_waypoint_t = float(t)
        return True

    def _start_home(self, now: float) -> None:
        cfg = self.cfg
        if self.faults:
            log.error("ur10e: home refused: fault(s) %s latched; recover first",
                      ", ".join(sorted(self.faults)))
            return
        if cfg.home_joints_rad is None:
            self.home_reason |= HOME_NOT_CONFIGURED
            log.error("ur10e: home refused: robot.home_joints_rad is not set (read the joint "
                      "angles of a safe tool-down pose inside the workspace off the pendant)")
            return
        try:
            ok = self.backend.start_home(cfg.home_joints_rad, cfg.home_speed_rad_s,
                                         cfg.home_accel_rad_s2)
        except Exception as e:
            ok = False
            log.error("ur10e: moveJ to home failed: %s", e)
        if not ok:
            self.home_reason |= HOME_MOVE_FAILED
            log.error("ur10e: the robot refused moveJ to robot.home_joints_rad=%s",
                      list(cfg.home_joints_rad))
            return
        self.home_reason &= ~(HOME_NOT_CONFIGURED | HOME_MOVE_FAILED)
        self._homing = True
        self.status |= STATUS_HOMING
        log.warning("ur10e: homing: moveJ to %s at %.2f rad/s", list(cfg.home_joints_rad),
                    cfg.home_speed_rad_s)

    # ------------------------------------------------------------------ one servo period
    def cycle(self, cmds: dict) -> bool:
        now = now_s()
        if not self.handle_commands(cmds, now):
            return False
        try:
            reading = self.backend.read()
            self.status &= ~STATUS_BACKEND_FAULT
        except Exception as e:
            self.status |= STATUS_BACKEND_FAULT
            self._logs.error("read", "ur10e: reading the robot state failed: %s", e)
            if "connection_lost" not in self.faults:
                self.faults.add("connection_lost")
                self.status |= STATUS_FAULT
                log.error("ur10e: FAULT connection_lost: servoing halted (%s)",
                          FAULT_HELP["connection_lost"])
            return True
        self._latch(reading_faults(reading), reading)
        if self.faults:
            self._try_recover(reading, now)
        elif self._homing:
            self._follow_home(reading, now)
        elif self.status & STATUS_NEEDS_HOME:
            self._keepalive()
        else:
            self._servo(reading, now)
        self.publish(reading, now)
        return True

    def _keepalive(self) -> None:
        try:
            self.backend.keepalive()
        except Exception as e:
            self._logs.warn("kick", "ur10e: watchdog kick failed: %s", e)

    def _servo(self, reading: RobotReading, now: float) -> None:
        if now - self.last_command_s > self.cfg.watchdog_timeout_s:
            if not self.status & STATUS_WATCHDOG_HOLD:
                log.warning("ur10e: no command for %.2f s: watchdog holds position",
                            self.cfg.watchdog_timeout_s)
                self.status |= STATUS_WATCHDOG_HOLD
                self._hold_here(now)
        if (self.path_until_s is not None and now > self.path_until_s
                and np.linalg.norm(self.limiter.vel) <= self.cfg.max_speed_mps):
            self._path_mode(False)  # the path is played out: ordinary limits again
        target = self.limiter.step(self.interp.smoothed(now, self.window_s))
        self.rotvec = rotate_toward(self.rotvec, self.tool_rotvec,
                                    self.cfg.max_rot_speed_rad_s * self.cfg.dt_s)
        try:
            ok = self.backend.servo(np.concatenate([target, self.rotvec]))
        except Exception as e:
            ok = False
            self.status |= STATUS_BACKEND_FAULT
            self._logs.error("servo", "ur10e: servo command failed: %s", e)
        if not ok:
            # the robot did not take it: find out why, and latch it (never keep integrating)
            try:
                reading = self.backend.read()
            except Exception:
                return
            faults = reading_faults(reading) or {"program_stopped"}
            self._latch(faults, reading)

    def _follow_home(self, reading: RobotReading, now: float) -> None:
        self._keepalive()
        try:
            done = self.backend.home_finished()
        except Exception as e:
            self._logs.error("home", "ur10e: reading the home move's progress failed: %s", e)
            return
        if not done:
            return
        self._homing = False
        self.status &= ~STATUS_HOMING
        self._resync_to(reading, now)
        self.last_command_s = now_s()
        self._check_start_pose(reading)
        if self.status & STATUS_NEEDS_HOME:
            log.error("ur10e: robot.home_joints_rad=%s puts the TCP at %s, %.1f deg from "
                      "robot.tool_rotvec: fix the home pose", list(self.cfg.home_joints_rad),
                      np.round(reading.tcp_pose[:3], 3).tolist(), self.orientation_error_deg)
        else:
            log.warning("ur10e: homed at %s; servoing enabled",
                        np.round(reading.tcp_pose[:3], 3).tolist())

    def _try_recover(self, reading: RobotReading, now: float) -> None:
        self._keepalive()
        if self.recover_requested_s is None:
            return
        cfg = self.cfg
        if now_s() - self.recover_requested_s > cfg.recover_timeout_s:
            self.recover_requested_s = None
            self.status &= ~STATUS_RECOVERING
            still = reading_faults(reading) or self.faults
            log.error("ur10e: recovery gave up after %.0f s: %s", cfg.recover_timeout_s,
                      "; ".join(f"{n}: {FAULT_HELP[n]}" for n in sorted(still)))
            return
        self.status |= STATUS_RECOVERING
        if reading.protective_stopped:
            waited = now_s() - (self.protective_since_s or now_s())
            if waited < cfg.protective_stop_unlock_delay_s:
                return
            try:
                unlocked = self.backend.unlock_protective_stop()
            except Exception as e:
                unlocked = False
                self._logs.error("unlock", "ur10e: protective-stop unlock failed: %s", e)
            if not unlocked:
                self.protective_since_s = now_s()  # try again after another delay
                self._logs.warn("unlock", "ur10e: robot still protective-stopped; will retry")
                return
            reading = self.backend.read()
        blocking = reading_faults(reading) - {"program_stopped"}
        if blocking:  # only the operator at the cell can clear these
            self._logs.warn("blocked", "ur10e: recovery waits for: %s", "; ".join(
                f"{n}: {FAULT_HELP[n]}" for n in sorted(blocking)))
            return
        try:
            problem = self.backend.restore_program()
        except Exception as e:
            problem = f"{type(e).__name__}: {e}"
        if problem:
            self._logs.error("restore", "ur10e: recovery: %s", problem)
            return
        reading = self.backend.read()
        if reading_faults(reading):
            return
        # resume from where the arm actually is, never toward the target it stopped on
        self._resync_to(reading, now)
        cleared = sorted(self.faults)
        self.faults.clear()
        self.protective_since_s = self.recover_requested_s = None
        self.status &= ~(STATUS_PROTECTIVE_STOP | STATUS_RECOVERING | STATUS_FAULT)
        self.last_command_s = now_s()
        self.n_recoveries += 1
        self._check_start_pose(reading)
        log.warning("ur10e: recovered from %s (script running, TCP offset and payload set and "
                    "read back); holding at %s", ", ".join(cleared),
                    np.round(reading.tcp_pose[:3], 3).tolist())

    def publish(self, reading: RobotReading, now: float) -> None:
        fault_bits = 0
        for name in self.faults:
            fault_bits |= FAULT_BIT[name]
        self.ring.put({
            "robot_joint_pos": reading.joint_pos, "robot_tcp_pose": reading.tcp_pose,
            "robot_eef_pos": reading.tcp_pose[:3], "servo_target": self.limiter.pos,
            "robot_time_s": reading.robot_time_s, "timestamp": now_s(),
            "status": self.status, "n_rejected": self.n_rejected,
            "n_step_limited": self.limiter.n_step_limited,
            "n_box_clamped": self.box.report.n_box_clamped, "n_stale": self.n_stale,
            "n_protective_stops": self.n_protective_stops, "n_commands": self.n_commands,
            "safety_bits": reading.safety_bits, "last_waypoint_t": self.last_waypoint_t,
            "cycle_start_s": now, "fault_bits": fault_bits, "home_reason": self.home_reason,
            "orientation_error_deg": self.orientation_error_deg,
            "n_dropped_faulted": self.n_dropped_faulted, "n_recoveries": self.n_recoveries,
        })


def _controller_main(cfg: RobotConfig, cmd_handle: RingHandle, state_handle: RingHandle,
                     ready, error_box, parent_pid: int) -> None:
    die_with_parent()
    stop = StopOnSignal()
    parent = ParentWatch(parent_pid)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    if cfg.rt_priority:
        log.warning("ur10e: %s", set_realtime_priority(int(cfg.rt_priority)))
    commands = SharedCommandQueue.attach(cmd_handle)
    ring = SharedRing.attach(state_handle)
    backend = make_backend(cfg)
    try:
        backend.connect()
        loop = ControlLoop(cfg, backend, ring)
        loop.publish(backend.read(), now_s())
        ready.set()
        while not stop.requested and parent.alive():
            token = backend.start_period()
            if not loop.cycle(commands.get_all()):
                break
            backend.wait_period(token)
    except Exception as e:
        error_box.put(f"{type(e).__name__}: {e}\n{traceback.format_exc()}")
        error_box.close()
        error_box.join_thread()  # delivered before the owner wakes up
        ready.set()
    finally:
        try:
            backend.stop_motion()
        except Exception:
            pass
        backend.close()
        commands.close()
        ring.close()


class UR10eController:
    """Owner-side handle of the controller process: commands in, state out, start/stop.

    Thread-safe: the command queue is single-producer, so every command goes through one lock.

    >>> with UR10eController(RobotConfig(backend="fake_rtde")) as robot:
    ...     robot.schedule_waypoint([0.55, 0.0, 0.40], now_s() + 1.0)
    """

    def __init__(self, cfg: RobotConfig, ctx=None):
        cfg.validate()
        self.cfg = cfg
        self._ctx = ctx or mp.get_context("spawn")
        cap = max(16, int(cfg.frequency_hz * cfg.state_history_s))
        self.state_ring = SharedRing.create(STATE_SPECS, capacity=cap)
        self.commands = SharedCommandQueue.create(CMD_SPECS, capacity=1024)
        self._send_lock = threading.Lock()
        self._ready = self._ctx.Event()
        self._errors = self._ctx.Queue()
        self.process = self._ctx.Process(
            target=_controller_main, name="ur10e-controller", daemon=True,
            args=(cfg, self.commands.handle, self.state_ring.handle, self._ready, self._errors,
                  os.getpid()))

    # lifecycle
    def start(self, timeout_s: float = 60.0) -> "UR10eController":
        self.process.start()
        if not self._ready.wait(timeout_s):
            self.stop()
            raise TimeoutError(f"UR10e controller ({self.cfg.backend}) not ready in {timeout_s} s")
        try:
            err = self._errors.get(timeout=0.2 if self.process.is_alive() else 2.0)
        except queue.Empty:
            err = None
        if err is not None:
            self.process.join(5)
            raise RuntimeError(f"UR10e controller failed to start: {err.splitlines()[0]}\n{err}")
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        if self.process.is_alive():
            try:
                self._send(CMD_STOP)
            except QueueFull:
                self.process.terminate()
            self.process.join(timeout_s)
            if self.process.is_alive():
                self.process.terminate()
                self.process.join(timeout_s)
        self.commands.close()
        self.state_ring.close()
        self._errors.close()
        self._errors.join_thread()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    @property
    def alive(self) -> bool:
        return self.process.is_alive()

    # commands (never block)
    def _send(self, code: int, pos=(0.0, 0.0, 0.0), t: float = 0.0) -> None:
        with self._send_lock:
            self.commands.put({"cmd": code, "pos": np.asarray(pos, dtype=np.float64), "t": t})

    def schedule_waypoint(self, pos_m, t_s: float) -> None:
        """Reach ``pos_m`` (base frame) at ``t_s`` on the monotonic clock (``clock.now_s()``)."""
        self._send(CMD_SCHEDULE, pos_m, t_s)

    def schedule_path_waypoint(self, pos_m, t_s: float) -> None:
        """As ``schedule_waypoint``, for one sample of a planned path already checked against
        the UR10e's limits: played under ``path_max_speed_mps`` / ``path_max_accel_mps2`` with
        ``path_blend_window_s``, until an ordinary waypoint or a hold ends it (the caps default
        to the ordinary ones)."""
        self._send(CMD_SCHEDULE_PATH, pos_m, t_s)

    def hold(self) -> None:
        self._send(CMD_HOLD)

    def keepalive(self) -> None:
        self._send(CMD_KEEPALIVE)

    def home(self) -> None:
        """Slow moveJ to ``home_joints_rad`` (the operator has confirmed the path is clear)."""
        self._send(CMD_HOME)

    def recover(self) -> None:
        """Operator-confirmed recovery from the latched fault(s): see the module docstring."""
        self._send(CMD_RECOVER)

    recover_protective_stop = recover  # the name the scripts used first

    # state
    def get_state(self) -> dict[str, np.ndarray]:
        return self.state_ring.get_last()

    def get_state_k(self, k: int) -> dict[str, np.ndarray]:
        return self.state_ring.get_last_k(k)

    def describe(self, state: dict | None = None) -> str:
        """One line a person can act on: the latched faults or the homing need, else ``ok``."""
        s = state if state is not None else self.get_state()
        return describe_state(s, self.cfg)


def describe_state(s: dict, cfg: RobotConfig | None = None) -> str:
    status = int(s["status"])
    parts = []
    faults = fault_names(int(s["fault_bits"]))
    if faults:
        parts.append("FAULT " + ", ".join(faults) + " -> " + "; ".join(FAULT_HELP[f]
                                                                       for f in faults))
    if status & STATUS_RECOVERING:
        parts.append("recovering")
    if status & STATUS_HOMING:
        parts.append("homing")
    elif status & STATUS_NEEDS_HOME:
        parts.append("NEEDS HOME (" + ", ".join(home_reason_names(int(s["home_reason"])))
                     + f"; orientation off by {float(s['orientation_error_deg']):.0f} deg)")
    if status & STATUS_WATCHDOG_HOLD:
        parts.append("holding (no commands)")
    return " | ".join(parts) if parts else "ok"

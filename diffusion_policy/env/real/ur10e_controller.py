"""UR10e servo controller in its own process: timestamped xyz waypoints in, servoL at 250/500 Hz out.

Orientation is fixed (tool pointing down). Every target passes the same gate before it reaches a
backend: non-finite or huge targets are rejected (hold, logged), speed and acceleration are
limited, the result is clamped into the workspace box; no fresh command within the watchdog
timeout holds position; a protective stop halts servoing until the operator asks for recovery.
The loop never blocks on its callers: commands arrive through a shared-memory queue and state
leaves through a shared-memory ring.
"""
from __future__ import annotations

import logging
import math
import multiprocessing as mp
import os
import queue
import time
import traceback
from dataclasses import dataclass, field
from typing import Any, Protocol, Sequence

import numpy as np

from diffusion_policy.action import WorkspaceBox
from diffusion_policy.common.config import dataclass_from_dict
from diffusion_policy.common.shm_ring import (QueueFull, RingHandle, SharedCommandQueue,
                                              SharedRing, make_specs)
from diffusion_policy.env.real.process_utils import (Pacer, ParentWatch, StopOnSignal,
                                                     die_with_parent)

log = logging.getLogger("chicgrasp.ur10e")

# command codes
CMD_STOP, CMD_SCHEDULE, CMD_HOLD, CMD_RECOVER, CMD_KEEPALIVE = 0, 1, 2, 3, 4
# status bits published in the state ring
STATUS_PROTECTIVE_STOP = 1 << 0
STATUS_WATCHDOG_HOLD = 1 << 1
STATUS_BACKEND_FAULT = 1 << 2
STATUS_RECOVERING = 1 << 3
# UR safety status bits (RTDEReceiveInterface.getSafetyStatusBits)
SAFETY_PROTECTIVE_STOPPED = 1 << 2
SAFETY_EMERGENCY_STOPPED = (1 << 5) | (1 << 6) | (1 << 7)  # system / robot / e-stop button

TOP_DOWN_ROTVEC = (math.pi, 0.0, 0.0)

CMD_SPECS = make_specs({"cmd": np.int64(0), "pos": np.zeros(3), "t": 0.0})
STATE_SPECS = make_specs({
    "robot_joint_pos": np.zeros(6), "robot_tcp_pose": np.zeros(6), "robot_eef_pos": np.zeros(3),
    "servo_target": np.zeros(3), "robot_time_s": 0.0, "timestamp": 0.0, "status": np.int64(0),
    "n_rejected": np.int64(0), "n_step_limited": np.int64(0), "n_box_clamped": np.int64(0),
    "n_stale": np.int64(0), "n_protective_stops": np.int64(0), "n_commands": np.int64(0),
    "safety_bits": np.int64(0), "last_waypoint_t": 0.0, "cycle_start_s": 0.0,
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
    tool_rotvec: Sequence[float] = TOP_DOWN_ROTVEC
    tcp_offset: Sequence[float] = (0.0, 0.0, 0.20, 0.0, 0.0, 0.0)  # flange -> TCP pose
    payload_kg: float = 4.0
    payload_cog_m: Sequence[float] = (0.0, 0.0, 0.08)
    blend_window_s: float | None = None  # path smoothing; None: 2 max_speed / max_accel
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
        for name in ("max_speed_mps", "max_accel_mps2", "watchdog_timeout_s", "payload_kg"):
            if getattr(self, name) <= 0:
                raise ValueError(f"robot.{name} must be positive, got {getattr(self, name)}")
        WorkspaceBox(self.workspace_low_m, self.workspace_high_m)  # raises on a bad box

    @property
    def dt_s(self) -> float:
        return 1.0 / self.frequency_hz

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
    tcp_pose: np.ndarray
    robot_time_s: float
    protective_stopped: bool  # protective or emergency stop: the arm will not move
    safety_bits: int = 0


class RobotBackend(Protocol):
    """What the controller loop needs from a robot (real arm through ur_rtde, or the sim cell)."""

    def connect(self) -> None: ...

    def read(self) -> RobotReading: ...

    def start_period(self) -> Any: ...

    def wait_period(self, token: Any) -> None: ...

    def servo(self, tcp_pose: Sequence[float]) -> bool: ...

    def stop_motion(self) -> None: ...

    def unlock_protective_stop(self) -> bool: ...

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
        if not self.ctrl.setTcp([float(v) for v in cfg.tcp_offset]):
            raise RuntimeError(f"UR10e at {cfg.ip} refused setTcp({list(cfg.tcp_offset)})")
        if not self.ctrl.setPayload(float(cfg.payload_kg), [float(v) for v in cfg.payload_cog_m]):
            raise RuntimeError(f"UR10e at {cfg.ip} refused setPayload({cfg.payload_kg}, "
                               f"{list(cfg.payload_cog_m)})")
        if cfg.rtde_watchdog_hz > 0:
            # if this process freezes (or dies without closing), the robot itself stops
            self.ctrl.setWatchdog(float(cfg.rtde_watchdog_hz))

    def read(self) -> RobotReading:
        bits = int(self.recv.getSafetyStatusBits())
        stopped = bool(self.recv.isProtectiveStopped()) or bool(
            bits & (SAFETY_PROTECTIVE_STOPPED | SAFETY_EMERGENCY_STOPPED))
        return RobotReading(np.asarray(self.recv.getActualQ(), dtype=np.float64),
                            np.asarray(self.recv.getActualTCPPose(), dtype=np.float64),
                            float(self.recv.getTimestamp()), stopped, bits)

    def start_period(self):
        return self.ctrl.initPeriod()

    def wait_period(self, token) -> None:
        self.ctrl.waitPeriod(token)

    def servo(self, tcp_pose) -> bool:
        cfg = self.cfg
        if cfg.rtde_watchdog_hz > 0:
            self.ctrl.kickWatchdog()
        # speed and acceleration are unused by servoL in ur_rtde 1.6 but must be passed
        return bool(self.ctrl.servoL([float(v) for v in tcp_pose], 0.5, 0.5, cfg.dt_s,
                                     cfg.lookahead_s, cfg.gain))

    def stop_motion(self) -> None:
        if self.ctrl is not None:
            self.ctrl.servoStop(10.0)

    def unlock_protective_stop(self) -> bool:
        """Dashboard unlock, then re-upload the RTDE script (a protective stop ends it)."""
        self.dash.closeSafetyPopup()
        self.dash.unlockProtectiveStop()
        if self.recv.isProtectiveStopped():
            return False
        if not self.ctrl.reuploadScript():
            return False
        if self.cfg.rtde_watchdog_hz > 0:  # a fresh script: arm its watchdog again
            self.ctrl.setWatchdog(float(self.cfg.rtde_watchdog_hz))
        return True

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


SIM_TARGET_SPECS = make_specs({"pos": np.zeros(3), "timestamp": 0.0, "unlock_seq": np.int64(0)})
SIM_STATE_SPECS = make_specs({"robot_joint_pos": np.zeros(6), "robot_eef_pos": np.zeros(3),
                              "sim_time_s": 0.0, "timestamp": 0.0,
                              "protective_stopped": np.int64(0)})


@dataclass(frozen=True)
class SimRobotLink:
    """Rings between the controller (writes servo targets) and the sim hardware (writes state)."""

    targets: RingHandle
    state: RingHandle


class SimBackend:
    """The simulated cell's robot: servo targets go to the sim hardware process, state comes back.

    The sim hardware advances its physics to wall-clock time; this backend only paces the loop.
    """

    def __init__(self, cfg: RobotConfig):
        if not isinstance(cfg.sim_link, SimRobotLink):
            raise ValueError("robot.backend=sim needs the sim hardware's link (start the sim "
                             "hardware first; real_cell does this for robot=sim)")
        self.cfg = cfg
        self.targets = self.state = None
        self.unlock_seq = 0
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
        return RobotReading(s["robot_joint_pos"].astype(np.float64), tcp, float(s["sim_time_s"]),
                            bool(s["protective_stopped"]))

    def start_period(self):
        return None

    def wait_period(self, token) -> None:
        # absolute period edges (no drift), unlike initPeriod/waitPeriod's relative ones
        if self._pacer is None:
            self._pacer = Pacer(self.cfg.dt_s)
        self._pacer.wait()

    def servo(self, tcp_pose) -> bool:
        self._last_pos = np.asarray(tcp_pose[:3], dtype=np.float64)
        self.targets.put({"pos": self._last_pos, "timestamp": time.time(),
                          "unlock_seq": self.unlock_seq})
        return True

    def stop_motion(self) -> None:
        pass  # the sim robot holds its last target

    def unlock_protective_stop(self) -> bool:
        self.unlock_seq += 1
        pos = self._last_pos if self._last_pos is not None else self.read().tcp_pose[:3]
        self.targets.put({"pos": pos, "timestamp": time.time(), "unlock_seq": self.unlock_seq})
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            if not self.read().protective_stopped:
                return True
            time.sleep(0.01)
        return False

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
        self.rotvec = np.asarray(cfg.tool_rotvec, dtype=np.float64)
        self.n_rejected = self.n_stale = self.n_protective_stops = self.n_commands = 0
        self.last_waypoint_t = 0.0  # requested time of the last waypoint taken (latency probes)
        self.status = 0
        self.last_command_s = time.monotonic()
        self.protective_since_s: float | None = None
        self.recover_requested = False
        self._log_budget = {"reject": 20, "stale": 5}
        reading = backend.read()
        start = reading.tcp_pose[:3]
        if not self.box.contains(start):
            log.warning("ur10e: start TCP %s is outside the workspace box %s..%s; targets will be "
                        "clamped into it", np.round(start, 3), self.box.low, self.box.high)
        now = time.time()
        self.interp = WaypointInterpolator(now, start)
        self.limiter = MotionLimiter(start, cfg.max_speed_mps, cfg.max_accel_mps2, cfg.dt_s,
                                     self.box)
        self.limiter.pos = start.copy()  # the first servo step starts at the actual pose
        if reading.protective_stopped:
            self._enter_protective_stop(reading)

    def _warn(self, kind: str, msg: str, *args) -> None:
        if self._log_budget[kind] > 0:
            self._log_budget[kind] -= 1
            log.warning(msg + ("" if self._log_budget[kind] else " (further ones not logged)"),
                        *args)

    def _hold_here(self, now: float) -> None:
        """Stop as fast as the acceleration limit allows: hold at the braking point."""
        lim = self.limiter
        speed = float(np.linalg.norm(lim.vel))
        stop_at = lim.pos + lim.vel * (speed / (2.0 * lim.a_max))
        stop_at = self.box.clamp(stop_at)
        lim.prev_cmd = stop_at.copy()
        self.interp = WaypointInterpolator(now, stop_at)

    def _resync_to(self, pos, now: float) -> None:
        self.limiter.reset(pos)
        self.interp = WaypointInterpolator(now, pos)

    def _enter_protective_stop(self, reading: RobotReading) -> None:
        if self.protective_since_s is None:
            self.protective_since_s = time.monotonic()
            self.n_protective_stops += 1
            log.error("ur10e: PROTECTIVE STOP at TCP %s; servoing halted, waiting for recovery",
                      np.round(reading.tcp_pose[:3], 3))
            try:
                self.backend.stop_motion()
            except Exception as e:
                log.warning("ur10e: stop after protective stop failed: %s", e)
        self.status |= STATUS_PROTECTIVE_STOP

    def handle_commands(self, cmds: dict, now: float) -> bool:
        """Apply queued commands; False when a stop was requested."""
        for code, pos, t in zip(cmds["cmd"], cmds["pos"], cmds["t"]):
            self.last_command_s = time.monotonic()
            self.n_commands += 1
            self.status &= ~STATUS_WATCHDOG_HOLD
            if code == CMD_STOP:
                return False
            if code == CMD_KEEPALIVE:
                continue
            if code == CMD_HOLD:
                self._hold_here(now)
            elif code == CMD_RECOVER:
                self.recover_requested = True
            elif code == CMD_SCHEDULE:
                if self.protective_since_s is not None:
                    continue  # never queue motion behind a protective stop
                if not target_is_sane(pos, self.cfg.reject_beyond_m):
                    self.n_rejected += 1
                    self._warn("reject", "ur10e: rejected target %s (non-finite or beyond %.1f m);"
                               " holding", pos, self.cfg.reject_beyond_m)
                    self._hold_here(now)
                    continue
                if t < now:
                    self.n_stale += 1
                    self._warn("stale", "ur10e: dropped a target %.3f s stale", now - t)
                    continue
                # the blend lags the path by half its window: plan that much earlier
                t_plan = max(float(t) - 0.5 * self.cfg.blend_s, now + self.cfg.dt_s)
                self.interp.schedule(pos, t_plan, now, self.cfg.max_speed_mps,
                                     keep_past_s=self.cfg.blend_s)
                self.last_waypoint_t = float(t)
        return True

    def cycle(self, cmds: dict) -> bool:
        now = time.time()
        if not self.handle_commands(cmds, now):
            return False
        try:
            reading = self.backend.read()
            self.status &= ~STATUS_BACKEND_FAULT
        except Exception as e:
            self.status |= STATUS_BACKEND_FAULT
            log.error("ur10e: reading the robot state failed: %s", e)
            return True
        if reading.protective_stopped:
            self._enter_protective_stop(reading)
        if self.protective_since_s is not None:
            self._try_recover(reading, now)
        else:
            if time.monotonic() - self.last_command_s > self.cfg.watchdog_timeout_s:
                if not self.status & STATUS_WATCHDOG_HOLD:
                    log.warning("ur10e: no command for %.2f s: watchdog holds position",
                                self.cfg.watchdog_timeout_s)
                    self.status |= STATUS_WATCHDOG_HOLD
                    self._hold_here(now)
            target = self.limiter.step(self.interp.smoothed(now, self.cfg.blend_s))
            try:
                ok = self.backend.servo(np.concatenate([target, self.rotvec]))
            except Exception as e:
                ok = False
                self.status |= STATUS_BACKEND_FAULT
                log.error("ur10e: servo command failed: %s", e)
            if not ok and not self.status & STATUS_BACKEND_FAULT:
                reading = self.backend.read()
                if reading.protective_stopped:
                    self._enter_protective_stop(reading)
        self.publish(reading, now)
        return True

    def _try_recover(self, reading: RobotReading, now: float) -> None:
        if not self.recover_requested:
            return
        waited = time.monotonic() - self.protective_since_s
        if waited < self.cfg.protective_stop_unlock_delay_s:
            self.status |= STATUS_RECOVERING
            return
        try:
            ok = self.backend.unlock_protective_stop()
        except Exception as e:
            ok = False
            log.error("ur10e: protective-stop recovery failed: %s", e)
        if not ok:
            self.protective_since_s = time.monotonic()  # try again after another delay
            log.warning("ur10e: robot still protective-stopped; will retry unlock")
            return
        reading = self.backend.read()
        # resume from where the arm actually is, never toward the target it stopped on
        self._resync_to(reading.tcp_pose[:3], now)
        self.protective_since_s = None
        self.recover_requested = False
        self.status &= ~(STATUS_PROTECTIVE_STOP | STATUS_RECOVERING)
        self.last_command_s = time.monotonic()
        log.warning("ur10e: protective stop cleared; holding at %s",
                    np.round(reading.tcp_pose[:3], 3))

    def publish(self, reading: RobotReading, now: float) -> None:
        self.ring.put({
            "robot_joint_pos": reading.joint_pos, "robot_tcp_pose": reading.tcp_pose,
            "robot_eef_pos": reading.tcp_pose[:3], "servo_target": self.limiter.pos,
            "robot_time_s": reading.robot_time_s, "timestamp": time.time(),
            "status": self.status, "n_rejected": self.n_rejected,
            "n_step_limited": self.limiter.n_step_limited,
            "n_box_clamped": self.box.report.n_box_clamped, "n_stale": self.n_stale,
            "n_protective_stops": self.n_protective_stops, "n_commands": self.n_commands,
            "safety_bits": reading.safety_bits, "last_waypoint_t": self.last_waypoint_t,
            "cycle_start_s": now,
        })


def _controller_main(cfg: RobotConfig, cmd_handle: RingHandle, state_handle: RingHandle,
                     ready, error_box, parent_pid: int) -> None:
    die_with_parent()
    stop = StopOnSignal()
    parent = ParentWatch(parent_pid)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    commands = SharedCommandQueue.attach(cmd_handle)
    ring = SharedRing.attach(state_handle)
    backend = make_backend(cfg)
    try:
        backend.connect()
        loop = ControlLoop(cfg, backend, ring)
        loop.publish(backend.read(), time.time())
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

    >>> with UR10eController(RobotConfig(backend="fake_rtde")) as robot:
    ...     robot.schedule_waypoint([0.55, 0.0, 0.40], time.time() + 1.0)
    """

    def __init__(self, cfg: RobotConfig, ctx=None):
        cfg.validate()
        self.cfg = cfg
        self._ctx = ctx or mp.get_context("spawn")
        cap = max(16, int(cfg.frequency_hz * cfg.state_history_s))
        self.state_ring = SharedRing.create(STATE_SPECS, capacity=cap)
        self.commands = SharedCommandQueue.create(CMD_SPECS, capacity=1024)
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
                self.commands.put({"cmd": CMD_STOP, "pos": np.zeros(3), "t": 0.0})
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
        self.commands.put({"cmd": code, "pos": np.asarray(pos, dtype=np.float64), "t": t})

    def schedule_waypoint(self, pos_m, t_s: float) -> None:
        """Reach ``pos_m`` (base frame) at wall-clock ``t_s`` (``time.time()``)."""
        self._send(CMD_SCHEDULE, pos_m, t_s)

    def hold(self) -> None:
        self._send(CMD_HOLD)

    def keepalive(self) -> None:
        self._send(CMD_KEEPALIVE)

    def recover_protective_stop(self) -> None:
        """Operator-confirmed recovery: unlock after the UR's delay and hold where the arm is."""
        self._send(CMD_RECOVER)

    # state
    def get_state(self) -> dict[str, np.ndarray]:
        return self.state_ring.get_last()

    def get_state_k(self, k: int) -> dict[str, np.ndarray]:
        return self.state_ring.get_last_k(k)

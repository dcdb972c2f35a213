"""A faithful fake of the ur_rtde 1.6 interfaces the UR10e controller uses, for machines without a robot.

Same class names, constructor and method signatures as ``rtde_control.RTDEControlInterface``,
``rtde_receive.RTDEReceiveInterface`` and ``dashboard_client.DashboardClient`` (positional-only
where pybind11 makes them so), the same refusals (connecting to an unknown host raises
``RuntimeError``; ``servoL`` returns False while the control script is not running; a protective
stop cannot be unlocked before the controller's delay), and a recorded call log. It never talks to
a network.

What a UR controller does and this fake models, because the host code has to survive it:

- **Safety limits, not jumps.** A servo target is followed with the lookahead lag. The arm
  protective-stops only when following it would break a limit: a TCP speed above
  ``tcp_speed_limit_mps``, a wrist turning faster than ``wrist_speed_limit_rad_s`` (an orientation
  far from the actual one, e.g. a "tool down" taught 180 degrees of yaw away), the floor plane.
- **The control script stops** when its RTDE watchdog is not kicked in time (a host stall), when
  someone presses stop on the pendant (``stop_program``), and after any protective stop; then every
  ``servoL`` returns False until ``reuploadScript()``.
- **A fresh script runs with the installation's TCP and payload** (``installation_tcp_offset``,
  ``installation_payload_kg``): after ``reuploadScript()`` the tool offset and payload set before are
  gone, and the reported TCP pose moves by the tool length.
- **Safeguard and emergency stops** (``set_safeguard_stop``, ``set_emergency_stop``) set their
  safety status bits; a safeguard stop pauses the script, an e-stop powers the arm off (robot mode
  POWER_OFF until ``power_on`` from the pendant).

The kinematics are the level the controller can observe: the flange pose moves, the TCP is the
flange times the active TCP offset; joint angles come from a planar UR10e model (tool down, the
wrist's yaw in the last joint), not a full kinematic model. ``moveJ`` goes through the same model.
"""
from __future__ import annotations

import datetime
import json
import math
import os
import tempfile
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from diffusion_policy.env.real.pose import (matrix_to_rotvec, pose_inv, pose_trans,
                                            rotate_toward, rotation_angle_between,
                                            rotvec_to_matrix)

# RTDE safety_status_bits (UR "Real-Time Data Exchange" guide)
SAFETY_BIT_NORMAL = 1 << 0
SAFETY_BIT_REDUCED = 1 << 1
SAFETY_BIT_PROTECTIVE_STOP = 1 << 2
SAFETY_BIT_RECOVERY_MODE = 1 << 3
SAFETY_BIT_SAFEGUARD_STOP = 1 << 4
SAFETY_BIT_SYSTEM_EMERGENCY_STOP = 1 << 5
SAFETY_BIT_ROBOT_EMERGENCY_STOP = 1 << 6
SAFETY_BIT_EMERGENCY_STOP = 1 << 7
SAFETY_BIT_VIOLATION = 1 << 8
SAFETY_BIT_FAULT = 1 << 9
SAFETY_BIT_STOPPED_DUE_TO_SAFETY = 1 << 10
ROBOT_MODE_POWER_OFF = 3
ROBOT_MODE_RUNNING = 7
SAFETY_MODE_NORMAL = 1
SAFETY_MODE_PROTECTIVE_STOP = 3
SAFETY_MODE_SAFEGUARD_STOP = 5
SAFETY_MODE_ROBOT_EMERGENCY_STOP = 7
RUNTIME_STOPPED, RUNTIME_PLAYING, RUNTIME_PAUSED = 1, 2, 4

# UR10e link lengths (m), for the fake's joint angles
_D1, _A2, _A3, _D4, _D5, _D6 = 0.1807, -0.6127, -0.57155, 0.17415, 0.11985, 0.11655
_TOOL_DOWN = np.diag([1.0, -1.0, -1.0])  # rotvec (pi, 0, 0): tool z along base -z, yaw 0


@dataclass
class FakeURConfig:
    """What the fake robot does; every field has the UR controller's behaviour as default."""

    start_tcp_pose: tuple = (0.55, 0.0, 0.45, math.pi, 0.0, 0.0)  # with tool_tcp_offset active
    tool_tcp_offset: tuple = (0.0, 0.0, 0.20, 0.0, 0.0, 0.0)  # the gripper the arm really carries
    installation_tcp_offset: tuple = (0.0,) * 6  # what a fresh control script starts with
    installation_payload_kg: float = 0.0
    tcp_speed_limit_mps: float = 1.5  # safety configuration: TCP speed (normal mode)
    wrist_speed_limit_rad_s: float = math.pi  # UR10e wrist joints, 180 deg/s
    floor_z_m: float = -0.05  # safety plane
    unlock_delay_s: float = 5.0  # UR: no unlock before 5 s after the stop
    protective_stop_after_s: float | None = None  # scheduled faults, counted from connection
    program_stop_after_s: float | None = None  # someone presses stop on the pendant
    record_path: str | None = None  # JSON call log written on control disconnect()


@dataclass
class FakeUR:
    """The shared state behind one fake controller (one per hostname, per process)."""

    hostname: str
    cfg: FakeURConfig
    flange: np.ndarray = None  # flange pose [x, y, z, rx, ry, rz] in the base frame
    calls: list = field(default_factory=list)
    protective_stop_time: float | None = None
    program_running: bool = True
    runtime_state: int = RUNTIME_PLAYING
    robot_mode: int = ROBOT_MODE_RUNNING
    safeguard_stopped: bool = False
    emergency_stopped: bool = False
    payload: tuple | None = None
    tcp_offset: list | None = None
    connected_at: float = 0.0
    watchdog_period_s: float | None = None  # set by setWatchdog: the script stops after this gap
    last_kick_s: float = 0.0
    watchdog_kicks: int = 0
    move: dict | None = None  # an asynchronous moveJ in progress
    lock: threading.RLock = field(default_factory=threading.RLock)

    def __post_init__(self):
        self.tcp_offset = [float(v) for v in self.cfg.installation_tcp_offset]
        self.payload = (float(self.cfg.installation_payload_kg), [0.0, 0.0, 0.0])
        self.flange = pose_trans(np.asarray(self.cfg.start_tcp_pose, np.float64),
                                 pose_inv(self.cfg.tool_tcp_offset))
        self.connected_at = time.monotonic()

    def record(self, name, *args):
        self.calls.append([name, time.monotonic(), [_jsonable(a) for a in args]])

    # -- what the arm is doing now (scheduled events fire lazily, on any call)
    def update(self) -> None:
        now = time.monotonic()
        after = self.cfg.protective_stop_after_s
        if (self.protective_stop_time is None and after is not None
                and now - self.connected_at >= after):
            self.cfg.protective_stop_after_s = None  # fires once
            self.raise_protective_stop("scheduled")
        after = self.cfg.program_stop_after_s
        if after is not None and now - self.connected_at >= after:
            self.cfg.program_stop_after_s = None
            self.stop_program("pendant stop (scheduled)")
        if (self.program_running and self.watchdog_period_s is not None
                and now - self.last_kick_s > self.watchdog_period_s):
            self.stop_program("RTDE watchdog: no kick for %.3f s" % (now - self.last_kick_s))
        if self.move is not None:
            m = self.move
            f = 1.0 if m["T"] <= 0 else min(1.0, (now - m["t0"]) / m["T"])
            f = f * f * (3.0 - 2.0 * f)  # smooth start and stop
            self.flange = flange_from_joints(m["q0"] + f * (m["q1"] - m["q0"]))
            if f >= 1.0:
                self.move = None

    @property
    def tcp(self) -> np.ndarray:
        return pose_trans(self.flange, self.tcp_offset)

    @property
    def protective_stopped(self) -> bool:
        self.update()
        return self.protective_stop_time is not None

    def can_move(self) -> bool:
        self.update()
        return (self.program_running and self.protective_stop_time is None
                and not self.safeguard_stopped and not self.emergency_stopped
                and self.robot_mode == ROBOT_MODE_RUNNING)

    def raise_protective_stop(self, why: str):
        if self.protective_stop_time is None:
            self.protective_stop_time = time.monotonic()
            self.move = None
            self.stop_program(f"protective stop: {why}")
            self.record("_protective_stop", why)

    def stop_program(self, why: str) -> None:
        """The control script ends (pendant stop, watchdog, safety): servoL returns False now."""
        if self.program_running:
            self.program_running = False
            self.runtime_state = RUNTIME_STOPPED
            self.move = None
            self.record("_program_stopped", why)

    def set_safeguard_stop(self, active: bool) -> None:
        """A light curtain or door switch: the arm stops, the script pauses until played again."""
        self.safeguard_stopped = bool(active)
        if active and self.program_running:
            self.program_running = False
            self.runtime_state = RUNTIME_PAUSED
            self.move = None
        self.record("_safeguard_stop", bool(active))

    def set_emergency_stop(self, active: bool) -> None:
        """E-stop pressed (or released: the arm then stays powered off until ``power_on``)."""
        self.emergency_stopped = bool(active)
        if active:
            self.stop_program("emergency stop")
        self.robot_mode = ROBOT_MODE_POWER_OFF
        self.record("_emergency_stop", bool(active))

    def power_on(self) -> None:
        """The operator powers the arm on and releases the brakes on the pendant."""
        if not self.emergency_stopped:
            self.robot_mode = ROBOT_MODE_RUNNING

    def safety_bits(self) -> int:
        self.update()
        bits = 0
        if self.protective_stop_time is not None:
            bits |= SAFETY_BIT_PROTECTIVE_STOP
        if self.safeguard_stopped:
            bits |= SAFETY_BIT_SAFEGUARD_STOP
        if self.emergency_stopped:
            bits |= SAFETY_BIT_EMERGENCY_STOP | SAFETY_BIT_ROBOT_EMERGENCY_STOP
        return bits or SAFETY_BIT_NORMAL

    def new_script(self) -> None:
        """A freshly uploaded control script: running, installation TCP and payload."""
        self.program_running = True
        self.runtime_state = RUNTIME_PLAYING
        self.tcp_offset = [float(v) for v in self.cfg.installation_tcp_offset]
        self.payload = (float(self.cfg.installation_payload_kg), [0.0, 0.0, 0.0])
        self.watchdog_period_s = None

    def dump(self):
        if not self.cfg.record_path:
            return
        d = os.path.dirname(os.path.abspath(self.cfg.record_path))
        fd, tmp = tempfile.mkstemp(dir=d, suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            json.dump({"hostname": self.hostname, "calls": self.calls}, f)
        os.replace(tmp, self.cfg.record_path)


_ROBOTS: dict[str, FakeUR] = {}


def install_fake_robot(hostname: str, cfg: FakeURConfig | None = None) -> FakeUR:
    """Make ``hostname`` reachable for the fake interfaces in this process."""
    robot = FakeUR(hostname, cfg or FakeURConfig())
    _ROBOTS[hostname] = robot
    return robot


def _robot(hostname: str) -> FakeUR:
    if hostname not in _ROBOTS:
        raise RuntimeError(f"Could not connect to robot at {hostname}: fake robot not installed")
    return _ROBOTS[hostname]


def _jsonable(a):
    if isinstance(a, datetime.timedelta):
        return a.total_seconds()
    if isinstance(a, np.ndarray):
        return a.tolist()
    if isinstance(a, (list, tuple)):
        return [_jsonable(x) for x in a]
    return a


def _yaw_of(rotvec) -> float:
    """The heading of the tool's x axis in the base xy plane."""
    r = rotvec_to_matrix(rotvec)
    return math.atan2(r[1, 0], r[0, 0])


def joints_from_flange(flange) -> np.ndarray:
    """Joint angles (rad) of a tool-down UR10e with its flange at ``flange`` (planar model).

    The wrist's yaw is in the last joint: ``q5 = q0 - yaw``. A tilted tool is reported as its
    heading only (the fake is not a full kinematic model)."""
    x, y, z = (float(v) for v in np.asarray(flange)[:3])
    q0 = math.atan2(y, x)
    r = max(math.hypot(x, y), 1e-6)
    h = z + _D5 + _D6 - _D1
    l1, l2 = abs(_A2), abs(_A3)
    d = min(math.hypot(r, h), l1 + l2 - 1e-6)
    c2 = (d * d - l1 * l1 - l2 * l2) / (2 * l1 * l2)
    q2 = math.acos(max(-1.0, min(1.0, c2)))
    q1 = -(math.atan2(h, r) + math.atan2(l2 * math.sin(q2), l1 + l2 * math.cos(q2)))
    q3 = -math.pi / 2 - q1 - q2
    q5 = q0 - _yaw_of(np.asarray(flange)[3:6]) if len(flange) >= 6 else 0.0
    q5 = math.atan2(math.sin(q5), math.cos(q5))
    return np.array([q0, q1, q2, q3, -math.pi / 2, q5])


def flange_from_joints(q) -> np.ndarray:
    """The flange pose of joint angles ``q`` in the same planar model (its inverse)."""
    q0, q1, q2, _, _, q5 = (float(v) for v in q)
    l1, l2 = abs(_A2), abs(_A3)
    a1 = -q1  # upper arm above horizontal
    r = l1 * math.cos(a1) + l2 * math.cos(a1 - q2)
    h = l1 * math.sin(a1) + l2 * math.sin(a1 - q2)
    yaw = q0 - q5
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ _TOOL_DOWN
    return np.array([r * math.cos(q0), r * math.sin(q0), h - _D5 - _D6 + _D1,
                     *matrix_to_rotvec(rot)])


def planar_ik_tool_down(pos) -> np.ndarray:
    """Joint angles (rad) that put a tool-down (yaw 0) UR10e's wrist over ``pos``."""
    x, y = float(pos[0]), float(pos[1])
    q = joints_from_flange([*pos[:3], math.pi, 0.0, 0.0])
    q[5] = math.atan2(y, x)  # yaw 0 whatever the base angle
    return q


class RTDEControlInterface:
    """Fake of ``rtde_control.RTDEControlInterface`` (ur_rtde 1.6)."""

    def __init__(self, hostname: str, frequency: float = -1.0, flags: int = 1,
                 ur_cap_port: int = 50002, rt_priority: int = 0):
        self._r = _robot(hostname)
        self._frequency = 500.0 if frequency <= 0 else float(frequency)
        self._dt = 1.0 / self._frequency
        self._connected = True
        with self._r.lock:
            self._r.record("RTDEControlInterface", hostname, frequency)
            self._r.new_script()  # the constructor uploads the control script

    def servoL(self, pose, speed, acceleration, time_s, lookahead_time, gain, /) -> bool:
        r = self._r
        pose = [float(v) for v in pose]
        if len(pose) != 6:
            raise ValueError(f"servoL pose needs 6 values, got {len(pose)}")
        if not 0.03 <= lookahead_time <= 0.2:
            raise ValueError(f"servoL lookahead_time {lookahead_time} outside [0.03, 0.2]")
        if not 100 <= gain <= 2000:
            raise ValueError(f"servoL gain {gain} outside [100, 2000]")
        with r.lock:
            r.record("servoL", pose, speed, acceleration, time_s, lookahead_time, gain)
            if not self._connected or not r.can_move():
                return False
            r.move = None  # a servo command ends an asynchronous move
            target = pose_trans(np.asarray(pose), pose_inv(r.tcp_offset))  # as a flange pose
            here = r.flange
            tcp_speed = np.linalg.norm(np.asarray(pose[:3]) - r.tcp[:3]) / lookahead_time
            if tcp_speed > r.cfg.tcp_speed_limit_mps:
                r.raise_protective_stop(f"TCP speed limit ({tcp_speed:.2f} m/s asked)")
                return False
            turn = rotation_angle_between(here[3:], target[3:])
            if turn / lookahead_time > r.cfg.wrist_speed_limit_rad_s:
                r.raise_protective_stop(f"joint speed limit (wrist asked "
                                        f"{math.degrees(turn / lookahead_time):.0f} deg/s)")
                return False
            alpha = min(1.0, float(time_s) / float(lookahead_time))
            new = here.copy()
            new[:3] += alpha * (target[:3] - here[:3])
            new[3:] = rotate_toward(here[3:], target[3:], alpha * turn)
            r.flange = new
            if r.tcp[2] < r.cfg.floor_z_m:
                r.raise_protective_stop("safety plane")
        return True

    def servoStop(self, a: float = 10.0) -> bool:
        self._r.record("servoStop", a)
        return True

    def stopL(self, a: float = 10.0, asynchronous: bool = False) -> None:
        self._r.record("stopL", a, asynchronous)

    def stopJ(self, a: float = 2.0, asynchronous: bool = False) -> None:
        with self._r.lock:
            self._r.record("stopJ", a, asynchronous)
            self._r.update()
            self._r.move = None

    def moveJ(self, q, speed: float = 1.05, acceleration: float = 1.4,
              asynchronous: bool = False) -> bool:
        r = self._r
        q1 = np.asarray([float(v) for v in q], dtype=np.float64)
        if len(q1) != 6:
            raise ValueError(f"moveJ needs 6 joint angles, got {len(q1)}")
        with r.lock:
            r.record("moveJ", q1.tolist(), speed, acceleration, asynchronous)
            if not r.can_move():
                return False
            q0 = joints_from_flange(r.flange)
            dq = float(np.max(np.abs(q1 - q0)))
            # trapezoidal profile of the largest joint move (the UR synchronises the others)
            t_acc = speed / acceleration
            T = (2 * math.sqrt(dq / acceleration) if dq < speed * t_acc
                 else dq / speed + t_acc)
            r.move = dict(q0=q0, q1=q1, t0=time.monotonic(), T=T)
        if asynchronous:
            return True
        while True:
            with r.lock:
                r.update()
                if r.move is None:
                    return r.can_move()
            time.sleep(0.005)

    def getAsyncOperationProgress(self) -> int:
        with self._r.lock:
            self._r.update()
            return 0 if self._r.move is not None else -1

    def isSteady(self) -> bool:
        with self._r.lock:
            self._r.update()
            return self._r.move is None

    def moveL(self, pose, speed: float = 0.25, acceleration: float = 1.2,
              asynchronous: bool = False) -> bool:
        r = self._r
        r.record("moveL", list(pose), speed, acceleration, asynchronous)
        with r.lock:
            if not r.can_move():
                return False
            r.flange = pose_trans(np.asarray(pose, dtype=np.float64), pose_inv(r.tcp_offset))
        return True

    def initPeriod(self) -> datetime.timedelta:
        return datetime.timedelta(seconds=time.monotonic())

    def waitPeriod(self, t_cycle_start: datetime.timedelta, /) -> None:
        end = t_cycle_start.total_seconds() + self._dt
        remaining = end - time.monotonic()
        if remaining > 0.0005:
            time.sleep(remaining - 0.0005)
        while time.monotonic() < end:
            pass

    def setPayload(self, mass: float, cog, /) -> bool:
        with self._r.lock:
            self._r.record("setPayload", mass, list(cog))
            if not self._r.can_move():
                return False
            self._r.payload = (float(mass), [float(c) for c in cog])
        return True

    def setTcp(self, tcp_offset, /) -> bool:
        with self._r.lock:
            self._r.record("setTcp", list(tcp_offset))
            if not self._r.can_move():
                return False
            self._r.tcp_offset = [float(v) for v in tcp_offset]
        return True

    def getTCPOffset(self) -> list:
        return list(self._r.tcp_offset)

    def setWatchdog(self, min_frequency: float = 10.0) -> bool:
        with self._r.lock:
            self._r.record("setWatchdog", min_frequency)
            self._r.watchdog_period_s = 1.0 / float(min_frequency)
            self._r.last_kick_s = time.monotonic()
        return True

    def kickWatchdog(self) -> bool:
        with self._r.lock:
            self._r.update()  # a kick after the deadline finds the script already stopped
            self._r.watchdog_kicks += 1
            self._r.last_kick_s = time.monotonic()
        return True

    def isProgramRunning(self) -> bool:
        with self._r.lock:
            self._r.update()
            return self._r.program_running

    def reuploadScript(self) -> bool:
        r = self._r
        with r.lock:
            r.record("reuploadScript")
            r.update()
            if (r.protective_stop_time is not None or r.safeguard_stopped
                    or r.emergency_stopped or r.robot_mode != ROBOT_MODE_RUNNING):
                return False
            r.new_script()
        return True

    def triggerProtectiveStop(self) -> bool:
        self._r.record("triggerProtectiveStop")
        self._r.raise_protective_stop("triggerProtectiveStop")
        return True

    def stopScript(self) -> None:
        self._r.record("stopScript")
        self._r.stop_program("stopScript")

    def isConnected(self) -> bool:
        return self._connected

    def reconnect(self) -> bool:
        self._connected = True
        return True

    def disconnect(self) -> None:
        self._r.record("disconnect")
        self._connected = False
        self._r.dump()


class RTDEReceiveInterface:
    """Fake of ``rtde_receive.RTDEReceiveInterface`` (ur_rtde 1.6)."""

    def __init__(self, hostname: str, frequency: float = -1.0, variables: list = [],
                 verbose: bool = False, use_upper_range_registers: bool = False,
                 rt_priority: int = 0):
        self._r = _robot(hostname)
        self._t0 = time.monotonic()
        self._connected = True
        self._r.record("RTDEReceiveInterface", hostname, frequency)

    def getActualTCPPose(self) -> list:
        with self._r.lock:
            self._r.update()
            return self._r.tcp.tolist()

    def getActualQ(self) -> list:
        with self._r.lock:
            self._r.update()
            return joints_from_flange(self._r.flange).tolist()

    def getActualTCPSpeed(self) -> list:
        return [0.0] * 6

    def getTimestamp(self) -> float:
        return time.monotonic() - self._t0

    def getSafetyStatusBits(self) -> int:
        with self._r.lock:
            return self._r.safety_bits()

    def isProtectiveStopped(self) -> bool:
        return self._r.protective_stopped

    def isEmergencyStopped(self) -> bool:
        return self._r.emergency_stopped

    def getRobotMode(self) -> int:
        return self._r.robot_mode

    def getRuntimeState(self) -> int:
        with self._r.lock:
            self._r.update()
            return self._r.runtime_state

    def getSafetyMode(self) -> int:
        r = self._r
        if r.emergency_stopped:
            return SAFETY_MODE_ROBOT_EMERGENCY_STOP
        if r.protective_stopped:
            return SAFETY_MODE_PROTECTIVE_STOP
        return SAFETY_MODE_SAFEGUARD_STOP if r.safeguard_stopped else SAFETY_MODE_NORMAL

    def getPayload(self) -> float:
        return float(self._r.payload[0])

    def getPayloadCog(self) -> list:
        return list(self._r.payload[1])

    def isConnected(self) -> bool:
        return self._connected

    def reconnect(self) -> bool:
        self._connected = True
        return True

    def disconnect(self) -> None:
        self._connected = False


class DashboardClient:
    """Fake of ``dashboard_client.DashboardClient`` (ur_rtde 1.6)."""

    def __init__(self, hostname: str, port: int = 29999, verbose: bool = False):
        self._hostname = hostname
        self._r = None

    def connect(self, timeout_ms: int = 2000) -> None:
        self._r = _robot(self._hostname)
        self._r.record("DashboardClient.connect", timeout_ms)

    def isConnected(self) -> bool:
        return self._r is not None

    def disconnect(self) -> None:
        self._r = None

    def closeSafetyPopup(self) -> None:
        self._r.record("closeSafetyPopup")

    def unlockProtectiveStop(self) -> None:
        r = self._r
        r.record("unlockProtectiveStop")
        if r.protective_stop_time is None:
            return
        if time.monotonic() - r.protective_stop_time < r.cfg.unlock_delay_s:
            # the real dashboard answers "Cannot unlock protective stop until 5s after occurrence"
            return
        r.protective_stop_time = None

    def safetymode(self) -> str:
        return "PROTECTIVE_STOP" if self._r.protective_stopped else "NORMAL"

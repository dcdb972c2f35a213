"""A faithful fake of the ur_rtde 1.6 interfaces the UR10e controller uses, for machines without a robot.

Same class names, constructor and method signatures as ``rtde_control.RTDEControlInterface``,
``rtde_receive.RTDEReceiveInterface`` and ``dashboard_client.DashboardClient`` (positional-only
where pybind11 makes them so), the same refusals (connecting to an unknown host raises
``RuntimeError``; ``servoL`` returns False while protective-stopped or when the script is not
running; a protective stop cannot be unlocked before the controller's delay), and a recorded call
log. The arm is modelled at the level the controller can observe: the TCP follows servo targets
with the lookahead lag; joint angles come from a planar UR10e inverse kinematics (tool down) and
are not a full kinematic model. It never talks to a network.

Safety behaviour modelled after the UR controller: a servo target more than ``jump_stop_m`` from
the previous one, a TCP below ``floor_z_m`` or ``triggerProtectiveStop()`` raise a protective stop
(safety status bit 2); the RTDE control script then stops until ``reuploadScript()``.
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

SAFETY_BIT_NORMAL = 1 << 0
SAFETY_BIT_PROTECTIVE_STOP = 1 << 2
ROBOT_MODE_RUNNING = 7
SAFETY_MODE_NORMAL = 1
SAFETY_MODE_PROTECTIVE_STOP = 3

# UR10e link lengths (m), for the fake's joint angles
_D1, _A2, _A3, _D4, _D5, _D6 = 0.1807, -0.6127, -0.57155, 0.17415, 0.11985, 0.11655


@dataclass
class FakeURConfig:
    """What the fake robot does; every field has the UR controller's behaviour as default."""

    start_tcp_pose: tuple = (0.55, 0.0, 0.45, math.pi, 0.0, 0.0)
    jump_stop_m: float = 0.05  # servo target jump that raises a protective stop
    floor_z_m: float = -0.05  # safety plane
    unlock_delay_s: float = 5.0  # UR: no unlock before 5 s after the stop
    protective_stop_after_s: float | None = None  # scheduled fault, counted from connection
    record_path: str | None = None  # JSON call log written on control disconnect()


@dataclass
class FakeUR:
    """The shared state behind one fake controller (one per hostname, per process)."""

    hostname: str
    cfg: FakeURConfig
    tcp: np.ndarray = None
    target: np.ndarray = None
    calls: list = field(default_factory=list)
    protective_stop_time: float | None = None
    program_running: bool = True
    payload: tuple | None = None
    tcp_offset: list | None = None
    connected_at: float = 0.0
    watchdog_kicks: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self):
        self.tcp = np.asarray(self.cfg.start_tcp_pose, dtype=np.float64).copy()
        self.target = self.tcp.copy()
        self.connected_at = time.monotonic()

    def record(self, name, *args):
        self.calls.append([name, time.monotonic(), [_jsonable(a) for a in args]])

    @property
    def protective_stopped(self) -> bool:
        after = self.cfg.protective_stop_after_s
        if (self.protective_stop_time is None and after is not None
                and time.monotonic() - self.connected_at >= after):
            self.cfg.protective_stop_after_s = None  # fires once
            self.raise_protective_stop("scheduled")
        return self.protective_stop_time is not None

    def raise_protective_stop(self, why: str):
        if self.protective_stop_time is None:
            self.protective_stop_time = time.monotonic()
            self.program_running = False
            self.record("_protective_stop", why)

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


def planar_ik_tool_down(pos) -> np.ndarray:
    """Joint angles (rad) that put a tool-down UR10e's wrist over ``pos`` (planar approximation)."""
    x, y, z = (float(v) for v in pos)
    q0 = math.atan2(y, x)
    r = max(math.hypot(x, y), 1e-6)
    h = z + _D5 + _D6 - _D1
    l1, l2 = abs(_A2), abs(_A3)
    d = min(math.hypot(r, h), l1 + l2 - 1e-6)
    c2 = (d * d - l1 * l1 - l2 * l2) / (2 * l1 * l2)
    q2 = math.acos(max(-1.0, min(1.0, c2)))
    q1 = -(math.atan2(h, r) + math.atan2(l2 * math.sin(q2), l1 + l2 * math.cos(q2)))
    q3 = -math.pi / 2 - q1 - q2
    return np.array([q0, q1, q2, q3, -math.pi / 2, 0.0])


class RTDEControlInterface:
    """Fake of ``rtde_control.RTDEControlInterface`` (ur_rtde 1.6)."""

    def __init__(self, hostname: str, frequency: float = -1.0, flags: int = 1,
                 ur_cap_port: int = 50002, rt_priority: int = 0):
        self._r = _robot(hostname)
        self._frequency = 500.0 if frequency <= 0 else float(frequency)
        self._dt = 1.0 / self._frequency
        self._connected = True
        self._r.record("RTDEControlInterface", hostname, frequency)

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
            if not self._connected or r.protective_stopped or not r.program_running:
                return False
            target = np.asarray(pose)
            if np.linalg.norm(target[:3] - r.target[:3]) > r.cfg.jump_stop_m:
                r.raise_protective_stop("servo target jump")
                return False
            r.target = target
            alpha = min(1.0, float(time_s) / float(lookahead_time))
            r.tcp[:3] += alpha * (target[:3] - r.tcp[:3])
            r.tcp[3:] = target[3:]
            if r.tcp[2] < r.cfg.floor_z_m:
                r.raise_protective_stop("safety plane")
        return True

    def servoStop(self, a: float = 10.0) -> bool:
        self._r.record("servoStop", a)
        return True

    def stopL(self, a: float = 10.0, asynchronous: bool = False) -> None:
        self._r.record("stopL", a, asynchronous)

    def moveL(self, pose, speed: float = 0.25, acceleration: float = 1.2,
              asynchronous: bool = False) -> bool:
        r = self._r
        r.record("moveL", list(pose), speed, acceleration, asynchronous)
        if r.protective_stopped or not r.program_running:
            return False
        with r.lock:
            r.tcp = np.asarray(pose, dtype=np.float64).copy()
            r.target = r.tcp.copy()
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
        self._r.record("setPayload", mass, list(cog))
        self._r.payload = (float(mass), [float(c) for c in cog])
        return True

    def setTcp(self, tcp_offset, /) -> bool:
        self._r.record("setTcp", list(tcp_offset))
        self._r.tcp_offset = [float(v) for v in tcp_offset]
        return True

    def getTCPOffset(self) -> list:
        return list(self._r.tcp_offset or [0.0] * 6)

    def setWatchdog(self, min_frequency: float = 10.0) -> bool:
        self._r.record("setWatchdog", min_frequency)
        return True

    def kickWatchdog(self) -> bool:
        self._r.watchdog_kicks += 1
        return True

    def isProgramRunning(self) -> bool:
        return self._r.program_running and not self._r.protective_stopped

    def reuploadScript(self) -> bool:
        r = self._r
        r.record("reuploadScript")
        if r.protective_stopped:
            return False
        r.program_running = True
        with r.lock:
            r.target = r.tcp.copy()
        return True

    def triggerProtectiveStop(self) -> bool:
        self._r.record("triggerProtectiveStop")
        self._r.raise_protective_stop("triggerProtectiveStop")
        return True

    def stopScript(self) -> None:
        self._r.record("stopScript")
        self._r.program_running = False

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
            return self._r.tcp.tolist()

    def getActualQ(self) -> list:
        with self._r.lock:
            return planar_ik_tool_down(self._r.tcp[:3]).tolist()

    def getActualTCPSpeed(self) -> list:
        return [0.0] * 6

    def getTimestamp(self) -> float:
        return time.monotonic() - self._t0

    def getSafetyStatusBits(self) -> int:
        return SAFETY_BIT_PROTECTIVE_STOP if self._r.protective_stopped else SAFETY_BIT_NORMAL

    def isProtectiveStopped(self) -> bool:
        return self._r.protective_stopped

    def isEmergencyStopped(self) -> bool:
        return False

    def getRobotMode(self) -> int:
        return ROBOT_MODE_RUNNING

    def getSafetyMode(self) -> int:
        return SAFETY_MODE_PROTECTIVE_STOP if self._r.protective_stopped else SAFETY_MODE_NORMAL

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

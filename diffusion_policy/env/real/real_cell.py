"""The real ChicGrasp cell behind the ``Cell`` protocol: UR10e + RealSense cameras + jaw board.

Each device runs in its own process (robot, one per camera; the jaw driver in a thread) and meets
this class in shared-memory rings with timestamps on one monotonic clock (``clock.now_s``).
``exec_actions`` only schedules: a feeder thread hands each target to the controller shortly
before its time and drops the ones whose time has passed (latency compensation). ``get_obs``
aligns the newest frames of every device on the control clock. Faults (camera stall, jaw link
lost, every robot fault the controller latches: protective/safeguard/emergency stop, program
stopped, ...) are latched and reported by ``info()``; the cell never decides success (the
operator labels it). ``reset`` refuses (:class:`CellNotReady`) while the arm needs homing or a
robot fault is latched: the operator's ``home()`` and ``recover()`` clear those.

``robot: sim`` builds the same processes on simulated hardware (``sim_hardware.py``).
"""
from __future__ import annotations

import collections
import dataclasses
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from diffusion_policy.common.config import dataclass_from_dict
from diffusion_policy.action import JAWS, POS, RehangConfig, WorkspaceBox, binarize_jaws
from diffusion_policy.env.base import RGB_KEYS
from diffusion_policy.env.real.realsense import (CameraConfig, CameraProcess, RealSenseSource,
                                                 SimFrameSource)
from diffusion_policy.env.real.clock import now_s
from diffusion_policy.env.real.process_utils import RateLimitedLog
from diffusion_policy.env.real.ur10e_controller import (FAULTS, STATUS_HOMING, STATUS_NEEDS_HOME,
                                                        STATUS_PROTECTIVE_STOP,
                                                        STATUS_WATCHDOG_HOLD, RobotConfig,
                                                        UR10eController, describe_state,
                                                        fault_names)

log = logging.getLogger("chicgrasp.real_cell")

FAULT_PROTECTIVE_STOP = "protective_stop"
FAULT_SERIAL_LINK = "serial_link_lost"
FAULT_JAW_WATCHDOG = "jaw_watchdog"
FAULT_CAMERA_STALL = "camera_stall"  # reported as camera_stall:<key>
FAULT_CONTROLLER = "controller_exited"
ROBOT_FAULTS = frozenset(FAULTS) | {FAULT_CONTROLLER}  # any of these: the arm is not under control


@dataclass
class RealCellConfig:
    """Config group ``cell`` of demo_real/eval_real (see config/real_cell.yaml)."""

    robot: str = "real"  # real | sim
    control_hz: float = 10.0
    n_obs_steps: int = 2
    cameras: list = field(default_factory=lambda: [{"key": k} for k in RGB_KEYS])
    obs_hw: tuple = (96, 96)
    ur10e: dict = field(default_factory=dict)  # RobotConfig fields
    jaws: dict = field(default_factory=dict)  # SerialJaws keywords (port, serial_number, ...)
    sim_hardware: dict = field(default_factory=dict)  # SimHardwareConfig fields (robot=sim)
    home_pos_m: tuple = (0.62, 0.0, 0.30)
    home_speed_mps: float = 0.1
    rehang: dict = field(default_factory=dict)  # RehangConfig fields (real shackle position)
    lead_s: float = 0.25  # targets are handed to the controller this long before their time
    path_dt_s: float = 0.02  # a checked path (the rehang, exec_path) is sampled this finely
    feeder_period_s: float = 0.01
    ready_timeout_s: float = 5.0  # reset waits this long at most for every camera to stream again

    @classmethod
    def from_dict(cls, d) -> "RealCellConfig":
        cfg = dataclass_from_dict(cls, d, "cell config")
        if cfg.robot not in ("real", "sim"):
            raise ValueError(f"cell.robot={cfg.robot!r}: use real or sim")
        if cfg.n_obs_steps < 1 or not 1 <= cfg.control_hz <= 100:
            raise ValueError("cell.n_obs_steps must be >= 1 and cell.control_hz in [1, 100]")
        if not 0.004 <= cfg.path_dt_s <= 1.0 / cfg.control_hz:
            raise ValueError(f"cell.path_dt_s={cfg.path_dt_s}: use a sample period between the "
                             f"servo's 4 ms and the control period ({1.0 / cfg.control_hz:g} s)")
        keys = [c["key"] if isinstance(c, dict) else c for c in cfg.cameras]
        bad = [k for k in keys if k not in RGB_KEYS]
        if bad:
            raise ValueError(f"cell.cameras: unknown key(s) {bad}; use {list(RGB_KEYS)}")
        return cfg


class CellNotReady(RuntimeError):
    """The cell cannot start a trial or an episode: the arm needs homing, or a robot fault is
    latched. The message is one line saying what to do."""


class TrialAborted(RuntimeError):
    """A fault listed in ``RealCell.abort_on_faults`` happened while the cell was waiting."""

    def __init__(self, faults):
        super().__init__(f"trial aborted: {', '.join(sorted(faults))}")
        self.faults = sorted(faults)


def fit_path_to_cap(timestamps, positions, cap_mps: float, now_s: float):
    """A path's sample times, stretched from ``now_s`` so that no segment between samples (nor
    the first one's arrival) is faster than ``cap_mps``; returns ``(times, factor)`` (factor 1:
    unchanged)."""
    t = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    if len(t) < 2 or not np.isfinite(cap_mps):
        return t.copy(), 1.0
    v = float((np.linalg.norm(np.diff(p, axis=0), axis=1) / np.maximum(np.diff(t), 1e-9)).max())
    k = max(1.0, v / cap_mps * 1.001) if v > cap_mps else 1.0
    return (now_s + (t - now_s) * k) if k > 1.0 else t.copy(), k


def rehang_within_path_cap(rehang: RehangConfig, cap_mps: float) -> tuple[RehangConfig, float]:
    """A timed rehang planned within the controller's path speed cap (``ur10e.path_max_speed_mps``):
    its ``speed_scale`` lowered so that its fastest TCP speed is the cap (every speed times the
    factor, every acceleration times its square, the swing shaping re-planned at that timing),
    and the slide into the slots and the set-down, which keep their own gentle limits at any
    ``speed_scale``, capped at it too. Returns ``(config, factor)``; factor 1: unchanged (a
    segments rehang, or one within the cap). A faster plan handed to ``exec_path`` is stretched
    in time instead, which keeps its path but not the timing its swing shaping was made for."""
    planned = float(rehang.tcp_speed_mps) * float(rehang.speed_scale)
    if rehang.profile != "timed" or not np.isfinite(cap_mps) or planned <= cap_mps:
        return rehang, 1.0
    k = float(cap_mps) / planned
    return dataclasses.replace(rehang, speed_scale=float(rehang.speed_scale) * k,
                               entry_speed_mps=min(float(rehang.entry_speed_mps), float(cap_mps))), k


class _Schedule:
    """Timestamped targets waiting for the feeder (sorted by time), each marked whether it is a
    sample of a checked path (``RealCell.exec_path``)."""

    def __init__(self):
        self.times = np.zeros(0)
        self.actions = np.zeros((0, 5))
        self.path = np.zeros(0, dtype=bool)
        self.lock = threading.Lock()

    def add(self, actions, times, path: bool = False):
        with self.lock:
            keep = self.times < times[0]
            self.times = np.concatenate([self.times[keep], times])
            self.actions = np.concatenate([self.actions[keep], actions])
            self.path = np.concatenate([self.path[keep], np.full(len(times), bool(path))])

    def pop_until(self, t_s: float):
        """``(times, actions, path flags)`` due by ``t_s``."""
        with self.lock:
            n = int(np.searchsorted(self.times, t_s, side="right"))
            out = self.times[:n], self.actions[:n], self.path[:n]
            self.times, self.actions, self.path = self.times[n:], self.actions[n:], self.path[n:]
            return out

    def clear(self):
        with self.lock:
            self.times, self.actions = np.zeros(0), np.zeros((0, 5))
            self.path = np.zeros(0, dtype=bool)

    def __len__(self):
        return len(self.times)


class RealCell:
    """See the module docstring. Use as a context manager (``start()``/``close()``)."""

    def __init__(self, cfg: RealCellConfig | dict):
        self.cfg = cfg if isinstance(cfg, RealCellConfig) else RealCellConfig.from_dict(cfg)
        self.control_dt_s = 1.0 / self.cfg.control_hz
        self.camera_keys = [c["key"] if isinstance(c, dict) else c for c in self.cfg.cameras]
        self.sim = None
        self.robot: UR10eController | None = None
        self.cameras: dict[str, CameraProcess] = {}
        self.jaws = None
        self.rehang_config = RehangConfig(**self.cfg.rehang)
        self.home_pos_m = np.asarray(self.cfg.home_pos_m, dtype=np.float64)
        self._schedule = _Schedule()
        self._pending_jaws: collections.deque = collections.deque()
        self._jaw_hist: collections.deque = collections.deque(maxlen=512)
        self._faults: set[str] = set()
        self._label: tuple[bool | None, str | None] = (None, None)
        self._n_stale = 0
        self._n_sent = 0
        self._path_slowed_logged = False  # one line per cell when a path is played slower
        # stamps of the targets the arm follows: a target sent later with an earlier stamp replaces
        # the ones after it in the controller's path, as it does here
        self._path_t: collections.deque = collections.deque(maxlen=4096)
        self._commanded = np.zeros(5)
        self._feeder: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.abort_on_faults: set[str] = set()  # eval: faults that end a trial at once
        self._logs = RateLimitedLog(log, 5.0)  # the feeder runs at 100 Hz: never a log flood

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "RealCell":
        from diffusion_policy.env.real.jaws import SerialJaws

        cfg = self.cfg
        try:
            robot_cfg = dict(cfg.ur10e)
            if cfg.robot == "sim":
                from diffusion_policy.env.real.sim_hardware import SimHardware, SimHardwareConfig

                sh = dict(cfg.sim_hardware)
                cell_cfg = dict(sh.get("cell", {}))
                cell_cfg.setdefault("cameras", list(self.camera_keys))
                cell_cfg.setdefault("image_hw", list(cfg.obs_hw))
                cell_cfg.setdefault("control_hz", cfg.control_hz)
                cell_cfg.setdefault("n_obs_steps", 1)
                cell_cfg.setdefault("render_shadows", False)
                sh["cell"] = cell_cfg
                sh_cfg = SimHardwareConfig.from_dict(sh)
                self.sim = SimHardware(sh_cfg).start()
                h = self.sim.handles
                robot_cfg.update(backend="sim", sim_link=h.robot,
                                 workspace_low_m=h.workspace_low_m,
                                 workspace_high_m=h.workspace_high_m)
                self.home_pos_m = np.asarray(h.home_pos_m)
                if not cfg.rehang:
                    self.rehang_config = RehangConfig(**h.rehang)
                for key in self.camera_keys:
                    cam_cfg = CameraConfig(key=key, fps=int(round(1.0 / h.control_dt_s)),
                                           obs_hw=tuple(cfg.obs_hw),
                                           stale_after_s=sh_cfg.camera_stale_after_s)
                    self.cameras[key] = CameraProcess(cam_cfg, SimFrameSource(h.cameras[key]))
                jaw_kwargs = {"port": h.jaw_port}
            else:
                for c in cfg.cameras:
                    c = dict(c) if isinstance(c, dict) else {"key": c}
                    c.setdefault("obs_hw", tuple(cfg.obs_hw))
                    cam_cfg = CameraConfig(**c)
                    cam_cfg.validate()
                    self.cameras[cam_cfg.key] = CameraProcess(cam_cfg, RealSenseSource(cam_cfg))
                jaw_kwargs = dict(cfg.jaws)
            robot_cfg = RobotConfig.from_dict(robot_cfg)
            self.rehang_config, k = rehang_within_path_cap(self.rehang_config, robot_cfg.path_speed_mps)
            if k < 1.0:
                log.warning("real cell: the timed rehang is planned at %.0f %% of its speeds to stay "
                            "under ur10e.path_max_speed_mps (%.2f m/s; raise it as the cell's risk "
                            "assessment allows)", 100 * k, robot_cfg.path_speed_mps)
            for cam in self.cameras.values():
                cam.start()
            self.jaws = SerialJaws(clock=now_s, **jaw_kwargs).start()
            # the robot last, and the feeder (its watchdog keep-alive) right after it
            self.robot = UR10eController(robot_cfg).start()
            self._stop.clear()
            self._feeder = threading.Thread(target=self._feed, name="real-cell-feeder",
                                            daemon=True)
            self._feeder.start()
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        """Stop every device process (the arm parks; the jaws keep their state)."""
        self._stop.set()
        if self._feeder is not None:
            self._feeder.join(2.0)
            self._feeder = None
        if self.robot is not None:
            self.robot.stop()
            self.robot = None
        if self.jaws is not None:
            self.jaws.stop()
            self.jaws = None
        for cam in self.cameras.values():
            cam.stop()
        self.cameras = {}
        if self.sim is not None:
            self.sim.stop()
            self.sim = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()

    def processes(self) -> list:
        """Every child process of this cell (for shutdown checks)."""
        procs = [c.process for c in self.cameras.values()]
        if self.robot is not None:
            procs.append(self.robot.process)
        if self.sim is not None:
            procs.append(self.sim.process)
        return procs

    # ------------------------------------------------------------------ feeder thread
    def _feed(self) -> None:
        last_keepalive = 0.0
        while not self._stop.wait(self.cfg.feeder_period_s):
            now = now_s()
            try:
                times, actions, path = self._schedule.pop_until(now + self.cfg.lead_s)
                for t, a, on_path in zip(times, actions, path):
                    if t < now:  # its time has passed: executing it late would only lag
                        self._n_stale += 1
                        continue
                    if on_path:
                        self.robot.schedule_path_waypoint(a[POS], t)
                    else:
                        self.robot.schedule_waypoint(a[POS], t)
                    self._n_sent += 1
                    while self._path_t and self._path_t[-1] >= t:
                        self._path_t.pop()
                    self._path_t.append(float(t))
                    self._pending_jaws.append((t, a[JAWS].copy()))
                    last_keepalive = now
                if now - last_keepalive > 0.05:
                    self.robot.keepalive()
                    last_keepalive = now
                while self._pending_jaws and self._pending_jaws[0][0] <= now:
                    t, jaws = self._pending_jaws.popleft()
                    self.jaws.set(int(jaws[0]), int(jaws[1]), wait=False)
                    self._commanded[JAWS] = jaws
                st = self.jaws.state()
                self._jaw_hist.append((now, st.as_obs()))
                self._check_faults(now, st)
            except Exception as e:  # never let the feeder die silently
                self._logs.error("feeder", "real cell feeder: %s", e)
                with self._lock:
                    self._faults.add(f"feeder_error:{type(e).__name__}")


    def _check_faults(self, now: float, jaw_state) -> None:
        from diffusion_policy.env.real.jaws import JawFault

        new = set()
        if self.robot is not None:
            if not self.robot.alive:
                new.add(FAULT_CONTROLLER)
            elif self.robot.state_ring.count:
                st = self.robot.get_state()
                new.update(fault_names(int(st["fault_bits"])))
                if int(st["status"]) & STATUS_PROTECTIVE_STOP:
                    new.add(FAULT_PROTECTIVE_STOP)
        if jaw_state.faults & (JawFault.LINK_LOST | JawFault.ACK_TIMEOUT) or not jaw_state.link_ok:
            new.add(FAULT_SERIAL_LINK)
        if jaw_state.faults & JawFault.WATCHDOG or jaw_state.mode == "SAFE":
            new.add(FAULT_JAW_WATCHDOG)
        for key, cam in self.cameras.items():
            if cam.health(now)["stale"]:
                new.add(f"{FAULT_CAMERA_STALL}:{key}")
        fresh = new - self._faults
        if fresh:
            log.warning("real cell: fault(s) %s", ", ".join(sorted(fresh)))
            with self._lock:
                self._faults |= fresh

    # ------------------------------------------------------------------ Cell protocol
    def now(self) -> float:
        return now_s()

    def wait_until(self, t_s: float) -> None:
        """Sleep until ``t_s`` (``now()``'s clock); raises :class:`TrialAborted` on an abort fault."""
        while True:
            hit = self.abort_on_faults & self.faults()
            if hit:
                self._schedule.clear()
                self.robot.hold()
                raise TrialAborted(hit)
            remaining = t_s - now_s()
            if remaining <= 0:
                return
            time.sleep(min(remaining, 0.02))

    def exec_actions(self, actions: np.ndarray, timestamps: np.ndarray) -> None:
        """Schedule targets at ``now()``-clock times; replaces anything scheduled from the first on."""
        self._exec(actions, timestamps, path=False)

    @property
    def box(self):
        """The workspace box the controller clips every target into (its ``ur10e.workspace_*``;
        None before ``start``)."""
        if self.robot is None:
            return None
        return WorkspaceBox(self.robot.cfg.workspace_low_m, self.robot.cfg.workspace_high_m)

    @property
    def path_dt_s(self) -> float:
        """How finely a checked path handed to ``exec_path`` should be sampled (s)."""
        return float(self.cfg.path_dt_s)

    def exec_path(self, actions: np.ndarray, timestamps: np.ndarray) -> None:
        """As ``exec_actions``, for the samples (every ``path_dt_s``) of a planned path already
        checked against the UR10e's joint and TCP limits (the rehang): the controller plays them
        at their own speed with only their knots smoothed (``ur10e.path_*``), where a policy's
        targets stay under ``ur10e.max_speed_mps`` and its smoothing window. The next
        ``exec_actions`` ends it. A path faster than the controller's path cap
        (``ur10e.path_max_speed_mps``, by default ``max_speed_mps``) is played that much slower,
        its jaw commands with it (one line says so), so the jaws still open where the plan
        opens them."""
        actions = np.asarray(actions, dtype=np.float64).reshape(-1, 5)
        cap = float(self.robot.cfg.path_speed_mps) if self.robot is not None else np.inf
        timestamps, k = fit_path_to_cap(timestamps, actions[:, POS], cap, now_s())
        if k > 1.0 and not self._path_slowed_logged:
            self._path_slowed_logged = True
            log.warning("real cell: the rehang is planned at up to %.2f m/s, above "
                        "ur10e.path_max_speed_mps (%.2f m/s): played %.1fx slower, jaws with it "
                        "(raise the path cap as the cell's risk assessment allows)", k * cap, cap, k)
        self._exec(actions, timestamps, path=True)

    def _exec(self, actions, timestamps, path: bool) -> None:
        actions = np.asarray(actions, dtype=np.float64).reshape(-1, 5).copy()
        timestamps = np.asarray(timestamps, dtype=np.float64).reshape(-1)
        if len(actions) != len(timestamps):
            raise ValueError(f"exec_actions got {len(actions)} actions, {len(timestamps)} times")
        actions[:, JAWS] = binarize_jaws(np.nan_to_num(actions[:, JAWS]), "bit")
        fresh = timestamps >= now_s()
        self._n_stale += int(np.sum(~fresh))
        if fresh.any():
            self._schedule.add(actions[fresh], timestamps[fresh], path)
            self._commanded = actions[fresh][-1].copy()

    def get_obs(self, n_obs_steps: int | None = None) -> dict[str, np.ndarray]:
        n = n_obs_steps or self.cfg.n_obs_steps
        dt = self.control_dt_s
        cam_frames = {}
        latest = []
        for key, cam in self.cameras.items():
            k = min(cam.ring.capacity - 1, max(4, int(np.ceil(n * dt * cam.cfg.fps)) + 4))
            cam_frames[key] = cam.ring.get_last_k(k)
            latest.append(float(cam_frames[key]["timestamp"][-1]))
        t_last = min(latest) if latest else now_s()
        t_obs = t_last - dt * np.arange(n - 1, -1, -1)
        obs = {}
        for key, f in cam_frames.items():
            idx = [_nearest(f["timestamp"], t) for t in t_obs]
            obs[key] = f["rgb"][idx]
        k = min(self.robot.state_ring.capacity - 1,
                int(np.ceil((n * dt + 0.1) * self.robot.cfg.frequency_hz)))
        s = self.robot.get_state_k(k)
        idx = [_nearest(s["timestamp"], t) for t in t_obs]
        obs["robot_joint_pos"] = s["robot_joint_pos"][idx].astype(np.float32)
        obs["robot_eef_pos"] = s["robot_eef_pos"][idx].astype(np.float32)
        hist = list(self._jaw_hist)
        if hist:
            jt = np.array([h[0] for h in hist])
            obs["jaw_state"] = np.stack([hist[_nearest(jt, t)][1] for t in t_obs])
        else:
            obs["jaw_state"] = np.tile(self.jaws.state().as_obs(), (n, 1))
        obs["jaw_state"] = obs["jaw_state"].astype(np.float32)
        obs["timestamp"] = t_obs
        return obs

    def reset(self, seed: int | None = None, **options: Any) -> dict[str, np.ndarray]:
        """Open the jaws, go home, clear faults; sim: a new carcass (``exemplar`` option)."""
        unknown = sorted(set(options) - {"exemplar", "timeout_s"})
        if unknown:
            raise ValueError(f"real cell reset: unknown option(s) {unknown}; valid: exemplar")
        self._schedule.clear()
        self._pending_jaws.clear()
        self.require_ready()
        self.jaws.set(0, 0, wait=True)
        if not self.move_to(self.home_pos_m, timeout_s=options.get("timeout_s", 30.0)):
            start = np.round(self.home_pos_m, 3).tolist()
            raise CellNotReady(f"the arm did not reach the start pose {start}: "
                               f"{self.robot_line()}")
        if self.sim is not None:
            self.sim.reset(seed=seed, exemplar=options.get("exemplar"))
        # a camera that was stalling (a loose cable re-seated, a busy host) must be streaming again
        # before the faults are cleared, or its last stale check latches onto the new trial; one
        # that stays dead past the timeout is flagged again by the feeder, as it should be
        deadline = now_s() + self.cfg.ready_timeout_s
        while now_s() < deadline and any(cam.health()["stale"] for cam in self.cameras.values()):
            time.sleep(0.02)
        # the same for the jaw board: a link coming back or a board still reporting SAFE from an
        # earlier watchdog trip (it returns to RUN on the next acknowledged command) would latch
        # its fault onto the new trial; a board that stays unhealthy is flagged again
        while now_s() < deadline and not self._jaws_ready():
            time.sleep(0.02)
        self.jaws.clear_faults()
        with self._lock:
            self._faults.clear()
        self._label = (None, None)
        self._n_stale = self._n_sent = 0
        self._path_t.clear()
        self._commanded = np.concatenate([self.home_pos_m, [0.0, 0.0]])
        # let every device publish post-reset data before the first observation
        t_ready = now_s() + max(self.cfg.n_obs_steps * self.control_dt_s, 0.05) + 0.05
        self.wait_until(t_ready)
        return self.get_obs()

    def _jaws_ready(self) -> bool:
        st = self.jaws.state()
        return bool(st.link_ok) and st.mode != "SAFE"

    def move_to(self, pos_m, speed_mps: float | None = None, timeout_s: float = 30.0,
                tol_m: float = 0.01) -> bool:
        """Blocking straight move at a gentle speed (homing); True once within ``tol_m``."""
        pos_m = np.asarray(pos_m, dtype=np.float64)
        here = self.robot.get_state()["robot_eef_pos"]
        dist = float(np.linalg.norm(pos_m - here))
        speed = speed_mps or self.cfg.home_speed_mps
        now = now_s()
        times = now + self.cfg.lead_s + np.linspace(0, dist / speed, max(2, int(dist / 0.01)))
        path = here + (pos_m - here) * np.linspace(0, 1, len(times))[:, None]
        jaws = np.tile(self._commanded[JAWS], (len(times), 1))
        self.exec_actions(np.concatenate([path, jaws], axis=1), times)
        deadline = now_s() + dist / speed + timeout_s
        while now_s() < deadline:
            if np.linalg.norm(self.robot.get_state()["robot_eef_pos"] - pos_m) < tol_m \
                    and len(self._schedule) == 0:
                return True
            st = self.robot.get_state()  # the arm's state now, not what this trial latched
            if not self.robot.alive or int(st["fault_bits"]) or int(st["status"]) & (
                    STATUS_NEEDS_HOME | STATUS_PROTECTIVE_STOP):
                return False
            time.sleep(0.02)
        log.warning("real cell: did not reach %s within %.0f s", np.round(pos_m, 3), timeout_s)
        return False

    def faults(self) -> set[str]:
        with self._lock:
            return set(self._faults)

    def label(self, success: bool | None, failure_reason: str | None = None) -> None:
        """The operator's verdict on the current trial (the real cell cannot see success)."""
        self._label = (success, failure_reason)

    # ------------------------------------------------------------------ operator actions
    def robot_line(self) -> str:
        """The robot's state in one line a person can act on (``ok`` when it can servo)."""
        if self.robot is None:
            return "robot not started"
        if not self.robot.alive:
            return "FAULT controller_exited -> restart the session"
        return describe_state(self.robot.get_state(), self.robot.cfg)

    def needs_home(self) -> bool:
        return bool(int(self.robot.get_state()["status"]) & STATUS_NEEDS_HOME)

    def require_ready(self) -> None:
        """Raise :class:`CellNotReady` (one line: what to do) unless the arm can servo."""
        st = self.robot.get_state()
        if not self.robot.alive or int(st["fault_bits"]) or int(st["status"]) & (
                STATUS_NEEDS_HOME | STATUS_HOMING):
            raise CellNotReady(self.robot_line())

    def home(self, timeout_s: float = 120.0) -> tuple[bool, str]:
        """Slow move to the home pose, after the operator confirmed the path is clear.

        With ``ur10e.home_joints_rad`` set: a joint-space ``moveJ`` there (the only way out of a
        needs-home state); otherwise a slow straight servo move to ``home_pos_m`` (only when the
        arm may servo). Returns (reached, one line for the operator)."""
        self._schedule.clear()
        if self.robot.cfg.home_joints_rad is not None and self.sim is None:
            self.robot.home()
            deadline = now_s() + timeout_s
            time.sleep(0.1)  # the controller takes the command on its next cycle
            while now_s() < deadline:
                st = self.robot.get_state()
                if not int(st["status"]) & STATUS_HOMING:
                    break
                time.sleep(0.05)
            st = self.robot.get_state()
            ok = not int(st["status"]) & (STATUS_HOMING | STATUS_NEEDS_HOME) and not int(
                st["fault_bits"])
            return ok, ("homed" if ok else f"homing failed: {self.robot_line()}")
        if self.needs_home():
            return False, ("the arm needs homing and ur10e.home_joints_rad is not set: move it "
                           "inside the workspace, tool down, with the pendant")
        ok = self.move_to(self.home_pos_m, timeout_s=timeout_s)
        return ok, ("at home" if ok else f"did not reach home: {self.robot_line()}")

    def recover(self, timeout_s: float | None = None) -> tuple[bool, str]:
        """Operator-confirmed recovery of latched robot faults (see the controller), and of the
        jaw board's; returns (recovered, one line for the operator)."""
        self._schedule.clear()
        self.robot.recover()
        cfg = self.robot.cfg
        wait = timeout_s if timeout_s is not None else (
            cfg.protective_stop_unlock_delay_s + cfg.recover_timeout_s + 1.0)
        deadline = now_s() + wait
        time.sleep(0.1)
        while now_s() < deadline:
            if not self.robot.alive:
                break
            st = self.robot.get_state()
            if not int(st["fault_bits"]) and not int(st["status"]) & STATUS_PROTECTIVE_STOP:
                self.jaws.clear_faults()
                with self._lock:
                    self._faults -= ROBOT_FAULTS
                return True, "recovered: " + self.robot_line()
            time.sleep(0.05)
        return False, "NOT recovered: " + self.robot_line()

    def recover_protective_stop(self) -> None:
        self.robot.recover()

    def info(self) -> dict[str, Any]:
        success, reason = self._label
        faults = sorted(self.faults())
        s = self.robot.get_state() if self.robot is not None and self.robot.state_ring.count \
            else None
        path = np.asarray(self._path_t)
        gaps = np.diff(path) if len(path) > 1 else np.zeros(0)
        out = dict(success=success, failure_reason=reason, faults=faults, flagged=bool(faults),
                   n_stale_actions=self._n_stale, n_sent_targets=self._n_sent,
                   max_target_gap_s=float(gaps.max()) if len(gaps) else None,
                   robot=self.cfg.robot)
        if s is not None:
            out.update(robot_status=int(s["status"]), n_rejected_targets=int(s["n_rejected"]),
                       n_step_limited=int(s["n_step_limited"]),
                       n_box_clamped=int(s["n_box_clamped"]),
                       watchdog_hold=bool(int(s["status"]) & STATUS_WATCHDOG_HOLD),
                       robot_state=self.robot_line())
        if self.sim is not None:
            out["sim_info"] = self.sim.info()
        return out

    @property
    def commanded_action(self) -> np.ndarray:
        """The last scheduled 5-D target (what a demo records as ``action``)."""
        return self._commanded.copy()



def _nearest(times: np.ndarray, t: float) -> int:
    i = int(np.searchsorted(times, t))
    if i <= 0:
        return 0
    if i >= len(times):
        return len(times) - 1
    return i if abs(times[i] - t) < abs(times[i - 1] - t) else i - 1

"""Simulated hardware for the real stack: the sim cell stepped in real time behind device interfaces.

One process owns the MuJoCo cell and plays three devices at once: the UR10e (reads the servo
targets the controller streams, publishes joint/TCP state), the cameras (renders each control
step into one sensor ring per camera, stamped in wall-clock time) and the jaw board (a fake
Arduino on a pty speaking the firmware protocol; its valve outputs drive the sim gripper).
Physics is advanced to wall-clock time; it never waits for its clients. Faults (cable pull,
camera stall, collision -> protective stop) are injected through its command queue, the way a
bench rig would be unplugged or bumped.
"""
from __future__ import annotations

import logging
import multiprocessing as mp
import os
import queue
import tempfile
import time
import traceback
from dataclasses import dataclass, field

import numpy as np

from diffusion_policy.common.config import dataclass_from_dict
from diffusion_policy.common.shm_ring import SharedCommandQueue, SharedRing, make_specs
from diffusion_policy.env.real.process_utils import ParentWatch, StopOnSignal, die_with_parent
from diffusion_policy.env.real.ur10e_controller import (SIM_STATE_SPECS, SIM_TARGET_SPECS,
                                                        SimRobotLink)

log = logging.getLogger("chicgrasp.sim_hardware")

SIM_STOP, SIM_RESET, SIM_PULL_CABLE, SIM_PLUG_CABLE, SIM_STALL_CAMERA, SIM_RESUME_CAMERA, \
    SIM_COLLISION, SIM_INFO, SIM_STOP_PROGRAM = range(9)
SIM_CMD_SPECS = make_specs({"cmd": np.int64(0), "arg": np.int64(0), "seed": np.int64(-1),
                            "text": np.zeros((), "S64")})
# The simulator's ground truth of the bird, published with every control step: privileged state
# a real cell does not have, for the scripted expert and tests on simulated hardware only.
SIM_TRUTH_KEYS = {"oracle_left_leg_pos": 3, "oracle_right_leg_pos": 3, "oracle_carcass_pos": 3,
                  "oracle_carcass_quat": 4}
SIM_TRUTH_SPECS = make_specs({**{k: np.zeros(n) for k, n in SIM_TRUTH_KEYS.items()},
                              "sim_time_s": 0.0, "timestamp": 0.0})


@dataclass
class SimHardwareConfig:
    """The simulated devices (config group ``sim_hardware``; ``cell`` = SimCellConfig fields)."""

    cell: dict = field(default_factory=dict)
    seed: int = 0
    jaw_safe_state: str = "HOLD"
    jaw_watchdog_ms: int = 500
    # the arm is blocked (-> protective stop) when its target stays this far from the TCP while
    # the TCP moves slower than blocked_speed_mps, for blocked_after_s, all in sim time. A sim
    # that runs slower than the wall clock (a busy host) trails its wall-clock targets by more
    # than tracking_stop_m while it still moves at full speed: that arm is late, not blocked.
    tracking_stop_m: float = 0.15
    blocked_speed_mps: float = 0.05
    blocked_after_s: float = 0.3
    unlock_delay_s: float = 5.0  # as the UR controller: no unlock before 5 s
    # rendering runs at the sim control rate and slows down on a busy machine: a sim camera
    # counts as stalled only after this long without a frame
    camera_stale_after_s: float = 1.0

    @classmethod
    def from_dict(cls, d: dict | None) -> "SimHardwareConfig":
        cfg = dataclass_from_dict(cls, d, "sim_hardware config")
        if min(cfg.tracking_stop_m, cfg.blocked_speed_mps, cfg.blocked_after_s) <= 0:
            raise ValueError("sim_hardware: tracking_stop_m, blocked_speed_mps and blocked_after_s "
                             "must be > 0 (defaults 0.15 m, 0.05 m/s, 0.3 s)")
        return cfg


@dataclass(frozen=True)
class SimHardwareHandles:
    robot: SimRobotLink
    cameras: dict  # camera key -> RingHandle of its sensor ring
    jaw_port: str
    control_dt_s: float
    image_hw: tuple
    home_pos_m: tuple
    rehang: dict  # RehangConfig fields of the simulated cell (its shackle)
    workspace_low_m: tuple
    workspace_high_m: tuple


def _camera_specs(hw) -> tuple:
    return make_specs({"rgb": np.zeros((hw[0], hw[1], 3), np.uint8), "timestamp": 0.0,
                       "frame_index": np.int64(0)})


class _SimServer:
    """The loop inside the sim hardware process."""

    def __init__(self, cfg: SimHardwareConfig, targets: SharedRing, state: SharedRing,
                 cams: dict, commands: SharedCommandQueue, replies, truth: SharedRing):
        from diffusion_policy.env.real.fake_arduino import FakeArduinoProcess
        from diffusion_policy.env.sim import make_sim_cell

        self.cfg = cfg
        self.cell = make_sim_cell(cfg.cell)
        self.cell.reset(seed=cfg.seed)
        self.targets, self.state, self.cams, self.truth = targets, state, cams, truth
        self.commands, self.replies = commands, replies
        self.link_dir = tempfile.mkdtemp(prefix="chicgrasp-simjaws-")
        # the board in its own process: physics holding this process's GIL cannot delay it
        self.arduino = FakeArduinoProcess(cfg.jaw_safe_state, cfg.jaw_watchdog_ms,
                                          link_path=os.path.join(self.link_dir, "ttyJAWS")).start()
        self.stalled: set[str] = set()
        self.protective_since: float | None = None
        self.program_running = True  # the sim arm's "control script": stopped, it holds still
        self.unlock_seq = self.restart_seq = 0
        self.target = self.cell.get_obs()["robot_eef_pos"][-1].astype(np.float64)
        self.last_eef: np.ndarray | None = None
        self.blocked_s = 0.0  # sim time the arm has been far from its target and not moving
        self.wall0 = time.monotonic() - self.cell.now()
        self.frame_index = 0
        self.max_lag_s = 0.0
        self.slip_s = 0.0
        self.publish()

    def handles(self) -> dict:
        o = self.cell.get_obs()
        c = self.cell.cfg
        return dict(jaw_port=self.arduino.port, control_dt_s=self.cell.control_dt_s,
                    image_hw=tuple(int(v) for v in c.image_hw),
                    home_pos_m=tuple(float(v) for v in o["robot_eef_pos"][-1]),
                    rehang=dict(vars(self.cell.rehang_config)),
                    workspace_low_m=tuple(c.workspace_low_m),
                    workspace_high_m=tuple(c.workspace_high_m))

    def publish(self) -> None:
        obs = self.cell.get_obs()
        t_wall = self.wall0 + self.cell.now()
        self.state.put({"robot_joint_pos": obs["robot_joint_pos"][-1],
                        "robot_eef_pos": obs["robot_eef_pos"][-1], "sim_time_s": self.cell.now(),
                        "timestamp": t_wall,
                        "protective_stopped": int(self.protective_since is not None),
                        "program_running": int(self.program_running)})
        if "oracle_left_leg_pos" in obs:
            self.truth.put({**{k: obs[k][-1] for k in SIM_TRUTH_KEYS},
                            "sim_time_s": self.cell.now(), "timestamp": t_wall})
        for key, ring in self.cams.items():
            if key not in self.stalled:
                ring.put({"rgb": obs[key][-1], "timestamp": t_wall,
                          "frame_index": self.frame_index})
        self.frame_index += 1

    def handle_commands(self) -> bool:
        cmds = self.commands.get_all()
        for code, arg, seed, text in zip(cmds["cmd"], cmds["arg"], cmds["seed"], cmds["text"]):
            text = bytes(text).decode().strip("\x00")
            if code == SIM_STOP:
                return False
            if code == SIM_RESET:
                opts = {"exemplar": text} if text else {}
                self.cell.reset(seed=None if seed < 0 else int(seed), **opts)
                self.wall0 = time.monotonic() - self.cell.now()
                self.protective_since = None
                self.program_running = True
                self.last_eef, self.blocked_s = None, 0.0
                self.publish()
                self.replies.put(("reset", {"exemplar": self.cell.exemplar}))
            elif code == SIM_PULL_CABLE:
                self.arduino.pull_cable(close=bool(arg))
            elif code == SIM_PLUG_CABLE:
                self.arduino.plug_cable()
            elif code == SIM_STALL_CAMERA:
                self.stalled.add(text)
            elif code == SIM_RESUME_CAMERA:
                self.stalled.discard(text)
            elif code == SIM_COLLISION:
                self._protective_stop("injected collision")
            elif code == SIM_STOP_PROGRAM:
                if self.program_running:
                    self.program_running = False
                    log.warning("sim UR10e: control program stopped (injected pendant stop)")
            elif code == SIM_INFO:
                info = self.cell.info()
                info["max_lag_s"] = self.max_lag_s
                info["realtime_slip_s"] = self.slip_s
                # the real cell's clock (monotonic) at the sim's time 0 of this episode: puts the
                # sim's event times (release_time_s, ...) on the clock the real cell stamps with
                info["clock_at_sim_zero_s"] = self.wall0
                self.replies.put(("info", _plain(info)))
        return True

    def _protective_stop(self, why: str) -> None:
        if self.protective_since is None:
            self.protective_since = time.monotonic()
            log.warning("sim UR10e: protective stop (%s)", why)

    def _check_blocked(self, eef: np.ndarray) -> None:
        """Protective stop where the arm cannot follow its target (see ``tracking_stop_m``)."""
        dt = self.cell.control_dt_s
        gap = float(np.linalg.norm(self.target - eef))
        moved = np.inf if self.last_eef is None else float(np.linalg.norm(eef - self.last_eef))
        self.last_eef = eef
        if self.protective_since is not None or gap <= self.cfg.tracking_stop_m or \
                moved >= self.cfg.blocked_speed_mps * dt:
            self.blocked_s = 0.0
            return
        self.blocked_s += dt
        if self.blocked_s >= self.cfg.blocked_after_s - 1e-9:
            self._protective_stop(f"target {np.round(self.target, 3)} is {gap:.2f} m from the "
                                  f"TCP, which has barely moved for {self.blocked_s:.1f} s")

    def step(self) -> None:
        if self.targets.count:
            t = self.targets.get_last()
            if int(t["unlock_seq"]) != self.unlock_seq:
                self.unlock_seq = int(t["unlock_seq"])
                if (self.protective_since is not None
                        and time.monotonic() - self.protective_since >= self.cfg.unlock_delay_s):
                    self.protective_since = None
            if int(t["restart_seq"]) != self.restart_seq:
                self.restart_seq = int(t["restart_seq"])
                if self.protective_since is None:
                    self.program_running = True  # a re-uploaded script
            if self.protective_since is None and self.program_running:
                self.target = t["pos"].astype(np.float64)
        eef = self.cell.get_obs()["robot_eef_pos"][-1].astype(np.float64)
        self._check_blocked(eef)
        if self.protective_since is not None or not self.program_running:
            self.target = eef.copy()  # brakes applied where it is
        action = np.concatenate([self.target, self.arduino.valves()]).astype(np.float64)
        self.cell.exec_actions(action[None], np.array([self.cell.now() + self.cell.control_dt_s]))
        self.publish()

    def run(self, stop: StopOnSignal, parent: ParentWatch) -> None:
        dt = self.cell.control_dt_s
        while not stop.requested and parent.alive():
            if not self.handle_commands():
                break
            due = self.wall0 + self.cell.now() + dt
            remaining = due - time.monotonic()
            if remaining > 0:
                time.sleep(min(remaining, 0.01))
                if due - time.monotonic() > 0:
                    continue  # re-check commands every 10 ms while waiting
            else:
                self.max_lag_s = max(self.max_lag_s, -remaining)
                if -remaining > 2 * dt:
                    # slower than real time (a busy machine): let sim time slip rather than
                    # publish ever staler frames; the slip is reported in info()
                    self.wall0 += -remaining
                    self.slip_s += -remaining
            self.step()

    def close(self) -> None:
        self.arduino.stop()
        self.cell.close()
        try:
            os.rmdir(self.link_dir)
        except OSError:
            pass


class WithGroundTruth:
    """A pick agent on simulated hardware that sees the bird as the simulator has it.

    The scripted expert reads the leg points the simulated cell publishes (an operator who sees
    the bird); the real cell's observation has only cameras, joints and jaws. This wrapper adds
    the sim hardware's ground truth (``SimHardware.ground_truth`` at the observation's stamp) to
    each observation, so the same expert can drive the real stack on simulated hardware: privileged
    state, for benchmarks and tests of the stack, never for a real robot.
    """

    def __init__(self, agent, sim: "SimHardware"):
        self.agent, self.sim = agent, sim

    def reset(self) -> None:
        self.agent.reset()

    def act(self, obs: dict) -> np.ndarray:
        # as the sim cell's observations, the bird at the instant the rest of it was observed
        truth = self.sim.ground_truth(float(np.asarray(obs["timestamp"]).reshape(-1)[-1]))
        n = len(np.asarray(obs["robot_eef_pos"]).reshape(-1, 3))
        seen = dict(obs)
        for k in SIM_TRUTH_KEYS:
            seen[k] = np.tile(np.asarray(truth[k], np.float32), (n, 1))
        return self.agent.act(seen)


def slip_line(sim_info: dict | None, min_slip_s: float = 0.5) -> str | None:
    """One line for the operator where the simulated hardware fell behind the wall clock during
    an episode (``realtime_slip_s`` of its info, past ``min_slip_s``), else None: its arm then
    trailed the controller's targets, and the episode's times are not a robot's."""
    info = sim_info or {}
    slip = info.get("realtime_slip_s")
    if slip is None or not slip > min_slip_s:
        return None
    sim_s = info.get("sim_time_s")
    of = f" in {sim_s:.1f} s of sim time" if sim_s else ""
    return (f"sim hardware: the physics fell {slip:.1f} s behind the wall clock{of} (a busy "
            f"host): the arm trailed its targets, and these times are not a robot's")


def _plain(x):
    """JSON-friendly copy of an info dict (numpy scalars/arrays to Python)."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x


def _sim_main(cfg, target_h, state_h, cam_hs, cmd_h, replies, parent_pid, truth_h) -> None:
    die_with_parent()
    stop = StopOnSignal()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    rings = [SharedRing.attach(target_h), SharedRing.attach(state_h), SharedRing.attach(truth_h)]
    cams = {k: SharedRing.attach(h) for k, h in cam_hs.items()}
    commands = SharedCommandQueue.attach(cmd_h)
    server = None
    try:
        server = _SimServer(cfg, rings[0], rings[1], cams, commands, replies, rings[2])
        replies.put(("ready", server.handles()))
        server.run(stop, ParentWatch(parent_pid))
    except Exception as e:
        replies.put(("error", f"{type(e).__name__}: {e}\n{traceback.format_exc()}"))
    finally:
        if server is not None:
            server.close()
        for r in [*rings, *cams.values(), commands]:
            r.close()
        replies.close()
        replies.join_thread()


class SimHardware:
    """Owner-side handle: starts the sim hardware process and exposes its device handles."""

    def __init__(self, cfg: SimHardwareConfig, ctx=None):
        from diffusion_policy.env.sim import SimCellConfig

        self.cfg = cfg
        cell_cfg = SimCellConfig.from_dict(cfg.cell)
        self.cameras = tuple(cell_cfg.cameras)
        hw = tuple(int(v) for v in cell_cfg.image_hw)
        self._ctx = ctx or mp.get_context("spawn")
        hist = max(16, int(4 * cell_cfg.control_hz))
        self.targets = SharedRing.create(SIM_TARGET_SPECS, 2048)
        self.state = SharedRing.create(SIM_STATE_SPECS, hist)
        self.cam_rings = {k: SharedRing.create(_camera_specs(hw), hist) for k in self.cameras}
        self.commands = SharedCommandQueue.create(SIM_CMD_SPECS, 64)
        self.truth = SharedRing.create(SIM_TRUTH_SPECS, hist)
        self._replies = self._ctx.Queue()
        self.handles: SimHardwareHandles | None = None
        # not a daemon: it starts the fake board's process; it still dies with us (PDEATHSIG)
        self.process = self._ctx.Process(
            target=_sim_main, name="sim-hardware", daemon=False,
            args=(cfg, self.targets.handle, self.state.handle,
                  {k: r.handle for k, r in self.cam_rings.items()}, self.commands.handle,
                  self._replies, os.getpid(), self.truth.handle))

    def start(self, timeout_s: float = 120.0) -> "SimHardware":
        self.process.start()
        kind, payload = self._reply("ready", timeout_s)
        self.handles = SimHardwareHandles(
            robot=SimRobotLink(self.targets.handle, self.state.handle),
            cameras={k: r.handle for k, r in self.cam_rings.items()}, **payload)
        return self

    def ground_truth(self, at_s: float | None = None) -> dict:
        """The bird as the simulator had it at ``at_s`` (the real cell's clock; the physics step
        nearest to it, default the newest): leg points, carcass pose, ``sim_time_s`` and
        ``timestamp``. The privileged state the scripted expert reads in the simulated cell; only
        simulated hardware has it. Raises where the cell publishes none (``include_oracle: false``)."""
        if not self.truth.count:
            raise RuntimeError("sim hardware: no ground truth published (the sim cell needs "
                               "include_oracle: true)")
        if at_s is None:
            return {k: np.asarray(v) for k, v in self.truth.get_last().items()}
        recent = self.truth.get_last_k(min(self.truth.count, self.truth.capacity - 1))
        i = int(np.argmin(np.abs(recent["timestamp"] - float(at_s))))
        return {k: np.asarray(v[i]) for k, v in recent.items()}

    def _reply(self, want: str, timeout_s: float):
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                kind, payload = self._replies.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                raise TimeoutError(f"sim hardware: no {want!r} reply within {timeout_s} s") from None
            if kind == "error":
                raise RuntimeError(f"sim hardware failed: {payload.splitlines()[0]}\n{payload}")
            if kind == want:
                return kind, payload

    def _send(self, code: int, arg: int = 0, seed: int = -1, text: str = "") -> None:
        self.commands.put({"cmd": code, "arg": arg, "seed": seed,
                           "text": np.array(text.encode()[:64], dtype="S64")})

    def reset(self, seed: int | None = None, exemplar: str | None = None,
              timeout_s: float = 30.0) -> dict:
        self._send(SIM_RESET, seed=-1 if seed is None else int(seed), text=exemplar or "")
        return self._reply("reset", timeout_s)[1]

    def info(self, timeout_s: float = 10.0) -> dict:
        """The simulator's ground truth (success, failure reason, ...): for tests and sim runs."""
        self._send(SIM_INFO)
        return self._reply("info", timeout_s)[1]

    # fault injection
    def pull_jaw_cable(self, close: bool = False) -> None:
        self._send(SIM_PULL_CABLE, arg=int(close))

    def plug_jaw_cable(self) -> None:
        self._send(SIM_PLUG_CABLE)

    def stall_camera(self, key: str) -> None:
        self._send(SIM_STALL_CAMERA, text=key)

    def resume_camera(self, key: str) -> None:
        self._send(SIM_RESUME_CAMERA, text=key)

    def collide(self) -> None:
        """Bump the simulated arm: the sim UR10e goes into a protective stop."""
        self._send(SIM_COLLISION)

    def stop_program(self) -> None:
        """Someone presses stop on the pendant: the arm's control program ends (it holds still)
        until the controller re-uploads it during an operator's recovery."""
        self._send(SIM_STOP_PROGRAM)

    def stop(self, timeout_s: float = 10.0) -> None:
        if self.process.is_alive():
            try:
                self._send(SIM_STOP)
            except Exception:
                self.process.terminate()
            self.process.join(timeout_s)
            if self.process.is_alive():
                self.process.terminate()
                self.process.join(timeout_s)
        for r in [self.targets, self.state, *self.cam_rings.values(), self.commands, self.truth]:
            r.close()
        self._replies.close()
        self._replies.join_thread()

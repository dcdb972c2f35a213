"""Hybrid controller: a pick agent (policy or scripted expert) until the stable-grasp detector
fires, then the scripted 7-waypoint rehang, then a settle; shared by the simulated and real cells.

It talks only to the ``Cell`` protocol (``diffusion_policy/env/base.py``); it never imports a
simulator or a device. Usage::

    from diffusion_policy.control.hybrid import HybridController, HybridConfig
    ctrl = HybridController(cell, HybridConfig(max_pick_time_s=30.0))
    result = ctrl.run_episode(agent, seed=7, on_step=lambda obs, action: ...)
    result.success, result.failure_reason, result.to_dict()   # JSON-able

``on_step(obs, action)`` is called once for every executed pick step with the observation the
action was chosen from (demo recording uses it with single-step agents). With ``on_step`` or a
video camera the pick chunk is executed one step at a time (``wait_until`` between steps);
otherwise the whole (truncated) chunk is scheduled at ``now + k * control_dt`` and the next
observation is taken after its last step (``timing="chunk"``: a simulated cell, whose clock stands
still while the policy thinks).

On a cell whose clock runs during inference (the real cell) use ``timing="timed"``, the way
real-stanford/diffusion_policy executes chunks: action ``k`` of a chunk predicted from an
observation stamped ``t_obs`` is meant for ``t_obs + k * dt``; the ones whose time is already
within ``action_exec_latency_s`` of now are dropped, the rest keep their stamps and replace what
was scheduled from the first of them on, and the next observation is taken after
``steps_per_inference`` steps, so the next inference overlaps the tail of the chunk and the arm
never pauses between chunks. ``EpisodeResult.timing`` then reports the longest gap between
executed targets and the observation-to-action latencies.
"""
from __future__ import annotations

import copy
import dataclasses
import os
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from ..action import ACTION_DIM, JAWS, POS, RehangConfig, RehangTrajectory, StableGraspDetector, binarize_jaws
from ..env.base import Cell, PickAgent, final_reason


@dataclass
class HybridConfig:
    max_pick_time_s: float = 30.0  # pick phase budget (cell clock); then "timeout"
    stable_k: int = 3  # both jaws closed this many consecutive steps -> rehang
    settle_s: float = 1.5  # after the rehang, before reading the cell's verdict
    rehang: RehangConfig | None = None  # None: the cell's ``rehang_config`` if it has one, else defaults
    video_camera: str | None = None  # record frames of this camera (cells with ``render_frame``)
    video_hw: Sequence[int] = (240, 320)
    video_every: int = 1  # keep every k-th control step
    timing: str = "chunk"  # chunk | timed (see the module docstring)
    steps_per_inference: int | None = None  # timed: observe again after this many steps (None: adaptive)
    action_exec_latency_s: float = 0.01  # timed: an action due sooner than this is dropped

    def __post_init__(self):
        if self.timing not in ("chunk", "timed"):
            raise ValueError(f"hybrid timing={self.timing!r}: use chunk (simulated cell) or timed "
                             "(a cell whose clock runs during inference)")
        if self.steps_per_inference is not None and self.steps_per_inference < 1:
            raise ValueError(f"steps_per_inference={self.steps_per_inference}: use >= 1 or None")


@dataclass
class EpisodeResult:
    success: bool
    failure_reason: str | None
    stable_grasp: bool  # the detector fired (pick phase ended by a grasp, not a timeout)
    n_pick_steps: int
    pick_time_s: float  # cell clock, first action to the stable grasp (or timeout)
    total_time_s: float  # cell clock, first action to the end of the settle
    wall_time_s: float
    commanded_jaws: list  # [[t_s, g_L, g_R], ...] every executed step (pick and rehang)
    applied_jaws: list  # [[t_s, g_L, g_R], ...] as the cell reports them
    grasp_pos: list | None  # TCP target when the detector fired (base frame, m)
    info: dict
    seed: int | None = None
    exemplar: str | None = None
    video: list | None = field(default=None, repr=False)  # (H, W, 3) uint8 frames; not in to_dict
    timing: dict | None = None  # timed execution: gaps and latencies (see ``TimedPick.summary``)

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "video"}
        return _jsonable(d)


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    return x


class HybridController:
    def __init__(self, cell: Cell, config: HybridConfig | None = None, **overrides: Any):
        cfg = config or HybridConfig()
        if overrides:
            cfg = dataclasses.replace(cfg, **overrides)
        self.cell = cell
        self.cfg = cfg
        self.rehang_cfg = cfg.rehang or getattr(cell, "rehang_config", None) or RehangConfig()
        if self.rehang_cfg.profile == "timed":
            # the planner's libraries loaded now: on a real cell the rehang is planned on the
            # robot's clock, with the bird held, and the first plan would pay for the import
            import toppra  # noqa: F401

    # ------------------------------------------------------------------------------------------
    def run_episode(self, agent: PickAgent, seed: int | None = None, reset_options: dict | None = None,
                    on_step: Callable[[dict, np.ndarray], None] | None = None) -> EpisodeResult:
        cell, cfg = self.cell, self.cfg
        dt = float(cell.control_dt_s)
        wall0 = time.perf_counter()
        obs = cell.reset(seed=seed, **(reset_options or {}))
        agent.reset()
        detector = StableGraspDetector(cfg.stable_k)
        video = [] if cfg.video_camera and hasattr(cell, "render_frame") else None
        commanded, applied = [], []
        t_start = cell.now()
        n_pick, fired, last_action = 0, False, None
        step_by_step = on_step is not None or video is not None
        max_steps = int(round(cfg.max_pick_time_s / dt))

        def grab(k):
            if video is not None and k % max(1, cfg.video_every) == 0:
                video.append(cell.render_frame(cfg.video_camera, cfg.video_hw))

        grab(0)
        timing = None
        ahead = _PlanAhead(self.rehang_cfg, enabled=hasattr(cell, "exec_path") and video is None)
        if cfg.timing == "timed" and not step_by_step:
            timed = TimedPick(cell, detector, cfg, dt, on_schedule=ahead.offer)
            n_pick, fired, last_action = timed.run(agent, max_steps, commanded, applied,
                                                   self._log_applied)
            timing = timed.summary()
        while n_pick < max_steps and not fired and timing is None:
            obs = cell.get_obs()
            self._log_applied(obs, applied)
            chunk = np.asarray(agent.act(obs), dtype=np.float64).reshape(-1, ACTION_DIM).copy()
            if len(chunk) == 0:
                raise ValueError("pick agent returned an empty action chunk")
            chunk[:, JAWS] = binarize_jaws(np.nan_to_num(chunk[:, JAWS]), "bit")
            chunk = chunk[: max_steps - n_pick]
            idx = detector.first_fire_index(chunk)
            if idx is not None:
                chunk, fired = chunk[: idx + 1], True
            ahead.offer(chunk)
            t0 = cell.now()
            ts = t0 + dt * np.arange(1, len(chunk) + 1)
            if step_by_step:
                for k, (a, t) in enumerate(zip(chunk, ts)):
                    if k > 0:
                        obs = cell.get_obs()
                        self._log_applied(obs, applied)
                    if on_step is not None:
                        on_step(obs, a.copy())
                    cell.exec_actions(a[None], np.array([t]))
                    cell.wait_until(t)
                    commanded.append([float(t), float(a[3]), float(a[4])])
                    n_pick += 1
                    grab(n_pick)
            else:
                cell.exec_actions(chunk, ts)
                cell.wait_until(ts[-1])
                commanded += [[float(t), float(a[3]), float(a[4])] for a, t in zip(chunk, ts)]
                n_pick += len(chunk)
            last_action = chunk[-1]
        pick_time = cell.now() - t_start
        grasp_pos = None
        if fired:
            grasp_pos = np.asarray(last_action[POS], dtype=np.float64)
            # the box the cell clips every target into (the sim cell's own, the real cell's
            # controller's): an untrained policy's target may lie far outside it, and the rehang
            # is planned from a point the arm can reach. np.clip, not box.clamp: no step limit,
            # and the cell's clamp report counts only the targets it was sent.
            box = getattr(cell, "box", None)
            if box is not None:
                grasp_pos = np.clip(grasp_pos, box.low, box.high)
            self._rehang(grasp_pos, commanded, applied, video, n_pick, ahead.take(grasp_pos))
        cell.wait_until(cell.now() + cfg.settle_s)
        self._log_applied(cell.get_obs(), applied)
        info = cell.info()
        if info.get("success") and info.get("failure_reason") is not None:
            raise RuntimeError(f"cell {type(cell).__name__} reported success=True with failure_reason="
                               f"{info['failure_reason']!r}: a bug in the cell, not an episode result")
        reason = final_reason(info.get("failure_reason"), fired)
        success = bool(info.get("success")) and fired and reason is None
        cell_applied = getattr(cell, "jaw_timeline", None)
        if cell_applied is not None and len(cell_applied):
            applied = np.asarray(cell_applied).tolist()
        return EpisodeResult(
            success=success and reason is None, failure_reason=None if success else reason, stable_grasp=fired,
            n_pick_steps=n_pick, pick_time_s=float(pick_time), total_time_s=float(cell.now() - t_start),
            wall_time_s=time.perf_counter() - wall0, commanded_jaws=commanded, applied_jaws=applied,
            grasp_pos=None if grasp_pos is None else grasp_pos.tolist(), info=info, seed=seed,
            exemplar=info.get("exemplar"), video=video, timing=timing)

    def _rehang(self, grasp_pos, commanded, applied, video, n_pick, planned=None):
        cell, dt = self.cell, float(self.cell.control_dt_s)
        native = getattr(cell, "run_rehang", None)
        if native is not None:  # e.g. the real UR as one blended moveL path
            native(grasp_pos, self.rehang_cfg)
            return
        play = getattr(cell, "exec_path", None)  # a cell that plays checked paths as such
        if video is None and play is not None:  # (the real cell: at their own speed, finely)
            traj = planned or RehangTrajectory(grasp_pos, self.rehang_cfg)
            times, actions = traj.sample(float(getattr(cell, "path_dt_s", dt)))
        else:
            play = cell.exec_actions
            times, actions = RehangTrajectory(grasp_pos, self.rehang_cfg).sample(dt)
        t0 = cell.now()
        if video is None:
            play(actions, t0 + times)
            cell.wait_until(t0 + times[-1])
        else:
            for k, (t, a) in enumerate(zip(t0 + times, actions)):
                cell.exec_actions(a[None], np.array([t]))
                cell.wait_until(t)
                if (n_pick + k + 1) % max(1, self.cfg.video_every) == 0:
                    video.append(cell.render_frame(self.cfg.video_camera, self.cfg.video_hw))
        commanded += [[float(t), float(a[3]), float(a[4])] for t, a in zip(t0 + times, actions)]

    @staticmethod
    def _log_applied(obs, applied):
        if "jaw_state" in obs and "timestamp" in obs:
            applied.append([float(np.asarray(obs["timestamp"]).reshape(-1)[-1]),
                            *np.asarray(obs["jaw_state"]).reshape(-1, 2)[-1].astype(float).tolist()])


def _lower_this_threads_priority(nice: int = 10) -> None:
    """Lower the calling thread's CPU priority (Linux: a thread's id is a process id to
    ``setpriority``); elsewhere, or if refused, it runs at the process's."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(),
                       min(19, os.getpriority(os.PRIO_PROCESS, 0) + nice))
    except (AttributeError, OSError):
        pass


class _PlanAhead:
    """The rehang planned in a thread from the first both-closed step's target while the
    stable-grasp detector still counts, on a cell with a wall clock (one that takes
    ``exec_path``: the real cell), where the plan's time (~0.3 s) would otherwise be spent holding
    the bird. Used only if the grasp is that target (the rehang starts from the last pick action:
    an agent that holds still while it closes, as the scripted expert does; one that moves on is
    planned for again from a later closed target, one plan at a time, or after the pick). A sim
    cell's clock stops while it plans, so there it is not used."""

    def __init__(self, rehang_cfg: RehangConfig, enabled: bool):
        self.cfg, self.enabled = rehang_cfg, enabled
        self.pos: np.ndarray | None = None
        self.thread: threading.Thread | None = None
        self.result: dict = {}

    def offer(self, actions) -> None:
        """Each scheduled chunk of (binarized) pick actions, in order."""
        if not self.enabled:
            return
        for a in np.asarray(actions, dtype=np.float64).reshape(-1, ACTION_DIM):
            closed = bool(a[JAWS][0] > 0.5 and a[JAWS][1] > 0.5)
            if not closed:
                self.pos = None  # a jaw opened again: any plan so far is for another grasp
            elif self.pos is None or not np.allclose(a[POS], self.pos, atol=1e-9):
                if self.thread is not None and self.thread.is_alive():
                    # moved on while a plan runs: one planning thread at a time (an agent that
                    # keeps moving would otherwise start one a step, and their Python would
                    # starve the cell's feeder thread); planned again once it is done
                    self.pos = None
                else:
                    self._start(a[POS])

    def _start(self, pos) -> None:
        self.pos = np.asarray(pos, dtype=np.float64).copy()
        result, target = {}, self.pos.copy()
        self.result = result

        def plan():
            _lower_this_threads_priority()  # the servo loop and the cell's devices come first
            try:
                result["traj"] = RehangTrajectory(target, self.cfg)
            except Exception as e:  # raised again where the plan is used
                result["error"] = e

        self.thread = threading.Thread(target=plan, name="rehang-plan", daemon=True)
        self.thread.start()

    def take(self, grasp_pos) -> RehangTrajectory | None:
        if self.thread is None:
            return None
        self.thread.join()
        if self.pos is None or not np.allclose(np.asarray(grasp_pos, dtype=np.float64), self.pos,
                                               atol=1e-9):
            return None
        if "error" in self.result:
            raise self.result["error"]
        return self.result["traj"]


class TimedPick:
    """The pick phase with diffusion_policy's timed, overlapping chunk execution.

    ``plan`` holds what is scheduled and not yet known to be executed; a new chunk replaces the
    plan from its first action on, and everything scheduled before that is committed (executed:
    fed to the stable-grasp detector, counted as pick steps, logged as commanded).
    """

    def __init__(self, cell, detector: StableGraspDetector, cfg: HybridConfig, dt: float,
                 on_schedule: Callable[[np.ndarray], None] | None = None):
        self.cell, self.detector, self.cfg, self.dt = cell, detector, cfg, dt
        self.on_schedule = on_schedule  # called with each chunk as it is scheduled
        self.plan_t = np.zeros(0)
        self.plan_a = np.zeros((0, ACTION_DIM))
        self.executed_t: list[float] = []
        self.inference_s: list[float] = []  # observation stamp -> chunk in hand
        self.obs_to_action_s: list[float] = []  # observation stamp -> its first executed action
        self.n_dropped = 0

    def _commit(self, until_t: float, commanded: list) -> tuple[int, np.ndarray | None]:
        """Plan entries due before ``until_t`` are executed; returns (how many, the last)."""
        n = int(np.searchsorted(self.plan_t, until_t, side="left"))
        last = None
        for t, a in zip(self.plan_t[:n], self.plan_a[:n]):
            self.detector.update(a[JAWS])
            commanded.append([float(t), float(a[3]), float(a[4])])
            self.executed_t.append(float(t))
            last = a
        self.plan_t, self.plan_a = self.plan_t[n:], self.plan_a[n:]
        return n, last

    def run(self, agent, max_steps: int, commanded: list, applied: list, log_applied):
        cell, cfg, dt = self.cell, self.cfg, self.dt
        n_pick, fired, last_action = 0, False, None
        t_next_obs = None
        while True:
            if t_next_obs is not None:
                cell.wait_until(t_next_obs)
            t_taken = cell.now()
            obs = cell.get_obs()
            log_applied(obs, applied)
            t_obs = float(np.asarray(obs["timestamp"]).reshape(-1)[-1])
            chunk = np.asarray(agent.act(obs), dtype=np.float64).reshape(-1, ACTION_DIM).copy()
            if len(chunk) == 0:
                raise ValueError("pick agent returned an empty action chunk")
            n_chunk = len(chunk)
            chunk[:, JAWS] = binarize_jaws(np.nan_to_num(chunk[:, JAWS]), "bit")
            now = cell.now()
            self.inference_s.append(now - t_obs)
            ts = t_obs + dt * np.arange(1, n_chunk + 1)
            fresh = ts > now + cfg.action_exec_latency_s
            self.n_dropped += int(np.sum(~fresh))
            if not fresh.any():  # inference overran the whole chunk: its last action, next step
                k = int(np.ceil((now + cfg.action_exec_latency_s - t_obs) / dt))
                ts, chunk, fresh = np.array([t_obs + k * dt]), chunk[-1:], np.array([True])
            ts, chunk = ts[fresh], chunk[fresh]
            # what was scheduled before the new chunk's first action has been (or will be) run
            n, last = self._commit(ts[0], commanded)
            n_pick += n
            last_action = last if last is not None else last_action
            room = max_steps - n_pick
            if room <= 0:
                break
            ts, chunk = ts[:room], chunk[:room]
            idx = copy.deepcopy(self.detector).first_fire_index(chunk)
            if idx is not None:
                ts, chunk, fired = ts[: idx + 1], chunk[: idx + 1], True
            cell.exec_actions(chunk, ts)
            if self.on_schedule is not None:
                self.on_schedule(chunk)
            self.plan_t, self.plan_a = ts, chunk
            self.obs_to_action_s.append(float(ts[0] - t_obs))
            if fired or n_pick + len(ts) >= max_steps:
                break
            # from the frame's stamp; but never sooner than a period after this observation was
            # taken: a frame older than the steps it was to cover (a camera's latency, a one-step
            # agent) would be observed and inferred on again at once, and a stateful agent (the
            # scripted expert) would then advance several steps per control period
            t_next_obs = max(t_obs + dt * min(self._steps_per_inference(n_chunk),
                                              int(round((ts[-1] - t_obs) / dt))),
                             t_taken + dt)
        if len(self.plan_t):  # the rest of the last plan runs out
            cell.wait_until(float(self.plan_t[-1]))
            n, last = self._commit(np.inf, commanded)
            n_pick += n
            last_action = last if last is not None else last_action
        return n_pick, fired, last_action

    def _steps_per_inference(self, n_chunk: int) -> int:
        """Observe again early enough that the next chunk arrives before this one runs out: the
        configured count, or the chunk less 1.5x the worst of the last 10 inference times (a
        margin for a busy host) and one step."""
        if self.cfg.steps_per_inference is not None:
            return int(self.cfg.steps_per_inference)
        worst = 1.5 * max(self.inference_s[-10:]) + self.cfg.action_exec_latency_s
        return max(1, n_chunk - int(np.ceil(worst / self.dt)) - 1)

    def summary(self) -> dict:
        gaps = np.diff(self.executed_t) if len(self.executed_t) > 1 else np.zeros(0)
        return dict(
            n_chunks=len(self.inference_s), n_dropped_late=self.n_dropped,
            max_gap_s=float(gaps.max()) if len(gaps) else 0.0,
            max_gap_periods=float(gaps.max() / self.dt) if len(gaps) else 0.0,
            inference_p50_s=float(np.median(self.inference_s)) if self.inference_s else None,
            inference_max_s=float(np.max(self.inference_s)) if self.inference_s else None,
            obs_to_action_p50_s=float(np.median(self.obs_to_action_s))
            if self.obs_to_action_s else None,
            obs_to_action_max_s=float(np.max(self.obs_to_action_s))
            if self.obs_to_action_s else None)

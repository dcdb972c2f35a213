"""Evaluate a trained policy on the real cell: ``python eval_real.py checkpoint=<ckpt> [overrides]``.

Each trial: the cell homes and opens the jaws, the policy drives the pick with timed execution
(action ``k`` of a chunk is stamped ``t_obs + k dt`` from its observation's time, the ones already
late are dropped, the rest keep their stamps, and the next inference starts before the chunk
runs out, so the arm does not pause between chunks), a stable grasp hands over to the scripted
7-waypoint rehang ending with the release at the shackle, then the operator labels the outcome
(``1`` success, ``2``.. a failure reason; keys are printed). Any robot fault (protective,
safeguard or emergency stop, the control script stopped, ...) aborts the trial (logged as
``aborted`` with the fault); ``r`` recovers, ``h`` homes, both after the operator has checked the
cell. An arm that starts away from its tool orientation or outside the workspace is not servoed
until the operator homes it (``h``: a slow moveJ to ``cell.ur10e.home_joints_rad``). Every trial is appended and flushed to
``trials.jsonl`` in the run directory, from which Table I is printed and written at the end, with
``report.html`` (every trial and its videos; also: ``python -m diffusion_policy.common.eval_report
trials.jsonl``, ``... --html <run directory>``). ``robot=sim`` runs the whole stack against
simulated hardware.

Examples::

    python eval_real.py checkpoint=data/outputs/.../checkpoints/latest.ckpt n_trials=20 exemplar=chi_2
    python eval_real.py robot=sim checkpoint=... label=sim wait_for_start=false n_trials=3
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import hydra
import numpy as np
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from diffusion_policy import CONFIG_DIR
from diffusion_policy.env.real.session import (StatusLine, open_keys, operator_fix,
                                               shutdown_signals_as_keyboard_interrupt)


class JsonlLog:
    """Append-only trial log: one JSON object a line, flushed and fsynced per trial."""

    def __init__(self, path: Path):
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(path, "a", encoding="utf-8")

    def append(self, row: dict) -> None:
        self._f.write(json.dumps(row, default=_json_default) + "\n")
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self) -> None:
        self._f.close()


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def _timeline(row: dict) -> dict:
    """A trial's jaw timeline in the report's plotting form (times from the first command)."""
    c = np.asarray(row["commanded_jaws"], float).reshape(-1, 3)
    a = np.asarray(row.get("applied_jaws") or [], float).reshape(-1, 3)
    t0 = c[0, 0] if len(c) else 0.0
    return dict(label=f"trial {row['trial']}", commanded_t=c[:, 0] - t0, commanded=c[:, 1:],
                applied_t=a[:, 0] - t0, applied=a[:, 1:])


def _wait_key(keys_src, status, want, prompt: str, pending: list):
    """Block until an event satisfying ``want`` (or quit); earlier key presses count too."""
    from diffusion_policy.env.real.keyboard import Command

    status.say(prompt)
    while True:
        events, pending[:] = list(pending) + keys_src.poll(), []
        for i, ev in enumerate(events):
            if ev.command is Command.QUIT:
                return None
            if want(ev):  # keys typed ahead count for the next prompt, a label before it too
                pending[:] = ([e for e in events[:i] if e.command is Command.LABEL]
                              + events[i + 1:])
                return ev
        # a label typed before it was asked for is kept for the label prompt
        pending[:] = [e for e in events if e.command is Command.LABEL]
        if getattr(keys_src, "done", False):  # a key script that has run out is end of input
            status.say("the key script has ended at a prompt: stopping")
            return None
        time.sleep(0.02)


def make_ready(cell, keys_src, status, pending: list, auto_recover: bool = False) -> bool:
    """Until the arm can servo: show what is wrong and act on the operator's ``r`` / ``h``.

    Returns False when the operator quits. ``auto_recover`` (simulated hardware) recovers
    without asking; homing always needs the key: only a person can see that the path is clear."""
    from diffusion_policy.env.real.keyboard import Command
    from diffusion_policy.env.real.real_cell import CellNotReady

    while True:
        try:
            cell.require_ready()
            return True
        except CellNotReady as e:
            problem = str(e)
        if auto_recover and "FAULT" in problem:
            ok, line = cell.recover()
            status.say(line)
            if ok:
                continue
        ev = _wait_key(keys_src, status,
                       lambda e: e.command in (Command.RECOVER, Command.HOME),
                       f"NOT READY: {problem}\n  clear the cell, then r to recover or h to home "
                       "slowly (check the path is clear); q quits", pending)
        if ev is None:
            return False
        operator_fix(cell, ev.command, status)


def run_trial(cell, ctrl, agent, cfg, trial: int, keys_src, status, pending: list, method: str,
              ckpt_path, out: Path):
    """One trial: run, stop videos, label; returns ``(row, aborted)`` (``row`` None: operator quit
    before labelling)."""
    from diffusion_policy.env.real.keyboard import LABEL_KEYS, Command
    from diffusion_policy.env.real.real_cell import TrialAborted

    videos = []
    if cfg.video:
        for key, cam in cell.cameras.items():
            path = out / "videos" / f"trial{trial:03d}_{key}.mp4"
            path.parent.mkdir(parents=True, exist_ok=True)
            cam.start_video(str(path))
            videos.append(os.path.relpath(path, out))  # beside the report: report.html links it
    status.say(f"trial {trial + 1}: running ({method})")
    t_wall = time.time()
    t_start = time.monotonic()
    aborted, result = None, None
    try:
        result = ctrl.run_episode(agent, seed=trial,
                                  reset_options={"exemplar": cfg.exemplar})
    except TrialAborted as e:
        aborted = e
        status.say(f"trial {trial + 1}: ABORTED ({', '.join(e.faults)}): {cell.robot_line()}")
    finally:
        for cam in cell.cameras.values():
            if cfg.video:
                cam.stop_video()
    info = cell.info()
    if aborted is not None:
        success, reason = False, "aborted"
    elif cfg.label == "sim":
        truth = info.get("sim_info", {})
        success, reason = bool(truth.get("success")), truth.get("failure_reason")
    else:
        ev = _wait_key(keys_src, status, lambda e: e.command is Command.LABEL,
                       "label the trial: " + " | ".join(f"{k} {v}"
                                                       for k, v in LABEL_KEYS.items()),
                       pending)
        if ev is None:
            status.say("quit before labelling: this trial is not logged")
            return None, aborted
        success = ev.label == "success"
        reason = None if success else ev.label
    cell.label(success, reason)
    row = dict(method=method, exemplar=cfg.exemplar, trial=trial, seed=trial,
               success=bool(success), failure_reason=reason,
               time_s=(result.total_time_s if result is not None
                       else time.monotonic() - t_start),
               robot=cfg.robot, checkpoint=str(ckpt_path), faults=info["faults"],
               flagged=info["flagged"], label_source=cfg.label,
               stable_grasp=None if result is None else result.stable_grasp,
               pick_time_s=None if result is None else result.pick_time_s,
               n_pick_steps=None if result is None else result.n_pick_steps,
               grasp_pos=None if result is None else result.grasp_pos,
               n_stale_actions=info.get("n_stale_actions"),
               max_target_gap_s=info.get("max_target_gap_s"),
               timing=None if result is None else result.timing,
               commanded_jaws=None if result is None else result.commanded_jaws,
               applied_jaws=None if result is None else result.applied_jaws,
               videos=videos, wall_start=t_wall)
    if cfg.robot == "sim":
        row["sim_info"] = info.get("sim_info")
    return row, aborted


def run(cfg: DictConfig) -> int:
    import torch

    from diffusion_policy.common import eval_report
    from diffusion_policy.common.checkpoint import CheckpointError, load_policy, read_checkpoint
    from diffusion_policy.control.hybrid import HybridConfig, HybridController
    from diffusion_policy.control.policy_agent import PolicyAgent
    from diffusion_policy.env.real.keyboard import Command
    from diffusion_policy.env.real.real_cell import ROBOT_FAULTS, CellNotReady, RealCell
    from diffusion_policy.env.real.sim_hardware import slip_line

    shutdown_signals_as_keyboard_interrupt()
    torch.set_num_threads(max(1, min(4, os.cpu_count() or 1)))
    if cfg.label not in ("operator", "sim") or (cfg.label == "sim" and cfg.robot != "sim"):
        raise SystemExit(f"error: label={cfg.label!r}: use operator, or sim with robot=sim")
    ckpt_path = Path(cfg.checkpoint)
    if not ckpt_path.is_file():
        raise SystemExit(f"error: checkpoint={ckpt_path}: no such file; pass the .ckpt train.py "
                         "wrote (data/outputs/<run>/checkpoints/latest.ckpt)")
    try:  # load_policy refuses a file naming anything but an allow-listed policy: one line
        ck_cfg = read_checkpoint(ckpt_path, with_state=False).config
        policy = load_policy(ckpt_path, cfg.device, dict(cfg.policy_overrides),
                             inference=cfg.get("inference", "auto"))
    except CheckpointError as e:
        raise SystemExit(f"error: {e}") from None
    shape_meta = getattr(policy, "shape_meta", None) or ck_cfg.get("shape_meta")
    method = cfg.method or ck_cfg.get("name") or ck_cfg.get("policy", {}).get("_target_", "policy")
    out = Path(HydraConfig.get().runtime.output_dir)
    log = JsonlLog(out / "trials.jsonl")
    status = StatusLine(cfg.status_every_s)
    keys_src = open_keys(cfg.keyboard)
    cell_cfg = OmegaConf.to_container(cfg.cell, resolve=True)
    cell_cfg["n_obs_steps"] = max(int(cell_cfg.get("n_obs_steps", 2)),
                                  int(getattr(policy, "n_obs_steps", 2) or 2))
    cell = RealCell(cell_cfg)
    needed = [k for k, v in shape_meta["obs"].items() if v.get("type") == "rgb"]
    missing = sorted(set(needed) - set(cell.camera_keys))
    if missing:
        raise SystemExit(f"error: the checkpoint needs camera(s) {missing}; cell.cameras has "
                         f"{cell.camera_keys}: add them to cell.cameras")
    agent = PolicyAgent(policy, shape_meta, cfg.device)
    pending: list = []
    n_done = 0
    try:
        cell.start()
        keys_src.start()
        cell.abort_on_faults = set(ROBOT_FAULTS)
        ctrl = HybridController(cell, HybridConfig(
            max_pick_time_s=cfg.max_pick_time_s, stable_k=cfg.stable_k, settle_s=cfg.settle_s,
            timing="timed", steps_per_inference=cfg.steps_per_inference,
            action_exec_latency_s=cfg.action_exec_latency_s))
        trial, not_ready = 0, 0
        while trial < cfg.n_trials:
            if not make_ready(cell, keys_src, status, pending, cfg.auto_recover):
                break
            if cfg.wait_for_start and _wait_key(
                    keys_src, status, lambda e: e.command is Command.START,
                    f"trial {trial + 1}/{cfg.n_trials}: place the carcass, c to start, q to quit",
                    pending) is None:
                break
            try:
                row, aborted = run_trial(cell, ctrl, agent, cfg, trial, keys_src, status,
                                         pending, method, ckpt_path, out)
            except CellNotReady as e:  # the arm stopped being ready while homing for the trial
                status.say(f"trial {trial + 1} not started: {e}")
                not_ready += 1
                if not_ready >= 3:  # a cell that cannot start a trial must not loop unattended
                    status.say("three trials in a row could not start: stopping")
                    break
                continue
            not_ready = 0
            if row is None:
                break
            success, reason = row["success"], row["failure_reason"]
            log.append(row)
            n_done += 1
            trial += 1
            status.say(f"trial {trial}: {'SUCCESS' if success else 'FAILED'}"
                       + (f" ({reason})" if reason else "") + f"  [{out / 'trials.jsonl'}]")
            t = row.get("timing") or {}
            if t.get("max_gap_periods") is not None:
                status.say(f"  timing: longest pause between targets {t['max_gap_periods']:.1f} "
                           f"control periods, inference p50 {1e3 * t['inference_p50_s']:.0f} ms, "
                           f"observation -> action p50 {1e3 * t['obs_to_action_p50_s']:.0f} ms")
            lag = slip_line(row.get("sim_info"))  # None on a real robot: no sim info
            if lag:
                status.say("  " + lag)
    except KeyboardInterrupt:
        status.say("interrupted: stopping (logged trials are kept)")
    finally:
        for closer in (keys_src.stop, cell.close, log.close):
            try:
                closer()
            except Exception as e:
                print(f"warning: while stopping: {e}", file=sys.stderr)
    rows = eval_report.read_jsonl(out / "trials.jsonl")
    if rows:
        timelines = [_timeline(r) for r in rows[-4:] if r.get("commanded_jaws")]
        paths = eval_report.write_report(rows, out, timelines=timelines,
                                         metadata=dict(robot=cfg.robot, checkpoint=str(ckpt_path)))
        where = "simulated" if cfg.robot == "sim" else "real"
        eval_report.print_table_i(rows, title=f"Table I: {method} on the {where} cell "
                                              f"({len(rows)} trials)")
        if "report_html" in paths:
            print(f"open {paths['report_html']} in a browser: every trial with its videos")
    print(f"{n_done} trial(s) this session; log: {out / 'trials.jsonl'}")
    return 0


@hydra.main(version_base="1.3", config_path=str(CONFIG_DIR), config_name="eval_real")
def main(cfg: DictConfig) -> int:
    return run(cfg)


if __name__ == "__main__":
    main()

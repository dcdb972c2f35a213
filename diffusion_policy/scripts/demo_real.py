"""Record SpaceMouse demonstrations on the real cell: ``python demo_real.py [overrides]``.

Keys (terminal, works over SSH): ``c`` home + start an episode, ``s`` stop and save it, Backspace
then ``y`` delete the last saved episode, ``r`` recover from a robot fault (protective, safeguard
or emergency stop, the control script stopped) once the cell is clear, ``h`` move slowly to the
home pose (check the path first), ``q`` quit. The status line names any fault and what to do
about it; while one is latched, or while the arm needs homing (it starts away from its tool
orientation or outside the workspace), the SpaceMouse does not move the arm. Each control step stores the newest aligned
observation, the commanded action ``[x, y, z, g_L, g_R]`` (the target sent for the next step) and
the step's wall-clock ``timestamp``, with the same keys and layout as the simulated demos, so ``train.py`` trains on them unchanged. An
episode is published to the store only when it is saved whole; a crash, Ctrl-C or SIGTERM loses
at most the unsaved one; SIGHUP (the SSH session dropped) ends the session the same way.
``robot=sim`` runs the same stack against simulated hardware.

Examples::

    python demo_real.py operator=alice exemplar=chi_2 output=data/demos/chicken_real.zarr
    python demo_real.py robot=sim teleop.device=script teleop.script=t.json \\
        keyboard.kind=script keyboard.script=k.json
"""
from __future__ import annotations

import datetime
import sys
import time
from pathlib import Path

import hydra
import numpy as np
from omegaconf import DictConfig, OmegaConf

from diffusion_policy import CONFIG_DIR
from diffusion_policy.action import WorkspaceBox
from diffusion_policy.env.real.process_utils import Pacer
from diffusion_policy.env.real.session import (Preview, StatusLine, open_keys, open_teleop,
                                               operator_fix,
                                               shutdown_signals_as_keyboard_interrupt)

FLOAT64_KEYS = ("timestamp",)


def _store_dtypes(steps: dict) -> dict:
    """Images uint8, timestamps float64, everything else float32 (the sim demos' dtypes)."""
    out = {}
    for k, v in steps.items():
        v = np.asarray(v)
        if v.dtype == np.uint8:
            out[k] = v
        elif k in FLOAT64_KEYS:
            out[k] = v.astype(np.float64)
        else:
            out[k] = v.astype(np.float32)
    return out


class EpisodeRecorder:
    """Steps of the episode being recorded, kept in memory until it is saved whole."""

    def __init__(self):
        self.steps: list[dict] = []
        self.start_time = None
        self.faults: set[str] = set()

    @property
    def active(self) -> bool:
        return self.start_time is not None

    def begin(self) -> None:
        self.steps, self.faults = [], set()
        self.start_time = time.time()

    def add(self, obs: dict, action: np.ndarray, keys, t_step: float) -> None:
        """One control step: the newest observation and the target commanded at ``t_step``."""
        step = {k: obs[k][-1] for k in keys}
        step["timestamp"] = t_step
        step["action"] = action.astype(np.float32)
        self.steps.append(step)

    def finish(self) -> dict | None:
        steps, self.start_time = self.steps, None
        self.steps = []
        if not steps:
            return None
        return _store_dtypes({k: np.stack([s[k] for s in steps]) for k in steps[0]})


def record_session(cell, teleop, keys_src, rb, cfg, status, preview=None) -> int:
    """The recording loop on a started cell and started devices; returns episodes saved.

    Runs until ``q``, ``cfg.max_episodes`` saved episodes, or KeyboardInterrupt (propagated).
    """
    from diffusion_policy.env.real.keyboard import Command
    from diffusion_policy.env.real.real_cell import CellNotReady

    saved_here, rec = 0, EpisodeRecorder()
    obs_keys = [*cell.camera_keys, "robot_joint_pos", "robot_eef_pos", "jaw_state"]
    box = WorkspaceBox(cell.robot.cfg.workspace_low_m, cell.robot.cfg.workspace_high_m)
    target = cell.get_obs(1)["robot_eef_pos"][-1].astype(np.float64)
    dt = cell.control_dt_s
    pacer = Pacer(dt, spin_s=0.0)
    quit_, pending = False, []
    while not quit_:
        events, pending = pending + keys_src.poll(), []
        for i, ev in enumerate(events):
            if ev.command is Command.QUIT:
                quit_ = True
                break
            elif ev.command is Command.START and not rec.active:
                status.say(f"episode {rb.n_episodes}: homing ...")
                try:
                    obs = cell.reset(seed=rb.n_episodes, exemplar=None)
                except CellNotReady as e:
                    status.say(f"NOT READY: {e} (r recovers, h homes)")
                    target = _actual(cell)
                    continue
                target = obs["robot_eef_pos"][-1].astype(np.float64)
                teleop.reset((0, 0))
                rec.begin()
                _videos(cell, cfg, rb.n_episodes, start=True)
                status.say(f"episode {rb.n_episodes}: recording (s to stop and save)")
                pending = events[i + 1:]  # keys typed meanwhile: after the first step
                break
            elif ev.command is Command.STOP_SAVE and rec.active:
                _videos(cell, cfg, rb.n_episodes, start=False)
                saved_here += _save(rb, rec, cfg, status)
            elif ev.command is Command.DELETE_REQUEST:
                status.say("delete the last saved episode? y to confirm")
            elif ev.command is Command.DELETE_CONFIRM and rb.n_episodes:
                rb.pop_episode()
                status.say(f"deleted the last episode; {rb.n_episodes} remain")
            elif ev.command is Command.DELETE_CANCEL:
                status.say("kept it")
            elif ev.command in (Command.RECOVER, Command.HOME):
                if rec.active:  # what was recorded before the fault is kept, flagged
                    _videos(cell, cfg, rb.n_episodes, start=False)
                    saved_here += _save(rb, rec, cfg, status)
                operator_fix(cell, ev.command, status)
                target = _actual(cell)  # the teleop target restarts where the arm is
        if quit_:
            break
        cmd = teleop.get()
        v = cmd.v_xyz_mps if cmd.ok else np.zeros(3)
        robot_line = cell.robot_line()
        if robot_line == "ok":
            target = box.clamp(target + v * dt)
        else:  # a fault or a needed home: nothing moves; the target waits where the arm is
            target = _actual(cell)
        action = np.concatenate([target, np.asarray(cmd.jaws, dtype=np.float64)])
        t_now = cell.now()
        cell.exec_actions(action[None], np.array([t_now + dt]))
        obs = cell.get_obs(1)
        faults = cell.faults()
        if rec.active:
            rec.add(obs, action, obs_keys, t_now)
            new = faults - rec.faults
            if new:
                # stop here: what was recorded before the fault is kept, marked as flagged
                rec.faults |= new
                status.say(f"FAULT {', '.join(sorted(new))}: episode flagged and saved")
                _videos(cell, cfg, rb.n_episodes, start=False)
                saved_here += _save(rb, rec, cfg, status)
        if preview is not None:
            preview.show(obs, cell.camera_keys)
        status.show(_status_text(rec, rb, obs, action, faults, robot_line))
        if cfg.max_episodes is not None and saved_here >= cfg.max_episodes:
            break
        pacer.wait()
    return saved_here


def run(cfg: DictConfig) -> int:
    from diffusion_policy.common.replay_buffer import ReplayBuffer
    from diffusion_policy.env.real.keyboard import KEY_HELP
    from diffusion_policy.env.real.real_cell import RealCell

    shutdown_signals_as_keyboard_interrupt()
    cell_cfg = OmegaConf.to_container(cfg.cell, resolve=True)
    status = StatusLine(cfg.status_every_s)
    keys_src = open_keys(cfg.keyboard)
    teleop = open_teleop(cfg.teleop)
    rb = ReplayBuffer.create_from_path(cfg.output, mode="a")
    status.say(f"store {cfg.output}: {rb.n_episodes} episodes already")
    status.say(KEY_HELP.splitlines()[0])
    cell = RealCell(cell_cfg)
    preview = Preview(cfg.preview)
    saved_here = 0
    try:
        cell.start()
        keys_src.start()
        teleop.start()
        saved_here = record_session(cell, teleop, keys_src, rb, cfg, status, preview)
    except KeyboardInterrupt:
        status.say("interrupted: stopping (the unsaved episode is discarded)")
    finally:
        for closer in (teleop.stop, keys_src.stop, preview.close, cell.close):
            try:
                closer()
            except Exception as e:
                print(f"warning: while stopping: {e}", file=sys.stderr)
    status.say(f"done: {saved_here} episode(s) saved this session; {cfg.output} has "
               f"{rb.n_episodes}")
    return 0


def _videos(cell, cfg, index: int, start: bool) -> None:
    """Full-resolution MP4 per camera per episode (``video=true``), next to the store."""
    if not cfg.get("video", False):
        return
    folder = Path(str(cfg.output) + ".videos")
    folder.mkdir(parents=True, exist_ok=True)
    for key, cam in cell.cameras.items():
        if start:
            cam.start_video(str(folder / f"episode{index:04d}_{key}.mp4"))
        else:
            cam.stop_video()


def _save(rb, rec: EpisodeRecorder, cfg, status) -> int:
    faults = sorted(rec.faults)
    start = rec.start_time
    data = rec.finish()
    if data is None:
        status.say("nothing recorded; not saved")
        return 0
    meta = dict(exemplar=cfg.exemplar, operator=cfg.operator, robot=cfg.robot,
                date=datetime.datetime.fromtimestamp(start).isoformat(timespec="seconds"),
                start_time=start, control_hz=float(cfg.cell.control_hz),
                n_steps=int(len(data["action"])), flagged=bool(faults), faults=faults)
    if cfg.robot == "sim":
        meta["seed"] = int(rb.n_episodes)
    i = rb.add_episode(data, meta)
    status.say(f"saved episode {i}: {meta['n_steps']} steps" + (f" (FLAGGED: {faults})"
                                                              if faults else ""))
    return 1


def _actual(cell) -> np.ndarray:
    return cell.get_obs(1)["robot_eef_pos"][-1].astype(np.float64)


def _status_text(rec, rb, obs, action, faults, robot_line: str = "ok") -> str:
    mode = f"REC {len(rec.steps):4d} steps" if rec.active else "idle (c to start)"
    p = obs["robot_eef_pos"][-1]
    j = obs["jaw_state"][-1]
    text = (f"{mode} | saved {rb.n_episodes} | tcp {p[0]:+.3f} {p[1]:+.3f} {p[2]:+.3f} | "
            f"jaws cmd {int(action[3])}{int(action[4])} applied {int(j[0])}{int(j[1])}")
    if faults:
        text += " | FAULTS " + ",".join(sorted(faults))
    if robot_line != "ok":
        text += " | ROBOT " + robot_line
    return text


@hydra.main(version_base="1.3", config_path=str(CONFIG_DIR), config_name="demo_real")
def main(cfg: DictConfig) -> int:
    return run(cfg)


if __name__ == "__main__":
    main()

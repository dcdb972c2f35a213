"""Speed of the simulated cell: physics ms per control step, render ms per camera, control steps/s
with three cameras at 84x84 and 96x96, and the same through robosuite's default camera-observation
path (``use_camera_obs=True``: its renderer, reflections and skybox on) in the same run.

    python benchmarks/bench_sim.py --steps 40
"""
from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

CAMS = ("eye_in_hand_rgb", "left_rgb", "right_rgb")


def _targets(cell, n, rng):
    obs = cell.get_obs()
    legs = 0.5 * (obs["oracle_left_leg_pos"][-1] + obs["oracle_right_leg_pos"][-1])
    p0 = obs["robot_eef_pos"][-1].astype(float)
    acts = np.zeros((n, 5))
    for k in range(n):  # a descent towards the legs with a jaw closing half way: contacts included
        s = (k + 1) / n
        acts[k, :3] = p0 + (legs + [0, 0, 0.002] - p0) * min(1.0, 1.4 * s) + rng.normal(0, 0.002, 3)
        acts[k, 4] = float(s > 0.7)
    return acts


def time_cell(cell, n, seed=0):
    rng = np.random.default_rng(seed)
    cell.reset(seed=seed)
    acts = _targets(cell, n, rng)
    t0 = time.perf_counter()
    for a in acts:
        cell.exec_actions(a[None], np.array([cell.now() + cell.control_dt_s]))
        cell.get_obs()
    return (time.perf_counter() - t0) / n


def jaw_close_time(cell) -> float:
    import mujoco
    from diffusion_policy.env.sim.dual_jaw_gripper import FINGER_STROKE_M
    cell.reset(seed=0)
    m, d = cell.model, cell.data
    slide = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "gripper0_right_right_outer_slide")
    d.ctrl[cell._jaw_act[1]] = 1.0
    t = 0.0
    while d.qpos[m.jnt_qposadr[slide]] < 0.9 * FINGER_STROKE_M and t < 1.0:
        mujoco.mj_step(m, d)
        t += m.opt.timestep
    return t


def time_robosuite_default(exemplar, hw, n, cams_mj):
    from diffusion_policy.env.sim.carcass import load_exemplar
    from diffusion_policy.env.sim.task_env import ChicGraspEnv
    env = ChicGraspEnv(load_exemplar(exemplar), use_camera_obs=True, camera_names=list(cams_mj),
                       camera_heights=hw[0], camera_widths=hw[1])
    env.reset()
    rv = env.tool_down_rotvec()
    p0 = env.sim.data.site_xpos[env.robots[0].eef_site_id["right"]] - env.base_pos_world
    a = np.concatenate([p0, rv, [0, 0]])
    for _ in range(3):
        obs, *_ = env.step(a)  # warm-up (numba, GL)
    t0 = time.perf_counter()
    for k in range(n):
        a[2] = p0[2] - 0.2 * (k + 1) / n
        obs, *_ = env.step(a)
    dt = (time.perf_counter() - t0) / n
    assert obs[f"{cams_mj[0]}_image"].shape == (hw[0], hw[1], 3)
    env.close()
    return dt


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=40, help="control steps per measurement")
    ap.add_argument("--exemplar", default="chi_1")
    args = ap.parse_args(argv)
    from diffusion_policy.env.sim import CAMERA_KEYS, make_sim_cell

    n = args.steps
    print(f"control at 10 Hz, {n} steps per figure, exemplar {args.exemplar}; medians of a shared machine vary +-30 %")
    cell = make_sim_cell({"exemplar": args.exemplar, "cameras": []})
    print(f"jaw close time in free air (90 % stroke): {1000 * jaw_close_time(cell):6.0f} ms")
    time_cell(cell, 5)
    phys = time_cell(cell, n)
    print(f"physics + control (no cameras):        {1000 * phys:7.1f} ms / control step")
    # raw render cost per camera, renderer reused
    for hw in ((84, 84), (96, 96)):
        for key in CAMS:
            cell.render_frame(key, hw)
        t0 = time.perf_counter()
        for _ in range(n):
            for key in CAMS:
                cell.render_frame(key, hw)
        print(f"render {hw[0]}x{hw[1]}, per camera:              {1000 * (time.perf_counter() - t0) / (3 * n):7.1f} ms")
    cell.close()
    rows = []
    for hw in ((84, 84), (96, 96)):
        res = []
        for shadows in (False, True):
            c3 = make_sim_cell({"exemplar": args.exemplar, "cameras": list(CAMS), "image_hw": list(hw),
                                "render_shadows": shadows})
            time_cell(c3, 3)
            res.append(time_cell(c3, n))
            c3.close()
        rs = time_robosuite_default(args.exemplar, hw, n, [CAMERA_KEYS[k] for k in CAMS])
        rows.append((hw, *res, rs))
    print(f"\n{'3 cameras':10s} {'ours steps/s':>13s} {'ours+shadows':>13s} {'robosuite default':>18s} "
          f"{'ratio':>6s} {'ratio (shadows both)':>21s}")
    for hw, ours, ours_sh, rs in rows:
        print(f"{hw[0]}x{hw[1]:<7d} {1 / ours:13.1f} {1 / ours_sh:13.1f} {1 / rs:18.1f} {rs / ours:6.2f}x "
              f"{rs / ours_sh:20.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())

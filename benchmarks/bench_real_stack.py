"""Real stack on simulated hardware: servo rate and jitter, observation-to-action latency.

Runs the real cell with ``robot=sim`` (controller process, camera process, sim hardware process,
jaw driver on the fake board) and drives it like a policy: every control step it reads an
observation, optionally "thinks" for ``--inference-ms``, and schedules the next target.

Figures:
- servo loop: mean rate and period error |period - 1/f| (p50, p99, max) from the controller's
  own cycle stamps over the run;
- observation age at ``get_obs`` (camera capture -> observation in hand);
- exec -> servo: ``exec_actions`` returned -> the controller's first cycle holding that target;
- observation -> action: camera capture -> that first servo cycle (age + inference + exec->servo).

Targets on an idle machine: mean rate within 1 % of 250 Hz, p99 period error < 2 ms. Never gates.

    python benchmarks/bench_real_stack.py --seconds 20 --freq 250
"""
from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np


def pct(x, q):
    return float(np.percentile(np.asarray(x), q)) if len(x) else float("nan")


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=20.0, help="measured run time (default 20)")
    p.add_argument("--freq", type=float, default=250.0, help="servo rate, Hz (250; 500 e-Series)")
    p.add_argument("--control-hz", type=float, default=10.0, help="policy/control rate (10)")
    p.add_argument("--inference-ms", type=float, default=0.0, help="emulated policy latency")
    p.add_argument("--cameras", default="eye_in_hand_rgb",
                   help="comma-separated camera keys rendered by the sim (default: eye_in_hand_rgb)")
    p.add_argument("--controller-only", action="store_true",
                   help="just the servo loop on the ur_rtde fake (no sim, cameras or jaws): "
                        "what the controller process itself achieves on this host")
    p.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = p.parse_args(argv)
    if args.controller_only:
        return controller_only(args)

    from tqdm import tqdm

    from diffusion_policy.env.real.real_cell import RealCell

    cams = [{"key": k} for k in args.cameras.split(",") if k]
    cfg = dict(robot="sim", cameras=cams, obs_hw=[64, 64], control_hz=args.control_hz,
               ur10e=dict(frequency_hz=args.freq))
    t_setup = time.time()
    with RealCell(cfg) as cell:
        obs = cell.reset(seed=0)
        setup_s = time.time() - t_setup
        home = obs["robot_eef_pos"][-1].astype(np.float64)
        dt = cell.control_dt_s
        n_steps = int(args.seconds / dt)
        ring = cell.robot.state_ring
        since, chunks = ring.count, []
        probes, ages = [], []
        t_next = time.time()
        for k in tqdm(range(n_steps), desc="control steps", unit="step"):
            obs = cell.get_obs()
            t_obs = float(obs["timestamp"][-1])
            ages.append(time.time() - t_obs)
            if args.inference_ms:
                time.sleep(args.inference_ms / 1000.0)
            target = home + np.array([0.0, 0.05 * np.sin(0.5 * k * dt), 0.0])
            t_target = time.time() + dt
            cell.exec_actions(np.array([[*target, 0, 0]]), np.array([t_target]))
            probes.append((t_obs, time.time(), t_target))
            got, since = ring.get_all_since(since)  # the ring keeps only seconds: collect as we go
            chunks.append(got)
            t_next += dt
            time.sleep(max(0.0, t_next - time.time()))
        time.sleep(0.3)
        chunks.append(ring.get_all_since(since)[0])
        st = {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}
        sim_info = cell.sim.info()
    cyc = st["cycle_start_s"]
    period = np.diff(cyc)
    err = np.abs(period - 1.0 / args.freq)
    wp_t, wp_cycle = st["last_waypoint_t"], st["cycle_start_s"]
    exec_to_servo, obs_to_action = [], []
    for t_obs, t_exec, t_target in probes:
        hit = np.nonzero(wp_t == t_target)[0]
        if len(hit) and wp_cycle[hit[0]] >= t_exec - 0.05:
            exec_to_servo.append(wp_cycle[hit[0]] - t_exec)
            obs_to_action.append(wp_cycle[hit[0]] - t_obs)
    res = dict(
        command=f"python benchmarks/bench_real_stack.py --seconds {args.seconds:g} --freq "
                f"{args.freq:g} --inference-ms {args.inference_ms:g} --cameras {args.cameras}",
        cpu_count=os.cpu_count(), load_avg_1min=os.getloadavg()[0], setup_s=setup_s,
        servo_target_hz=args.freq, servo_cycles=int(len(cyc)),
        servo_mean_hz=float(1.0 / period.mean()),
        servo_rate_error_pct=float(100 * (1.0 / period.mean() - args.freq) / args.freq),
        period_err_p50_ms=1e3 * pct(err, 50), period_err_p99_ms=1e3 * pct(err, 99),
        period_err_max_ms=1e3 * float(err.max()),
        obs_age_p50_ms=1e3 * pct(ages, 50), obs_age_p99_ms=1e3 * pct(ages, 99),
        exec_to_servo_p50_ms=1e3 * pct(exec_to_servo, 50),
        exec_to_servo_p99_ms=1e3 * pct(exec_to_servo, 99),
        obs_to_action_p50_ms=1e3 * pct(obs_to_action, 50),
        obs_to_action_p99_ms=1e3 * pct(obs_to_action, 99),
        n_probes_matched=len(exec_to_servo), n_probes=len(probes),
        sim_max_lag_s=sim_info.get("max_lag_s"), sim_realtime_slip_s=sim_info.get("realtime_slip_s"),
    )
    print("\nreal stack on simulated hardware")
    for k, v in res.items():
        print(f"  {k:24s} {v:.3f}" if isinstance(v, float) else f"  {k:24s} {v}")
    ok_rate = abs(res["servo_rate_error_pct"]) <= 1.0
    ok_jit = res["period_err_p99_ms"] < 2.0
    print(f"  targets (idle machine): mean rate within 1 % -> {'met' if ok_rate else 'NOT met'}; "
          f"p99 period error < 2 ms -> {'met' if ok_jit else 'NOT met'}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)
    return res


def controller_only(args) -> dict:
    """Servo rate and period error of the controller process alone (fake ur_rtde backend)."""
    from diffusion_policy.env.real.ur10e_controller import RobotConfig, UR10eController

    cfg = RobotConfig(backend="fake_rtde", ip="bench", frequency_hz=args.freq)
    with UR10eController(cfg) as robot:
        ring = robot.state_ring
        since, chunks = ring.count, []
        home = robot.get_state()["robot_eef_pos"].copy()
        t_end = time.time() + args.seconds
        k = 0
        while time.time() < t_end:
            k += 1
            robot.schedule_waypoint(home + [0, 0.05 * np.sin(0.05 * k), 0], time.time() + 0.1)
            got, since = ring.get_all_since(since)
            chunks.append(got)
            time.sleep(0.1)
        chunks.append(ring.get_all_since(since)[0])
    cyc = np.concatenate([c["cycle_start_s"] for c in chunks])
    period = np.diff(cyc)
    err = np.abs(period - 1.0 / args.freq)
    res = dict(command=f"python benchmarks/bench_real_stack.py --controller-only --seconds "
                       f"{args.seconds:g} --freq {args.freq:g}",
               cpu_count=os.cpu_count(), load_avg_1min=os.getloadavg()[0],
               servo_target_hz=args.freq, servo_cycles=int(len(cyc)),
               servo_mean_hz=float(1.0 / period.mean()),
               servo_rate_error_pct=float(100 * (1.0 / period.mean() - args.freq) / args.freq),
               period_err_p50_ms=1e3 * pct(err, 50), period_err_p99_ms=1e3 * pct(err, 99),
               period_err_max_ms=1e3 * float(err.max()))
    print("\nUR10e controller process alone (ur_rtde fake: initPeriod/waitPeriod pacing)")
    for key, v in res.items():
        print(f"  {key:24s} {v:.3f}" if isinstance(v, float) else f"  {key:24s} {v}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=2)
    return res


if __name__ == "__main__":
    main()

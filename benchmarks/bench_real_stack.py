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

``--rollout`` drives the cell through the hybrid controller's pick phase like ``eval_real.py``:
an agent returns an 8-step chunk after ``--inference-ms`` (or a trained ``--checkpoint`` really
infers), with chunk-by-chunk execution (observe after the chunk ends: stop-and-go) and with
timed execution (stamps from the observation, late actions dropped, the next inference
overlapping the chunk's tail), in the same process. It prints the longest pause between the
targets the cell sent to the controller (goal: no gap above 2 control periods) and the
observation-to-action latency of each.

    python benchmarks/bench_real_stack.py --seconds 20 --freq 250
    python benchmarks/bench_real_stack.py --rollout --seconds 15 --inference-ms 150
"""
from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np


def _save(res: dict, path: str | None) -> dict:
    """The figures, also as JSON when ``--json`` names a file."""
    if path:
        with open(path, "w") as f:
            json.dump(res, f, indent=2)
    return res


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
    p.add_argument("--rollout", action="store_true",
                   help="policy rollouts through the hybrid controller: chunk vs timed execution")
    p.add_argument("--checkpoint", default=None,
                   help="--rollout: a trained checkpoint to infer with (else an emulated agent)")
    p.add_argument("--steps-per-inference", type=int, default=None,
                   help="--rollout, timed: observe again after this many steps (default: adaptive)")
    p.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = p.parse_args(argv)
    if args.controller_only:
        return controller_only(args)
    if args.rollout:
        return rollout(args)

    from tqdm import tqdm

    from diffusion_policy.env.real.real_cell import RealCell

    cams = [{"key": k} for k in args.cameras.split(",") if k]
    cfg = dict(robot="sim", cameras=cams, obs_hw=[64, 64], control_hz=args.control_hz,
               ur10e=dict(frequency_hz=args.freq))
    t_setup = time.monotonic()
    with RealCell(cfg) as cell:
        obs = cell.reset(seed=0)
        setup_s = time.monotonic() - t_setup
        home = obs["robot_eef_pos"][-1].astype(np.float64)
        dt = cell.control_dt_s
        n_steps = int(args.seconds / dt)
        ring = cell.robot.state_ring
        since, chunks = ring.count, []
        probes, ages = [], []
        t_next = time.monotonic()
        for k in tqdm(range(n_steps), desc="control steps", unit="step"):
            obs = cell.get_obs()
            t_obs = float(obs["timestamp"][-1])
            ages.append(time.monotonic() - t_obs)
            if args.inference_ms:
                time.sleep(args.inference_ms / 1000.0)
            target = home + np.array([0.0, 0.05 * np.sin(0.5 * k * dt), 0.0])
            t_target = time.monotonic() + dt
            cell.exec_actions(np.array([[*target, 0, 0]]), np.array([t_target]))
            probes.append((t_obs, time.monotonic(), t_target))
            got, since = ring.get_all_since(since)  # the ring keeps only seconds: collect as we go
            chunks.append(got)
            t_next += dt
            time.sleep(max(0.0, t_next - time.monotonic()))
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
    return _save(res, args.json)


def controller_only(args) -> dict:
    """Servo rate and period error of the controller process alone (fake ur_rtde backend)."""
    from diffusion_policy.env.real.ur10e_controller import RobotConfig, UR10eController

    cfg = RobotConfig(backend="fake_rtde", ip="bench", frequency_hz=args.freq)
    with UR10eController(cfg) as robot:
        ring = robot.state_ring
        since, chunks = ring.count, []
        home = robot.get_state()["robot_eef_pos"].copy()
        t_end = time.monotonic() + args.seconds
        k = 0
        while time.monotonic() < t_end:
            k += 1
            robot.schedule_waypoint(home + [0, 0.05 * np.sin(0.05 * k), 0], time.monotonic() + 0.1)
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
    return _save(res, args.json)


class CircleAgent:
    """Chunks of 8 targets on a slow circle around where the arm is, after a fixed think time."""

    def __init__(self, inference_s: float, dt: float, n: int = 8):
        self.inference_s, self.dt, self.n = inference_s, dt, n
        self.k = 0

    def reset(self) -> None:
        self.k = 0

    def act(self, obs):
        time.sleep(self.inference_s)
        p = np.asarray(obs["robot_eef_pos"][-1], dtype=np.float64)
        out = []
        for i in range(1, self.n + 1):
            a = 0.4 * (self.k + i) * self.dt  # 0.4 rad/s on a 3 cm circle: 1.2 cm/s
            out.append([p[0] + 0.03 * (np.cos(a) - np.cos(0.4 * self.k * self.dt)),
                        p[1] + 0.03 * (np.sin(a) - np.sin(0.4 * self.k * self.dt)), p[2], 0, 0])
        self.k += 1
        return np.array(out)


def rollout(args) -> dict:
    """Chunk-by-chunk vs timed execution of the same agent on the real stack (simulated hardware)."""
    from diffusion_policy.control.hybrid import HybridConfig, HybridController
    from diffusion_policy.env.real.real_cell import RealCell

    cams = [{"key": k} for k in args.cameras.split(",") if k]
    agent, n_obs = None, 2
    if args.checkpoint:
        from diffusion_policy.common.checkpoint import load_policy, read_checkpoint
        from diffusion_policy.control.policy_agent import PolicyAgent

        policy = load_policy(args.checkpoint, "cpu", {})
        meta = getattr(policy, "shape_meta", None) or read_checkpoint(
            args.checkpoint, with_state=False).config["shape_meta"]
        cams = [{"key": k} for k, v in meta["obs"].items() if v.get("type") == "rgb"]
        hw = [v["shape"][1:] for v in meta["obs"].values() if v.get("type") == "rgb"][0]
        n_obs = int(getattr(policy, "n_obs_steps", 2) or 2)
        agent = PolicyAgent(policy, meta, "cpu")
    cfg = dict(robot="sim", cameras=cams, obs_hw=list(hw) if args.checkpoint else [64, 64],
               control_hz=args.control_hz, n_obs_steps=n_obs, ur10e=dict(frequency_hz=args.freq))
    res = dict(command="python benchmarks/bench_real_stack.py --rollout --seconds "
                       f"{args.seconds:g} --inference-ms {args.inference_ms:g}"
                       + (f" --checkpoint {args.checkpoint}" if args.checkpoint else "")
                       + (f" --steps-per-inference {args.steps_per_inference}"
                          if args.steps_per_inference else ""),
               cpu_count=os.cpu_count(), load_avg_1min=os.getloadavg()[0],
               control_hz=args.control_hz, agent="checkpoint" if args.checkpoint else
               f"emulated {args.inference_ms:g} ms inference, 8-step chunks")
    with RealCell(cfg) as cell:
        dt = cell.control_dt_s
        agent = agent or CircleAgent(args.inference_ms / 1000.0, dt)
        for timing in ("chunk", "timed"):
            ctrl = HybridController(cell, HybridConfig(
                max_pick_time_s=args.seconds, settle_s=0.0, timing=timing,
                steps_per_inference=args.steps_per_inference))
            result = ctrl.run_episode(agent, seed=0)
            info = cell.info()
            t = result.timing or {}
            gap = info["max_target_gap_s"]
            res[timing] = dict(
                max_target_gap_s=gap, max_target_gap_periods=gap / dt,
                n_sent_targets=info["n_sent_targets"], n_stale_dropped=info["n_stale_actions"],
                pick_steps=result.n_pick_steps, stable_grasp=result.stable_grasp,
                pick_max_gap_periods=None if not t else t["max_gap_periods"],
                inference_p50_ms=None if not t else 1e3 * t["inference_p50_s"],
                obs_to_action_p50_ms=None if not t else 1e3 * t["obs_to_action_p50_s"],
                obs_to_action_max_ms=None if not t else 1e3 * t["obs_to_action_max_s"],
                n_dropped_late=t.get("n_dropped_late"), faults=info["faults"])
    print(f"\npolicy rollouts on the real stack (simulated hardware), {res['agent']}, "
          f"{args.seconds:g} s each, control period {1e3 / args.control_hz:.0f} ms")
    for timing in ("chunk", "timed"):
        r = res[timing]
        line = (f"  {timing:5s}: longest pause between targets {1e3 * r['max_target_gap_s']:6.0f} ms "
                f"= {r['max_target_gap_periods']:.2f} control periods; {r['n_sent_targets']} "
                f"targets, {r['pick_steps']} executed steps")
        if r["obs_to_action_p50_ms"] is not None:
            line += (f"; inference p50 {r['inference_p50_ms']:.0f} ms, observation -> first "
                     f"action p50 {r['obs_to_action_p50_ms']:.0f} ms (max "
                     f"{r['obs_to_action_max_ms']:.0f} ms), {r['n_dropped_late']} late actions "
                     "dropped")
        print(line)
    ratio = res["chunk"]["max_target_gap_s"] / max(res["timed"]["max_target_gap_s"], 1e-9)
    met = res["timed"]["max_target_gap_periods"] <= 2.0
    print(f"  timed execution: no gap above 2 control periods -> {'met' if met else 'NOT met'} "
          f"(chunk/timed longest pause: {ratio:.1f}x)")
    return _save(res, args.json)


if __name__ == "__main__":
    main()

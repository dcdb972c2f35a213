"""Where a pick-and-rehang cycle's time goes, in the simulated cell, for the scripted expert and/or a
checkpoint: per exemplar the median and p90 of pick time, rehang time and cycle time (first action
to the release at the shackle, the paper's definition), success, and the time of each phase
(approach, descent, close, lift, transfer, hook; release and withdraw after the cycle) as a
stacked bar PNG, and the TCP height each agent commands while the jaws close (median and spread
per bird: where a learned grasp's height is lost). Prints the cycle-time targets with PASS/FAIL
(the expert's: median <= 5 s, p90 <= 6 s, success >= 95 %; a learned policy's: median <= 6 s at
>= 90 %); never gates CI.

    python benchmarks/cycle_time.py --out data/outputs/cycle_time                       # expert, test seeds
    python benchmarks/cycle_time.py --checkpoint <run>/checkpoints/latest.ckpt --expert --n 50 --out ...
    python benchmarks/cycle_time.py --real-cell 5 --n 5 --out ...   # also on the real stack (sim hardware)
    python benchmarks/cycle_time.py --checkpoint ... --set num_inference_steps=100 ...  # a saved policy key replaced

Phases, from the executed commands (the same definition for any agent):
- approach: first action until the commanded TCP is within ``--near-m`` (3 cm) of the grasp point
  in x-y for good (the grasp point is where the stable-grasp detector fired);
- descent: from there to the first jaw-close command;
- close: from the first jaw-close command to the stable grasp (3 both-closed steps);
- lift, transfer (retreat, transfer and approach segments), hook (down into the slots and the
  hook dwell): the scripted rehang, timed by its own trajectory; release (the release dwell) and
  withdraw follow the cycle's end and are drawn hatched.

``--real-cell N`` also plays the scripted expert through the real cell's stack on simulated
hardware (``RealCell(robot=sim)``: the UR10e controller process servoing at 250 Hz, the jaw board
on its serial link, the sim cell stepped in real time), on the first N seeds of each exemplar,
reading the bird from the simulator (privileged, as the expert does in the sim cell). Both cells
are then timed the same way, by the simulator's judge: first action to the moment the jaws open
at the shackle (``release_time_s``), and compared episode by episode (target: within 10 %).
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

from diffusion_policy.control.scripted_expert import (add_expert_args, expert_kwargs,  # noqa: E402
                                                     expert_settings)
from diffusion_policy.env.sim.presets import add_preset_arg, apply_preset  # noqa: E402

PICK_PHASES = ("approach", "descent", "close")
REHANG_PHASES = ("lift", "transfer", "hook")
AFTER_PHASES = ("release", "withdraw")
# the cycle-time targets, per exemplar: the scripted expert, and a learned policy on its demos
TARGETS = {"median_cycle_s": 5.0, "p90_cycle_s": 6.0, "success": 0.95}
LEARNED_TARGETS = {"median_cycle_s": 6.0, "success": 0.90}


def is_scripted(target) -> bool:
    """Whether a target names the scripted expert (``scripted`` or ``scripted:<style>``) rather
    than a checkpoint."""
    return target == "scripted" or str(target).startswith("scripted:")


def verdicts(results: dict) -> list[str]:
    """One PASS/FAIL line per agent against its targets (expert or learned), per exemplar."""
    lines = []
    for name, r in results.items():
        expert = is_scripted(r["target"])
        t = TARGETS if expert else LEARNED_TARGETS
        rows = [s for ex, s in r["summary"].items() if ex != "all"]
        ok = [s["median_cycle_s"] is not None and s["median_cycle_s"] <= t["median_cycle_s"]
              and (s["p90_cycle_s"] <= t["p90_cycle_s"] if "p90_cycle_s" in t else True)
              and s["success"] >= t["success"] for s in rows]
        what = (f"median cycle <= {t['median_cycle_s']:g} s"
                + (f", p90 <= {t['p90_cycle_s']:g} s" if "p90_cycle_s" in t else "")
                + f", success >= {100 * t['success']:.0f} %")
        lines.append(f"targets for {name} ({'scripted expert' if expert else 'learned policy'}, per "
                     f"exemplar: {what}): {'PASS' if ok and all(ok) else 'FAIL'} "
                     f"({sum(ok)}/{len(ok)} exemplars)")
    return lines


def pick_phases(actions: np.ndarray, dt: float, near_m: float) -> dict[str, float]:
    """Approach / descent / close durations (s) of one pick from its executed actions (N, 5),
    the last of which is the stable grasp."""
    a = np.asarray(actions, dtype=np.float64)
    n = len(a)
    grasp = a[-1, :3]
    far = np.linalg.norm(a[:, :2] - grasp[:2], axis=1) > near_m
    i_near = int(np.max(np.nonzero(far)[0]) + 1) if far.any() else 0  # in the circle for good
    closed = np.nonzero(np.any(a[:, 3:5] > 0.5, axis=1))[0]
    i_close = int(closed[0]) if len(closed) else n - 1
    i_near = min(i_near, i_close)
    return {"approach": i_near * dt, "descent": (i_close - i_near) * dt, "close": (n - i_close) * dt}


def close_targets(actions: np.ndarray) -> dict[str, float]:
    """The commanded TCP height while the jaws close (first close command to the stable grasp):
    its mean and its standard deviation (m). Where the pads bite is where the arm holds then, so
    a policy whose height jitters or sits high there grasps above the hocks."""
    a = np.asarray(actions, dtype=np.float64)
    closed = np.nonzero(np.any(a[:, 3:5] > 0.5, axis=1))[0]
    z = a[int(closed[0]) if len(closed) else len(a) - 1:, 2]
    return {"close_z_m": float(z.mean()), "close_z_std_m": float(z.std())}


def rehang_phases(grasp_pos, rehang_cfg, traj=None) -> dict[str, float]:
    """Lift / transfer / hook / release / withdraw durations (s) of the scripted rehang."""
    from diffusion_policy.action import RehangTrajectory

    traj = traj or RehangTrajectory(grasp_pos, rehang_cfg)
    ends = dict(zip(traj.names, traj.waypoint_times_s))
    return {"lift": ends["lift"], "transfer": ends["approach"] - ends["lift"],
            "hook": ends["hook"] - ends["approach"], "release": ends["release"] - ends["hook"],
            "withdraw": ends["withdraw"] - ends["release"]}


def rehang_joint_check(traj) -> dict[str, float]:
    """The largest joint speed and acceleration a rehang trajectory commands, as fractions of the
    UR10e limits: its path sampled every 10 ms and solved in joint space."""
    from diffusion_policy.control.trajectory import MotionLimits, check_joint_limits

    t = np.arange(0.0, traj.duration_s, 0.01)
    chk = check_joint_limits(t, traj.at(t)[:, :3], MotionLimits(
        joint_accel_rad_s2=(traj.config.joint_accel_rad_s2,) * 6))
    return {"joint_speed_frac": chk.max_speed_frac, "joint_accel_frac": chk.max_accel_frac}


def episode_timing(record: dict, actions: np.ndarray, dt: float, rehang_cfg, near_m: float) -> dict:
    out = {"exemplar": record["exemplar"], "seed": int(record["seed"]),
           "success": bool(record.get("success")), "failure_reason": record.get("failure_reason"),
           "stable_grasp": bool(record.get("stable_grasp")),
           "pick_s": float(record.get("pick_time_s") or 0.0),
           "released_s": judge_cycle_s(record, dt),
           # how far above each hock's centre the pads closed (the judge's, at the clamp)
           "pads_above_hock_m": ((record.get("info") or {}).get("pads_above_hock_m") or {})}
    if out["stable_grasp"] and record.get("grasp_pos") is not None and len(actions):
        out.update(pick_phases(actions, dt, near_m))
        out.update(close_targets(actions))
        from diffusion_policy.action import RehangTrajectory

        traj = RehangTrajectory(record["grasp_pos"], rehang_cfg)  # planned once (timed: ~1 s)
        out.update(rehang_phases(record["grasp_pos"], rehang_cfg, traj))
        out.update(rehang_joint_check(traj))
        out["rehang_s"] = sum(out[p] for p in REHANG_PHASES)
        out["cycle_s"] = out["pick_s"] + out["rehang_s"]
    return out


def judge_cycle_s(record: dict, dt: float) -> float | None:
    """First action to the release at the shackle as the simulator's judge saw it: the jaws'
    ``release_time_s`` (sim clock) less the start of the first executed action (the first commanded
    step's stamp less one control period, on the cell's clock). A real cell on simulated hardware
    reports the judge under ``sim_info``, with ``clock_at_sim_zero_s`` putting its clock on the
    sim's. None without a release."""
    info = record.get("info") or {}
    info = info.get("sim_info", info)
    rel, cmds = info.get("release_time_s"), record.get("commanded_jaws") or []
    if rel is None or not len(cmds):
        return None
    return float(rel) - (float(cmds[0][0]) - dt - float(info.get("clock_at_sim_zero_s", 0.0)))


def summarize(timings: list[dict]) -> dict:
    """Per exemplar (and ``all``): success, median / p90 of pick, rehang and cycle time over the
    successful episodes, and the median of each phase."""
    out = {}
    groups = {ex: [t for t in timings if t["exemplar"] == ex]
              for ex in dict.fromkeys(t["exemplar"] for t in timings)}
    groups["all"] = timings
    for name, ts in groups.items():
        ok = [t for t in ts if t["success"] and "cycle_s" in t]
        row = {"n": len(ts), "success": sum(t["success"] for t in ts) / max(len(ts), 1)}
        for key in ("pick_s", "rehang_s", "cycle_s"):
            v = np.array([t[key] for t in ok])
            row[f"median_{key}"] = float(np.median(v)) if len(v) else None
            row[f"p90_{key}"] = float(np.percentile(v, 90)) if len(v) else None
        for p in PICK_PHASES + REHANG_PHASES + AFTER_PHASES:
            v = np.array([t[p] for t in ok])
            row[f"median_{p}_s"] = float(np.median(v)) if len(v) else None
        for key in ("close_z_m", "close_z_std_m"):  # every grasp, held or dropped
            v = [t[key] for t in ts if key in t]
            row[f"median_{key}"] = float(np.median(v)) if v else None
        for key in ("joint_speed_frac", "joint_accel_frac"):  # every rehang played, not only wins
            v = [t[key] for t in ts if key in t]
            row[f"max_{key}"] = float(max(v)) if v else None
        row["by_pads_above_hock"] = by_pads_above_hock(ts)
        out[name] = row
    return out


# bins (mm) of how far above its hock's centre the pads closed on the worse-held leg
PADS_ABOVE_BINS_MM = (3.0, 6.0)


def by_pads_above_hock(timings: list[dict]) -> dict:
    """Episodes with both legs clamped, split by how far above its hock's centre the pads closed
    on the worse-held leg (``<=3 mm``, ``3-6 mm``, ``>6 mm``): episodes and successes per bin.
    A hock clamped above its centre is pulled down out of the pads once the bird hangs."""
    lo, hi = PADS_ABOVE_BINS_MM
    names = (f"<={lo:g} mm", f"{lo:g}-{hi:g} mm", f">{hi:g} mm")
    out = {n: {"n": 0, "success": 0} for n in names}
    from diffusion_policy.env.sim.judge import worse_pads_above_hock_mm

    for t in timings:
        worst = worse_pads_above_hock_mm(t.get("pads_above_hock_m"))
        if worst is None:
            continue
        b = out[names[0] if worst <= lo else names[1] if worst <= hi else names[2]]
        b["n"] += 1
        b["success"] += bool(t["success"])
    return out


def cell_overrides(items) -> dict:
    """``--cell key=value`` pairs (dotted keys, YAML values) as a nested sim cell config."""
    from diffusion_policy.common.config import dotlist_overrides

    return dotlist_overrides(items, "--cell", "rehang.profile=timed --cell max_step_m=0.1")


def run_agent(target: str, args) -> tuple[str, list[dict], float]:
    from diffusion_policy.env.sim import SimCellConfig
    from diffusion_policy.env_runner.episode_pool import EpisodePool
    from diffusion_policy.env_runner.sim_runner import SimRunner
    from diffusion_policy.env_runner.specs import WorkerSpec
    from tqdm import tqdm

    cell = args.cell_cfg
    checkpoint = not is_scripted(target)
    if checkpoint:
        from omegaconf import OmegaConf

        from diffusion_policy.env_runner.sim_runner import checkpoint_task_info

        # the cell the checkpoint was trained for (its rollouts'), under the --cell overrides
        cell = OmegaConf.to_container(OmegaConf.merge(checkpoint_task_info(target)["cell"], cell))
    runner = SimRunner(cell=cell, exemplars=args.exemplars,
                       n_episodes_per_exemplar=args.n, seed_set=args.seeds,
                       seed=args.seed, n_workers=args.workers, progress=False,
                       controller={"max_pick_time_s": args.max_pick_time})
    agent = runner.agent_spec(target, policy_overrides=args.policy_overrides if checkpoint else None)
    if agent.kind == "scripted" and expert_kwargs(args):
        import dataclasses

        agent = dataclasses.replace(agent, expert_kwargs={**dict(agent.expert_kwargs),
                                                          **expert_kwargs(args)})
    name = agent.method_name
    spec = WorkerSpec(agent=agent, cell_cfg=runner.cell_config_for(agent),
                      controller_cfg=runner.controller_cfg)
    tasks = runner.tasks()
    for t in tasks:
        t.record_steps = True  # the executed pick actions, for the phase split
    cell = SimCellConfig.from_dict(dict(spec.cell_cfg))
    rehang_cfg = cell.rehang_config()  # what the controller plays in this cell
    dt = 1.0 / float(cell.control_hz)
    t0 = time.perf_counter()
    timings = []
    with EpisodePool(spec, args.workers if args.workers > 1 else 0) as pool:
        for out in tqdm(pool.imap(tasks), total=len(tasks), desc=f"cycle {name}", unit="ep",
                        disable=args.no_progress):
            rec = out["record"]
            acts = (out.get("steps") or {}).get("action", np.zeros((0, 5)))
            timings.append(episode_timing(rec, acts, dt, rehang_cfg, args.near_m))
        if pool.local_worker is not None:  # an in-process cell: free its renderer before exit
            pool.local_worker.cell.close()
    return name, timings, time.perf_counter() - t0


def run_real_cell(args, n: int) -> list[dict]:
    """The scripted expert on the real stack with simulated hardware, the first ``n`` seeds of
    each exemplar (the seeds the sim cell ran): one record per episode, timed by the judge."""
    from omegaconf import OmegaConf
    from tqdm import tqdm

    from diffusion_policy.control.hybrid import HybridConfig, HybridController
    from diffusion_policy.control.scripted_expert import ScriptedExpert
    from diffusion_policy.env.real.real_cell import RealCell
    from diffusion_policy.env.real.sim_hardware import WithGroundTruth
    from diffusion_policy.env_runner.sim_runner import SimRunner

    runner = SimRunner(cell={}, exemplars=args.exemplars, n_episodes_per_exemplar=n,
                       seed_set=args.seeds, seed=args.seed, n_workers=1, progress=False)
    # no cameras: the expert does not look, and on 2 cores their renders would take the sim's
    # real-time budget; the arm, the jaws and the cell's clock are what is timed
    cfg = dict(robot="sim", cameras=[], sim_hardware=dict(cell=args.cell_cfg))
    cfg = OmegaConf.to_container(OmegaConf.merge(cfg, args.real_cfg))
    out = []
    with RealCell(cfg) as cell:
        dt = cell.control_dt_s
        ctrl = HybridController(cell, HybridConfig(max_pick_time_s=args.max_pick_time,
                                                   timing="timed"))
        slip0 = limited0 = 0  # the sim's slip and the controller's counter run across episodes
        tasks = runner.tasks()
        for task in tqdm(tasks, desc="cycle real cell (sim hardware)", unit="ep",
                         disable=args.no_progress):
            expert = ScriptedExpert(seed=int(task.seed), control_dt_s=dt, **expert_kwargs(args))
            res = ctrl.run_episode(WithGroundTruth(expert, cell.sim), seed=int(task.seed),
                                   reset_options={"exemplar": task.exemplar})
            rec = res.to_dict()
            sim = rec["info"]["sim_info"]
            out.append({
                "exemplar": task.exemplar, "seed": int(task.seed), "success": bool(sim["success"]),
                "failure_reason": sim.get("failure_reason"), "pick_s": res.pick_time_s,
                "released_s": judge_cycle_s(rec, dt),
                "realtime_slip_s": float(sim["realtime_slip_s"]) - slip0,
                "faults": rec["info"]["faults"],
                "n_step_limited": int(rec["info"].get("n_step_limited") or 0) - limited0})
            slip0 = float(sim["realtime_slip_s"])
            limited0 = int(rec["info"].get("n_step_limited") or 0)
            if rec["info"]["faults"]:  # latched: the cell refuses the next reset until recovered
                left = len(tasks) - len(out)
                if left:
                    print(f"real cell: fault(s) {', '.join(rec['info']['faults'])} latched in "
                          f"{task.exemplar} seed {task.seed}: its other {left} episode(s) are not "
                          "run (a latched fault waits for the operator's recovery); the episodes "
                          "so far are kept", flush=True)
                break
    return out


def compare_real(sim_timings: list[dict], real: list[dict], tol: float = 0.10) -> dict:
    """The real stack's judge-timed cycles against the sim cell's on the same seeds."""
    sim = {(t["exemplar"], t["seed"]): t for t in sim_timings}
    pairs = [(sim[(r["exemplar"], r["seed"])], r) for r in real
             if (r["exemplar"], r["seed"]) in sim]
    both = [(s, r) for s, r in pairs if s["success"] and r["success"]
            and s["released_s"] is not None and r["released_s"] is not None]
    rel = np.array([r["released_s"] / s["released_s"] - 1.0 for s, r in both])
    med_s = float(np.median([s["released_s"] for s, _ in both])) if both else None
    med_r = float(np.median([r["released_s"] for _, r in both])) if both else None
    res = {"n": len(pairs), "n_success_sim": sum(s["success"] for s, _ in pairs),
           "n_success_real": sum(r["success"] for _, r in pairs), "n_both": len(both),
           "median_cycle_sim_s": med_s, "median_cycle_real_s": med_r,
           "median_diff": None if not both else med_r / med_s - 1.0,
           "max_abs_episode_diff": float(np.abs(rel).max()) if both else None,
           "max_realtime_slip_s": max((r["realtime_slip_s"] for r in real), default=0.0),
           "tolerance": tol}
    res["within"] = bool(both) and abs(res["median_diff"]) <= tol \
        and res["max_abs_episode_diff"] <= tol
    return res


def plot(results: dict, path: Path) -> None:
    from diffusion_policy.common.eval_report import _atomic_savefig, _pyplot, exemplar_labels

    plt = _pyplot()
    bars = [(agent, ex) for agent, r in results.items() for ex in r["summary"] if ex != "all"]
    labels = exemplar_labels([ex for _, ex in bars])
    fig, ax = plt.subplots(figsize=(max(6.0, 1.3 * len(bars) + 2), 4.5), constrained_layout=True)
    colors = plt.get_cmap("tab10").colors
    x = np.arange(len(bars))
    bottom = np.zeros(len(bars))
    for k, p in enumerate(PICK_PHASES + REHANG_PHASES + AFTER_PHASES):
        v = np.array([results[a]["summary"][ex][f"median_{p}_s"] or 0.0 for a, ex in bars])
        ax.bar(x, v, bottom=bottom, color=colors[k % 10], label=p,
               hatch="//" if p in AFTER_PHASES else None, alpha=0.55 if p in AFTER_PHASES else 1.0)
        bottom += v
    ax.axhline(TARGETS["median_cycle_s"], color="k", ls="--", lw=1, label="target cycle 5 s")
    ax.set_xticks(x, [f"{labels[ex]}\n{a}" for a, ex in bars], fontsize=8)
    ax.set_ylabel("median time per phase (s), successful episodes")
    ax.set_title("Where the cycle goes (hatched: after the release, outside the cycle)")
    ax.legend(fontsize=8, ncol=2, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    _atomic_savefig(fig, path)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python benchmarks/cycle_time.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", help="also (or only, without --expert) time this checkpoint")
    p.add_argument("--expert", action="store_true",
                   help="time the scripted expert (the default when no --checkpoint is given)")
    p.add_argument("--n", type=int, default=50, help="episodes per exemplar")
    p.add_argument("--exemplars", default="chi_1,chi_2,chi_3")
    p.add_argument("--seeds", default="test", choices=["dev", "test"], help="seed set (default test)")
    p.add_argument("--seed", type=int, default=None, help="first seed (default: the set's first)")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    p.add_argument("--max-pick-time", type=float, default=15.0, help="pick budget, cell seconds")
    p.add_argument("--near-m", type=float, default=0.03,
                   help="x-y distance to the grasp point that ends the approach (m)")
    p.add_argument("--out", default=None, help="folder for cycle_time.json and cycle_time.png "
                                               "(default data/outputs/cycle_time/<date>_<time>)")
    add_expert_args(p)
    p.add_argument("--cell", action="append", default=[], metavar="KEY=VALUE",
                   help="sim cell config override, repeatable (e.g. rehang.profile=timed, "
                        "rehang.swing_period_s=0.9, max_step_m=0.1)")
    add_preset_arg(p)
    p.add_argument("--real-cell", type=int, default=0, metavar="N",
                   help="also run the scripted expert on the real stack with simulated hardware "
                        "(real time: ~20 s an episode) on the first N seeds of each exemplar, and "
                        "compare its judge-timed cycles with the sim cell's (needs --n >= N)")
    p.add_argument("--real-set", action="append", default=[], metavar="KEY=VALUE",
                   help="--real-cell: a real cell config override, repeatable (dotted keys as "
                        "in config/real_cell/ur10e_3cam.yaml, e.g. ur10e.max_speed_mps=0.5): "
                        "what the controller's limits cost")
    from diffusion_policy.scripts.eval_sim import (add_policy_override_arg, parse_policy_overrides,
                                                   source_commit)

    add_policy_override_arg(p)
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    args.policy_overrides = parse_policy_overrides(p, args.policy_overrides, args.checkpoint)
    source_commit()  # the code that runs, read before it runs (kept for the results file)
    args.exemplars = [e.strip() for e in args.exemplars.split(",") if e.strip()]
    if args.n < 1 or not args.exemplars:
        p.error("--n must be at least 1 and --exemplars not empty")
    if not 0 <= args.real_cell <= args.n:
        p.error(f"--real-cell {args.real_cell}: use 0..--n ({args.n}); it runs the sim cell's seeds")
    # parsed once, before anything runs: a malformed pair is one line now, not after the sim runs
    from diffusion_policy.common.config import dotlist_overrides

    args.preset_file = (apply_preset(args) or {}).get("path")  # before the flags are read
    args.cell_cfg = cell_overrides(args.cell)
    args.real_cfg = dotlist_overrides(args.real_set, "--real-set", "ur10e.max_speed_mps=0.5")
    targets = (["scripted"] if args.expert or args.real_cell or not args.checkpoint else []) + (
        [args.checkpoint] if args.checkpoint else [])
    from diffusion_policy.accel.isa import cpu_summary
    from diffusion_policy.common.eval_report import atomic_write_json
    from diffusion_policy.env.sim_protocol import CELL_VERSION

    out = Path(args.out or Path("data/outputs/cycle_time") / _dt.datetime.now().strftime("%Y-%m-%d_%H%M%S"))
    out.mkdir(parents=True, exist_ok=True)
    print(f"machine: {cpu_summary()}, {os.cpu_count()} cores; simulated cell version {CELL_VERSION}; "
          f"{args.seeds} seeds, {args.n} per exemplar")
    results = {}
    try:
        for target in targets:
            name, timings, wall = run_agent(target, args)
            results[name] = {"target": target, "episodes": timings, "summary": summarize(timings),
                             "wall_time_s": wall}
        real = None
        if args.real_cell:
            real = {"episodes": run_real_cell(args, args.real_cell)}
            expert = next(r for r in results.values() if r["target"] == "scripted")
            real["comparison"] = compare_real(expert["episodes"], real["episodes"])
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    head = (f"{'agent':24s} {'exemplar':9s} {'succ':>6s} {'pick med/p90':>13s} {'rehang med':>10s} "
            f"{'cycle med/p90':>14s}  " + " ".join(f"{ph:>8s}" for ph in PICK_PHASES + REHANG_PHASES))
    print(head)
    fmt = lambda v: "   -" if v is None else f"{v:4.1f}"  # noqa: E731
    for name, r in results.items():
        for ex, s in r["summary"].items():
            print(f"{name[:24]:24s} {ex[:9]:9s} {100 * s['success']:5.1f}% "
                  f"{fmt(s['median_pick_s'])}/{fmt(s['p90_pick_s'])} s {fmt(s['median_rehang_s']):>8s} s "
                  f"{fmt(s['median_cycle_s'])}/{fmt(s['p90_cycle_s'])} s  "
                  + " ".join(f"{fmt(s[f'median_{ph}_s']):>8s}" for ph in PICK_PHASES + REHANG_PHASES))
    for name, r in results.items():
        a = r["summary"]["all"]
        if a.get("max_joint_speed_frac") is not None:
            ok = a["max_joint_speed_frac"] <= 1.0 + 1e-6 and a["max_joint_accel_frac"] <= 1.0 + 1e-6
            print(f"{name}: every rehang's largest joint speed {100 * a['max_joint_speed_frac']:.0f} % "
                  f"and acceleration {100 * a['max_joint_accel_frac']:.0f} % of the UR10e limits "
                  f"-> {'within' if ok else 'EXCEEDED'}")
    for name, r in results.items():
        bins = r["summary"]["all"]["by_pads_above_hock"]
        print(f"{name}: success by how far above its hock's centre the pads closed (worse leg): "
              + ", ".join(f"{k} {b['success']}/{b['n']}" for k, b in bins.items()))
    for name, r in results.items():
        for ex, s in r["summary"].items():
            if ex != "all" and s.get("median_close_z_m") is not None:
                print(f"{name}: {ex} commanded TCP height while the jaws close: median "
                      f"{1e3 * s['median_close_z_m']:.1f} mm, its spread (std) "
                      f"{1e3 * s['median_close_z_std_m']:.2f} mm")
    for line in verdicts(results):
        print(line)
    if real is not None:
        c = real["comparison"]
        for r in real["episodes"]:
            print(f"real cell {r['exemplar']} seed {r['seed']}: "
                  f"{'success' if r['success'] else r['failure_reason']}, cycle (judge) "
                  + ("-" if r["released_s"] is None else f"{r['released_s']:.2f} s")
                  + f", real-time slip {r['realtime_slip_s']:.2f} s"
                  + (f", faults {r['faults']}" if r["faults"] else ""))
        if c["n_both"]:
            print(f"real stack on sim hardware vs sim cell, scripted expert, {c['n_both']} of "
                  f"{c['n']} seeds successful on both (sim {c['n_success_sim']}, real "
                  f"{c['n_success_real']}): median cycle (judge: first action -> jaws open at the "
                  f"shackle) {c['median_cycle_real_s']:.2f} s vs {c['median_cycle_sim_s']:.2f} s "
                  f"({100 * c['median_diff']:+.1f} %), largest episode difference "
                  f"{100 * c['max_abs_episode_diff']:.1f} % -> within 10 %: "
                  f"{'PASS' if c['within'] else 'FAIL'}")
        else:
            print(f"real stack on sim hardware: no seed succeeded on both cells ({c}) -> FAIL")
        if c["max_realtime_slip_s"] > 0.05:
            print(f"warning: the sim hardware fell behind real time by up to "
                  f"{c['max_realtime_slip_s']:.2f} s in an episode (a busy machine): those "
                  "cycles are longer by up to that much")
    plot(results, out / "cycle_time.png")
    expert = expert_settings(args)
    atomic_write_json(out / "cycle_time.json", {
        "command": "python benchmarks/cycle_time.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "commit": source_commit(), "machine": cpu_summary(), "cell_version": CELL_VERSION,
        "seed_set": args.seeds, "n_per_exemplar": args.n, "max_pick_time_s": args.max_pick_time,
        "preset": args.preset, "cell_overrides": args.cell_cfg,
        "expert_speed_scale": expert["speed_scale"], "expert_pace": expert["pace"],
        "expert_grasp_height": expert["grasp_height"],
        "expert_touchdown_speed_mps": expert["touchdown_speed_mps"],
        "expert_pad_clearance_m": expert["pad_clearance_m"],  # the settings it ran with
        "expert_kwargs": expert_kwargs(args),  # everything the scripted expert was given
        "real_cell_overrides": args.real_set, "policy_overrides": args.policy_overrides,
        "targets": {"expert": TARGETS, "learned": LEARNED_TARGETS},
        "finished_at": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "results": results, "real_cell": real})
    print(f"wrote {out / 'cycle_time.json'} and {out / 'cycle_time.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

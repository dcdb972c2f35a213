"""Realism figures of the simulated cell: scripted-expert success per exemplar, what the paper's
failure modes (naive grasp, grasp too low, early close, one leg) turn into, and a stability sweep
of random actions (NaN / explosion count). Prints tables and writes JSON; never gates anything.

    python benchmarks/sim_realism.py --episodes 50 --style-episodes 20 --random-episodes 1000 -j 2
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor, as_completed

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
from tqdm import tqdm

_CELLS = {}


def _cell(exemplar):
    from diffusion_policy.env.sim import make_sim_cell
    if exemplar not in _CELLS:
        _CELLS[exemplar] = make_sim_cell({"exemplar": exemplar, "cameras": []})
    return _CELLS[exemplar]


def run_style(job):
    from diffusion_policy.control.hybrid import HybridController
    from diffusion_policy.control.scripted_expert import ScriptedExpert
    exemplar, style, seed = job
    cell = _cell(exemplar)
    r = HybridController(cell).run_episode(ScriptedExpert(style, seed=seed), seed=seed)
    return dict(kind="style", exemplar=exemplar, style=style, seed=seed, success=r.success,
                failure_reason=r.failure_reason, pick_time_s=r.pick_time_s, total_time_s=r.total_time_s,
                wall_time_s=r.wall_time_s, max_lift_m=r.info["max_lift_m"], slip_m=r.info["slip_m"],
                mu_force_n=r.info["pad_friction_x_force_n"], max_tilt_deg=r.info.get("max_tool_tilt_deg"))


def run_random(job):
    """Random targets (a third of them down among the legs) and random jaw bits."""
    exemplar, seed, n_steps = job
    cell = _cell(exemplar)
    rng = np.random.default_rng(seed)
    obs = cell.reset(seed=seed)
    lo, hi = cell.box.low, cell.box.high
    legs = 0.5 * (obs["oracle_left_leg_pos"][-1] + obs["oracle_right_leg_pos"][-1])
    acts = np.empty((n_steps, 5))
    for k in range(n_steps):
        if rng.random() < 0.35:
            p = legs + rng.normal(0, [0.03, 0.05, 0.0]) + [0, 0, rng.uniform(-0.02, 0.05)]
        else:
            p = rng.uniform(lo, hi)
        acts[k, :3] = p
        acts[k, 3:] = rng.integers(0, 2, 2)
    t0 = time.perf_counter()
    cell.exec_actions(acts, cell.now() + cell.control_dt_s * np.arange(1, n_steps + 1))
    info = cell.info()
    return dict(kind="random", exemplar=exemplar, seed=seed, unstable=info["failure_reason"] == "unstable_physics",
                detail=info["unstable_detail"], wall_time_s=time.perf_counter() - t0)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--exemplars", nargs="+", default=["chi_1", "chi_2", "chi_3"])
    ap.add_argument("--episodes", type=int, default=50, help="scripted-expert episodes per exemplar")
    ap.add_argument("--styles", nargs="*", default=["naive", "too_low", "early_close", "one_leg"])
    ap.add_argument("--style-episodes", type=int, default=20, help="episodes per failure style and exemplar")
    ap.add_argument("--random-episodes", type=int, default=1000, help="random-action stability episodes")
    ap.add_argument("--random-steps", type=int, default=20, help="control steps per random episode")
    ap.add_argument("-j", "--workers", type=int, default=2)
    ap.add_argument("--seed0", type=int, default=1000, help="first episode seed")
    ap.add_argument("-o", "--out", default=None, help="write all episode records here (JSON)")
    args = ap.parse_args(argv)

    jobs = [(run_style, (ex, "expert", args.seed0 + i)) for ex in args.exemplars for i in range(args.episodes)]
    jobs += [(run_random, (args.exemplars[i % len(args.exemplars)], args.seed0 + i, args.random_steps))
             for i in range(args.random_episodes)]
    jobs += [(run_style, (ex, st, args.seed0 + i)) for st in args.styles for ex in args.exemplars
             for i in range(args.style_episodes)]
    t0 = time.perf_counter()
    records = []

    def save():
        if args.out:  # rewritten as results come in: an interrupted run keeps what it measured
            tmp = args.out + ".tmp"
            with open(tmp, "w") as f:
                json.dump(dict(args=vars(args), wall_s=time.perf_counter() - t0, records=records), f, indent=1)
            os.replace(tmp, args.out)

    with ProcessPoolExecutor(args.workers) as pool:
        futs = [pool.submit(fn, job) for fn, job in jobs]
        try:
            for i, f in enumerate(tqdm(as_completed(futs), total=len(futs), desc="episodes")):
                records.append(f.result())
                if i % 10 == 9:
                    save()
        except KeyboardInterrupt:
            for f in futs:
                f.cancel()
            print("interrupted: summarising what finished")
    wall = time.perf_counter() - t0

    print(f"\nscripted styles ({wall:.0f} s wall, {args.workers} workers)")
    print(f"{'style':12s} {'exemplar':9s} {'success':>9s} {'n':>4s}  failure reasons")
    for st in ["expert"] + args.styles:
        for ex in args.exemplars:
            rs = [r for r in records if r["kind"] == "style" and r["style"] == st and r["exemplar"] == ex]
            if not rs:
                continue
            ok = sum(r["success"] for r in rs)
            reasons = Counter(r["failure_reason"] for r in rs if not r["success"])
            print(f"{st:12s} {ex:9s} {100 * ok / len(rs):8.1f}% {len(rs):4d}  {dict(reasons)}")
    ex_recs = [r for r in records if r["kind"] == "style" and r["style"] == "expert" and r["success"]]
    if ex_recs:
        tilt = [r["max_tilt_deg"] for r in ex_recs if r["max_tilt_deg"] is not None]
        print(f"expert successes: pick {np.mean([r['pick_time_s'] for r in ex_recs]):.1f} s, cycle "
              f"{np.mean([r['total_time_s'] for r in ex_recs]):.1f} s (sim clock), slip before 50 mm "
              f"max {1000 * max(r['slip_m'] for r in ex_recs):.1f} mm"
              + (f", tool tilt max {max(tilt):.2f} deg" if tilt else ""))
    rnd = [r for r in records if r["kind"] == "random"]
    if rnd:
        bad = [r for r in rnd if r["unstable"]]
        print(f"random-action stability: {len(bad)} unstable of {len(rnd)} episodes x {args.random_steps} steps"
              + (f"; e.g. {bad[0]['detail']}" if bad else ""))
    save()
    if args.out:
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

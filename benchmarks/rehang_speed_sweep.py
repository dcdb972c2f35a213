"""Speed against success for the timed rehang: the scripted expert picks, the rehang plays at each
``speed_scale`` (every speed times the scale, every acceleration times its square), and per point
the success, the median rehang and cycle times and the largest joint speed and acceleration the
rehangs command are printed, written to ``sweep.json`` and plotted (``sweep.png``), with the
rest-to-rest segments (cell v2's rehang) as the reference point. Tune on ``dev`` seeds; never gates CI.

    python benchmarks/rehang_speed_sweep.py --scales 0.4,0.55,0.7,0.85,1.0 --n 10 --out data/outputs/rehang_sweep
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

import cycle_time as ct  # noqa: E402

from diffusion_policy.env.sim.presets import cell_items, load_preset  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python benchmarks/rehang_speed_sweep.py",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--scales", default="0.4,0.55,0.7,0.85,1.0", help="speed_scale values")
    p.add_argument("--n", type=int, default=10, help="episodes per exemplar per point")
    p.add_argument("--exemplars", default="chi_1,chi_2,chi_3")
    p.add_argument("--seeds", default="dev", choices=["dev", "test"])
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    p.add_argument("--swing-period", type=float, default=None,
                   help="rehang.swing_period_s (0: unshaped; default: the --preset's, else 0.9); "
                        "the simulated birds swing at ~0.9 s")
    p.add_argument("--cell", action="append", default=[], metavar="KEY=VALUE",
                   help="more sim cell overrides (as cycle_time.py --cell)")
    ct.add_expert_args(p)  # the picks' expert, as cycle_time.py takes it
    ct.add_preset_arg(p)
    p.add_argument("--no-segments", action="store_true", help="skip the segments reference point")
    p.add_argument("--out", required=True, help="folder for sweep.json and sweep.png")
    args = p.parse_args(argv)
    preset = ct.apply_preset(args, fold_cell=False)  # fills the --expert-* flags not given
    # every point: the preset's cell, then the point's own settings, then the --cell flags
    base = cell_items(preset)
    if args.swing_period is None:  # the preset's shaping; none there (v2's segments): 0.9 s
        period = preset["cell"].get("rehang", {}).get("swing_period_s") if preset else None
        args.swing_period = 0.9 if period is None else period
    from diffusion_policy.scripts.eval_sim import source_commit

    source_commit()  # the code that runs, read before it runs (kept for the results file)
    try:
        scales = [float(s) for s in args.scales.split(",") if s]
    except ValueError:
        raise SystemExit(f"error: --scales {args.scales!r}: give numbers in (0, 1], e.g. 0.5,1.0")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # the reference: cell v2's rest-to-rest segments with its 0.5 s hook dwell (its whole rehang,
    # config/sim_preset/v2.yaml, over the preset's cell)
    v2_rehang = [i for i in cell_items(load_preset("v2")) if i.startswith("rehang.")]
    points = [] if args.no_segments else [("segments", None, v2_rehang)]
    # the timed rehang moves up to 0.1 m per 10 Hz step: the cell's per-step cap must allow it
    fast = ["rehang.profile=timed", f"rehang.swing_period_s={args.swing_period or 'null'}",
            "max_step_m=0.12"]
    points += [(f"timed x{s:g}", s, fast + [f"rehang.speed_scale={s}"]) for s in scales]
    points = [(label, scale, base + cell) for label, scale, cell in points]
    rows = []
    for label, scale, cell in points:
        ns = argparse.Namespace(exemplars=args.exemplars.split(","), n=args.n, seeds=args.seeds,
                                seed=None, workers=args.workers, max_pick_time=15.0, near_m=0.03,
                                no_progress=False, cell=cell + list(args.cell),
                                # every --expert-* flag, as cycle_time's main would pass it
                                **{k: v for k, v in vars(args).items() if k.startswith("expert_")})
        ns.cell_cfg = ct.cell_overrides(ns.cell)  # as cycle_time's main parses --cell
        _, timings, wall = ct.run_agent("scripted", ns)
        s = ct.summarize(timings)["all"]
        fails: dict[str, int] = {}
        for t in timings:
            if not t["success"]:
                fails[t["failure_reason"]] = fails.get(t["failure_reason"], 0) + 1
        row = dict(label=label, speed_scale=scale, cell=cell, success=s["success"], n=s["n"],
                   median_rehang_s=s["median_rehang_s"], median_cycle_s=s["median_cycle_s"],
                   p90_cycle_s=s["p90_cycle_s"], max_joint_speed_frac=s["max_joint_speed_frac"],
                   max_joint_accel_frac=s["max_joint_accel_frac"], failures=fails,
                   by_pads_above_hock=s["by_pads_above_hock"], wall_s=wall)
        rows.append(row)
        print(f"{label:12s} success {100 * row['success']:5.1f} % (n={row['n']})  rehang "
              f"{_f(row['median_rehang_s'])} s  cycle {_f(row['median_cycle_s'])} s  joints "
              f"{100 * (row['max_joint_speed_frac'] or 0):.0f} % speed / "
              f"{100 * (row['max_joint_accel_frac'] or 0):.0f} % accel  failures {fails}",
              flush=True)
    ok = [r for r in rows if r["speed_scale"] is not None and r["success"] >= 0.95
          and r["median_cycle_s"] is not None]
    best = min(ok, key=lambda r: r["median_cycle_s"]) if ok else None
    print("fastest timed point at >= 95 %: " + (f"{best['label']} (rehang "
          f"{_f(best['median_rehang_s'])} s, cycle {_f(best['median_cycle_s'])} s)" if best
          else "none"))
    from diffusion_policy.accel.isa import cpu_summary
    from diffusion_policy.common.eval_report import atomic_write_json
    from diffusion_policy.env.sim_protocol import CELL_VERSION

    atomic_write_json(out / "sweep.json", dict(
        command="python benchmarks/rehang_speed_sweep.py " + " ".join(
            sys.argv[1:] if argv is None else argv),
        commit=source_commit(), machine=cpu_summary(), cell_version=CELL_VERSION,
        seed_set=args.seeds, n_per_exemplar=args.n, preset=args.preset,
        **{f"expert_{k}": v for k, v in ct.expert_settings(args).items()},  # what it ran with
        expert_kwargs=ct.expert_kwargs(args), points=rows,
        fastest_at_95=None if best is None else best["label"]))
    _plot(rows, out / "sweep.png")
    print(f"wrote {out / 'sweep.json'} and {out / 'sweep.png'}")
    return 0


def _f(v) -> str:
    return "  -" if v is None else f"{v:4.1f}"


def _plot(rows, path: Path) -> None:
    from diffusion_policy.common.eval_report import _atomic_savefig, _pyplot

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4.2), constrained_layout=True)
    timed = [r for r in rows if r["speed_scale"] is not None and r["median_rehang_s"] is not None]
    ax.plot([r["median_rehang_s"] for r in timed], [100 * r["success"] for r in timed], "o-",
            label="timed rehang (labels: speed_scale)")
    for r in timed:
        ax.annotate(f"x{r['speed_scale']:g}", (r["median_rehang_s"], 100 * r["success"]),
                    textcoords="offset points", xytext=(4, 4), fontsize=8)
    seg = [r for r in rows if r["speed_scale"] is None and r["median_rehang_s"] is not None]
    if seg:
        ax.plot([seg[0]["median_rehang_s"]], [100 * seg[0]["success"]], "s", color="k",
                label="segments (the v2 rehang)")
    ax.axhline(95, color="grey", ls="--", lw=1, label="95 %")
    ax.set_xlabel("median rehang time, grasp to release (s)")
    ax.set_ylabel("success (%)")
    ax.set_title("Rehang speed against success (scripted expert's picks)")
    ax.legend(fontsize=8)
    _atomic_savefig(fig, path)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())

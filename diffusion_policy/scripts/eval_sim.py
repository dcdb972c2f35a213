"""Evaluate a checkpoint (or the scripted expert) in the simulated ChicGrasp cell: the paper's Table I.

    python eval_sim.py --checkpoint data/outputs/.../checkpoints/latest.ckpt --n 50
    python eval_sim.py --policy scripted --n 50 --workers 2 --video 1

N seeded episodes per exemplar through the hybrid controller (policy pick, scripted rehang), in
parallel processes; prints Table I and writes results.json, episodes.csv, summary.csv, the
figures, MP4s and report.html (all of it on one page) into the output directory. A thin CLI over
SimRunner and eval_report.
"""
from __future__ import annotations

import argparse
import datetime as _dt
import functools
import json
import os
import re
import sys
import time
from pathlib import Path


def parse_args(argv=None) -> argparse.Namespace:
    from diffusion_policy.env.base import RGB_KEYS
    from diffusion_policy.env.sim_protocol import SEED_SETS
    from diffusion_policy.env_runner.sim_runner import DEFAULT_EXEMPLARS
    from diffusion_policy.scripts import check_episode_args

    p = argparse.ArgumentParser(
        description="Evaluate a policy in the simulated ChicGrasp cell and print the paper's "
                    "Table I (success per exemplar, execution time), with JSON/CSV results, "
                    "figures and videos.")
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--checkpoint", help="checkpoint written by train.py")
    who.add_argument("--policy", help="'scripted' (the scripted expert), 'scripted:<style>' or "
                                      "just the style: naive, too_low, early_close, one_leg")
    p.add_argument("--n", type=int, default=50, help="seeded episodes per exemplar")
    p.add_argument("--exemplars", default=",".join(DEFAULT_EXEMPLARS),
                   help="comma-separated carcass exemplars")
    p.add_argument("--seeds", default="test", choices=[k for k in SEED_SETS if k != "demo"],
                   help="seed set: 'test' for figures you report (default), 'dev' for tuning; "
                        + ", ".join(f"{k} = [{lo}, {hi})" for k, (lo, hi) in SEED_SETS.items())
                        + " (demos use 'demo')")
    p.add_argument("--seed", type=int, default=None,
                   help="seed of episode 0 of every exemplar, inside the --seeds set (default: the "
                        "set's first seed; episode i uses seed + i)")
    p.add_argument("--allow-cell-version-mismatch", action="store_true",
                   help="evaluate a checkpoint trained on demos from another simulated cell version "
                        "(refused by default: its figures are not comparable)")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                   help="parallel processes (1 = in this process)")
    p.add_argument("-o", "--output", help="output directory (default data/outputs/eval/"
                                          "<date>_<time>_<name>)")
    p.add_argument("--name", help="method name in the table (default: from the policy)")
    p.add_argument("--video", type=int, default=0, metavar="N",
                   help="save MP4s of the first N episodes of each exemplar")
    p.add_argument("--device", default=None, help="torch device (default: cuda when present)")
    p.add_argument("--cameras", default=None,
                   help="comma-separated cameras to render (default: those the policy reads; "
                        f"none for the scripted expert); from {', '.join(RGB_KEYS)}")
    p.add_argument("--image-size", type=int, default=None,
                   help="square camera size (default: the policy's shape_meta, else 96)")
    p.add_argument("--randomization", default=None, choices=["none", "default", "wide"],
                   help="per-episode scene variation level (default: the checkpoint's training cell, "
                        "else 'default'); 'wide' is a stress test beyond the demos' ranges")
    p.add_argument("--perception", default=None, choices=["oracle", "perceived"],
                   help="what the oracle leg keys carry: 'oracle' = the exact points, 'perceived' = a "
                        "keypoint detector's (noise, calibration bias, 1-step latency, dropouts; "
                        "docs/perception.md); default: the checkpoint's training cell, else 'oracle'")
    p.add_argument("--max-pick-time", type=float, default=None, metavar="S",
                   help="pick-phase budget in cell seconds before 'timeout' (controller default 30)")
    add_policy_override_arg(p)
    p.add_argument("--inference", default="auto", choices=["auto", "plain", "float32", "bfloat16", "float16"],
                   help="how the loaded policy runs on a CPU: auto = oneDNN-packed float32 convolutions "
                        "where torch has oneDNN; plain = the modules' own calls; bfloat16/float16 = "
                        "half-width U-Net convolutions (opt-in, moves the actions; falls back to "
                        "float32 with one line on a CPU without native kernels)")
    p.add_argument("--timelines", type=int, default=2,
                   help="episodes per exemplar drawn in the jaw-state timeline figure")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--cell-factory", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    check_episode_args(p, args)
    args.policy_overrides = parse_policy_overrides(p, args.policy_overrides, args.checkpoint)
    if args.policy is not None:
        from diffusion_policy.env_runner.sim_runner import expert_styles

        kind, _, style = args.policy.partition(":")
        if kind in expert_styles() and not style:  # --policy naive == --policy scripted:naive
            kind, style = "scripted", kind
        if kind != "scripted" or (style and style not in expert_styles()):
            p.error(f"--policy {args.policy!r}: use 'scripted', 'scripted:<style>' or a style "
                    f"({', '.join(expert_styles())}); learned policies go through --checkpoint")
        args.policy = f"scripted:{style}" if style else "scripted"
    if args.checkpoint is not None and not Path(args.checkpoint).is_file():
        p.error(f"--checkpoint {args.checkpoint}: no such file; point it at a checkpoint "
                "written by train.py (e.g. <run>/checkpoints/latest.ckpt)")
    from diffusion_policy.env.sim_protocol import check_seeds, first_seed

    if args.seed is None:
        args.seed = first_seed(args.seeds)
    try:
        check_seeds(args.seeds, (args.seed, args.seed + args.n - 1), "--seed/--n")
    except ValueError as e:
        p.error(str(e))
    return args


def add_policy_override_arg(p: argparse.ArgumentParser) -> None:
    """``--set KEY=VALUE``: replace a key of a checkpoint's saved policy config at load."""
    p.add_argument("--set", dest="policy_overrides", action="append", default=[],
                   metavar="KEY=VALUE",
                   help="replace a key of the checkpoint's policy config at load (repeatable; "
                        "YAML values), e.g. --set n_action_steps=4 --set num_inference_steps=8")


def parse_policy_overrides(p: argparse.ArgumentParser, items, checkpoint) -> dict:
    """``--set`` pairs as ``{key: YAML value}``; a malformed pair, or one without a checkpoint,
    is a one-line parser error."""
    overrides = {}
    for item in items:
        key, eq, value = item.partition("=")
        if not eq or not key.strip():
            p.error(f"--set {item!r}: use KEY=VALUE, e.g. --set n_action_steps=4")
        import yaml

        overrides[key.strip()] = yaml.safe_load(value)
    if overrides and checkpoint is None:
        p.error("--set changes a checkpoint's policy config; it needs --checkpoint")
    return overrides


def git_commit(where: Path) -> str | None:
    """The commit checked out at ``where`` (None outside a checkout), with ``-dirty`` appended
    when tracked files differ from it, as ``git describe --dirty`` marks it (untracked files,
    such as data/ and run outputs, do not count)."""
    import subprocess

    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=where,
                             capture_output=True, text=True, timeout=10)
        if out.returncode != 0 or not out.stdout.strip():
            return None
        status = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                                cwd=where, capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return None
    dirty = status.returncode == 0 and bool(status.stdout.strip())
    return out.stdout.strip() + ("-dirty" if dirty else "")


@functools.lru_cache(maxsize=1)
def source_commit() -> str | None:
    """The git commit of the code that runs (:func:`git_commit` of this package's checkout; None
    from a wheel), ``-dirty`` when it was run from uncommitted changes. Read once per process and
    kept: a script calls it as it starts, so a commit made while a long run goes on does not
    relabel that run's results."""
    return git_commit(Path(__file__).resolve().parent)


def default_output_dir(name: str) -> Path:
    stamp = _dt.datetime.now().strftime("%Y.%m.%d_%H.%M.%S")
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", name)
    return Path("data/outputs/eval") / f"{stamp}_{safe}"


def main(argv=None) -> int:
    args = parse_args(argv)
    source_commit()  # the code that runs, read before it runs
    os.environ.setdefault("MUJOCO_GL", "egl")
    from diffusion_policy.accel import isa
    from diffusion_policy.common import eval_report
    from diffusion_policy.env.sim_protocol import CELL_VERSION
    from diffusion_policy.env_runner.sim_runner import SimRunner

    device = args.device
    if device is None:
        import torch

        device = "cuda" if torch.cuda.is_available() else "cpu"
    target = args.checkpoint if args.checkpoint else args.policy
    cell_cfg = {}
    if args.checkpoint:
        from diffusion_policy.env_runner.sim_runner import checkpoint_task_info

        try:  # the cell settings of the training run's rollouts, under the CLI's overrides
            info = checkpoint_task_info(args.checkpoint)
        except Exception as e:  # noqa: BLE001 - one line, whatever the reader raised
            print(f"error: {args.checkpoint}: cannot read the checkpoint ({e})", file=sys.stderr)
            return 2
        cell_cfg.update(info["cell"])
        from diffusion_policy.env.sim_protocol import check_cell_version

        if info["trained_on_sim"]:
            try:
                warning = check_cell_version(info["cell_version"], args.checkpoint,
                                             args.allow_cell_version_mismatch)
            except ValueError as e:
                print(f"error: {e}", file=sys.stderr)
                return 2
            if warning:
                print(f"warning: {warning}", file=sys.stderr)
    if args.cameras is not None:
        cell_cfg["cameras"] = args.cameras
    elif args.policy is not None:
        cell_cfg["cameras"] = []  # the expert reads oracle keys; videos render their own camera
    if args.image_size is not None:
        cell_cfg["image_hw"] = [args.image_size, args.image_size]
    if args.randomization is not None:
        cell_cfg["randomization"] = args.randomization
    if args.perception is not None:
        cell_cfg["perception"] = args.perception
    runner = SimRunner(cell=cell_cfg, exemplars=args.exemplars, n_episodes_per_exemplar=args.n,
                       seed_set=args.seeds, seed=args.seed, n_workers=args.workers, n_videos=args.video,
                       device=device, n_timelines=args.timelines,
                       progress=not args.no_progress, method_name=args.name, inference=args.inference,
                       controller=({"max_pick_time_s": args.max_pick_time}
                                   if args.max_pick_time else None),
                       **({"cell_factory": args.cell_factory} if args.cell_factory else {}))
    try:
        agent = runner.agent_spec(target, policy_overrides=args.policy_overrides)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    name = args.name or agent.method_name
    out = Path(args.output) if args.output else default_output_dir(name)
    try:
        from diffusion_policy.env_runner.sim_runner import validate_exemplars

        validate_exemplars(runner.exemplars, runner.cell_factory, runner.cell_config_for(agent))
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    cell_used = runner.cell_config_for(agent)
    perception = cell_used.get("perception", "oracle")  # for the results' metadata
    perception_params = None
    if perception == "perceived":
        from diffusion_policy.env.sim.perception import resolve_perception

        try:
            perception_params = resolve_perception(cell_used.get("perception_overrides")).to_dict()
        except ValueError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    out.mkdir(parents=True, exist_ok=True)
    # every episode is appended to episodes.jsonl (flushed, fsynced) the moment it is done, so a
    # crash or kill keeps what was evaluated; Ctrl-C still writes the report for those episodes
    log_path = out / "episodes.jsonl"
    log = open(log_path, "w", encoding="utf-8")

    def log_record(record):
        log.write(json.dumps(eval_report._finite_or_none(json.loads(json.dumps(
            record, default=eval_report._json_default)))) + "\n")
        log.flush()
        os.fsync(log.fileno())

    t0 = time.perf_counter()
    try:
        res = runner.evaluate(agent, video_dir=out / "videos", method=name, on_record=log_record,
                              stop_on_interrupt=True)
    finally:
        log.close()
    wall = time.perf_counter() - t0
    n_total = len(res["rows"])
    if n_total == 0:
        print(f"interrupted before any episode finished; nothing to report in {out}",
              file=sys.stderr)
        return 130
    metadata = dict(
        command=" ".join(["eval_sim.py"] + list(sys.argv[1:] if argv is None else argv)),
        checkpoint=args.checkpoint, policy=args.policy, method=name, exemplars=args.exemplars,
        policy_overrides=args.policy_overrides, inference=args.inference, machine=isa.cpu_summary(),
        commit=source_commit(),
        n_per_exemplar=args.n, seed_set=args.seeds, seed=args.seed, workers=args.workers, device=device,
        cell_version=CELL_VERSION,
        trained_on_cell_version=info["cell_version"] if args.checkpoint else None,
        cell=cell_used, perception=perception, perception_params=perception_params, wall_time_s=wall,
        interrupted=res["interrupted"],
        finished_at=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        videos=[os.path.relpath(v, out) for v in res["videos"]])
    paths = eval_report.write_report(res["rows"], out, timelines=res["timelines"],
                                     metadata=metadata)
    print()
    eval_report.print_table_i(res["rows"], title=f"Table I: {name} in the simulated cell v{CELL_VERSION} "
                                                  f"({args.n} episodes per exemplar, {args.seeds} seeds)")
    if res["interrupted"]:
        print(f"interrupted: report covers the {n_total} finished episodes")
    print(f"{n_total} episodes in {wall:.1f} s ({n_total / (wall / 60.0):.1f} episodes/min, "
          f"{args.workers} worker(s)); results in {out}")
    print("files: " + ", ".join(sorted(p.name for p in paths.values()))
          + (f", {len(res['videos'])} MP4s in videos/" if res["videos"] else ""))
    if "report_html" in paths:
        print(f"open {paths['report_html']} in a browser: Table I, figures, every episode and video")
    return 130 if res["interrupted"] else 0


def cli() -> None:
    """``eval_sim.py`` / ``chicgrasp-eval-sim``."""
    sys.exit(main())


if __name__ == "__main__":
    cli()

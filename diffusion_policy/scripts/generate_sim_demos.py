"""Scripted demonstrations in the simulated cell, written to a replay-buffer store.

Each attempt runs the scripted expert through the hybrid controller: the pick phase up to the
stable grasp is recorded (newest obs frame + commanded action per control step, the keys and
semantics ``demo_real.py`` writes), then the scripted rehang decides success; only successful
attempts are kept. Workers run episodes in parallel; the parent appends in a fixed order, so the
same seed gives the same store. Appending to an existing store continues its seeds.

    python -m diffusion_policy.scripts.generate_sim_demos --n 50 -o data/demos/chicken_sim.zarr
"""
from __future__ import annotations

import argparse
import collections
import datetime as _dt
import json
import os
import sys
import time
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from diffusion_policy.control.scripted_expert import add_expert_args, expert_kwargs
from diffusion_policy.env.sim.presets import add_preset_arg, apply_preset
from diffusion_policy.scripts import check_episode_args
from diffusion_policy.env.base import RGB_KEYS
from diffusion_policy.env.sim_protocol import SEED_SETS
from diffusion_policy.env_runner.sim_runner import (DEFAULT_CELL_FACTORY, DEFAULT_EXEMPLARS,
                                                    AgentSpec, EpisodePool, EpisodeTask,
                                                    WorkerSpec)

FLOAT64_KEYS = ("timestamp",)  # everything else low-dim is float32, images uint8
# exemplar e draws its episodes from seeds seed + e * SEED_BLOCK + j: the exemplars get different
# carcass poses (more diverse demos); all of them in the 'demo' seed set, disjoint from 'dev'/'test'
SEED_BLOCK = 10_000
DEMO_SEEDS = SEED_SETS["demo"]


def split_quota(n: int, exemplars: Sequence[str]) -> dict[str, int]:
    """``n`` demos over the exemplars as evenly as possible, the first ones getting the extra."""
    base, extra = divmod(int(n), len(exemplars))
    return {ex: base + (i < extra) for i, ex in enumerate(exemplars)}


def store_dtypes(steps: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Cast a recorded episode to the store's dtypes: images uint8, timestamp float64, the rest
    float32."""
    out = {}
    for k, v in steps.items():
        v = np.asarray(v)
        if k in RGB_KEYS or (v.dtype == np.uint8 and v.ndim == 4):
            out[k] = v.astype(np.uint8, copy=False)
        elif k in FLOAT64_KEYS:
            out[k] = v.astype(np.float64, copy=False)
        else:
            out[k] = v.astype(np.float32, copy=False)
    return out


class DemoPlan:
    """Which (exemplar, seed) to attempt next, deterministic in the order results are consumed.

    Exemplar ``e`` attempts seeds ``start[e], start[e] + 1, ...`` until it has ``quota[e]`` kept
    demos or ``max_attempts`` attempts. Tasks are handed out exemplar by exemplar (a cell rebuilds
    its model when the exemplar changes), never more ahead than an exemplar's remaining quota;
    results are consumed in hand-out order, and a result for an exemplar already full is dropped
    (not counted), so the kept set does not depend on timing.
    """

    def __init__(self, quota: dict[str, int], start_seed: dict[str, int], max_attempts: int):
        self.quota = dict(quota)
        self.next_seed = dict(start_seed)
        self.max_attempts = int(max_attempts)
        self.kept = collections.Counter()
        self.attempts = collections.Counter()
        self.issued = collections.Counter()
        self.since_kept = collections.Counter()  # attempts since the last kept demo
        self._index = 0

    def wants(self, ex: str) -> bool:
        return self.kept[ex] < self.quota[ex] and self.attempts[ex] < self.max_attempts

    def _can_issue(self, ex: str) -> bool:
        # never issue more than the remaining quota ahead per exemplar beyond what could be needed
        return (self.wants(ex) and self.issued[ex] < self.max_attempts
                and self.issued[ex] - self.attempts[ex] < max(1, self.quota[ex] - self.kept[ex]))

    def next_task(self) -> EpisodeTask | None:
        for ex in self.quota:
            if self._can_issue(ex):
                task = EpisodeTask(index=self._index, exemplar=ex, seed=self.next_seed[ex],
                                   record_steps=True)
                self.next_seed[ex] += 1
                self.issued[ex] += 1
                self._index += 1
                return task
        return None

    def consume(self, task: EpisodeTask, success: bool) -> str:
        """``keep``, ``discard`` (a failed attempt, counted) or ``drop`` (not needed, uncounted)."""
        self.issued[task.exemplar] -= 1
        if not self.wants(task.exemplar):
            return "drop"
        self.attempts[task.exemplar] += 1
        self.since_kept[task.exemplar] += 1
        if success:
            self.kept[task.exemplar] += 1
            return "keep"
        return "discard"

    @property
    def done(self) -> bool:
        return not any(self.wants(ex) for ex in self.quota)


def run_plan(pool: EpisodePool, plan: DemoPlan, window: int) -> Iterator[tuple[EpisodeTask, dict]]:
    """Keep ``window`` tasks in flight; yield (task, result) in hand-out order."""
    pending: collections.deque = collections.deque()
    while True:
        while len(pending) < window:
            task = plan.next_task()
            if task is None:
                break
            pending.append((task, pool.submit(task)))
        if not pending:
            return
        task, handle = pending.popleft()
        yield task, handle.get()


class DemoCollector:
    """Kept demos in canonical order: exemplar by exemplar, seeds ascending, whatever the window
    (worker count). A later exemplar's demos wait until every exemplar before it is complete.

    ``run(pool)`` yields ``(task, result, attempts)`` (``attempts``: tries since the previous
    kept demo); after an interruption ``leftover()`` gives the demos kept but not yet yielded,
    in the same order. ``on_discard(task, record)`` sees each failed attempt, ``on_result(task,
    verdict)`` every result.
    """

    def __init__(self, plan: DemoPlan, window: int, on_discard=None, on_result=None):
        self.plan, self.window = plan, int(window)
        self.on_discard, self.on_result = on_discard, on_result
        self.exemplars = list(plan.quota)
        self.buffers: dict[str, list] = {ex: [] for ex in self.exemplars}
        self.head = 0

    def run(self, pool) -> Iterator[tuple[EpisodeTask, dict, int]]:
        plan = self.plan
        for task, res in run_plan(pool, plan, self.window):
            verdict = plan.consume(task, bool(res["record"].get("success")))
            if verdict == "keep":
                self.buffers[task.exemplar].append((task, res, plan.since_kept[task.exemplar]))
                plan.since_kept[task.exemplar] = 0
            elif verdict == "discard" and self.on_discard is not None:
                self.on_discard(task, res["record"])
            if self.on_result is not None:
                self.on_result(task, verdict)
            while self.head < len(self.exemplars):
                ex = self.exemplars[self.head]
                while self.buffers[ex]:
                    yield self.buffers[ex].pop(0)
                if plan.wants(ex):
                    break
                self.head += 1
            if plan.done:
                return

    def leftover(self) -> list[tuple[EpisodeTask, dict, int]]:
        out = []
        for ex in self.exemplars:
            out += self.buffers[ex]
            self.buffers[ex] = []
        return out


def collect_demos(pool, plan: DemoPlan, window: int, on_discard=None, on_result=None):
    """``DemoCollector(plan, window, ...).run(pool)``."""
    return DemoCollector(plan, window, on_discard, on_result).run(pool)


def continue_seeds(rb, exemplars: Sequence[str], seed: int) -> dict[str, int]:
    """First seed per exemplar: ``seed + e * SEED_BLOCK``, or after the last seed the store
    recorded for that exemplar (appending continues a store instead of repeating its episodes)."""
    start = {ex: int(seed) + e * SEED_BLOCK for e, ex in enumerate(exemplars)}
    for m in rb.episodes_meta:
        ex = m.get("exemplar")
        if ex in start:
            last = m.get("last_attempted_seed", m.get("seed"))
            if last is not None:
                start[ex] = max(start[ex], int(last) + 1)
    return start


def store_perception(rb) -> set[str]:
    """The ``perception`` modes a store's episodes were recorded with (episodes from before the
    switch existed count as ``oracle``; an empty store gives an empty set)."""
    return {m.get("perception", "oracle") for m in rb.episodes_meta}


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m diffusion_policy.scripts.generate_sim_demos",
        description="Generate scripted demonstrations in the simulated ChicGrasp cell: the pick "
                    "phase up to the stable grasp is recorded, the scripted rehang decides success, "
                    "and only successful demos are kept.")
    p.add_argument("--n", type=int, default=50, help="demos to add (split evenly over exemplars)")
    p.add_argument("-o", "--output", default="data/demos/chicken_sim.zarr",
                   help="replay-buffer store (zarr); an existing store is continued")
    p.add_argument("--exemplars", default=",".join(DEFAULT_EXEMPLARS),
                   help="comma-separated carcass exemplars (config names)")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                   help="parallel processes (1 = in this process)")
    p.add_argument("--seed", type=int, default=0,
                   help=f"base seed, inside the 'demo' seed set [{DEMO_SEEDS[0]}, {DEMO_SEEDS[1]}): "
                        f"exemplar e uses seeds seed + e*{SEED_BLOCK}, seed + e*{SEED_BLOCK} + 1, ... "
                        "(the 'dev' and 'test' sets are for evaluation and are refused)")
    p.add_argument("--cameras", default=",".join(RGB_KEYS),
                   help="comma-separated cameras to record ('' or 'none' for low-dim only)")
    p.add_argument("--image-size", type=int, default=96, help="square image size in pixels")
    p.add_argument("--randomization", default=None, choices=["none", "default", "wide"],
                   help="per-episode scene variation level of the cell (default: the cell's, 'default')")
    p.add_argument("--perception", default=None, choices=["oracle", "perceived"],
                   help="what the recorded oracle leg keys carry (the expert acts on the truth): 'oracle' = "
                        "the exact points (default), 'perceived' = a keypoint detector's (noise, "
                        "calibration bias, 1-step latency, dropouts; docs/perception.md)")
    p.add_argument("--style", default=None,
                   help="scripted-expert style (default: the expert's default teleoperator)")
    p.add_argument("--max-attempts", type=int, default=None,
                   help="attempts per exemplar before giving up (default 2 x quota + 10)")
    p.add_argument("--control-hz", type=float, default=None, help="control rate (cell default)")
    p.add_argument("--cell", action="append", default=[], metavar="KEY=VALUE",
                   help="sim cell config override, repeatable, as benchmarks/cycle_time.py takes "
                        "them (e.g. rehang.profile=timed); recorded with each demo, and a store "
                        "holds one set of them")
    add_expert_args(p)
    add_preset_arg(p)
    p.add_argument("--cell-factory", default=DEFAULT_CELL_FACTORY, help=argparse.SUPPRESS)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    check_episode_args(p, args)
    if args.image_size < 8:
        p.error("--image-size must be at least 8")
    from diffusion_policy.common.config import dotlist_overrides

    apply_preset(args)  # recorded as what it expands to: the cell overrides and expert keywords
    args.cell_overrides = dotlist_overrides(args.cell)
    args.expert_kwargs = expert_kwargs(args)
    return args


def store_recipe(rb) -> set[str]:
    """The distinct (cell overrides, expert keywords) a store's episodes were recorded with, as
    JSON strings (episodes from before these were recorded count as none)."""
    return {json.dumps([m.get("cell_overrides") or {}, m.get("expert_kwargs") or {}], sort_keys=True)
            for m in rb.episodes_meta}


def cell_config(args: argparse.Namespace) -> dict:
    cfg = {**getattr(args, "cell_overrides", {}), "cameras": list(args.cameras),
           "image_hw": [args.image_size, args.image_size]}
    if args.control_hz:
        cfg["control_hz"] = float(args.control_hz)
    if args.randomization:
        cfg["randomization"] = args.randomization
    if args.perception:
        cfg["perception"] = args.perception
    return cfg


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    from diffusion_policy.common.replay_buffer import ReplayBuffer, ReplayBufferError

    from diffusion_policy.env_runner.sim_runner import validate_exemplars

    out = Path(args.output)
    try:
        validate_exemplars(args.exemplars, args.cell_factory, cell_config(args))
        rb = ReplayBuffer.create_from_path(out, mode="a")
    except (ReplayBufferError, ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if rb.n_episodes:
        have = sorted(k for k in rb.keys() if k in RGB_KEYS)
        sizes = {tuple(rb[k].shape[1:3]) for k in have}
        want = (args.image_size, args.image_size)
        if have != sorted(args.cameras) or (sizes and sizes != {want}):
            print(f"error: {out} holds cameras {have or 'none'} at {sorted(sizes) or '-'}; "
                  f"appending needs the same --cameras and --image-size (asked for "
                  f"{sorted(args.cameras) or 'none'} at {want}), or write a new store with -o",
                  file=sys.stderr)
            return 2
    from diffusion_policy.dataset.replay_dataset import store_cell_version
    from diffusion_policy.env.sim_protocol import CELL_VERSION, check_seeds

    try:
        have_version = store_cell_version(rb, str(out))
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if have_version is not None and have_version != CELL_VERSION:
        print(f"error: {out} holds demos from simulated cell version {have_version}, this is version "
              f"{CELL_VERSION}; one store holds one cell version: write a new store with -o",
              file=sys.stderr)
        return 2
    perception = args.perception or "oracle"
    held = store_perception(rb)
    if held and held != {perception}:
        print(f"error: {out} holds demos recorded with --perception {', '.join(sorted(held))}, this run "
              f"records {perception}; the leg keys of one store mean one thing: write a new store with -o",
              file=sys.stderr)
        return 2
    recipe = store_recipe(rb)
    mine = json.dumps([args.cell_overrides, args.expert_kwargs], sort_keys=True)
    if recipe and recipe != {mine}:
        print(f"error: {out} holds demos recorded with other --cell / --expert-* settings "
              f"({', '.join(sorted(recipe))}; this run: {mine}); one store holds one recipe: "
              "give the same flags or write a new store with -o", file=sys.stderr)
        return 2
    perception_params = None
    if perception == "perceived":  # what the defaults were when these demos were written
        from diffusion_policy.env.sim.perception import resolve_perception

        perception_params = resolve_perception().to_dict()
    n_before = rb.n_episodes
    quota = split_quota(args.n, args.exemplars)
    max_attempts = args.max_attempts or max(2 * max(quota.values()) + 10, 1)
    start = continue_seeds(rb, args.exemplars, args.seed)
    try:  # every seed this run may attempt stays in the demo set
        check_seeds("demo", [v for s in start.values() for v in (s, s + max_attempts - 1)], "--seed")
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    plan = DemoPlan(quota, start, max_attempts)
    spec = WorkerSpec(agent=AgentSpec("scripted", style=args.style, expert_kwargs=args.expert_kwargs),
                      cell_cfg=cell_config(args), cell_factory=args.cell_factory)
    failures: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    t0 = time.perf_counter()
    n_steps_added = 0
    bar = None
    if not args.no_progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=args.n, desc="demos", unit="demo", dynamic_ncols=True)
    window = max(2 * args.workers, 1)
    interrupted = False

    def discarded(task, rec):
        failures[task.exemplar][rec.get("failure_reason") or "unknown"] += 1

    def progress(task, verdict):
        if bar is not None:
            bar.set_postfix(attempts=sum(plan.attempts.values()),
                            failed=sum(sum(c.values()) for c in failures.values()))

    def write(task, res, attempts):
        rec = res["record"]
        steps = store_dtypes(res["steps"])
        meta = dict(
            exemplar=task.exemplar, seed=int(task.seed), success=True,
            attempts=int(attempts), last_attempted_seed=int(task.seed),
            start_time=rec.get("start_time") or _dt.datetime.now(
                _dt.timezone.utc).isoformat(timespec="seconds"),
            source="sim_scripted_expert", expert_style=args.style or "expert", cell_version=CELL_VERSION,
            randomization=args.randomization or "default",
            perception=perception, **({"perception_params": perception_params} if perception_params else {}),
            n_pick_steps=int(rec.get("n_pick_steps") or len(steps["action"])),
            pick_time_s=rec.get("pick_time_s"), total_time_s=rec.get("total_time_s"),
            cameras=list(args.cameras), image_size=args.image_size,
            **({"cell_overrides": args.cell_overrides} if args.cell_overrides else {}),
            **({"expert_kwargs": args.expert_kwargs} if args.expert_kwargs else {}))
        rb.add_episode(steps, meta)
        if bar is not None:
            bar.update(1)
        return len(steps["action"])

    collector = DemoCollector(plan, window, discarded, progress)
    try:
        with EpisodePool(spec, args.workers if args.workers > 1 else 0) as pool:
            for item in collector.run(pool):
                n_steps_added += write(*item)
    except KeyboardInterrupt:
        interrupted = True
        # demos already kept for later exemplars are written too; reopening drops whatever an
        # append cut short by the interrupt left unpublished
        rb = ReplayBuffer.create_from_path(out, mode="a")
        for item in collector.leftover():
            n_steps_added += write(*item)
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    n_added = rb.n_episodes - n_before
    print(f"\n{'interrupted: ' if interrupted else ''}wrote {n_added} demos "
          f"({n_steps_added} steps) to {out} (now {rb.n_episodes} episodes, {rb.n_steps} steps)")
    print(f"{'exemplar':10s} {'kept':>5s} {'attempted':>9s}  failure reasons of the discarded")
    for ex in args.exemplars:
        reasons = ", ".join(f"{r} {c}" for r, c in sorted(failures[ex].items())) or "-"
        print(f"{ex:10s} {plan.kept[ex]:5d} {plan.attempts[ex]:9d}  {reasons}")
    total_att = sum(plan.attempts.values())
    print(f"{'total':10s} {sum(plan.kept.values()):5d} {total_att:9d}")
    rate = n_added / (wall / 60.0) if wall > 0 else float("nan")
    print(f"wall time {wall:.1f} s, {rate:.1f} demos/min, {total_att / (wall / 60.0):.1f} "
          f"episodes/min, {args.workers} worker(s), cameras {args.cameras or 'none'} at "
          f"{args.image_size}x{args.image_size}")
    short = [ex for ex in args.exemplars if plan.kept[ex] < plan.quota[ex]]
    if interrupted:
        return 130
    if short:
        print(f"warning: gave up on {short} after {max_attempts} attempts each "
              "(--max-attempts)", file=sys.stderr)
        return 1
    return 0


def cli() -> None:
    """``python -m diffusion_policy.scripts.generate_sim_demos`` / ``chicgrasp-generate-demos``."""
    sys.exit(main())


if __name__ == "__main__":
    cli()

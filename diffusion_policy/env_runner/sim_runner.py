"""Seeded episodes in the simulated cell, in parallel processes: in-training rollouts and eval_sim.

One code path for both: ``SimRunner.run(policy)`` returns scalar metrics for the training log
(``metrics_from_rows``) and ``SimRunner.evaluate(agent)`` the per-episode records the report
module turns into Table I. It never writes demonstrations.

The parts live beside it: ``specs`` (what to run: ``AgentSpec``, ``EpisodeTask``, ``WorkerSpec``,
``build_agent`` and the checks made before any worker starts), ``episode_pool`` (the workers,
each owning one cell and one hybrid controller, and the pool that returns their results in task
order, so a given seed gives the same records whatever the number of workers), ``video`` (the
episodes' MP4s) and ``signals``. Their public names are re-exported here, where the scripts and
the Hydra configs (``_target_: diffusion_policy.env_runner.sim_runner.SimRunner``) find them.
Importing this module stays cheap (no torch, no simulator): scripts import it before workers
start.
"""
from __future__ import annotations

import collections
import copy
import math
import os
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from diffusion_policy.common.preload import preload_torch_extensions
from diffusion_policy.env.sim_protocol import check_seeds, first_seed
from diffusion_policy.env_runner.episode_pool import EpisodePool, EpisodeWorker, StepRecorder
# worker entry points under their old module too: a pool started by a process that imported
# sim_runner before the split pickles them by this name (a long training run across an update)
from diffusion_policy.env_runner.episode_pool import _init_worker, _run_task  # noqa: F401
from diffusion_policy.env_runner.signals import sigint_deferred as _sigint_deferred
from diffusion_policy.env_runner.specs import (DEFAULT_CELL_FACTORY, DEFAULT_EXEMPLARS, AgentSpec,
                                               EpisodeTask, WorkerSpec, _check_style, _plain,
                                               build_agent, cameras_for, check_policy_overrides,
                                               checkpoint_task_info, expert_styles, import_object,
                                               validate_exemplars)
from diffusion_policy.env_runner.video import episode_video_name, exemplar_slug, write_mp4

__all__ = [
    # specs
    "DEFAULT_CELL_FACTORY", "DEFAULT_EXEMPLARS", "AgentSpec", "EpisodeTask", "WorkerSpec",
    "build_agent", "cameras_for", "check_policy_overrides", "checkpoint_task_info",
    "expert_styles", "import_object", "validate_exemplars",
    # episode_pool, video
    "EpisodePool", "EpisodeWorker", "StepRecorder", "write_mp4",
    # this module
    "DEFAULT_SEED_SET", "DEFAULT_EVAL_SEED", "SimRunner", "episode_row", "jaw_timeline",
    "metrics_from_rows",
]

DEFAULT_SEED_SET = "dev"  # in-training rollouts and tuning; reported figures use "test" (eval_sim)
DEFAULT_EVAL_SEED = first_seed(DEFAULT_SEED_SET)


# ----------------------------------------------------------------------------------------------
# The runner
# ----------------------------------------------------------------------------------------------

def _progress(iterable, total: int, desc: str, enabled: bool):
    if not enabled:
        return iterable
    from tqdm.auto import tqdm

    return tqdm(iterable, total=total, desc=desc, unit="ep", dynamic_ncols=True)


def episode_row(record: Mapping[str, Any], method: str) -> dict:
    """The flat per-episode row of the report (Table I fields first). With both legs clamped, the
    simulated cell's ``pads_above_hock_mm``: how far above its hock's centre the pads closed on
    the worse-held leg (docs/grip_physics.md)."""
    from diffusion_policy.env.sim.judge import worse_pads_above_hock_mm

    worse = worse_pads_above_hock_mm((record.get("info") or {}).get("pads_above_hock_m"))
    return dict(
        method=method, exemplar=record["exemplar"], episode=int(record["index"]),
        seed=int(record["seed"]), success=bool(record.get("success")),
        failure_reason=record.get("failure_reason"),
        time_s=float(record.get("total_time_s", float("nan"))),
        pick_time_s=float(record.get("pick_time_s", float("nan"))),
        n_pick_steps=int(record.get("n_pick_steps", 0) or 0),
        wall_time_s=float(record.get("wall_time_s", float("nan"))),
        **({"video": str(record["video"])} if record.get("video") else {}),
        **({"pads_above_hock_mm": round(worse, 1)} if worse is not None else {}),
    )


def jaw_timeline(record: Mapping[str, Any], label: str) -> dict | None:
    """Commanded/applied jaw timelines of one episode record, in the report's plotting form."""
    cmd = record.get("commanded_jaws")
    app = record.get("applied_jaws")
    if cmd is None or app is None:
        return None

    def split(tl):
        arr = np.asarray(tl, float).reshape(-1, 3)  # rows of [t_s, g_L, g_R]
        return arr[:, 0], arr[:, 1:]

    ct, c = split(cmd)
    at, a = split(app)
    grasp_t = record.get("pick_time_s") if record.get("stable_grasp", True) else None
    return dict(label=label, commanded_t=ct, commanded=c, applied_t=at, applied=a, grasp_t=grasp_t)


class SimRunner:
    """N seeded episodes per exemplar of a policy in the simulated cell, in parallel processes.

    Plain arguments, so Hydra can instantiate it from ``task.env_runner``:
    ``cell``: the sim-cell config (cameras, image size, n_obs_steps, ... as ``make_sim_cell``
    takes it; the cameras default to the policy's RGB keys); ``exemplars``;
    ``n_episodes_per_exemplar``; ``seed_set`` (``dev`` or ``test``, see ``env.sim_protocol``:
    every episode's seed must lie in it) and ``seed`` (episode ``i`` of every exemplar uses
    ``seed + i``; default: the set's first seed);
    ``n_workers`` (0/1 = in process, the cell then persists across ``run`` calls);
    ``n_videos`` (episodes per exemplar saved as MP4 under ``output_dir``, from
    ``video_camera``: any cell camera, default ``frontview``); ``controller``:
    HybridController options; ``inference``: how a loaded (or worker-copied) policy runs its
    inference (``diffusion_policy.accel``: auto | plain | float32 | bfloat16 | float16);
    ``shape_meta``/``n_obs_steps``: the policy's (for the obs
    conversion) when it does not carry them.
    """

    def __init__(self, cell: Mapping[str, Any] | None = None,
                 exemplars: Sequence[str] = DEFAULT_EXEMPLARS, n_episodes_per_exemplar: int = 10,
                 seed: int | None = None, n_workers: int = 1, n_videos: int = 0,
                 output_dir: str | None = None, shape_meta: Mapping | None = None,
                 n_obs_steps: int | None = None, controller: Mapping[str, Any] | None = None,
                 cell_factory: str = DEFAULT_CELL_FACTORY, device: str = "cpu",
                 video_fps: float | None = None, video_camera: str | None = None,
                 video_every: int = 2,
                 n_timelines: int = 2, progress: bool = True,
                 method_name: str | None = None, inference: str = "auto",
                 seed_set: str = DEFAULT_SEED_SET):
        self.cell_cfg = dict(_plain(cell) or {})
        self.exemplars = [str(e) for e in (exemplars or DEFAULT_EXEMPLARS)]
        if not self.exemplars:
            raise ValueError("SimRunner needs at least one exemplar (e.g. chi_1)")
        if int(n_episodes_per_exemplar) < 1:
            raise ValueError(f"n_episodes_per_exemplar must be >= 1, got {n_episodes_per_exemplar}")
        self.n_episodes = int(n_episodes_per_exemplar)
        if seed_set == "demo":
            raise ValueError("SimRunner seed_set='demo': demonstration seeds are for generate_sim_demos; "
                             "evaluate on 'dev' (tuning) or 'test' (reported figures)")
        self.seed_set = str(seed_set)
        self.seed = first_seed(self.seed_set) if seed is None else int(seed)
        check_seeds(self.seed_set, (self.seed, self.seed + self.n_episodes - 1), "SimRunner seed")
        self.n_workers = int(n_workers)
        self.n_videos = int(n_videos)
        self.output_dir = Path(output_dir) if output_dir else None
        self.shape_meta = _plain(shape_meta) if shape_meta else None
        self.n_obs_steps = n_obs_steps
        self.controller_cfg = dict(_plain(controller) or {})
        self.controller_cfg.setdefault("video_every", int(video_every))  # 5 fps at 10 Hz
        self.cell_factory = cell_factory
        self.device = str(device)
        self.video_fps = video_fps
        self.video_camera = video_camera
        self.n_timelines = int(n_timelines)
        self.progress = bool(progress)
        self.method_name = method_name
        from diffusion_policy.accel import check_inference_mode

        self.inference = check_inference_mode(inference)
        self._n_runs = 0
        self._local: tuple[Any, EpisodeWorker] | None = None  # (cell config key, worker)

    # -------------------------------------------------------------- tasks
    def tasks(self, video_dir: Path | None = None) -> list[EpisodeTask]:
        out = []
        slugs = [exemplar_slug(ex) for ex in self.exemplars]
        for e, ex in enumerate(self.exemplars):
            for i in range(self.n_episodes):
                video = None
                if video_dir is not None and i < self.n_videos:
                    name = episode_video_name(ex, i, self.seed + i)
                    if slugs.count(slugs[e]) > 1:  # two YAML files with one stem: keep both
                        name = f"{slugs[e]}_{e}" + name[len(slugs[e]):]
                    video = str(video_dir / name)
                out.append(EpisodeTask(index=i, exemplar=ex, seed=self.seed + i,
                                       video_path=video))
        return out

    def cell_config_for(self, agent: AgentSpec) -> dict:
        cfg = dict(self.cell_cfg)
        cams = cameras_for(agent.shape_meta)
        if cams is not None and "cameras" not in cfg:
            cfg["cameras"] = cams
            shapes = {tuple(agent.shape_meta["obs"][c]["shape"]) for c in cams}
            if len(shapes) == 1 and "image_hw" not in cfg:
                c, h, w = next(iter(shapes))
                cfg["image_hw"] = [int(h), int(w)]
        if agent.n_obs_steps is not None and "n_obs_steps" not in cfg:
            cfg["n_obs_steps"] = int(agent.n_obs_steps)
        return cfg

    def agent_spec(self, policy, policy_overrides: Mapping[str, Any] | None = None) -> AgentSpec:
        """AgentSpec for a Policy object, an AgentSpec, a checkpoint path or ``"scripted[:style]"``.

        ``policy_overrides`` (checkpoints only): saved policy config keys to replace at load,
        checked here against the checkpoint so a typo fails before any worker starts."""
        if isinstance(policy, AgentSpec):
            spec = copy.copy(policy)
        elif isinstance(policy, (str, os.PathLike)):
            s = str(policy)
            if s == "scripted" or s.startswith("scripted:"):
                spec = AgentSpec("scripted", style=s.partition(":")[2] or None)
                _check_style(spec.style)
            else:
                if not Path(s).exists():
                    raise FileNotFoundError(f"checkpoint {s} does not exist; pass a checkpoint "
                                            "file written by train.py or --policy scripted")
                spec = AgentSpec("checkpoint", path=s, device=self.device,
                                 policy_overrides=dict(policy_overrides or {}), inference=self.inference)
                if policy_overrides:
                    check_policy_overrides(s, policy_overrides)
        else:
            spec = AgentSpec("policy", policy=policy, device=None, inference=self.inference)
        if policy_overrides and spec.kind != "checkpoint":
            raise ValueError("policy overrides apply to checkpoints only (they are keys of the "
                             "saved policy config)")
        if spec.kind == "checkpoint" and (spec.shape_meta is None or spec.n_obs_steps is None):
            info = checkpoint_task_info(spec.path)
            spec.shape_meta = spec.shape_meta or self.shape_meta or info["shape_meta"]
            spec.n_obs_steps = spec.n_obs_steps or self.n_obs_steps or info["n_obs_steps"]
        if spec.kind == "policy":
            spec.shape_meta = spec.shape_meta or self.shape_meta or _plain(
                getattr(spec.policy, "shape_meta", None))
            if spec.n_obs_steps is None:
                spec.n_obs_steps = self.n_obs_steps or getattr(spec.policy, "n_obs_steps", None)
        return spec

    def _worker_spec(self, agent: AgentSpec, for_processes: bool) -> WorkerSpec:
        if for_processes and agent.kind == "policy":
            # ship a CPU copy; the caller's policy (maybe on CUDA, mid-training) stays untouched
            agent = copy.copy(agent)
            agent.policy = copy.deepcopy(agent.policy).to("cpu")
            agent.device = "cpu"
            agent.copied = True
        return WorkerSpec(agent=agent, cell_cfg=self.cell_config_for(agent),
                          cell_factory=self.cell_factory, controller_cfg=self.controller_cfg,
                          video_fps=self.video_fps, video_camera=self.video_camera)

    def _pool(self, agent: AgentSpec) -> EpisodePool:
        if self.n_workers > 1:
            return EpisodePool(self._worker_spec(agent, True), self.n_workers)
        spec = self._worker_spec(agent, False)
        key = (self.cell_factory, repr(sorted(spec.cell_cfg.items())),
               repr(sorted(self.controller_cfg.items())))
        if self._local is None or self._local[0] != key:
            self._local = (key, EpisodeWorker(spec))
        else:  # same cell, new agent (the policy of this training epoch)
            self._local[1].spec = spec
            self._local[1].agent = build_agent(agent, self._local[1].cell)
        return EpisodePool(spec, 0, reuse_worker=self._local[1])

    # -------------------------------------------------------------- running
    def evaluate(self, policy, video_dir: str | os.PathLike | None = None,
                 method: str | None = None, on_record: Callable[[dict], None] | None = None,
                 stop_on_interrupt: bool = False) -> dict:
        """Run every task; returns ``rows`` (report rows), ``records`` (full episode dicts),
        ``timelines``, ``videos``, ``method``, ``wall_time_s``, ``interrupted``.

        ``on_record(record)`` sees each episode as it completes, in task order (eval_sim logs it
        at once). With ``stop_on_interrupt``, Ctrl-C stops the workers and returns what was done.
        """
        agent = self.agent_spec(policy)
        if agent.kind in ("checkpoint", "policy"):
            preload_torch_extensions()  # before this process's first EGL context (EpisodeWorker)
        validate_exemplars(self.exemplars, self.cell_factory, self.cell_config_for(agent))
        method = method or self.method_name or agent.method_name
        vdir = Path(video_dir) if video_dir is not None else (
            self.output_dir / "videos" if self.output_dir and self.n_videos > 0 else None)
        tasks = self.tasks(vdir if self.n_videos > 0 else None)
        t0 = time.perf_counter()
        records, videos = [], []
        interrupted = False
        try:
            with self._pool(agent) as pool:
                it = _progress(pool.imap(tasks), len(tasks), f"eval {method}", self.progress)
                n_ok = 0
                for out in it:
                    record = out["record"]
                    record["method"] = method
                    if out.get("video_path"):  # the MP4 beside the report (episodes.jsonl too):
                        # relative to the folder holding video_dir
                        record["video"] = os.path.relpath(out["video_path"], vdir.parent)
                    with _sigint_deferred():  # reported and logged episodes stay the same set
                        records.append(record)
                        if on_record is not None:
                            on_record(record)
                    n_ok += bool(record.get("success"))
                    if out.get("video_path"):
                        videos.append(out["video_path"])
                    if hasattr(it, "set_postfix"):
                        it.set_postfix(success=f"{n_ok}/{len(records)}")
        except KeyboardInterrupt:
            if not stop_on_interrupt:
                raise
            interrupted = True
        wall = time.perf_counter() - t0
        rows = [episode_row(r, method) for r in records]
        timelines = []
        from diffusion_policy.common.eval_report import exemplar_labels

        labels = exemplar_labels(self.exemplars)
        for ex in self.exemplars:
            for r in [r for r in records if r["exemplar"] == ex][: self.n_timelines]:
                tl = jaw_timeline(r, f"{labels[ex]} seed {r['seed']}")
                if tl is not None:
                    timelines.append(tl)
        return dict(method=method, rows=rows, records=records, timelines=timelines,
                    videos=videos, wall_time_s=wall, interrupted=interrupted)

    def run(self, policy) -> dict:
        """Training-log metrics named after the seed set they ran on (``dev/success_rate`` for
        the default ``dev`` set): per-exemplar success, mean pick time, failure counts, a video
        path (when ``n_videos`` > 0)."""
        run_dir = None
        if self.output_dir is not None:
            run_dir = self.output_dir / f"run_{self._n_runs:04d}"
        self._n_runs += 1
        res = self.evaluate(policy, video_dir=(run_dir / "videos") if run_dir else None)
        return metrics_from_rows(res["rows"], res["videos"], res["wall_time_s"], self.seed_set)


def metrics_from_rows(rows: Sequence[Mapping[str, Any]], videos: Sequence[str] = (),
                      wall_time_s: float | None = None, seed_set: str = DEFAULT_SEED_SET) -> dict:
    """Flat scalar metrics for the training log, prefixed with the seed set the episodes ran on
    (``dev/success_rate``, ``dev/failures/<reason>``, ...), so a log or a checkpoint's name never
    passes a dev-seed figure off as a test-seed one."""
    out: dict[str, Any] = {}
    k = f"{seed_set}/"
    n = len(rows)
    out[k + "success_rate"] = sum(r["success"] for r in rows) / n if n else float("nan")
    out[k + "n_episodes"] = n
    for ex in dict.fromkeys(r["exemplar"] for r in rows):
        ex_rows = [r for r in rows if r["exemplar"] == ex]
        out[k + f"success_rate/{ex}"] = sum(r["success"] for r in ex_rows) / len(ex_rows)
    picks = [r["pick_time_s"] for r in rows if r["success"] and math.isfinite(r["pick_time_s"])]
    out[k + "mean_pick_time_s"] = float(np.mean(picks)) if picks else float("nan")
    times = [r["time_s"] for r in rows if math.isfinite(r["time_s"])]
    out[k + "mean_episode_time_s"] = float(np.mean(times)) if times else float("nan")
    for reason, count in collections.Counter(r["failure_reason"] for r in rows
                                             if not r["success"]).items():
        out[k + f"failures/{reason}"] = count
    if videos:
        out[k + "video"] = str(videos[0])
    if wall_time_s is not None:
        out[k + "wall_time_s"] = float(wall_time_s)
    return out

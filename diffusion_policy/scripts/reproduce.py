"""The paper's experiment from pixels, end to end, in one resumable command (``make reproduce``).

    python -m diffusion_policy.scripts.reproduce                  # CPU size, into data/reproduce/cpu
    python -m diffusion_policy.scripts.reproduce --profile paper --workers 14 --device cuda \\
        --train-wall-s 300                                       # one GPU machine, paper size

Stages, each a subprocess of the project's own CLIs (their commands are logged):

1. ``demos``: camera demonstrations on the ``demo`` seeds (``generate_sim_demos``);
2. ``train/<method>``: the image diffusion policy, IBC and LSTM-GMM on the same store
   (``train.py`` with ``+profile=<profile>_<method>``; dev-seed rollouts pick the checkpoint);
3. ``eval/<method>``: ``eval_sim.py`` on the ``test`` seeds for chi_1..3 and the held-out birds;
4. ``table``: one Table I with every method on chi_1..3 (``table/table_i.md``) and one on the
   held-out birds (``table_heldout/``), Fig. 9, the failure-reason mix, and ``reproduce.json``
   (commands, commit, cell version, machine, each stage's wall time).

Every stage skips what is already done (a store with enough demos, a training run with its
``summary.json``, an evaluation with its ``results.json``); an interrupted training run
continues from its ``latest.ckpt``. Re-running the command continues the experiment.
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path
from typing import Sequence

METHODS = ("diffusion_unet", "ibc_dfo", "lstm_gmm")
PROFILES = {  # name -> (train profile prefix or None for the paper's config, camera size)
    "cpu": ("cpu", 64),
    "paper": (None, 96),
}
MAIN_EXEMPLARS = ("chi_1", "chi_2", "chi_3")
HELDOUT_EXEMPLARS = ("heldout_1", "heldout_2")


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m diffusion_policy.scripts.reproduce",
        description="Demos -> image diffusion policy, IBC and LSTM-GMM -> Table I on the test "
                    "seeds, in one run folder; re-running skips the stages already done.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--profile", choices=sorted(PROFILES), default="cpu",
                   help="cpu: the config/profile/cpu_<method>.yaml sizes (2 CPU cores); paper: "
                        "the paper's sizes (three 96x96 cameras, ResNet-18, U-Net [256,512,1024])")
    p.add_argument("-o", "--output", type=Path, default=None,
                   help="run folder (default data/reproduce/<profile>)")
    p.add_argument("--methods", default=",".join(METHODS),
                   help=f"comma-separated, from {', '.join(METHODS)}")
    p.add_argument("--demos", type=Path, default=None,
                   help="demonstration store (default <output>/demos.zarr; made when missing)")
    p.add_argument("--n-demos", type=int, default=50, help="demonstrations (the paper: 50)")
    p.add_argument("--preset", default=None, metavar="NAME",
                   help="the demos' sim preset (generate_sim_demos --preset; config/sim_preset/): "
                        "v2 makes them on cell v2's settings, as the README's Table I figures were; "
                        "the cell the policies are evaluated on follows from the demos")
    p.add_argument("--n-eval", type=int, default=50, help="test-seed episodes per exemplar")
    p.add_argument("--n-eval-heldout", type=int, default=25,
                   help="test-seed episodes per held-out bird (at most --n-eval)")
    p.add_argument("--max-pick-time", type=float, default=15.0, metavar="S",
                   help="pick-phase budget before 'timeout', the same for every method: three "
                        "times the demos' ~5 s picks (a policy that never grasps costs "
                        "evaluation time, not information)")
    p.add_argument("--heldout", default=",".join(HELDOUT_EXEMPLARS),
                   help="held-out birds evaluated besides chi_1..3 ('' for none)")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                   help="processes for demo generation and evaluation")
    p.add_argument("--device", default=None, help="training/evaluation device (default: auto)")
    p.add_argument("--train-wall-s", type=float, default=None,
                   help="leave each training run after the epoch that passes this wall time "
                        "(training.max_wall_s); the learning-rate schedule still spans num_epochs")
    p.add_argument("--image-size", type=int, default=None,
                   help="square camera size of the demos (default: the profile's, 64 cpu / 96 "
                        "paper); the training overrides must then match (task.image_shape)")
    p.add_argument("--set-train", action="append", default=[], metavar="[METHOD:]OVERRIDE",
                   help="Hydra override added to the training runs (repeatable), e.g. "
                        "training.num_epochs=10; prefixed with a method (ibc_dfo:policy."
                        "hidden_dim=128) it reaches that method's run only")
    p.add_argument("--video", type=int, default=1, help="MP4s per exemplar in each evaluation")
    p.add_argument("--stages", default="demos,train,eval,table",
                   help="comma-separated subset of demos,train,eval,table")
    p.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")
    args = p.parse_args(argv)
    args.methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = sorted(set(args.methods) - set(METHODS))
    if unknown or not args.methods:
        p.error(f"--methods: unknown {unknown or 'empty'}; choose from {', '.join(METHODS)}")
    args.heldout = [h.strip() for h in args.heldout.split(",") if h.strip()]
    for item in args.set_train:
        target, sep, _ = item.partition(":")
        if sep and "=" not in target and target not in METHODS:
            p.error(f"--set-train {item!r}: {target!r} is not a method; use one of "
                    f"{', '.join(METHODS)} or no prefix")
    args.stages = [s.strip() for s in args.stages.split(",") if s.strip()]
    bad = sorted(set(args.stages) - {"demos", "train", "eval", "table"})
    if bad:
        p.error(f"--stages: unknown {bad}; use demos,train,eval,table")
    if args.n_demos < 1 or args.n_eval < 1:
        p.error("--n-demos and --n-eval must be at least 1")
    args.output = args.output or Path("data/reproduce") / args.profile
    args.demos = args.demos or args.output / "demos.zarr"
    return args


class Experiment:
    """The run folder: stage commands, what is done, and ``reproduce.json`` (written atomically)."""

    def __init__(self, args: argparse.Namespace):
        self.args = args
        self.out: Path = args.output
        self.prefix, self.image_size = PROFILES[args.profile]
        self.image_size = args.image_size or self.image_size
        self.record_path = self.out / "reproduce.json"
        self.record = {"stages": {}}
        self.touched: set[str] = set()  # stages this call ran (the only ones it writes)
        if self.record_path.exists():
            self.record = json.loads(self.record_path.read_text())
            self.record.setdefault("stages", {})

    # ---------------------------------------------------------------- paths and commands
    def train_dir(self, method: str) -> Path:
        return self.out / "train" / method

    def eval_dir(self, method: str, heldout: bool = False) -> Path:
        return self.out / "eval" / (f"{method}_heldout" if heldout else method)

    def demos_cmd(self, n: int) -> list[str]:
        return [sys.executable, "-m", "diffusion_policy.scripts.generate_sim_demos", "--n", str(n),
                "--image-size", str(self.image_size), "--workers", str(self.args.workers),
                "--cameras", "eye_in_hand_rgb,left_rgb,right_rgb", "-o", str(self.args.demos),
                *(["--preset", self.args.preset] if self.args.preset else [])]

    def train_cmd(self, method: str) -> list[str]:
        a = self.args
        cmd = [sys.executable, "-m", "diffusion_policy.scripts.train",
               f"--config-name=train_{method}_image", f"task.dataset_path={a.demos}",
               f"hydra.run.dir={self.train_dir(method)}", "training.resume=true"]
        if self.prefix:
            cmd.append(f"+profile={self.prefix}_{method}")
        else:
            cmd.append(f"task.image_shape=[3,{self.image_size},{self.image_size}]")
        if a.device:
            cmd.append(f"training.device={a.device}")
        if a.train_wall_s:
            cmd.append(f"training.max_wall_s={a.train_wall_s:g}")
        for item in a.set_train:
            target, sep, override = item.partition(":")
            if not sep or "=" in target:  # no method prefix (a value may hold a colon)
                cmd.append(item)
            elif target == method:
                cmd.append(override)
        return cmd

    def checkpoint(self, method: str) -> Path:
        """The dev-seed rollouts' best checkpoint when the run kept one, else the latest."""
        summary = self.train_dir(method) / "summary.json"
        if summary.exists():
            best = json.loads(summary.read_text()).get("best_checkpoint")
            if best and (self.train_dir(method) / best).exists():  # relative to the run folder
                return self.train_dir(method) / best
        return self.train_dir(method) / "checkpoints" / "latest.ckpt"

    def eval_cmd(self, method: str, heldout: bool) -> list[str]:
        a = self.args
        birds = a.heldout if heldout else list(MAIN_EXEMPLARS)
        n = min(a.n_eval_heldout, a.n_eval) if heldout else a.n_eval
        cmd = [sys.executable, "-m", "diffusion_policy.scripts.eval_sim",
               "--checkpoint", str(self.checkpoint(method)), "--seeds", "test", "--n", str(n),
               "--exemplars", ",".join(birds), "--workers", str(a.workers),
               "--name", f"{method}_image_{a.profile}", "--video", str(a.video),
               "--max-pick-time", f"{a.max_pick_time:g}",
               "-o", str(self.eval_dir(method, heldout)), "--no-progress"]
        if a.device:
            cmd += ["--device", a.device]
        return cmd

    # ---------------------------------------------------------------- running
    def save(self) -> None:
        """Merge this call's stages into the file on disk and write it atomically, under a lock:
        two calls may run side by side (e.g. ``--methods ibc_dfo`` and ``--methods lstm_gmm``)."""
        import fcntl

        from diffusion_policy.common.eval_report import atomic_write_json

        with open(self.out / ".reproduce.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            on_disk = (json.loads(self.record_path.read_text()) if self.record_path.exists()
                       else {"stages": {}})
            stages = {**on_disk.get("stages", {}),
                      **{k: v for k, v in self.record["stages"].items() if k in self.touched}}
            self.record = {**on_disk, **self.record, "stages": stages}
            atomic_write_json(self.record_path, self.record)

    def run(self, name: str, cmd: list[str]) -> None:
        """One stage's command, its output teed into ``logs/<name>.log``; its wall time recorded."""
        log = self.out / "logs" / f"{name.replace('/', '_')}.log"
        print(f"[{name}] {shlex.join(cmd)}\n[{name}] log: {log}", flush=True)
        if self.args.dry_run:
            return
        log.parent.mkdir(parents=True, exist_ok=True)
        t0 = time.monotonic()
        with open(log, "ab") as f:
            f.write(f"$ {shlex.join(cmd)}\n".encode())
            f.flush()
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                    env={**os.environ, "WANDB_MODE":
                                         os.environ.get("WANDB_MODE", "offline")})
            for raw in proc.stdout:  # bytes: a text pipe would turn tqdm's \r into new lines
                f.write(raw)
                f.flush()
                shown = raw.rsplit(b"\r", 1)[-1]  # tqdm redraws stay in the log; its summary line
                if shown.strip():                # after the last \r and every other line show
                    sys.stdout.write(f"[{name}] {shown.decode(errors='replace')}")
                    sys.stdout.flush()
            rc = proc.wait()
        wall = time.monotonic() - t0
        stage = self.record["stages"].setdefault(name, {"runs": []})
        self.touched.add(name)
        stage["command"] = shlex.join(cmd)
        stage["runs"].append({"wall_s": round(wall, 1), "exit": rc,
                              "ended": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
        stage["wall_s_total"] = round(sum(r["wall_s"] for r in stage["runs"]), 1)
        self.save()
        if rc != 0:
            raise SystemExit(f"error: stage {name} failed (exit {rc}); see {log}, then re-run "
                             "this command to continue")
        print(f"[{name}] done in {wall / 60:.1f} min", flush=True)

    def skip(self, name: str, why: str) -> None:
        print(f"[{name}] skipped: {why}", flush=True)

    def stage_demos(self) -> None:
        from diffusion_policy.common.replay_buffer import ReplayBuffer

        have = (ReplayBuffer.create_from_path(str(self.args.demos), mode="r").n_episodes
                if self.args.demos.exists() else 0)
        if have >= self.args.n_demos:
            return self.skip("demos", f"{self.args.demos} holds {have} demos")
        self.run("demos", self.demos_cmd(self.args.n_demos - have))

    def stage_train(self, method: str) -> None:
        name = f"train/{method}"
        if (self.train_dir(method) / "summary.json").exists():
            return self.skip(name, f"{self.train_dir(method) / 'summary.json'} exists")
        self.run(name, self.train_cmd(method))

    def stage_eval(self, method: str) -> None:
        for heldout in ([False, True] if self.args.heldout else [False]):
            name = f"eval/{method}" + ("_heldout" if heldout else "")
            if (self.eval_dir(method, heldout) / "results.json").exists():
                self.skip(name, f"{self.eval_dir(method, heldout) / 'results.json'} exists")
                continue
            self.run(name, self.eval_cmd(method, heldout))

    def stage_table(self) -> None:
        """Table I on chi_1..3 (``table/``, the paper's layout) and on the held-out birds
        (``table_heldout/``), every method a block of rows, from the evaluations done so far."""
        from diffusion_policy.common import eval_report
        from diffusion_policy.env.sim_protocol import CELL_VERSION
        from diffusion_policy.accel.isa import cpu_summary
        from diffusion_policy.scripts.eval_sim import source_commit

        if self.args.dry_run:
            return
        written = {}
        for heldout, folder in ((False, "table"), (True, "table_heldout")):
            rows, sources = [], []
            for method in self.args.methods:
                res = self.eval_dir(method, heldout) / "results.json"
                if res.exists():
                    rows += json.loads(res.read_text())["episodes"]
                    sources.append(str(res))
            if not rows:
                continue
            meta = {"profile": self.args.profile, "cell_version": CELL_VERSION, "seed_set": "test",
                    "birds": "held-out" if heldout else "chi_1..3", "sources": sources,
                    "commit": source_commit(), "machine": cpu_summary()}
            paths = eval_report.write_report(rows, self.out / folder, metadata=meta)
            written[folder] = str(paths["table_i_md"])
            print(Path(paths["table_i_txt"]).read_text())
            print(Path(paths["failure_reasons_txt"]).read_text(), end="")
            print(f"Table I and Fig. 9: {paths['table_i_md']}, {paths['success_failure_png']}")
        if not written:
            return self.skip("table", "no evaluation has finished yet")
        self.record.update(profile=self.args.profile, cell_version=CELL_VERSION,
                           machine=cpu_summary(), tables=written)
        self.save()

    def main(self) -> int:
        from diffusion_policy.scripts.eval_sim import source_commit

        a = self.args
        self.out.mkdir(parents=True, exist_ok=True)
        if not a.dry_run:
            self.record.setdefault("commit_at_start", source_commit())
            self.save()
        t0 = time.monotonic()
        if "demos" in a.stages:
            self.stage_demos()
        for method in a.methods:
            if "train" in a.stages:
                self.stage_train(method)
            if "eval" in a.stages:
                self.stage_eval(method)
        if "table" in a.stages:
            self.stage_table()
        print(f"reproduce: {self.out} ({(time.monotonic() - t0) / 60:.1f} min this call; "
              f"per stage: {self.record_path})")
        return 0


def main(argv: Sequence[str] | None = None) -> int:
    return Experiment(parse_args(argv)).main()


def cli() -> None:
    sys.exit(main())


if __name__ == "__main__":
    cli()

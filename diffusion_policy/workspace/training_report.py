"""A training run at a glance: ``summary.png`` (losses, action error, rollout success per epoch)
from the run's ``logs.jsonl``, and ``report.html`` (that figure, the run's summary and one row per
in-training rollout with its video, linked by relative path); written by the workspace at the end
of every run, rebuilt with ``python -m diffusion_policy.workspace.training_report RUN_DIR``.
"""
from __future__ import annotations

import argparse
import collections
import json
import sys
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import yaml

from diffusion_policy.common.eval_report import (_HTML_CSS, _atomic_savefig, _esc, _img, _pyplot,
                                                 atomic_write_text, read_jsonl)
from diffusion_policy.env.sim_protocol import SEED_SETS

# In-training rollouts log their metrics under the seed set they ran on (``dev/success_rate``;
# never ``demo``, which SimRunner refuses); logs written before that named them ``test/...``
# although they ran on the dev seeds.
ROLLOUT_SEED_SETS = tuple(s for s in SEED_SETS if s != "demo")


def rollout_seed_set(record: Mapping) -> str | None:
    """The seed set an epoch record's rollout metrics are named after, or None (no rollout)."""
    for s in ROLLOUT_SEED_SETS:
        if isinstance(record.get(f"{s}/success_rate"), (int, float)):
            return s
    return None


def rollout_seeds(run_dir: str | Path, rows: Sequence[Mapping]) -> str:
    """The seed set a run's rollouts ran on: its Hydra config's ``task.env_runner.seed_set`` when
    the run folder holds one (right for old logs too, whose keys said ``test/`` whatever the set),
    else the seed set its metrics are named after."""
    cfg = Path(run_dir) / ".hydra" / "config.yaml"
    if cfg.is_file():
        try:
            seed_set = ((yaml.safe_load(cfg.read_text()) or {}).get("task") or {}) \
                .get("env_runner", {}).get("seed_set")
        except (yaml.YAMLError, AttributeError):
            seed_set = None
        if seed_set:
            return str(seed_set)
    sets = sorted({r["seed_set"] for r in rows})
    return ", ".join(sets) if sets else "dev"


def read_training_log(run_dir: str | Path) -> tuple[list[dict], list[dict]]:
    """``(step_records, epoch_records)`` of a run's ``logs.jsonl`` (epoch records are the lines
    written at the end of each epoch, with validation and rollout metrics when they ran)."""
    path = Path(run_dir) / "logs.jsonl"
    if not path.exists():
        raise FileNotFoundError(f"{path}: no training log; give the output folder of a train.py run")
    rows = read_jsonl(path)
    epochs = [r for r in rows if r.get("epoch_end")]
    steps = [r for r in rows if not r.get("epoch_end") and "train_loss" in r]
    return steps, epochs


def _series(records: Sequence[Mapping], key: str) -> tuple[np.ndarray, np.ndarray]:
    xs = [r["epoch"] for r in records if isinstance(r.get(key), (int, float))]
    ys = [r[key] for r in records if isinstance(r.get(key), (int, float))]
    return np.asarray(xs, dtype=float), np.asarray(ys, dtype=float)


def rollout_rows(epochs: Sequence[Mapping], run_dir: str | Path | None = None) -> list[dict]:
    """One row per epoch that ran rollouts: epoch, the seed set, success (overall and per
    exemplar), the failure mix and the video (relative to ``run_dir`` when it lies inside it)."""
    out = []
    for r in epochs:
        seed_set = rollout_seed_set(r)
        if seed_set is None:
            continue
        key = f"{seed_set}/success_rate"
        per_ex = {k.rsplit("/", 1)[1]: v for k, v in r.items()
                  if k.startswith(key + "/") and isinstance(v, (int, float))}
        fails = {k.rsplit("/", 1)[1]: int(v) for k, v in r.items()
                 if k.startswith(f"{seed_set}/failures/") and isinstance(v, (int, float))}
        video = r.get(f"{seed_set}/video")
        if video and run_dir is not None:
            try:
                video = str(Path(video).resolve().relative_to(Path(run_dir).resolve()))
            except ValueError:
                pass
        out.append(dict(epoch=int(r["epoch"]), seed_set=seed_set, success_rate=float(r[key]),
                        n_episodes=r.get(f"{seed_set}/n_episodes"), per_exemplar=per_ex,
                        failures=fails, video=video))
    return out


def plot_training_summary(run_dir: str | Path, out: str | Path | None = None,
                          title: str | None = None) -> Path:
    """Write ``summary.png`` (or ``out``): train loss per step and its epoch mean, validation
    loss, validation action MSE, and rollout success per epoch (overall and per exemplar)."""
    run_dir = Path(run_dir)
    steps, epochs = read_training_log(run_dir)
    plt = _pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), constrained_layout=True)
    ax = axes[0, 0]
    if steps:
        n_per_epoch = collections.Counter(r["epoch"] for r in steps)
        xs = np.asarray([r["epoch"] for r in steps], dtype=float)
        # spread each epoch's steps over [epoch, epoch + 1) so the step curve sits on the epoch axis
        seen: dict[int, int] = collections.Counter()
        frac = []
        for r in steps:
            frac.append(seen[r["epoch"]] / max(n_per_epoch[r["epoch"]], 1))
            seen[r["epoch"]] += 1
        ax.plot(xs + np.asarray(frac), [r["train_loss"] for r in steps], color="0.75", lw=0.6,
                label="per step")
    ex, ey = _series(epochs, "train_loss")
    if len(ex):
        ax.plot(ex + 0.5, ey, color="C0", lw=1.5, label="epoch mean")
    ax.set_title("train loss")
    ax.set_yscale("log")
    ax.legend(loc="upper right", fontsize=8)
    for ax, key, label in ((axes[0, 1], "val_loss", "validation loss"),
                           (axes[1, 0], "val_action_mse", "validation action MSE (normalized)")):
        x, y = _series(epochs, key)
        if len(x):
            ax.plot(x + 1, y, "o-", ms=3, color="C1")
            ax.set_yscale("log")
        else:
            ax.text(0.5, 0.5, "not measured", ha="center", va="center", transform=ax.transAxes)
        ax.set_title(label)
    ax = axes[1, 1]
    rows = rollout_rows(epochs)
    if rows:
        x = [r["epoch"] + 1 for r in rows]
        ax.plot(x, [100 * r["success_rate"] for r in rows], "o-", color="k", lw=2, label="all")
        for name in sorted({n for r in rows for n in r["per_exemplar"]}):
            ax.plot(x, [100 * r["per_exemplar"].get(name, np.nan) for r in rows], ".--", lw=1,
                    label=name)
        ax.set_ylim(-3, 103)
        ax.legend(loc="lower right", fontsize=8)
    else:
        ax.text(0.5, 0.5, "no rollouts in this run", ha="center", va="center", transform=ax.transAxes)
    ax.set_title(f"rollout success ({rollout_seeds(run_dir, rows)} seeds), %")
    for a in axes.flat:
        a.set_xlabel("epoch")
        a.grid(alpha=0.3)
    fig.suptitle(title or run_dir.name)
    path = Path(out) if out is not None else run_dir / "summary.png"
    _atomic_savefig(fig, path)
    plt.close(fig)
    return path


def render_training_html(run_dir: str | Path, png: bytes | None = None) -> str:
    """The run's page: summary.json's figures, the curves, one row per rollout with its video."""
    run_dir = Path(run_dir)
    _, epochs = read_training_log(run_dir)
    summary: dict[str, Any] = {}
    if (run_dir / "summary.json").exists():
        summary = json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))
    if png is None and (run_dir / "summary.png").exists():
        png = (run_dir / "summary.png").read_bytes()
    rows = rollout_rows(epochs, run_dir)
    h = ["<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
         f"<title>{_esc(run_dir.name)}: training report</title>\n<style>{_HTML_CSS}#rollouts video {{ width: 240px; display: block; }}</style>\n"
         "</head>\n<body>\n", f"<h1>Training report: {_esc(run_dir.name)}</h1>\n"]
    last = summary.get("last_metrics") or (epochs[-1] if epochs else {})
    facts = [("Epochs", summary.get("epochs", len(epochs))), ("Steps", summary.get("global_step")),
             ("Wall time", f"{summary['wall_time_s'] / 60:.1f} min" if summary.get("wall_time_s") else None),
             ("Stopped early", summary.get("stopped_early")),
             ("Best checkpoint", summary.get("best_checkpoint")),
             ("Latest checkpoint", summary.get("latest_checkpoint")),
             ("Last train loss", last.get("train_loss")), ("Last validation loss", last.get("val_loss"))]
    h.append("<h2>Run</h2>\n<table class=\"meta\">\n")
    h += [f"<tr><th>{_esc(k)}</th><td>{_esc(v)}</td></tr>\n" for k, v in facts if v not in (None, "")]
    h.append("</table>\n")
    if png:
        h.append(f"<h2>Curves</h2>\n<figure>{_img(png, 'training curves')}</figure>\n")
    h.append(f"<h2>Rollouts during training ({_esc(rollout_seeds(run_dir, rows))} seeds)</h2>\n")
    if not rows:
        h.append("<p class=\"sub\">This run made no rollouts (training.rollout_every=0, or a "
                 "low-dim task without a simulated cell).</p>\n")
    else:
        names = sorted({n for r in rows for n in r["per_exemplar"]})
        h.append("<table id=\"rollouts\">\n<thead><tr><th>Epoch</th><th class=\"num\">Success</th>"
                 + "".join(f"<th class=\"num\">{_esc(n)}</th>" for n in names)
                 + "<th>Failures</th><th>Video</th></tr></thead>\n<tbody>\n")
        for r in rows:
            video = ""
            if r["video"] and (run_dir / r["video"]).is_file():
                src = _esc(Path(r["video"]).as_posix())
                video = (f'<video controls preload="metadata" src="{src}"></video>'
                         f'<div class="video-note"><a href="{src}">{_esc(Path(r["video"]).name)}</a></div>')
            fails = ", ".join(f"{k} {v}" for k, v in sorted(r["failures"].items())) or "-"
            h.append(f"<tr><td class=\"num\">{r['epoch'] + 1}</td>"
                     f"<td class=\"num\">{100 * r['success_rate']:.1f} %</td>"
                     + "".join(f"<td class=\"num\">{100 * r['per_exemplar'][n]:.0f} %</td>"
                               if n in r["per_exemplar"] else "<td></td>" for n in names)
                     + f"<td>{_esc(fails)}</td><td>{video}</td></tr>\n")
        h.append("</tbody>\n</table>\n")
    if summary:
        h.append("<details><summary>summary.json</summary><pre>"
                 f"{_esc(json.dumps(summary, indent=2))}</pre></details>\n")
    h.append("</body>\n</html>\n")
    return "".join(h)


def write_training_report(run_dir: str | Path, title: str | None = None) -> dict[str, Path]:
    """``summary.png`` and ``report.html`` of a run folder (both written atomically)."""
    run_dir = Path(run_dir)
    png_path = plot_training_summary(run_dir, title=title)
    html_path = run_dir / "report.html"
    atomic_write_text(html_path, render_training_html(run_dir, png_path.read_bytes()))
    return {"summary_png": png_path, "report_html": html_path}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m diffusion_policy.workspace.training_report",
        description="Rebuild a training run's summary.png (train/val loss, action MSE, rollout "
                    "success per epoch) and report.html (with the rollout videos) from its "
                    "logs.jsonl and summary.json.")
    p.add_argument("run_dir", help="the output folder of a train.py run")
    args = p.parse_args(argv)
    try:
        paths = write_training_report(args.run_dir)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {paths['summary_png']} and {paths['report_html']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

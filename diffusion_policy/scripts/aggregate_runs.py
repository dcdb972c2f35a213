"""Aggregate a Hydra sweep of train.py runs into one table and one plot (mean ± std over seeds).

    python -m diffusion_policy.scripts.aggregate_runs <sweep dir, e.g. data/outputs/multirun/...>
    python -m diffusion_policy.scripts.aggregate_runs <sweep dir> --metric val_loss

A run is any folder under the sweep dir holding ``summary.json`` (written last, atomically, by the
training workspace) and ``.hydra/config.yaml``. Its group is (policy, n_demos): the policy from
the config's ``name`` (``train_<policy>_<obs>``), n_demos from ``task.dataset.max_train_episodes``
(``all`` when unset); its value is ``--metric`` from the summary's ``last_metrics`` (the final
epoch: the rollout evaluation, validation), else from the last epoch line of ``logs.jsonl``.
Writes ``ablation_<metric>.csv`` and ``ablation_<metric>.png`` into the sweep dir (or ``--out``),
each atomically. Reads runs only; never modifies them.
"""
from __future__ import annotations

import argparse
import io
import json
import math
import sys
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
import yaml

from diffusion_policy.common.checkpoint import atomic_write_bytes
from diffusion_policy.common.eval_report import atomic_write_csv

DEFAULT_METRIC = "dev/success_rate"  # the in-training rollouts (dev seeds); older runs: test/...


class AggregateError(ValueError):
    """Nothing to aggregate (no runs, or no run measured the metric)."""


@dataclass
class RunResult:
    run_dir: Path
    policy: str
    n_demos: int | None  # None: every training episode
    seed: int | None
    value: float | None  # None: this run did not log the metric
    metrics: dict


def policy_label(cfg: dict) -> str:
    name = str(cfg.get("name") or "")
    if name:
        return name.removeprefix("train_")
    target = str((cfg.get("policy") or {}).get("_target_", "unknown"))
    return target.rsplit(".", 1)[-1]


def _last_epoch_metrics(run_dir: Path) -> dict:
    """The last epoch-end line of logs.jsonl (for runs whose summary lacks a metric)."""
    path = run_dir / "logs.jsonl"
    if not path.exists():
        return {}
    last: dict = {}
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line cut by a kill
        if rec.get("epoch_end"):
            last = rec
    return last


def read_run(run_dir: Path, metric: str) -> RunResult:
    cfg = yaml.safe_load((run_dir / ".hydra" / "config.yaml").read_text()) or {}
    summary = json.loads((run_dir / "summary.json").read_text())
    metrics = {**_last_epoch_metrics(run_dir), **(summary.get("last_metrics") or {})}
    value = metrics.get(metric)
    value = float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) \
        else None
    dataset = ((cfg.get("task") or {}).get("dataset") or {})
    n_demos = dataset.get("max_train_episodes")
    seed = (cfg.get("training") or {}).get("seed")
    return RunResult(run_dir, policy_label(cfg), None if n_demos is None else int(n_demos),
                     None if seed is None else int(seed), value, metrics)


def find_runs(sweep_dir: Path) -> tuple[list[Path], list[Path]]:
    """(finished run dirs, started-but-unfinished run dirs) under ``sweep_dir``."""
    finished, unfinished = [], []
    for hydra_dir in sorted(sweep_dir.rglob(".hydra")):
        run_dir = hydra_dir.parent
        if not (hydra_dir / "config.yaml").exists():
            continue
        (finished if (run_dir / "summary.json").exists() else unfinished).append(run_dir)
    return finished, unfinished


def _n_demos_key(n: int | None) -> float:
    return math.inf if n is None else float(n)


def aggregate(runs: Iterable[RunResult]) -> list[dict]:
    """One row per (policy, n_demos): mean and sample std (ddof=1; 0 for one seed) over seeds."""
    groups: dict[tuple[str, int | None], list[RunResult]] = defaultdict(list)
    for r in runs:
        if r.value is not None and math.isfinite(r.value):
            groups[(r.policy, r.n_demos)].append(r)
    rows = []
    for (policy, n_demos), rs in sorted(groups.items(),
                                        key=lambda kv: (kv[0][0], _n_demos_key(kv[0][1]))):
        rs = sorted(rs, key=lambda r: (r.seed is None, r.seed))
        values = np.array([r.value for r in rs], dtype=np.float64)
        rows.append({"policy": policy, "n_demos": "all" if n_demos is None else n_demos,
                     "n_seeds": len(rs), "mean": float(values.mean()),
                     "std": float(values.std(ddof=1)) if len(rs) > 1 else 0.0,
                     "seeds": " ".join(str(r.seed) for r in rs),
                     "values": " ".join(f"{v:.6g}" for v in values)})
    return rows


def format_table(rows: Sequence[dict], metric: str) -> str:
    header = ["policy", "n_demos", "n_seeds", f"{metric} (mean ± std)", "seeds"]
    body = [[str(r["policy"]), str(r["n_demos"]), str(r["n_seeds"]),
             f"{r['mean']:.4g} ± {r['std']:.2g}", r["seeds"]] for r in rows]
    widths = [max(len(h), *(len(b[i]) for b in body)) for i, h in enumerate(header)]
    line = lambda cells: "  ".join(c.ljust(w) for c, w in zip(cells, widths))  # noqa: E731
    return "\n".join([line(header), line(["-" * w for w in widths]), *map(line, body)])


def plot(rows: Sequence[dict], metric: str, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = sorted({r["n_demos"] for r in rows},
                    key=lambda n: math.inf if n == "all" else float(n))
    x_of = {n: i for i, n in enumerate(labels)}
    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    for policy in dict.fromkeys(r["policy"] for r in rows):
        rs = [r for r in rows if r["policy"] == policy]
        ax.errorbar([x_of[r["n_demos"]] for r in rs], [r["mean"] for r in rs],
                    yerr=[r["std"] for r in rs], marker="o", capsize=4, label=policy)
    ax.set_xticks(range(len(labels)), [str(n) for n in labels])
    ax.set_xlabel("training demonstrations")
    ax.set_ylabel(f"{metric} (mean ± std over seeds)")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def metric_slug(metric: str) -> str:
    return metric.replace("/", "_")


def run(sweep_dir: Path, metric: str = DEFAULT_METRIC, out_dir: Path | None = None) -> dict:
    if not sweep_dir.is_dir():
        raise AggregateError(f"{sweep_dir} is not a folder; pass the sweep dir train.py -m "
                             f"printed (data/outputs/multirun/<date>/<time>_...)")
    finished, unfinished = find_runs(sweep_dir)
    if not finished:
        raise AggregateError(f"{sweep_dir}: no finished run (no */summary.json next to "
                             f".hydra/config.yaml); wait for the sweep or check its job logs")
    results = [read_run(d, metric) for d in finished]
    rows = aggregate(results)
    if not rows:
        keys = sorted({k for r in results for k, v in r.metrics.items()
                       if isinstance(v, (int, float)) and not isinstance(v, bool)})
        raise AggregateError(f"{sweep_dir}: no run logged --metric {metric!r}; metrics there: "
                             f"{', '.join(keys)}")
    out_dir = out_dir or sweep_dir
    csv_path = out_dir / f"ablation_{metric_slug(metric)}.csv"
    png_path = out_dir / f"ablation_{metric_slug(metric)}.png"
    atomic_write_csv(csv_path, rows, ["policy", "n_demos", "n_seeds", "mean", "std", "seeds",
                                      "values"])
    plot(rows, metric, png_path, title=str(sweep_dir.name))
    missing = [r.run_dir for r in results if r.value is None]
    return {"rows": rows, "csv": csv_path, "png": png_path, "n_runs": len(results),
            "unfinished": unfinished, "missing_metric": missing}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description="Aggregate the runs of a train.py sweep into a table (mean ± std over "
                    "seeds, per policy x n_demos; CSV + printed) and a PNG plot.")
    p.add_argument("sweep_dir", type=Path, help="the multirun dir (holds one folder per run)")
    p.add_argument("--metric", default=DEFAULT_METRIC,
                   help=f"any epoch metric the runs logged (default {DEFAULT_METRIC}; e.g. "
                        f"val_loss, val_action_mse)")
    p.add_argument("--out", type=Path, default=None,
                   help="folder for ablation_<metric>.csv/.png (default: the sweep dir)")
    a = p.parse_args(argv)
    try:
        res = run(a.sweep_dir, a.metric, a.out)
    except AggregateError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(format_table(res["rows"], a.metric))
    n_used = sum(r["n_seeds"] for r in res["rows"])
    print(f"\n{n_used} of {res['n_runs']} finished runs aggregated"
          + (f"; {len(res['missing_metric'])} without {a.metric}" if res["missing_metric"] else "")
          + (f"; {len(res['unfinished'])} unfinished (no summary.json)"
             if res["unfinished"] else ""))
    print(f"table: {res['csv']}\nplot:  {res['png']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

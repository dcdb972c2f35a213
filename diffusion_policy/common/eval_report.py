"""Evaluation report shared by eval_sim.py and eval_real.py: the paper's Table I, JSON/CSV, figures.

Input is a list of per-episode dicts (``method``, ``exemplar``, ``success``, ``failure_reason``,
``time_s``), whatever produced them (simulated rollouts or a real trial log). Every file is written
to a temporary name and renamed, so a crash never leaves a half-written report. Never runs a cell.
"""
from __future__ import annotations

import csv
import io
import json
import math
import os
import sys
import tempfile
from collections import Counter, OrderedDict
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

REQUIRED_FIELDS = ("method", "exemplar", "success")
TIME_FIELDS = ("time_s", "time", "total_time_s")  # accepted names for the execution time, seconds
TOTAL = "Total"
TABLE_COLUMNS = ("Method", "Exemplar", "Success Rate", "Successful", "Failed", "Total",
                 "Exec. Time")


# ----------------------------------------------------------------------------------------------
# Rows and summary
# ----------------------------------------------------------------------------------------------

def normalize_rows(rows: Iterable[Mapping[str, Any]], source: str = "episode rows") -> list[dict]:
    """Check and normalise per-episode dicts: ``success`` bool, ``time_s`` float (NaN if absent).

    Raises ``ValueError`` naming the row and key on bad input.
    """
    out = []
    for i, row in enumerate(rows):
        if not isinstance(row, Mapping):
            raise ValueError(f"{source}: row {i} is a {type(row).__name__}, expected a dict with "
                             f"keys {', '.join(REQUIRED_FIELDS)}, failure_reason, time_s")
        for key in REQUIRED_FIELDS:
            if key not in row:
                raise ValueError(f"{source}: row {i} has no {key!r} key; every row needs "
                                 f"{', '.join(REQUIRED_FIELDS)} (and failure_reason, time_s)")
        r = dict(row)
        success = r["success"]
        if isinstance(success, str):
            if success.strip().lower() not in ("true", "false", "1", "0"):
                raise ValueError(f"{source}: row {i} key 'success' is {success!r}; use true/false")
            success = success.strip().lower() in ("true", "1")
        r["success"] = bool(success)
        r["method"] = str(r["method"])
        r["exemplar"] = str(r["exemplar"])
        t = next((r[k] for k in TIME_FIELDS if k in r and r[k] is not None), None)
        try:
            r["time_s"] = float("nan") if t is None or t == "" else float(t)
        except (TypeError, ValueError):
            raise ValueError(f"{source}: row {i} key 'time_s' is {t!r}; use seconds as a number")
        reason = r.get("failure_reason")
        r["failure_reason"] = None if r["success"] or reason in (None, "") else str(reason)
        if not r["success"] and r["failure_reason"] is None:
            r["failure_reason"] = "unknown"
        out.append(r)
    return out


def _mean(values: Sequence[float]) -> float:
    vals = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.mean(vals)) if vals else float("nan")


def _summary_row(method: str, exemplar: str, rows: list[dict]) -> dict:
    n = len(rows)
    n_ok = sum(r["success"] for r in rows)
    return OrderedDict(
        method=method, exemplar=exemplar,
        success_rate=(n_ok / n) if n else float("nan"),
        successful=n_ok, failed=n - n_ok, total=n,
        exec_time_s=_mean([r["time_s"] for r in rows]),
        exec_time_success_s=_mean([r["time_s"] for r in rows if r["success"]]),
        failure_reasons=dict(sorted(Counter(r["failure_reason"] for r in rows
                                            if not r["success"]).items())),
    )


def summarize(rows: Iterable[Mapping[str, Any]]) -> list[dict]:
    """Table I rows: one per (method, exemplar) in first-seen order, then a ``Total`` per method.

    ``exec_time_s`` is the mean execution time over all episodes of the row (the paper quotes a
    per-attempt time), ``exec_time_success_s`` over the successful ones only.
    """
    rows = normalize_rows(rows)
    groups: "OrderedDict[str, OrderedDict[str, list]]" = OrderedDict()
    for r in rows:
        groups.setdefault(r["method"], OrderedDict()).setdefault(r["exemplar"], []).append(r)
    summary = []
    for method, by_ex in groups.items():
        for exemplar, ex_rows in by_ex.items():
            summary.append(_summary_row(method, exemplar, ex_rows))
        summary.append(_summary_row(method, TOTAL, [r for ex in by_ex.values() for r in ex]))
    return summary


def failure_counts(rows: Iterable[Mapping[str, Any]]) -> dict[str, dict[str, dict[str, int]]]:
    """``{method: {exemplar: {failure_reason: count}}}`` over the failed episodes."""
    out: dict = {}
    for r in normalize_rows(rows):
        if r["success"]:
            continue
        by_ex = out.setdefault(r["method"], {}).setdefault(r["exemplar"], {})
        by_ex[r["failure_reason"]] = by_ex.get(r["failure_reason"], 0) + 1
    return out


# ----------------------------------------------------------------------------------------------
# Table I
# ----------------------------------------------------------------------------------------------

def _fmt_rate(x: float) -> str:
    return "n/a" if not math.isfinite(x) else f"{100.0 * x:.2f}%"


def _fmt_time(x: float) -> str:
    return "n/a" if not math.isfinite(x) else f"{x:.1f} s"


def table_i_cells(summary: list[dict]) -> list[list[str]]:
    """Table I as rows of strings (method name only on the first row of its block)."""
    cells, last_method = [], None
    for s in summary:
        cells.append([s["method"] if s["method"] != last_method else "", s["exemplar"],
                      _fmt_rate(s["success_rate"]), str(s["successful"]), str(s["failed"]),
                      str(s["total"]), _fmt_time(s["exec_time_s"])])
        last_method = s["method"]
    return cells


def format_table_i(summary: list[dict], style: str = "text") -> str:
    """Render Table I; ``style`` is ``text`` (aligned columns), ``markdown`` or ``latex``."""
    cells = table_i_cells(summary)
    if style == "markdown":
        lines = ["| " + " | ".join(TABLE_COLUMNS) + " |",
                 "|" + "|".join(["---"] * len(TABLE_COLUMNS)) + "|"]
        lines += ["| " + " | ".join(c) + " |" for c in cells]
        return "\n".join(lines) + "\n"
    if style == "latex":
        lines = [r"\begin{tabular}{@{}lllllll@{}}", r"\toprule",
                 " & ".join(rf"\textbf{{{c}}}" for c in TABLE_COLUMNS) + r" \\", r"\midrule"]
        for s, c in zip(summary, cells):
            c = [x.replace("%", r"\%").replace("_", r"\_") for x in c]
            if s["exemplar"] == TOTAL:
                c = c[:1] + [rf"\textbf{{{x}}}" for x in c[1:]]
            lines.append(" & ".join(c) + r" \\")
            if s["exemplar"] == TOTAL:
                lines.append(r"\midrule")
        lines[-1] = r"\bottomrule"
        lines.append(r"\end{tabular}")
        return "\n".join(lines) + "\n"
    if style != "text":
        raise ValueError(f"unknown table style {style!r}; use text, markdown or latex")
    widths = [max(len(h), *(len(c[i]) for c in cells)) if cells else len(h)
              for i, h in enumerate(TABLE_COLUMNS)]
    sep = "-+-".join("-" * w for w in widths)

    def line(c):
        return " | ".join(x.ljust(w) if i < 2 else x.rjust(w)
                          for i, (x, w) in enumerate(zip(c, widths)))

    out = [line(TABLE_COLUMNS), sep]
    for s, c in zip(summary, cells):
        out.append(line(c))
        if s["exemplar"] == TOTAL:
            out.append(sep)
    return "\n".join(out) + "\n"


def format_failure_table(rows: Iterable[Mapping[str, Any]]) -> str:
    """Failure-reason counts as text: one line per (method, reason), columns per exemplar."""
    counts = failure_counts(rows)
    if not counts:
        return "no failed episodes\n"
    lines = []
    for method, by_ex in counts.items():
        exemplars = list(by_ex)
        reasons = sorted({r for c in by_ex.values() for r in c})
        w = max(len("failure reason"), *(len(r) for r in reasons))
        lines.append(f"{method}: failure reasons")
        lines.append("  " + "failure reason".ljust(w) + "".join(f" {e:>8}" for e in exemplars)
                     + f" {'total':>8}")
        for reason in reasons:
            vals = [by_ex[e].get(reason, 0) for e in exemplars]
            lines.append("  " + reason.ljust(w) + "".join(f" {v:>8d}" for v in vals)
                         + f" {sum(vals):>8d}")
    return "\n".join(lines) + "\n"


def print_table_i(rows: Iterable[Mapping[str, Any]], file=None, title: str | None = None) -> list[dict]:
    """Print Table I (and failure counts) for per-episode dicts; returns the summary rows."""
    rows = normalize_rows(rows)
    summary = summarize(rows)
    file = file or sys.stdout
    if title:
        print(title, file=file)
    print(format_table_i(summary), file=file)
    print(format_failure_table(rows), file=file, end="")
    return summary


# ----------------------------------------------------------------------------------------------
# Atomic files
# ----------------------------------------------------------------------------------------------

def _atomic_write_bytes(path: Path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)  # mkstemp makes 0600; reports are meant to be shared
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    _atomic_write_bytes(path, text.encode("utf-8"))


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


def _finite_or_none(o):
    """JSON has no NaN: replace non-finite floats by null, recursively."""
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, dict):
        return {k: _finite_or_none(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite_or_none(v) for v in o]
    return o


def atomic_write_json(path: Path, obj: Any) -> None:
    text = json.dumps(_finite_or_none(json.loads(json.dumps(obj, default=_json_default))),
                      indent=2, allow_nan=False)
    atomic_write_text(path, text + "\n")


def _csv_text(rows: list[Mapping[str, Any]], columns: Sequence[str]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(columns), extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: (json.dumps(v, default=_json_default) if isinstance(v, (dict, list))
                        else v) for k, v in r.items()})
    return buf.getvalue()


def atomic_write_csv(path: Path, rows: list[Mapping[str, Any]],
                     columns: Sequence[str] | None = None) -> None:
    if columns is None:
        columns = []
        for r in rows:
            columns += [k for k in r if k not in columns]
    atomic_write_text(path, _csv_text(rows, columns))


def _atomic_savefig(fig, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format=Path(path).suffix.lstrip(".") or "png", dpi=120, bbox_inches="tight")
    _atomic_write_bytes(path, buf.getvalue())


# ----------------------------------------------------------------------------------------------
# Figures
# ----------------------------------------------------------------------------------------------

def _pyplot():
    import matplotlib

    matplotlib.use("Agg")  # no display on the machines this runs on
    import matplotlib.pyplot as plt

    return plt


def plot_success_failure(summary: list[dict], path: Path) -> None:
    """Paper Fig. 9: one panel per exemplar, successful (blue) and failed (grey) per method."""
    plt = _pyplot()
    rows = [s for s in summary if s["exemplar"] != TOTAL]
    exemplars = list(OrderedDict.fromkeys(s["exemplar"] for s in rows))
    methods = list(OrderedDict.fromkeys(s["method"] for s in rows))
    fig, axes = plt.subplots(1, max(len(exemplars), 1), figsize=(3.2 * max(len(exemplars), 1), 3.2),
                             sharey=True, squeeze=False)
    x = np.arange(len(methods))
    for ax, ex in zip(axes[0], exemplars):
        by_m = {s["method"]: s for s in rows if s["exemplar"] == ex}
        ok = [by_m[m]["successful"] if m in by_m else 0 for m in methods]
        bad = [by_m[m]["failed"] if m in by_m else 0 for m in methods]
        ax.bar(x - 0.2, ok, 0.4, color="tab:blue", label="successful")
        ax.bar(x + 0.2, bad, 0.4, color="tab:grey", label="failed")
        ax.set_xticks(x, methods, rotation=20, ha="right")
        ax.set_title(ex)
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].set_ylabel("episodes")
    axes[0][0].legend(loc="upper right", fontsize=8)
    fig.suptitle("Success vs. failure per exemplar")
    fig.tight_layout()
    _atomic_savefig(fig, path)
    plt.close(fig)


def plot_failure_reasons(rows: list[dict], path: Path) -> None:
    """Stacked bars: failure reasons per (method, exemplar)."""
    plt = _pyplot()
    rows = normalize_rows(rows)
    groups = list(OrderedDict.fromkeys((r["method"], r["exemplar"]) for r in rows))
    reasons = sorted({r["failure_reason"] for r in rows if not r["success"]})
    fig, ax = plt.subplots(figsize=(max(4.0, 0.9 * len(groups) + 2), 3.4))
    x = np.arange(len(groups))
    bottom = np.zeros(len(groups))
    cmap = plt.get_cmap("tab10")
    for k, reason in enumerate(reasons):
        h = np.array([sum(1 for r in rows if (r["method"], r["exemplar"]) == g
                          and not r["success"] and r["failure_reason"] == reason)
                      for g in groups], dtype=float)
        ax.bar(x, h, 0.6, bottom=bottom, color=cmap(k % 10), label=reason)
        bottom += h
    ax.set_xticks(x, [f"{m}\n{e}" for m, e in groups], fontsize=8)
    ax.set_ylabel("failed episodes")
    ax.set_title("Failure reasons" if reasons else "Failure reasons (no failures)")
    if reasons:
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    _atomic_savefig(fig, path)
    plt.close(fig)


def plot_jaw_timeline(timelines: list[Mapping[str, Any]], path: Path) -> None:
    """Paper Fig. 5: commanded and applied g_L / g_R over time, one row per episode.

    Each timeline dict: ``label``, ``commanded_t`` (N,), ``commanded`` (N, 2) (stamped at the end
    of the control period they command), ``applied_t`` (M,), ``applied`` (M, 2) (jaw state
    sampled at those times), optional ``grasp_t`` (stable-grasp switch time, s).
    """
    plt = _pyplot()
    n = max(len(timelines), 1)
    fig, axes = plt.subplots(n, 2, figsize=(9, 1.6 * n + 0.6), sharex=True, squeeze=False)
    for row, tl in zip(axes, timelines):
        for j, (ax, name) in enumerate(zip(row, ("g_L (left)", "g_R (right)"))):
            ct, c = np.asarray(tl["commanded_t"], float), np.asarray(tl["commanded"], float)
            at, a = np.asarray(tl["applied_t"], float), np.asarray(tl["applied"], float)
            if len(ct):
                # a command stamped t is the target over the control period ending at t
                ax.step(ct, c[:, j], where="pre", color="tab:orange", lw=1.5, label="commanded")
            if len(at):
                ax.plot(at, a[:, j], color="tab:blue", lw=1.0, alpha=0.8, label="applied")
            if tl.get("grasp_t") is not None:
                ax.axvline(float(tl["grasp_t"]), color="k", ls=":", lw=0.8, label="stable grasp")
            ax.set_ylim(-0.1, 1.1)
            ax.set_yticks([0, 1], ["open", "closed"], fontsize=7)
            ax.set_title(f"{tl.get('label', '')}  {name}", fontsize=8)
            ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7, loc="center left")
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    fig.suptitle("Jaw states over time (1 = closed)")
    fig.tight_layout()
    _atomic_savefig(fig, path)
    plt.close(fig)


# ----------------------------------------------------------------------------------------------
# Whole report
# ----------------------------------------------------------------------------------------------

EPISODE_COLUMNS = ("method", "exemplar", "episode", "seed", "success", "failure_reason", "time_s",
                   "pick_time_s", "n_pick_steps", "wall_time_s")
SUMMARY_COLUMNS = ("method", "exemplar", "success_rate", "successful", "failed", "total",
                   "exec_time_s", "exec_time_success_s", "failure_reasons")


def write_report(rows: Iterable[Mapping[str, Any]], outdir: str | os.PathLike,
                 timelines: list[Mapping[str, Any]] | None = None,
                 metadata: Mapping[str, Any] | None = None, plots: bool = True) -> dict:
    """Write ``results.json``, ``episodes.csv``, ``summary.csv``, ``table_i.{txt,md,tex}``,
    ``failure_reasons.txt`` and the figures (``success_failure.png``, ``failure_reasons.png``,
    ``jaw_timeline.png`` when timelines are given) into ``outdir``; returns ``{name: path}``.
    """
    rows = normalize_rows(rows)
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(rows)
    paths = {}
    extra_cols = [k for r in rows for k in r if k not in EPISODE_COLUMNS]
    columns = list(EPISODE_COLUMNS) + list(OrderedDict.fromkeys(extra_cols))
    columns = [c for c in columns if any(c in r for r in rows)] or list(EPISODE_COLUMNS)
    paths["episodes_csv"] = out / "episodes.csv"
    atomic_write_csv(paths["episodes_csv"], rows, columns)
    paths["summary_csv"] = out / "summary.csv"
    atomic_write_csv(paths["summary_csv"], summary, SUMMARY_COLUMNS)
    for style, ext in (("text", "txt"), ("markdown", "md"), ("latex", "tex")):
        paths[f"table_i_{ext}"] = out / f"table_i.{ext}"
        atomic_write_text(paths[f"table_i_{ext}"], format_table_i(summary, style))
    paths["failure_reasons_txt"] = out / "failure_reasons.txt"
    atomic_write_text(paths["failure_reasons_txt"], format_failure_table(rows))
    if plots:
        paths["success_failure_png"] = out / "success_failure.png"
        plot_success_failure(summary, paths["success_failure_png"])
        paths["failure_reasons_png"] = out / "failure_reasons.png"
        plot_failure_reasons(rows, paths["failure_reasons_png"])
        if timelines:
            paths["jaw_timeline_png"] = out / "jaw_timeline.png"
            plot_jaw_timeline(timelines, paths["jaw_timeline_png"])
    # results.json last: its presence says the report is complete
    paths["results_json"] = out / "results.json"
    atomic_write_json(paths["results_json"], dict(
        metadata=dict(metadata or {}), summary=summary,
        failure_counts=failure_counts(rows), episodes=rows,
        files={k: p.name for k, p in paths.items() if k != "results_json"}))
    return paths


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    """Per-episode dicts from a JSONL trial log (one JSON object a line; blank lines skipped).

    A last line cut short by a crash (no newline, not JSON) is skipped: logs are appended one
    flushed line per episode, so everything before it is intact.
    """
    rows = []
    with open(path, encoding="utf-8") as f:
        lines = f.readlines()
    for n, raw in enumerate(lines, 1):
        line = raw.strip()
        if not line:
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as e:
            if n == len(lines) and not raw.endswith("\n"):
                break  # torn tail of a crashed writer
            raise ValueError(f"{path}:{n}: not a JSON object ({e.msg}); fix or delete the "
                             "line") from None
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(
        prog="python -m diffusion_policy.common.eval_report",
        description="Print the paper's Table I from per-episode JSONL logs (e.g. eval_real's trial "
                    "log) or results.json files, optionally writing the full report.")
    p.add_argument("logs", nargs="+", help="JSONL trial logs or results.json files")
    p.add_argument("-o", "--output", help="write the report (JSON, CSV, tables, figures) here")
    p.add_argument("--style", default="text", choices=("text", "markdown", "latex"))
    args = p.parse_args(argv)
    rows = []
    for path in args.logs:
        if str(path).endswith(".json"):
            with open(path, encoding="utf-8") as f:
                rows += json.load(f)["episodes"]
        else:
            rows += read_jsonl(path)
    try:
        rows = normalize_rows(rows, source=", ".join(args.logs))
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(format_table_i(summarize(rows), args.style))
    print(format_failure_table(rows), end="")
    if args.output:
        paths = write_report(rows, args.output)
        print(f"report written to {Path(paths['results_json']).parent}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

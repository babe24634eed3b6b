"""The per-subject summary of a batch: status, frames, tracking error, correlation, time."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from bladder4d.io.atomic import atomic_path
from bladder4d.io.stagefile import read_stage
from bladder4d.workflow.manifest import Subject

# (stage, output file inside the subject's folder), in pipeline order.
STAGES = (("mesh", "mesh.h5"), ("track", "track.h5"), ("feature", "features.h5"),
          ("correlate", "correlate/correlation.h5"))
COLUMNS = ("subject", "status", "frames", "tracking_error_mm", "min_correlation", "seconds",
           "error", "log")


def summarise(subjects: list[Subject], outdir: Path) -> list[dict]:
    """One row per subject from the files a batch left in ``outdir``.

    status: ``done`` (every stage file present), ``failed`` (the first missing stage left a
    non-empty log: its last line is the error), or ``not run``. tracking_error_mm: mean contour
    distance over the tracked frames after the first; min_correlation: the minimum of the
    geodesic feature's Pearson curve; seconds: wall time of the stages (Snakemake
    benchmarks, else the stage files' own timings).
    """
    return [_row(s.name, outdir / s.name) for s in subjects]


def _row(name: str, folder: Path) -> dict:
    row = dict.fromkeys(COLUMNS, "")
    row["subject"] = name
    missing = [(stage, file) for stage, file in STAGES if not (folder / file).is_file()]
    if not missing:
        row["status"] = "done"
    else:
        stage = missing[0][0]
        log = folder / "logs" / f"{stage}.log"
        # With -q a stage writes to its log only when it fails.
        failed = log.is_file() and log.stat().st_size > 0
        row["status"] = "failed" if failed else "not run"
        if failed:
            row["error"] = f"{stage}: {_last_line(log)}"
            row["log"] = str(log)
    if (folder / "track.h5").is_file():
        track = read_stage(folder / "track.h5", "track")
        row["frames"] = int(len(track["frames"]))
        if len(track["error"]) > 1:
            row["tracking_error_mm"] = round(float(np.mean(track["error"][1:])), 4)
    correlation = folder / "correlate" / "correlation.h5"
    if correlation.is_file():
        curves = read_stage(correlation, "correlation")
        curve = curves.data.get("correlation/geodesic")
        if curve is not None and np.isfinite(curve).any():
            row["min_correlation"] = round(float(np.nanmin(curve)), 4)
    seconds = _benchmark_seconds(folder / "logs")
    if seconds is not None:
        row["seconds"] = round(seconds, 1)
    return row


def _last_line(log: Path) -> str:
    lines = [ln.strip() for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
    return lines[-1] if lines else "(empty log)"


def _benchmark_seconds(logs: Path) -> float | None:
    total, found = 0.0, False
    for stage, _ in STAGES:
        path = logs / f"{stage}.tsv"
        if path.is_file():
            with open(path, newline="") as fh:
                rows = list(csv.DictReader(fh, delimiter="\t"))
            if rows and rows[-1].get("s"):
                total += float(rows[-1]["s"])
                found = True
    return total if found else None


def write_summary(rows: list[dict], path: Path) -> Path:
    """``summary.csv`` (atomically)."""
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    return path


def format_table(rows: list[dict]) -> str:
    """The summary as an aligned text table (for stderr)."""
    shown = COLUMNS[:6] + ("error",)
    cells = [list(shown)] + [[str(r[c]) for c in shown] for r in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(shown))]
    return "\n".join("  ".join(v.ljust(w) for v, w in zip(row, widths, strict=True)).rstrip()
                     for row in cells)

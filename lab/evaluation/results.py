"""results.csv: one row per evaluated run, identifying columns first, then the metrics."""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from pathlib import Path

from lab.evaluation.metrics import RunMetrics, RunResult
from protocol.io import atomic_write_text

ID_COLUMNS = (
    "run_id", "phantom", "stage", "stage_axes", "velocity_mm_s", "trajectory", "n_points",
    "backend", "group", "complete", "folder",
)  # fmt: skip
METRIC_COLUMNS = tuple(RunMetrics.__dataclass_fields__)
COLUMNS = ID_COLUMNS + METRIC_COLUMNS


def _cell(value: object) -> str:
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.6g}"
    return str(value)


def results_csv(results: Sequence[RunResult]) -> str:
    """The CSV text, one row per run: the ID_COLUMNS (`run_id,phantom,stage,...,folder`), then
    the metrics (`mean_error_mm,std_error_mm,...,duration_s,video_latency_s,robot_speed_mm_s`)."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(COLUMNS)
    for r in results:
        ident = [getattr(r.meta, c) for c in ID_COLUMNS]
        metrics = r.metrics.as_row()
        writer.writerow([_cell(v) for v in ident] + [_cell(metrics[c]) for c in METRIC_COLUMNS])
    return buf.getvalue()


def write_results_csv(results: Sequence[RunResult], path: Path) -> None:
    """Write results.csv atomically."""
    atomic_write_text(path, results_csv(results))


def read_results_csv(path: Path) -> list[dict[str, str]]:
    """The rows of a results.csv as dictionaries of strings."""
    with Path(path).open(newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))

"""Several methods x several runs in one table, in the form of thesis Tables 2 and 3.

One row per (sequence, method): number of runs, APE RMSE, number of map points
(density), median cloud error, total time and FPS excluding initialisation,
each the median over the runs. Written as Markdown and as CSV.
"""

import csv
import io
import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from geoexplore.errors import EvaluationError


@dataclass(frozen=True)
class RunRecord:
    """The figures of one run of one method on one sequence; ``None`` where not measured."""

    sequence: str
    method: str
    run: str
    ape_rmse: float | None = None
    n_points: int | None = None
    cloud_median: float | None = None
    time_s: float | None = None
    fps: float | None = None


# (column key, header, number format)
COLUMNS = (
    ("sequence", "sequence", None),
    ("method", "method", None),
    ("runs", "runs", "d"),
    ("ape_rmse", "APE RMSE [m]", ".4f"),
    ("n_points", "points", ".0f"),
    ("cloud_median", "cloud error median [m]", ".4f"),
    ("time_s", "time [s]", ".2f"),
    ("fps", "FPS", ".1f"),
)
_METRICS = ("ape_rmse", "n_points", "cloud_median", "time_s", "fps")


def _median(values) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.median(vals)) if vals else None


def summarize_runs(records: Iterable[RunRecord]) -> list[dict]:
    """Median over runs per (sequence, method), in first-seen order.

    Returns
    -------
    list of dict
        Keys as in :data:`COLUMNS`; a metric no run measured is ``None``.
    """
    groups: dict[tuple[str, str], list[RunRecord]] = {}
    for r in records:
        groups.setdefault((r.sequence, r.method), []).append(r)
    if not groups:
        raise EvaluationError("no runs to tabulate")
    rows = []
    for (seq, method), runs in groups.items():
        row = {"sequence": seq, "method": method, "runs": len(runs)}
        for key in _METRICS:
            row[key] = _median(getattr(r, key) for r in runs)
        if row["n_points"] is not None and float(row["n_points"]).is_integer():
            row["n_points"] = int(row["n_points"])  # a count stays a count (an even run count may give .5)
        rows.append(row)
    return rows


def _cell(value, fmt) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return ""
    return format(value, fmt) if fmt else str(value)


def to_markdown(rows: list[dict]) -> str:
    """A GitHub Markdown table; columns no row has a value for are left out."""
    cols = [c for c in COLUMNS if c[2] is None or c[0] == "runs" or any(r.get(c[0]) is not None for r in rows)]
    out = ["| " + " | ".join(h for _, h, _ in cols) + " |",
           "|" + "|".join("---" if f is None else "---:" for _, _, f in cols) + "|"]
    for r in rows:
        out.append("| " + " | ".join(_cell(r.get(k), f) or "–" for k, _, f in cols) + " |")
    return "\n".join(out) + "\n"


def to_csv(rows: list[dict]) -> str:
    """CSV with every column (empty cells where not measured), full precision."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([k for k, _, _ in COLUMNS])
    for r in rows:
        w.writerow(["" if r.get(k) is None else (repr(r[k]) if isinstance(r[k], float) else r[k])
                    for k, _, _ in COLUMNS])
    return buf.getvalue()

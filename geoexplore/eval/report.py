"""The result of an evaluation: per-estimate results, printed tables, figures, and the output directory.

:class:`EvaluationReport` renders what ``geoexplore evaluate`` prints (a readable
table, or the ``--json`` object) and what it writes with ``--out`` (results.json,
results.md, summary.csv, per_estimate.csv and the PNGs); :func:`write_report`
writes those files atomically.
"""

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from geoexplore.errors import EvaluationError
from geoexplore.eval.ape import ApeResult
from geoexplore.eval.cloud import CLOUD_MODEL_NAMES, CloudAccuracy
from geoexplore.eval.config import EvalConfig
from geoexplore.eval.speed import SpeedStats
from geoexplore.eval.tables import RunRecord, summarize_runs, to_csv, to_markdown
from geoexplore.geometry import Trajectory


@dataclass(frozen=True)
class EstimateResult:
    """APE (with its alignment), cloud accuracy and speed of one estimate."""

    name: str
    method: str
    run: str
    ape: ApeResult
    cloud: CloudAccuracy | None = None
    speed: SpeedStats | None = None

    def as_dict(self) -> dict:
        d = {"name": self.name, **self.ape.as_dict()}
        if self.cloud is not None:
            d["cloud"] = self.cloud.as_dict()
        if self.speed is not None:
            d["speed"] = {"total_time_s": self.speed.total_time_s, "fps": self.speed.fps,
                          "n_frames": self.speed.n_frames, "n_init_frames": self.speed.n_init_frames}
        return d


@dataclass(frozen=True)
class EvaluationReport:
    """Everything :func:`evaluate` computed, ready to print, tabulate and plot."""

    gt_name: str
    gt: Trajectory
    config: EvalConfig
    results: tuple[EstimateResult, ...]
    gt_cloud: np.ndarray | None = field(default=None, repr=False)

    def as_dict(self) -> dict:
        """The ``--json`` object: ``{"results": [...]}``, one entry per estimate, in order."""
        return {"results": [r.as_dict() for r in self.results]}

    def to_json(self) -> str:
        return json.dumps(self.as_dict(), indent=2, allow_nan=False)

    def run_records(self) -> list[RunRecord]:
        return [RunRecord(sequence=self.gt_name, method=r.method, run=r.run, ape_rmse=r.ape.stats.rmse,
                          n_points=None if r.cloud is None else r.cloud.n_points,
                          cloud_median=None if r.cloud is None else r.cloud.stats.median,
                          time_s=None if r.speed is None else r.speed.total_time_s,
                          fps=None if r.speed is None else r.speed.fps)
                for r in self.results]

    def summary_rows(self) -> list[dict]:
        """Thesis Tables 2/3: per method, the median over its runs."""
        return summarize_runs(self.run_records())

    def text_table(self) -> str:
        """A readable per-estimate table (what ``geoexplore evaluate`` prints without ``--json``)."""
        c = self.config
        head = (f"reference: {self.gt_name} ({len(self.gt)} poses); alignment {c.align}"
                + (f" on the first {c.n_align} poses" if c.n_align else "")
                + f"; max_diff {c.max_diff:g} s; offset {c.offset:g} s")
        cols = ["estimate", "matched", "rmse", "mean", "median", "std", "min", "max", "scale"]
        with_cloud = any(r.cloud is not None for r in self.results)
        with_speed = any(r.speed is not None for r in self.results)
        if with_cloud:
            cols += ["points", "cloud median", "cloud rmse"]
        if with_speed:
            cols += ["time [s]", "FPS"]
        rows = []
        for r in self.results:
            s = r.ape.stats
            row = [r.name, str(r.ape.n_matched)] + [f"{v:.4f}" for v in (s.rmse, s.mean, s.median, s.std, s.min,
                                                                            s.max)]
            row.append(f"{r.ape.alignment.s:.4f}")
            if with_cloud:
                row += (["-"] * 3 if r.cloud is None else
                        [str(r.cloud.n_points), f"{r.cloud.stats.median:.4f}", f"{r.cloud.stats.rmse:.4f}"])
            if with_speed:
                row += ["-"] * 2 if r.speed is None else [f"{r.speed.total_time_s:.2f}", f"{r.speed.fps:.1f}"]
            rows.append(row)
        widths = [max(len(cols[i]), *(len(row[i]) for row in rows)) for i in range(len(cols))]
        fmt = [(lambda v, w: v.ljust(w)) if i == 0 else (lambda v, w: v.rjust(w)) for i in range(len(cols))]
        lines = [head, "APE (translation) in metres:", "  ".join(f(c_, w) for f, c_, w in zip(fmt, cols, widths))]
        lines += ["  ".join(f(v, w) for f, v, w in zip(fmt, row, widths)) for row in rows]
        if with_cloud:
            spacing = next(r.cloud.gt_spacing for r in self.results if r.cloud is not None)
            lines.append(f"cloud distances: {CLOUD_MODEL_NAMES[c.cloud_model]}; ground-truth spacing "
                         f"{spacing:.4f} m (a perfect map's nearest-point median is about this)")
        return "\n".join(lines) + "\n"

    def per_estimate_csv(self) -> str:
        import csv
        import io

        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        keys = ["rmse", "mean", "median", "std", "min", "max", "sse"]
        ckeys = ["n_points", "median", "mean", "rmse", "std", "min", "max", "model", "gt_spacing"]
        w.writerow(["name", "method", "run", "n_matched", *[f"ape_{k}" for k in keys], "scale",
                    *[f"cloud_{k}" for k in ckeys], "time_s", "fps"])
        for r in self.results:
            s = r.ape.stats.as_dict()
            cl = r.cloud.as_dict() if r.cloud is not None else {}
            w.writerow([r.name, r.method, r.run, r.ape.n_matched, *[repr(s[k]) for k in keys],
                        repr(r.ape.alignment.s), *[_csv_cell(cl.get(k)) for k in ckeys],
                        "" if r.speed is None else repr(r.speed.total_time_s),
                        "" if r.speed is None else repr(r.speed.fps)])
        return buf.getvalue()

    def markdown(self) -> str:
        """results.md: the per-estimate table and the thesis-style summary."""
        return ("# Evaluation\n\n```\n" + self.text_table() + "```\n\n"
                "## Per method (median over runs; thesis Tables 2 and 3)\n\n" + to_markdown(self.summary_rows()))

    def figures(self) -> dict[str, bytes]:
        """PNG bytes per file name (see :mod:`geoexplore.eval.plots`)."""
        from geoexplore.eval import plots

        names = [r.name for r in self.results]
        t0 = float(self.gt.timestamps[0])
        out = {
            plots.FIGURE_FILES["trajectories"]: plots.plot_trajectories(
                self.gt.positions_xyz, [(r.name, r.ape.aligned_estimate.positions_xyz) for r in self.results],
                title=f"{self.gt_name}: trajectories after {self.config.align} alignment"),
            plots.FIGURE_FILES["error_over_time"]: plots.plot_error_over_time(
                [(r.name, r.ape.timestamps - t0, r.ape.errors) for r in self.results],
                title=f"{self.gt_name}: positional error over time"),
            plots.FIGURE_FILES["ape_boxplot"]: plots.plot_ape_boxplot(
                [(n, r.ape.errors) for n, r in zip(names, self.results)], title=f"{self.gt_name}: APE"),
        }
        clouds = [r for r in self.results if r.cloud is not None]
        if clouds and self.gt_cloud is not None:
            out[plots.FIGURE_FILES["cloud_topdown"]] = plots.plot_cloud_topdown(
                self.gt_cloud, [(r.name, r.cloud.aligned_points) for r in clouds], seed=self.config.seed,
                title=f"{self.gt_name}: aligned map points over the ground-truth cloud (top view)")
            out[plots.FIGURE_FILES["cloud_error_boxplot"]] = plots.plot_cloud_error_boxplot(
                [(r.name, r.cloud.distances) for r in clouds], title=f"{self.gt_name}: cloud error")
        return out


def write_report(report: EvaluationReport, out_dir, plots: bool = True, overwrite: bool | None = None) -> Path:
    """Write results.json, results.md, summary.csv, per_estimate.csv and (optionally) the PNGs, atomically.

    Everything is rendered into a temporary sibling directory that replaces
    ``out_dir`` only when all files are written, so a failure leaves nothing
    half-written.

    Parameters
    ----------
    overwrite : bool or None
        None (default) replaces ``out_dir`` only when it is empty or holds a previous
        result (a results.json); True always; False never.
    """
    from geoexplore.io.atomic import atomic_directory

    out = Path(out_dir)
    if overwrite is None:
        overwrite = out.is_dir() and (not any(out.iterdir()) or (out / "results.json").is_file())
        if out.exists() and not overwrite:
            raise EvaluationError(f"{out}: exists and is not an earlier evaluation output; choose another --out")
    # render everything before touching the file system
    files = {
        "results.json": (report.to_json() + "\n").encode(),
        "results.md": report.markdown().encode(),
        "summary.csv": to_csv(report.summary_rows()).encode(),
        "per_estimate.csv": report.per_estimate_csv().encode(),
    }
    if plots:
        files.update(report.figures())
    with atomic_directory(out, overwrite=overwrite) as tmp:
        for name, data in files.items():
            (tmp / name).write_bytes(data)
    return out


def _csv_cell(v) -> str:
    """A CSV cell: numbers exactly (``repr``), text as it is, missing as empty."""
    return "" if v is None else v if isinstance(v, str) else repr(v)

"""High-level evaluation of one or more estimates against one ground truth.

:func:`evaluate` works on in-memory values (used by ``geoexplore evaluate`` and
``geoexplore slam --evaluate``); :func:`evaluate_files` reads the files first;
:func:`~geoexplore.eval.report.write_report` writes results.json, the tables and
the plots into an output directory atomically.
"""

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geoexplore.errors import EvaluationError
from geoexplore.eval.ape import ape
from geoexplore.eval.cloud import build_gt_index, cloud_accuracy, gt_spacing
from geoexplore.eval.config import EvalConfig
from geoexplore.eval.naming import display_names, find_timing_log, sequence_name, split_method_run
from geoexplore.eval.report import EstimateResult, EvaluationReport, write_report
from geoexplore.eval.speed import TimingLog, speed_stats
from geoexplore.geometry import Trajectory

__all__ = ["EvalConfig", "Estimate", "EstimateResult", "EvaluationReport", "display_names", "evaluate",
           "evaluate_files", "find_timing_log", "sequence_name", "split_method_run", "write_report"]

log = logging.getLogger(__name__)

Progress = Callable[[int, int], None]


@dataclass(frozen=True)
class Estimate:
    """One estimate to evaluate: its trajectory and, optionally, its map cloud and timing log."""

    name: str
    trajectory: Trajectory
    cloud: np.ndarray | None = None
    timing: TimingLog | None = None
    method: str | None = None
    run: str | None = None
    source: str | None = None  # trajectory file, for error messages; ``name`` when None
    cloud_source: str | None = None  # cloud file, for error messages


def evaluate(gt: Trajectory, estimates: Sequence[Estimate], config: EvalConfig | None = None,
             gt_cloud=None, gt_name: str = "ground truth", progress: Progress | None = None,
             gt_source: str | None = None) -> EvaluationReport:
    """APE after alignment for each estimate, plus cloud accuracy and speed where given.

    Parameters
    ----------
    gt : Trajectory
        Ground truth.
    estimates : sequence of Estimate
        Evaluated in order; each cloud is moved with *its own trajectory's* alignment.
    config : EvalConfig or None
        None: the defaults (Sim(3), max_diff 0.01 s).
    gt_cloud : (m, 3) float64 or None
        Required when any estimate has a cloud.
    gt_name, gt_source : str
        Name for tables and plots; file name for error messages (``gt_name`` when None).
    progress : callable(done, total) or None
        Work units are poses (APE) plus queried cloud points.

    Raises
    ------
    EvaluationError
        See :func:`~geoexplore.eval.ape.ape` and :func:`~geoexplore.eval.cloud.cloud_accuracy`.
    """
    config = EvalConfig() if config is None else config
    if not estimates:
        raise EvaluationError("no estimate to evaluate")
    with_cloud = [e for e in estimates if e.cloud is not None]
    if with_cloud and gt_cloud is None:
        raise EvaluationError(f"{with_cloud[0].name}: an estimated cloud needs a ground-truth cloud (--gt-cloud)")

    def n_cloud(e):
        if e.cloud is None:
            return 0
        n = len(e.cloud)
        return min(n, config.sample) if config.sample else n

    total = sum(len(e.trajectory) + n_cloud(e) for e in estimates)
    done = 0
    if progress is not None:
        progress(0, total)
    tree = build_gt_index(gt_cloud) if with_cloud else None
    spacing = gt_spacing(tree) if with_cloud else None  # one ground truth: its spacing once, for every estimate
    results = []
    for e in estimates:
        a = ape(gt, e.trajectory, align=config.align, n_align=config.n_align, max_diff=config.max_diff,
                offset=config.offset, ref_name=gt_source or gt_name, est_name=e.source or e.name)
        done += len(e.trajectory)
        if progress is not None:
            progress(done, total)
        cloud = None
        if e.cloud is not None:
            base = done
            cloud = cloud_accuracy(
                e.cloud, alignment=a.alignment, sample=config.sample, seed=config.seed, tree=tree,
                progress=None if progress is None else (lambda d, _t, b=base: progress(b + d, total)),
                name=e.cloud_source or f"{e.name} cloud", model=config.cloud_model, spacing=spacing)
            done += n_cloud(e)
        speed = None
        if e.timing is not None:
            try:
                speed = speed_stats(e.timing, f"{e.source or e.name} timing log")
            except EvaluationError as exc:  # a run that never initialised still has an APE to report
                log.warning("%s", exc)
        method, run = (e.method, e.run) if e.method else split_method_run(e.name)
        results.append(EstimateResult(e.name, method, run or "1", a, cloud, speed))
    return EvaluationReport(gt_name, gt, config, tuple(results), None if gt_cloud is None else np.asarray(gt_cloud))


def evaluate_files(gt_path, est_paths: Sequence, config: EvalConfig | None = None, fmt: str = "auto",
                   gt_cloud_path=None, est_cloud_paths: Sequence = (), sort: bool = False,
                   timing: bool = True, progress: Progress | None = None,
                   on_read: Callable[[str], None] | None = None) -> EvaluationReport:
    """Read the files and :func:`evaluate` them.

    Parameters
    ----------
    gt_path, est_paths : path, sequence of paths
        Trajectory files (TUM, EuRoC ASL ground truth, KITTI; ``fmt`` or detected).
    gt_cloud_path : path or None
    est_cloud_paths : sequence of paths
        One per estimate, or a single one for a single estimate.
    sort : bool
        Sort unsorted stamps instead of rejecting the file.
    timing : bool
        Look for a SLAM ``timing.csv`` beside each estimate.
    on_read : callable(path) or None
        Called before each file is read (progress display).

    Raises
    ------
    InputFormatError, EvaluationError
    """
    from geoexplore.eval.speed import read_timing_log
    from geoexplore.io import check_same_length, detect_format, read_ply, read_trajectory

    config = EvalConfig() if config is None else config
    est_paths = [Path(p) for p in est_paths]
    if not est_paths:
        raise EvaluationError("no estimate given")
    est_cloud_paths = [Path(p) for p in est_cloud_paths]
    if est_cloud_paths and len(est_cloud_paths) != len(est_paths):
        raise EvaluationError(
            f"--est-cloud: got {len(est_cloud_paths)} clouds for {len(est_paths)} estimates; "
            "give one cloud per estimate"
        )
    if est_cloud_paths and gt_cloud_path is None:
        raise EvaluationError("--est-cloud needs --gt-cloud")
    if gt_cloud_path is not None and not est_cloud_paths:
        raise EvaluationError("--gt-cloud needs --est-cloud (one per estimate)")

    def read(p):
        f = detect_format(p) if fmt == "auto" else fmt
        return read_trajectory(p, fmt=f, sort=sort), f

    loaded = []
    for p in [Path(gt_path), *est_paths]:
        if on_read is not None:
            on_read(str(p))
        loaded.append(read(p))
    gt, gt_fmt = loaded[0]
    ests = []
    for p, (t, f) in zip(est_paths, loaded[1:]):
        if (f == "kitti") != (gt_fmt == "kitti"):
            raise EvaluationError(
                f"{p if f == 'kitti' else gt_path} is KITTI (no timestamps) but "
                f"{gt_path if f == 'kitti' else p} is stamped; KITTI files can only be compared with KITTI files"
            )
        if f == "kitti":
            check_same_length(gt, t, (str(gt_path), str(p)))
        ests.append(t)
    gt_cloud = None
    clouds = [None] * len(est_paths)
    if gt_cloud_path is not None:
        clouds = []
        for p in [Path(gt_cloud_path), *est_cloud_paths]:
            if on_read is not None:
                on_read(str(p))
            clouds.append(read_ply(p))
        gt_cloud, clouds = clouds[0], clouds[1:]
    logs = [None] * len(est_paths)
    if timing:
        logs = []
        for p in est_paths:
            tp = find_timing_log(p)
            logs.append(None if tp is None else read_timing_log(tp))
    names = display_names(est_paths)
    cloud_sources = [str(p) for p in est_cloud_paths] or [None] * len(est_paths)
    estimates = []
    for n, t, c, lg, p, cs in zip(names, ests, clouds, logs, est_paths, cloud_sources):
        method, run = split_method_run(p.resolve().as_posix())
        if run == "1" and method == p.resolve().as_posix():  # no run marker: the display name is the method
            method = n
        estimates.append(Estimate(n, t, c, lg, method=method, run=run, source=str(p), cloud_source=cs))
    return evaluate(gt, estimates, config, gt_cloud=gt_cloud, gt_name=sequence_name(Path(gt_path)),
                    progress=progress, gt_source=str(gt_path))

"""The high-level evaluate(): several methods x runs, names, the report files and the plots."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from geoexplore.errors import EvaluationError
from geoexplore.eval.evaluate import (
    Estimate,
    EvalConfig,
    display_names,
    evaluate,
    sequence_name,
    split_method_run,
    write_report,
)
from geoexplore.eval.speed import parse_timing_log
from geoexplore.geometry import Sim3, Trajectory


def world(seed=0, n=200):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.1
    gt = Trajectory.from_positions(t, np.c_[2 * np.cos(t / 3), np.sin(t / 2), 0.2 * t])
    cloud = rng.uniform([-3, -3, 0], [3, 3, 4], (3000, 3))
    return gt, cloud


def run_of(gt, cloud, seed, noise, ms=30.0):
    rng = np.random.default_rng(seed)
    S = Sim3(float(rng.uniform(0.3, 3)), Rotation.random(random_state=seed).as_matrix(), rng.normal(0, 3, 3))
    P = S.apply_pose(gt.poses_se3)
    P[:, :3, 3] += S.s * rng.normal(0, noise, (len(gt), 3))
    pts = S.apply(cloud[:500] + rng.normal(0, noise, (500, 3)))
    log = parse_timing_log("frame,timestamp,ms,state,keyframe\n0,0,200,not_initialized,0\n"
                           + "".join(f"{i},{i / 10},{ms},ok,0\n" for i in range(1, 11)))
    return Trajectory(gt.timestamps, P), pts, log


def test_methods_and_runs_table():
    gt, cloud = world()
    ests = []
    for method, noise in (("orb", 0.01), ("dso", 0.05)):
        for run in (1, 2, 3):
            traj, pts, log = run_of(gt, cloud, seed=10 * run + len(method), noise=noise, ms=20.0 + run)
            ests.append(Estimate(f"{method}_run{run}", traj, pts, log))
    rep = evaluate(gt, ests, EvalConfig(), gt_cloud=cloud, gt_name="room")
    assert [r.name for r in rep.results] == [e.name for e in ests]
    rows = rep.summary_rows()
    assert [(r["method"], r["runs"]) for r in rows] == [("orb", 3), ("dso", 3)]
    orb_rmse = sorted(r.ape.stats.rmse for r in rep.results[:3])
    assert rows[0]["ape_rmse"] == orb_rmse[1]
    assert rows[0]["ape_rmse"] < rows[1]["ape_rmse"]
    assert rows[0]["n_points"] == 500 and rows[0]["fps"] == pytest.approx(10 / 0.22)
    # each cloud moved with its own trajectory's alignment: the errors stay at the noise level
    assert all(r.cloud.stats.median < 0.05 for r in rep.results[:3])
    doc = rep.as_dict()
    assert list(doc["results"][0]) == ["name", "ape", "alignment", "cloud", "speed"]
    json.dumps(doc, allow_nan=False)


def test_cloud_needs_gt_cloud():
    gt, cloud = world()
    traj, pts, _ = run_of(gt, cloud, 1, 0.01)
    with pytest.raises(EvaluationError, match="--gt-cloud"):
        evaluate(gt, [Estimate("a", traj, pts)])
    with pytest.raises(EvaluationError, match="no estimate"):
        evaluate(gt, [])


def test_bad_config():
    for kw in ({"align": "affine"}, {"n_align": 0}, {"max_diff": -1}, {"sample": 0}, {"offset": float("nan")}):
        with pytest.raises(EvaluationError):
            EvalConfig(**kw)


def test_names():
    assert split_method_run("orb_run2") == ("orb", "2")
    assert split_method_run("orb-run-12") == ("orb", "12")
    assert split_method_run("/x/orb/run1/trajectory.txt") == ("orb", "1")
    assert split_method_run("run3/keyframes") == ("keyframes", "3")
    assert split_method_run("dso.run4.txt") == ("dso", "4")
    assert split_method_run("V1_01_easy") == ("V1_01_easy", "1")
    assert display_names(["a/x/traj.txt", "b/x/traj.txt"]) == ["a/x/traj", "b/x/traj"]
    assert display_names(["/r/orb.txt", "/r/dso.txt"]) == ["orb", "dso"]
    assert display_names(["/r/e.txt", "/r/e.txt"]) == ["r/e", "r/e#2"]
    assert sequence_name("V1_01_easy/mav0/state_groundtruth_estimate0/data.csv") == "V1_01_easy"
    assert sequence_name("/x/gt.txt") == "gt"


def test_write_report_overwrite_policy(tmp_path):
    gt, cloud = world()
    traj, pts, _ = run_of(gt, cloud, 1, 0.01)
    rep = evaluate(gt, [Estimate("a", traj)])
    out = write_report(rep, tmp_path / "res", plots=False)
    assert sorted(p.name for p in out.iterdir()) == ["per_estimate.csv", "results.json", "results.md",
                                                     "summary.csv"]
    write_report(rep, out, plots=False)  # a previous result is replaced
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "keep.txt").write_text("x")
    with pytest.raises(EvaluationError, match="not an earlier evaluation output"):
        write_report(rep, tmp_path / "other")
    assert (tmp_path / "other" / "keep.txt").exists()


def test_figures_are_pngs():
    gt, cloud = world()
    ests = [Estimate(f"m{k}", *run_of(gt, cloud, k, 0.02)[:2]) for k in range(2)]
    figs = evaluate(gt, ests, gt_cloud=cloud).figures()
    assert sorted(figs) == ["fig09_trajectories.png", "fig10_error_over_time.png", "fig11_ape_boxplot.png",
                            "fig12_cloud_topdown.png", "fig13_cloud_error_boxplot.png"]
    assert all(v[:8] == b"\x89PNG\r\n\x1a\n" for v in figs.values())


def test_import_stays_light():
    """The evaluate path imports numpy only: scipy (KD-tree), matplotlib and tqdm wait until they are needed.

    Start-up is most of a ``geoexplore evaluate`` run on trajectories (benchmarks/bench_ape.py).
    """
    import subprocess
    import sys

    code = ("import sys, geoexplore.cli.main, geoexplore.eval.evaluate, geoexplore.cli.evaluate_cmd, geoexplore.io; "
            "print([m for m in ('matplotlib', 'tqdm', 'cv2', 'scipy') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"

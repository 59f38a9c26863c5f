"""Bigger checks, marked slow: full-size real trajectories against evo, and the 1M-point cloud."""

import json
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from geoexplore.eval.ape import ape
from geoexplore.geometry import Sim3, Trajectory

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("seq", ["MH_01_easy", "V2_01_easy"])
def test_full_real_trajectory_agrees_with_evo_all_modes(shared_data, tmp_path, seq):
    fi = pytest.importorskip("evo.tools.file_interface")
    sync = pytest.importorskip("evo.core.sync")
    metrics = pytest.importorskip("evo.core.metrics")
    from geoexplore.io import read_tum, write_tum

    src = shared_data / "euroc_trajectories" / f"{seq}.txt"
    gt = read_tum(src)
    rng = np.random.default_rng(42)
    S = Sim3(1.7, Rotation.random(random_state=rng).as_matrix(), [5.0, -3.0, 2.0])
    idx = np.arange(0, len(gt), 4)
    P = S.apply_pose(gt.poses_se3[idx])
    P[:, :3, 3] += rng.normal(0, 0.05, (idx.size, 3))
    dt = float(np.median(np.diff(gt.timestamps)))
    est_file = write_tum(tmp_path / "est.txt", Trajectory(gt.timestamps[idx] + 3.0 + rng.uniform(-0.2, 0.2, idx.size)
                                                          * dt, P))
    est = read_tum(est_file)
    evo_gt, evo_est = fi.read_tum_trajectory_file(str(src)), fi.read_tum_trajectory_file(str(est_file))
    for mode in ("sim3", "se3", "scale", "none"):
        res = ape(gt, est, align=mode, max_diff=0.4 * dt, offset=-3.0)
        r, e = sync.associate_trajectories(evo_gt, evo_est, max_diff=0.4 * dt, offset_2=-3.0)
        if mode != "none":
            e.align(r, correct_scale=mode == "sim3", correct_only_scale=mode == "scale")
        m = metrics.APE(metrics.PoseRelation.translation_part)
        m.process_data((r, e))
        assert res.n_matched == r.num_poses
        for k, v in m.get_all_statistics().items():
            np.testing.assert_allclose(getattr(res.stats, k), v, rtol=1e-9, err_msg=f"{mode} {k}")


def test_million_point_cloud_process_equals_plain_ckdtree(tmp_path):
    from geoexplore.io import write_ply, write_tum

    rng = np.random.default_rng(0)
    n = 2000
    t = np.arange(n) * 0.05
    gt = Trajectory.from_positions(t, np.c_[3 * np.cos(t / 9), 2 * np.sin(t / 7), 1 + 0.2 * np.sin(t)])
    S = Sim3(0.4, Rotation.random(random_state=1).as_matrix(), [1.0, 2.0, 3.0])
    write_tum(tmp_path / "gt.txt", gt)
    write_tum(tmp_path / "est.txt", Trajectory(t, S.apply_pose(gt.poses_se3)))
    cloud = rng.uniform([-10, -8, 0], [10, 8, 5], (1_000_000, 3))
    est = S.apply(cloud[:300_000] + rng.normal(0, 0.02, (300_000, 3)))
    write_ply(tmp_path / "gt.ply", cloud)
    write_ply(tmp_path / "est.ply", est)
    proc = subprocess.run([sys.executable, "-m", "geoexplore", "evaluate", str(tmp_path / "gt.txt"),
                           str(tmp_path / "est.txt"), "--gt-cloud", str(tmp_path / "gt.ply"), "--est-cloud",
                           str(tmp_path / "est.ply"), "--json"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    res = json.loads(proc.stdout)["results"][0]
    al = res["alignment"]
    aligned = al["scale"] * (est @ np.array(al["rotation"]).T) + np.array(al["translation"])
    d, _ = cKDTree(cloud).query(aligned, workers=-1)
    assert res["cloud"]["n_points"] == 300_000
    assert res["cloud"]["median"] == float(np.median(d))
    assert res["cloud"]["max"] == float(d.max()) and res["cloud"]["min"] == float(d.min())
    assert res["cloud"]["mean"] == pytest.approx(float(d.mean()), rel=1e-12)

"""``geoexplore evaluate``: the JSON contract, tables, --out, progress, and every bad-input case.

Bad input must give one line on stderr, exit 1, nothing on stdout and no output
directory. The commands run in-process through ``geoexplore.cli.main.main``; one
runs as a real subprocess to show there is no traceback.
"""

import json
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from geoexplore.cli.main import main
from geoexplore.geometry import Sim3, Trajectory
from geoexplore.io import write_ply, write_tum


def run_cli(capsys, *argv):
    code = main(["evaluate", *map(str, argv)])
    out, err = capsys.readouterr()
    return code, out, err


def make_pair(tmp_path, n=300, seed=0, noise=0.01, name="est.txt", scale=0.5):
    rng = np.random.default_rng(seed)
    t = 1403715273.0 + np.arange(n) * 0.05
    xyz = np.c_[3 * np.cos(t / 4), 2 * np.sin(t / 3), 1 + 0.3 * np.sin(t)]
    q = Rotation.from_rotvec(np.c_[0 * t, 0 * t, t / 5]).as_quat()
    gt = Trajectory.from_tum_arrays(t, xyz, q)
    S = Sim3(scale, Rotation.random(random_state=seed).as_matrix(), rng.normal(0, 2, 3))  # world -> SLAM
    P = S.apply_pose(gt.poses_se3)
    P[:, :3, 3] += rng.normal(0, noise * scale, (n, 3))
    est = Trajectory(t + rng.uniform(-0.003, 0.003, n), P)
    return write_tum(tmp_path / "gt.txt", gt), write_tum(tmp_path / name, est), S


def write_clouds(tmp_path, S, n_gt=4000, n_est=800, seed=1, name="est.ply"):
    rng = np.random.default_rng(seed)
    gt = rng.uniform([-4, -3, 0], [4, 3, 2], (n_gt, 3))
    est = S.apply(gt[:n_est] + rng.normal(0, 0.01, (n_est, 3)))
    return write_ply(tmp_path / "gt.ply", gt), write_ply(tmp_path / name, est)


# --- the contract ------------------------------------------------------------------


def test_json_contract_and_evo_agreement(tmp_path, capsys):
    gt, est, S = make_pair(tmp_path)
    gtc, estc = write_clouds(tmp_path, S)
    code, out, err = run_cli(capsys, gt, est, "--json", "--gt-cloud", gtc, "--est-cloud", estc)
    assert code == 0, err
    doc = json.loads(out)  # exactly one JSON object
    assert list(doc) == ["results"] and len(doc["results"]) == 1
    r = doc["results"][0]
    assert r["name"] == "est"
    assert set(r["ape"]) == {"rmse", "mean", "median", "std", "min", "max", "sse", "n_matched"}
    assert set(r["alignment"]) == {"scale", "rotation", "translation"}
    assert np.shape(r["alignment"]["rotation"]) == (3, 3) and np.shape(r["alignment"]["translation"]) == (3,)
    assert set(r["cloud"]) == {"n_points", "median", "mean", "rmse", "std", "min", "max", "model", "gt_spacing"}
    assert r["cloud"]["model"] == "nn" and r["cloud"]["gt_spacing"] > 0
    assert r["cloud"]["n_points"] == 800 and r["cloud"]["median"] < 0.03
    assert r["alignment"]["scale"] == pytest.approx(1 / S.s, rel=1e-2)

    sync = pytest.importorskip("evo.core.sync")
    metrics = pytest.importorskip("evo.core.metrics")
    from evo.tools import file_interface

    ref, e = sync.associate_trajectories(file_interface.read_tum_trajectory_file(str(gt)),
                                         file_interface.read_tum_trajectory_file(str(est)))
    e.align(ref, correct_scale=True)
    m = metrics.APE(metrics.PoseRelation.translation_part)
    m.process_data((ref, e))
    for k, v in m.get_all_statistics().items():
        assert r["ape"][k] == pytest.approx(v, rel=1e-9)
    assert r["ape"]["n_matched"] == ref.num_poses


def test_several_estimates_in_order_and_table(tmp_path, capsys):
    gt, est1, _ = make_pair(tmp_path, name="orb_run1.txt", seed=0)
    _, est2, _ = make_pair(tmp_path, name="orb_run2.txt", seed=0, noise=0.05)
    code, out, err = run_cli(capsys, gt, est1, est2, "--json", "--align", "se3")
    assert code == 0, err
    names = [r["name"] for r in json.loads(out)["results"]]
    assert names == ["orb_run1", "orb_run2"]
    assert all(r["alignment"]["scale"] == 1.0 for r in json.loads(out)["results"])
    code, out, err = run_cli(capsys, gt, est1, est2)
    assert code == 0 and "orb_run1" in out and "rmse" in out and not out.lstrip().startswith("{")


@pytest.mark.parametrize("mode", ["sim3", "se3", "scale", "none"])
def test_align_modes_and_n_align(tmp_path, capsys, mode):
    gt, est, _ = make_pair(tmp_path, scale=1.0)
    code, out, _ = run_cli(capsys, gt, est, "--json", "--align", mode, "--n-align", "50")
    assert code == 0
    r = json.loads(out)["results"][0]
    if mode in ("none", "scale"):
        assert r["alignment"]["rotation"] == np.eye(3).tolist()
    if mode in ("sim3", "se3"):  # Umeyama on all poses minimises the SSE over all poses
        full = json.loads(run_cli(capsys, gt, est, "--json", "--align", mode)[1])["results"][0]
        assert full["ape"]["rmse"] < 0.03 <= r["ape"]["rmse"]


def test_out_dir_with_plots(tmp_path, capsys):
    gt, est, S = make_pair(tmp_path)
    gtc, estc = write_clouds(tmp_path, S)
    out_dir = tmp_path / "res"
    code, out, err = run_cli(capsys, gt, est, "--gt-cloud", gtc, "--est-cloud", estc, "--out", out_dir, "--plots",
                             "--json")
    assert code == 0, err
    files = sorted(p.name for p in out_dir.iterdir())
    assert files == sorted(["results.json", "results.md", "summary.csv", "per_estimate.csv",
                            "fig09_trajectories.png", "fig10_error_over_time.png", "fig11_ape_boxplot.png",
                            "fig12_cloud_topdown.png", "fig13_cloud_error_boxplot.png"])
    assert json.loads((out_dir / "results.json").read_text()) == json.loads(out)
    for png in out_dir.glob("*.png"):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000
    assert "| sequence | method |" in (out_dir / "results.md").read_text()
    # a second run into the same result directory replaces it
    assert run_cli(capsys, gt, est, "--out", out_dir)[0] == 0
    assert not (out_dir / "fig09_trajectories.png").exists()


def test_out_dir_is_atomic_when_plotting_fails(tmp_path, capsys, monkeypatch):
    from geoexplore.eval import plots

    gt, est, _ = make_pair(tmp_path)
    monkeypatch.setattr(plots, "plot_ape_boxplot", lambda *a, **k: 1 / 0)
    with pytest.raises(ZeroDivisionError):
        main(["evaluate", str(gt), str(est), "--out", str(tmp_path / "res"), "--plots"])
    assert not (tmp_path / "res").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".res")]


def test_timing_log_beside_estimate_gives_speed(tmp_path, capsys):
    gt, est, _ = make_pair(tmp_path)
    (tmp_path / "timing.csv").write_text("frame,timestamp,ms,state,keyframe\n0,0,500,not_initialized,0\n"
                                         "1,0.05,40,ok,1\n2,0.1,60,ok,0\n")
    code, out, _ = run_cli(capsys, gt, est, "--json")
    speed = json.loads(out)["results"][0]["speed"]
    assert speed["fps"] == pytest.approx(2 / 0.1) and speed["n_init_frames"] == 1


def test_sampled_cloud_is_seeded(tmp_path, capsys):
    gt, est, S = make_pair(tmp_path)
    gtc, estc = write_clouds(tmp_path, S)
    args = (gt, est, "--gt-cloud", gtc, "--est-cloud", estc, "--sample", "100", "--json")
    a = json.loads(run_cli(capsys, *args, "--seed", "3")[1])["results"][0]["cloud"]
    b = json.loads(run_cli(capsys, *args, "--seed", "3")[1])["results"][0]["cloud"]
    c = json.loads(run_cli(capsys, *args, "--seed", "4")[1])["results"][0]["cloud"]
    assert a == b and a != c and a["n_points"] == 800


def test_progress_bar_on_a_terminal(monkeypatch, capsys):
    import time

    from geoexplore.cli import evaluate_cmd

    quick = evaluate_cmd._Progress(enabled=True)  # as on a terminal
    quick.reading("gt.txt")
    quick(100, 100)
    quick.close()
    assert capsys.readouterr().err == ""  # work under half a second shows nothing
    slow = evaluate_cmd._Progress(enabled=True)
    slow.reading("big.txt")
    time.sleep(0.8)  # one long call (e.g. parsing): the bar shows up meanwhile
    err = capsys.readouterr().err
    slow(50, 100)
    slow.close()
    assert "reading big.txt" in err


# --- bad input: one line, exit 1, no partial output -----------------------------------

TUM_LINES = "".join(f"{1000 + 0.05 * i:.2f} {np.cos(i / 5):.4f} {np.sin(i / 7):.4f} {0.01 * i:.3f} 0 0 0 1\n"
                    for i in range(60))


def bad_case(tmp_path, case):
    """Return (argv, expected substring) for a bad-input case."""
    gt = tmp_path / "gt.txt"
    gt.write_text(TUM_LINES)
    est = tmp_path / "est.txt"
    lines = TUM_LINES.splitlines(keepends=True)
    if case == "empty":
        est.write_text("")
        return [gt, est], "empty"
    if case == "malformed":
        est.write_text("".join(lines[:6]) + "1000.30 1 2 3\n" + "".join(lines[7:]))
        return [gt, est], "line 7"
    if case == "nan":
        est.write_text("".join(lines[:3]) + "1000.15 nan 0 0 0 0 0 1\n" + "".join(lines[4:]))
        return [gt, est], "line 4"
    if case == "inf":
        est.write_text("".join(lines[:3]) + "1000.15 inf 0 0 0 0 0 1\n" + "".join(lines[4:]))
        return [gt, est], "inf"
    if case == "non_monotonic":
        est.write_text("".join(lines[:5]) + lines[7] + lines[6] + lines[5] + "".join(lines[8:]))
        return [gt, est], "--sort"
    if case == "duplicate":
        est.write_text("".join(lines[:5]) + lines[5].replace(" 0 0 0 1", " 0 0 1 0") + "".join(lines[5:]))
        return [gt, est], "duplicate"
    if case == "nanoseconds":
        est.write_text("".join(f"{int(float(ln.split()[0]) * 1e9)} {' '.join(ln.split()[1:])}\n" for ln in lines))
        return [gt, est], "nanoseconds"
    if case == "no_match":
        est.write_text("".join(f"{float(ln.split()[0]) + 500:.2f} {' '.join(ln.split()[1:])}\n" for ln in lines))
        return [gt, est], "--offset"
    if case == "few_matches":
        est.write_text("".join(lines[:2]))
        return [gt, est], "at least 3 matched poses, got 2"
    if case == "degenerate":
        line = "".join(f"{1000 + 0.05 * i:.2f} {i} {2 * i} 0 0 0 0 1\n" for i in range(60))
        gt.write_text(line)
        est.write_text(line)
        return [gt, est], "collinear"
    if case == "ply_no_vertices":
        est.write_text(TUM_LINES)
        (tmp_path / "g.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\n"
                                        "property float y\nproperty float z\nend_header\n")
        write_ply(tmp_path / "e.ply", np.ones((4, 3)))
        return [gt, est, "--gt-cloud", tmp_path / "g.ply", "--est-cloud", tmp_path / "e.ply"], "no vertices"
    if case == "kitti_lengths":
        row = "1 0 0 {x} 0 1 0 0 0 0 1 0\n"
        gt.write_text("".join(row.format(x=i) for i in range(10)))
        est.write_text("".join(row.format(x=i) for i in range(9)))
        return [gt, est], "same length"
    if case == "cloud_count":
        est.write_text(TUM_LINES)
        write_ply(tmp_path / "g.ply", np.ones((4, 3)))
        return [gt, est, est, "--gt-cloud", tmp_path / "g.ply", "--est-cloud", tmp_path / "g.ply"], "one per EST"
    if case == "plots_without_out":
        est.write_text(TUM_LINES)
        return [gt, est, "--plots"], "--plots needs --out"
    if case == "sample_without_clouds":
        est.write_text(TUM_LINES)
        return [gt, est, "--sample", "10"], "--sample applies to clouds"
    if case == "missing_file":
        return [gt, tmp_path / "nope.txt"], "nope.txt"
    raise AssertionError(case)


BAD_CASES = ["empty", "malformed", "nan", "inf", "non_monotonic", "duplicate", "nanoseconds", "no_match",
             "few_matches", "degenerate", "ply_no_vertices", "kitti_lengths", "cloud_count", "missing_file",
             "plots_without_out", "sample_without_clouds"]


@pytest.mark.parametrize("case", BAD_CASES)
def test_bad_input_gives_one_line_and_exit_1(tmp_path, capsys, case):
    argv, expected = bad_case(tmp_path, case)
    out_dir = tmp_path / "res"
    extra = [] if case == "plots_without_out" else ["--out", out_dir, "--plots"]
    code, out, err = run_cli(capsys, *argv, "--json", *extra)
    assert code == 1
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("geoexplore evaluate: error: ")
    assert expected in lines[0], lines[0]
    assert not out_dir.exists()


def test_no_match_message_says_how_far_apart(tmp_path, capsys):
    argv, _ = bad_case(tmp_path, "no_match")
    err = run_cli(capsys, *argv)[2]
    assert "497.050 s apart" in err and "--offset -500.000000" in err  # end of one to start of other
    argv2 = [*argv, "--offset", "-500"]
    assert run_cli(capsys, *argv2)[0] == 0


def test_sort_flag_accepts_unsorted_stamps(tmp_path, capsys):
    argv, _ = bad_case(tmp_path, "non_monotonic")
    code, out, err = run_cli(capsys, *argv, "--sort", "--json")
    assert code == 0, err
    assert json.loads(out)["results"][0]["ape"]["n_matched"] == 60


def test_subprocess_bad_input_has_no_traceback(tmp_path):
    argv, _ = bad_case(tmp_path, "malformed")
    proc = subprocess.run([sys.executable, "-m", "geoexplore", "evaluate", *map(str, argv)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr and proc.stdout == ""
    assert proc.stderr.count("\n") == 1 and "line 7" in proc.stderr


def test_subprocess_json_is_one_object(tmp_path):
    gt, est, _ = make_pair(tmp_path, n=100)
    proc = subprocess.run([sys.executable, "-m", "geoexplore", "evaluate", str(gt), str(est), "--json"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["results"][0]["ape"]["n_matched"] == 100
    assert proc.stderr == ""



# --- other formats ---------------------------------------------------------------------


def test_euroc_csv_ground_truth_against_tum_estimate(shared_data, tmp_path, capsys):
    """The real EuRoC ASL ground truth (ns stamps, wxyz) against a TUM estimate, checked with evo's reader."""
    from geoexplore.io import read_euroc_groundtruth

    fi = pytest.importorskip("evo.tools.file_interface")
    sync = pytest.importorskip("evo.core.sync")
    metrics = pytest.importorskip("evo.core.metrics")
    csv_path = shared_data / "euroc_v101_static" / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    gt = read_euroc_groundtruth(csv_path)
    rng = np.random.default_rng(0)
    P = gt.poses_se3.copy()
    P[:, :3, 3] += rng.normal(0, 0.01, (len(gt), 3))
    est = write_tum(tmp_path / "est.txt", Trajectory(gt.timestamps + 0.001, P))
    code, out, err = run_cli(capsys, csv_path, est, "--json", "--align", "se3")
    assert code == 0, err
    r = json.loads(out)["results"][0]
    ref, e = sync.associate_trajectories(fi.read_euroc_csv_trajectory(str(csv_path)),
                                         fi.read_tum_trajectory_file(str(est)))
    e.align(ref)
    m = metrics.APE(metrics.PoseRelation.translation_part)
    m.process_data((ref, e))
    assert r["ape"]["n_matched"] == len(gt) == ref.num_poses
    for k, v in m.get_all_statistics().items():
        assert r["ape"][k] == pytest.approx(v, rel=1e-9)


def test_kitti_pair(tmp_path, capsys):
    rng = np.random.default_rng(2)
    n = 50
    R = Rotation.from_rotvec(np.c_[np.zeros(n), np.zeros(n), np.linspace(0, 2, n)]).as_matrix()
    xyz = np.c_[np.cos(np.linspace(0, 3, n)), np.sin(np.linspace(0, 3, n)), 0.1 * np.arange(n)]
    noisy = xyz + rng.normal(0, 0.01, (n, 3))
    for name, p in (("gt.txt", xyz), ("est.txt", 2.0 * noisy)):
        rows = np.concatenate([R, p[:, :, None]], axis=2).reshape(n, 12)
        (tmp_path / name).write_text("".join(" ".join(f"{v:.9f}" for v in row) + "\n" for row in rows))
    code, out, err = run_cli(capsys, tmp_path / "gt.txt", tmp_path / "est.txt", "--json")
    assert code == 0, err
    r = json.loads(out)["results"][0]
    assert r["ape"]["n_matched"] == n and r["alignment"]["scale"] == pytest.approx(0.5, rel=0.02)
    (tmp_path / "tum").mkdir()
    code, _, err = run_cli(capsys, tmp_path / "gt.txt", make_pair(tmp_path / "tum", n=20)[1], "--json")
    assert code == 1 and "KITTI" in err


def test_cloud_model_plane(tmp_path, capsys):
    gt, est, S = make_pair(tmp_path)
    gtc, estc = write_clouds(tmp_path, S)
    args = (gt, est, "--gt-cloud", gtc, "--est-cloud", estc)
    nn = json.loads(run_cli(capsys, *args, "--json")[1])["results"][0]["cloud"]
    plane = json.loads(run_cli(capsys, *args, "--json", "--cloud-model", "plane")[1])["results"][0]["cloud"]
    assert (nn["model"], plane["model"]) == ("nn", "plane") and nn["gt_spacing"] == plane["gt_spacing"]
    assert plane["median"] <= nn["median"]
    code, out, _ = run_cli(capsys, *args, "--cloud-model", "plane")
    assert code == 0 and "cloud distances: distance to the local plane of the 6 nearest" in out
    with pytest.raises(SystemExit):  # argparse's one-line usage error
        run_cli(capsys, *args, "--cloud-model", "mesh")
    assert "--cloud-model: invalid choice: 'mesh'" in capsys.readouterr().err


def test_cli_cloud_model_choices_are_the_librarys():
    from geoexplore.cli.evaluate_cmd import CLOUD_MODEL_CHOICES
    from geoexplore.eval.cloud import CLOUD_MODELS

    assert CLOUD_MODEL_CHOICES == CLOUD_MODELS  # the CLI copies them so that its import stays cheap

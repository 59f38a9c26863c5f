"""`geoexplore sim record`: the EuRoC ASL output, its agreement with the ground truth, and bad input."""

import json

import numpy as np
import pytest

from geoexplore.cli.main import main
from geoexplore.geometry import ARDRONE_FRONT, Trajectory
from geoexplore.geometry.transforms import T_BODY_CAM
from geoexplore.sim.patterns import level_poses, resample


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec") / "room_orbit"
    rc = main(["sim", "record", "--world", "room", "--trajectory", "orbit", "--duration", "2", "--rate", "10",
               "--depth", "--gt-points", "3000", "--no-progress", "--out", str(out)])
    assert rc == 0
    return out


@pytest.fixture(scope="module")
def room():
    from geoexplore.sim.world import load_world

    return load_world("room")


def test_layout_and_io_reader(seq):
    from geoexplore.io import open_sequence

    for rel in ["mav0/cam0/data.csv", "mav0/cam0/sensor.yaml", "mav0/state_groundtruth_estimate0/data.csv",
                "mav0/depth0/data.csv", "gt_cloud.ply", "world.json"]:
        assert (seq / rel).is_file(), rel
    s = open_sequence(seq)
    assert len(s) == 21 and s.rate_hz == 10
    np.testing.assert_allclose(s.timestamps, np.arange(21) / 10, atol=1e-9)
    c = s.camera
    assert (c.width, c.height, c.fx, c.cx, c.cy) == (640, 360, ARDRONE_FRONT.fx, 320.5, 180.5)
    np.testing.assert_allclose(s.T_body_cam, T_BODY_CAM, atol=1e-12)
    gt = s.groundtruth
    assert len(gt) == 401 and np.allclose(np.diff(gt.timestamps), 1 / 200)
    img = s.image(0)
    assert img.shape == (360, 640) and img.dtype == np.uint8 and img.std() > 10
    assert len(list((seq / "mav0/depth0/data").glob("*.png"))) == 21
    info = json.loads((seq / "world.json").read_text())
    assert info["world"] == "room" and info["pattern"]["name"] == "orbit" and info["n_frames"] == 21
    assert info["omega"] == {"lo": [-4.0, -4.0, 0.0], "hi": [4.0, 4.0, 4.0]}


def test_evo_reads_groundtruth(seq):
    from evo.tools import file_interface

    from geoexplore.io import read_euroc_groundtruth

    traj = file_interface.read_euroc_csv_trajectory(str(seq / "mav0/state_groundtruth_estimate0/data.csv"))
    ours = read_euroc_groundtruth(seq / "mav0/state_groundtruth_estimate0/data.csv")
    np.testing.assert_allclose(traj.positions_xyz, ours.positions_xyz, atol=1e-9)
    np.testing.assert_allclose(traj.timestamps, ours.timestamps, atol=1e-9)


def test_depth_agrees_with_groundtruth_cloud(seq):
    """Project the ground-truth cloud with the ground-truth camera poses: it lands where depth0 says."""
    from geoexplore.io import open_sequence, read_ply
    from geoexplore.io.images import _cv2

    s = open_sequence(seq)
    cloud = read_ply(seq / "gt_cloud.ply")
    cams = resample(s.groundtruth_cam, s.timestamps)
    cv2 = _cv2()
    near, in_front = [], []
    for i in (0, 10, 20):
        depth = cv2.imread(str(seq / "mav0/depth0/data" / s.image_paths[i].name), cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.uint16
        T_cw = np.linalg.inv(cams.poses_se3[i])
        pc = cloud @ T_cw[:3, :3].T + T_cw[:3, 3]
        uv, ok = s.camera.project(pc)
        ok &= s.camera.in_image(uv, 1)
        u, v = np.rint(uv[ok]).astype(int).T
        d = depth[v, u] / 1000.0
        z = pc[ok, 2]
        valid = d > 0
        near.append(np.abs(z[valid] - d[valid]) < 0.03)
        in_front.append(z[valid] < d[valid] - 0.05)  # a point in front of the rendered surface = misregistration
    near, in_front = np.concatenate(near), np.concatenate(in_front)
    print(f"{len(near)} points, {near.mean():.3f} within 3 cm, {in_front.mean():.4f} in front")
    assert len(near) > 300
    assert near.mean() > 0.5 and in_front.mean() < 0.02


def _write_tum(path, t, poses):
    from geoexplore.io import write_tum

    write_tum(path, Trajectory(t, poses))


def _run(capsys, *argv):
    rc = main(["sim", "record", "--world", "room", "--no-progress", "--gt-points", "100", *argv])
    err = capsys.readouterr().err.strip().splitlines()
    return rc, err


def test_bad_trajectory_files(tmp_path, capsys):
    bad = tmp_path / "bad.txt"
    bad.write_text("# t x y z qx qy qz qw\n0 1 2 3 0 0 0 1\n0.1 1 2\n")
    rc, err = _run(capsys, "--trajectory", str(bad), "--out", str(tmp_path / "o1"))
    assert rc == 1 and len(err) == 1 and "bad.txt" in err[0] and "line 3" in err[0]
    short = tmp_path / "short.txt"
    short.write_text("0 0 0 1 0 0 0 1\n")
    rc, err = _run(capsys, "--trajectory", str(short), "--out", str(tmp_path / "o2"))
    assert rc == 1 and len(err) == 1 and "too short" in err[0]
    rc, err = _run(capsys, "--trajectory", str(tmp_path / "missing.txt"), "--out", str(tmp_path / "o3"))
    assert rc == 1 and len(err) == 1 and "missing.txt" in err[0]
    assert not any(p.name.startswith(("o1", "o2", "o3", ".o")) for p in tmp_path.iterdir())


def test_colliding_and_leaving_trajectories_say_when_and_where(tmp_path, capsys):
    t = np.linspace(0, 3, 31)
    # straight at the room's pillar (centre (-1.5, -1.2), radius 0.2) at 1 m/s from x = -3.5
    pos = np.column_stack([-3.5 + t, np.full_like(t, -1.2), np.full_like(t, 1.0)])
    f = tmp_path / "hit.txt"
    _write_tum(f, t, level_poses(pos, np.zeros_like(t)))
    rc, err = _run(capsys, "--trajectory", str(f), "--out", str(tmp_path / "o"))
    assert rc == 1 and len(err) == 1 and "collides" in err[0]
    # the body (radius 0.25) meets the pillar when its centre is at x = -1.5 - 0.45, i.e. t = 1.55 s
    assert "t=1.55 s" in err[0] and "(-1.95, -1.20, 1.00)" in err[0]
    pos = np.column_stack([np.zeros_like(t), 2.0 * t, np.full_like(t, 1.0)])  # leaves y = 4 at t = 2 s
    f2 = tmp_path / "leave.txt"
    _write_tum(f2, t, level_poses(pos, np.zeros_like(t)))
    rc, err = _run(capsys, "--trajectory", str(f2), "--out", str(tmp_path / "o"))
    assert rc == 1 and len(err) == 1 and "leaves" in err[0] and "t=2.10 s" in err[0]
    assert not (tmp_path / "o").exists()


def test_bad_noise_fails_before_any_work(tmp_path, capsys):
    rc, err = _run(capsys, "--trajectory", "orbit", "--noise", "blur_px=2,sparkle=1", "--out", str(tmp_path / "o"))
    assert rc == 1 and len(err) == 1 and "sparkle" in err[0]
    assert list(tmp_path.iterdir()) == []


def test_existing_output_refused(tmp_path, capsys):
    out = tmp_path / "exists"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    rc, err = _run(capsys, "--trajectory", "orbit", "--duration", "1", "--out", str(out))
    assert rc == 1 and len(err) == 1 and "exists" in err[0] and "--overwrite" in err[0]
    assert (out / "keep.txt").read_text() == "mine"
    rc, err = _run(capsys, "--trajectory", "orbit", "--duration", "0.5", "--rate", "4", "--overwrite",
                   "--out", str(out))
    assert rc == 0 and not (out / "keep.txt").exists() and len(list((out / "mav0/cam0/data").iterdir())) == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["exists"]  # no temporary or old copies left


def test_api_atomic_on_failure_and_progress(tmp_path, room):
    from geoexplore.sim.recorder import RecordConfig, record_sequence

    t = np.linspace(0, 1, 11)
    pos = np.column_stack([-0.5 + 0.3 * t, np.zeros_like(t), np.full_like(t, 1.0)])
    traj = Trajectory(t, level_poses(pos, np.zeros_like(t)))
    calls = []

    def progress(done, total):
        calls.append((done, total))
        if done == 3:
            raise RuntimeError("stop here")

    out = tmp_path / "seq"
    with pytest.raises(RuntimeError):
        record_sequence(room, traj, out, RecordConfig(rate_hz=10, gt_cloud_points=0), progress=progress)
    assert calls == [(1, 11), (2, 11), (3, 11)]
    assert list(tmp_path.iterdir()) == []  # nothing half-written


def test_fit_to_world_euroc_camera(tmp_path, capsys):
    """A foreign trajectory that would collide is fitted into the room; the euroc profile sets 752 x 480."""
    from scipy.spatial.transform import Rotation

    from geoexplore.io import open_sequence

    t = 1.4e9 + np.linspace(0, 1.0, 101)  # EuRoC-like absolute stamps
    a = 2 * np.pi * (t - t[0])
    pos = np.column_stack([6 * np.cos(a), 6 * np.sin(a), np.full_like(t, 1.2)])  # a 12 m circle: through the walls
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, :3, :3] = Rotation.from_euler("y", -90, degrees=True).as_matrix()  # an IMU-like body frame
    T[:, :3, 3] = pos
    f = tmp_path / "foreign.txt"
    _write_tum(f, t, T)
    out = tmp_path / "fitted"
    rc, err = _run(capsys, "--trajectory", str(f), "--out", str(out))
    assert rc == 1 and "leaves" in err[0] and "s in)" in err[0]
    rc, err = _run(capsys, "--trajectory", str(f), "--fit-to-world", "--heading", "velocity", "--camera", "euroc",
                   "--rate", "10", "--out", str(out))
    assert rc == 0, err
    s = open_sequence(out)
    assert (s.camera.width, s.camera.height) == (752, 480) and len(s) == 11
    assert s.timestamps[0] == pytest.approx(t[0], abs=1e-6)
    gt = s.groundtruth
    np.testing.assert_allclose(gt.poses_se3[:, 2, :3], [[0, 0, 1]] * len(gt), atol=1e-9)  # level: heading velocity
    info = json.loads((out / "world.json").read_text())
    assert info["fit"]["scale"] < 1.0 and info["fit"]["min_clearance_m"] >= 0.4 - 0.02


@pytest.mark.slow
def test_ten_second_room_orbit_records_quickly(tmp_path):
    """The SLAM test sequence: a 10 s orbit in room at 20 Hz (201 frames) in well under a minute even when loaded."""
    import time

    t0 = time.perf_counter()
    rc = main(["sim", "record", "--world", "room", "--trajectory", "orbit", "--duration", "10", "--no-progress",
               "--out", str(tmp_path / "orbit")])
    wall = time.perf_counter() - t0
    print(f"10 s room orbit recorded in {wall:.1f} s")
    assert rc == 0 and wall < 60
    assert len(list((tmp_path / "orbit/mav0/cam0/data").glob("*.png"))) == 201


@pytest.mark.slow
def test_recording_is_deterministic(tmp_path):
    """Same inputs, same bytes: threads encode PNGs but the files do not depend on scheduling."""
    import hashlib

    args = ["sim", "record", "--world", "room", "--trajectory", "figure8", "--duration", "2", "--rate", "10",
            "--gt-points", "500", "--seed", "3", "--noise", "medium", "--no-progress"]
    digests = []
    for k in range(2):
        out = tmp_path / f"r{k}"
        assert main([*args, "--out", str(out)]) == 0
        h = hashlib.sha256()
        for p in sorted((out / "mav0").rglob("*")):
            if p.is_file():
                h.update(p.relative_to(out).as_posix().encode() + p.read_bytes())
        h.update((out / "gt_cloud.ply").read_bytes())
        digests.append(h.hexdigest())
    assert digests[0] == digests[1]


@pytest.mark.slow
def test_evo_traj_cli_reads_sequence(seq, tmp_path):
    """`evo_traj euroc` (the command, not just its library) reads the ground truth unchanged."""
    import shutil
    import subprocess

    exe = shutil.which("evo_traj")
    if exe is None:
        pytest.skip("evo_traj not on PATH")
    gt = seq / "mav0/state_groundtruth_estimate0/data.csv"
    r = subprocess.run([exe, "euroc", str(gt), "--save_as_tum"], cwd=tmp_path, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert "401 poses" in r.stdout
    tum = np.loadtxt(tmp_path / "data.tum")
    from geoexplore.io import read_euroc_groundtruth

    np.testing.assert_allclose(tum[:, 1:4], read_euroc_groundtruth(gt).positions_xyz, atol=1e-6)


def test_exposure_gives_true_motion_blur(tmp_path, room):
    """A shutter of 40 ms on a fast turn averages renders: the frame loses fine detail, the poses stay."""
    from geoexplore.io import open_sequence
    from geoexplore.sim.recorder import RecordConfig, record_sequence

    t = np.linspace(0, 0.4, 41)
    pos = np.tile([-0.5, 0.0, 1.0], (len(t), 1))
    traj = Trajectory(t, level_poses(pos, 3.0 * t))  # turning in place at 3 rad/s
    sharpness = []
    for k, exposure in enumerate((0.0, 0.04)):
        out = tmp_path / f"s{k}"
        record_sequence(room, traj, out, RecordConfig(rate_hz=10, gt_cloud_points=0, exposure_s=exposure))
        s = open_sequence(out)
        img = s.image(2).astype(float)
        sharpness.append(np.abs(np.diff(img, axis=1)).mean())  # horizontal gradients: what a yaw smears
        np.testing.assert_allclose(s.groundtruth.poses_se3[40], traj.poses_se3[20], atol=1e-9)  # t = 0.2 s
    print("mean |d/du| sharp vs blurred:", sharpness)
    assert sharpness[1] < 0.8 * sharpness[0]

"""EuRoC writers: read back by our readers, by OpenCV FileStorage and by evo."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from geoexplore.errors import InputFormatError
from geoexplore.geometry import PinholeCamera, Trajectory
from geoexplore.geometry.transforms import T_BODY_CAM
from geoexplore.io import (
    image_filenames,
    open_sequence,
    read_euroc_camera_yaml,
    read_euroc_groundtruth,
    write_euroc_camera_csv,
    write_euroc_groundtruth,
    write_euroc_sensor_yaml,
    write_png,
)

CAM = PinholeCamera(752, 480, 458.654, 457.296, 367.215, 248.375,
                    (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05))


def _traj(n=40, t0=0.0, dt=0.05, seed=0):
    rng = np.random.default_rng(seed)
    t = t0 + dt * np.arange(n)
    return Trajectory.from_tum_arrays(t, rng.normal(size=(n, 3)), Rotation.random(n, random_state=seed).as_quat())


def test_groundtruth_round_trip_and_header(tmp_path):
    traj = _traj()
    vel = np.random.default_rng(1).normal(size=(len(traj), 3))
    p = write_euroc_groundtruth(tmp_path / "data.csv", traj, velocities=vel)
    lines = p.read_text().splitlines()
    assert lines[0].startswith("#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x []")
    assert lines[0].endswith("b_a_RS_S_z [m s^-2]") and len(lines[0].split(",")) == 17
    assert all(len(line.split(",")) == 17 for line in lines[1:])
    assert lines[2].split(",")[0] == "50000000"
    np.testing.assert_allclose([float(v) for v in lines[1].split(",")[8:11]], vel[0])
    back = read_euroc_groundtruth(p)
    np.testing.assert_allclose(back.timestamps, traj.timestamps, rtol=0, atol=1e-15)
    np.testing.assert_allclose(back.poses_se3, traj.poses_se3, atol=1e-14)


def test_groundtruth_reads_in_evo(tmp_path):
    fi = pytest.importorskip("evo.tools.file_interface")
    traj = _traj(t0=1403715273.262143)
    p = write_euroc_groundtruth(tmp_path / "data.csv", traj)
    ref = fi.read_euroc_csv_trajectory(str(p))
    np.testing.assert_allclose(ref.timestamps, traj.timestamps, rtol=0, atol=5e-7)
    np.testing.assert_allclose(ref.poses_se3, traj.poses_se3, atol=1e-12)


def test_sensor_yaml_reads_back_here_and_in_opencv(tmp_path):
    cv2 = pytest.importorskip("cv2")
    p = write_euroc_sensor_yaml(tmp_path / "sensor.yaml", CAM, T_BODY_CAM, 20.0, comment='sim "cam0"\nfront')
    assert p.read_text().startswith("%YAML:1.0\n")
    cam, T, rate = read_euroc_camera_yaml(p)
    assert cam == CAM and rate == 20.0
    np.testing.assert_array_equal(T, T_BODY_CAM)
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    try:
        data = fs.getNode("T_BS").getNode("data")
        np.testing.assert_array_equal([data.at(i).real() for i in range(data.size())], T_BODY_CAM.reshape(-1))
        intr = fs.getNode("intrinsics")
        assert [intr.at(i).real() for i in range(4)] == [CAM.fx, CAM.fy, CAM.cx, CAM.cy]
        assert fs.getNode("rate_hz").real() == 20.0
        assert fs.getNode("comment").string() == 'sim "cam0" front'
        assert fs.getNode("distortion_coefficients").size() == 4
    finally:
        fs.release()
    # k3 != 0 is kept, and a fractional rate survives
    cam5 = PinholeCamera(640, 360, 374.67, 374.67, 320.5, 180.5, (0.1, -0.01, 0.001, 0.002, 0.0003))
    p5 = write_euroc_sensor_yaml(tmp_path / "s5.yaml", cam5, np.eye(4), 29.97)
    cam_back, _, rate_back = read_euroc_camera_yaml(p5)
    assert cam_back == cam5 and rate_back == 29.97


def test_recorded_sequence_opens(tmp_path):
    traj = _traj(n=6, t0=12.5)
    mav0 = tmp_path / "rec" / "mav0"
    write_euroc_camera_csv(mav0 / "cam0" / "data.csv", traj.timestamps)
    write_euroc_sensor_yaml(mav0 / "cam0" / "sensor.yaml", CAM, T_BODY_CAM, 20)
    write_euroc_groundtruth(mav0 / "state_groundtruth_estimate0" / "data.csv", traj)
    for i, name in enumerate(image_filenames(traj.timestamps)):
        write_png(mav0 / "cam0" / "data" / name, np.full((480, 752), i * 10, np.uint8))
    seq = open_sequence(tmp_path / "rec")
    assert len(seq) == 6 and seq.name == "rec" and seq.rate_hz == 20.0
    np.testing.assert_array_equal(seq.timestamps, traj.timestamps)
    assert [p.name for p in seq.image_paths][0] == "12500000000.png"
    assert [int(img[0, 0]) for _, img in seq] == [0, 10, 20, 30, 40, 50]
    np.testing.assert_allclose(seq.groundtruth.poses_se3, traj.poses_se3, atol=1e-14)
    np.testing.assert_allclose(seq.groundtruth_cam.poses_se3, traj.poses_se3 @ T_BODY_CAM, atol=1e-14)


def test_camera_csv_custom_names_and_errors(tmp_path):
    p = write_euroc_camera_csv(tmp_path / "data.csv", [1.0, 2.0], filenames=["a.png", "b.png"])
    assert p.read_text() == "#timestamp [ns],filename\n1000000000,a.png\n2000000000,b.png\n"
    with pytest.raises(InputFormatError, match=r"not strictly increasing in ns at index 1"):
        write_euroc_camera_csv(tmp_path / "x.csv", [1.0, 1.0 + 1e-12])
    with pytest.raises(InputFormatError, match=r"non-finite value at index 1"):
        write_euroc_camera_csv(tmp_path / "x.csv", [1.0, np.nan])
    with pytest.raises(InputFormatError, match=r">= 0 s"):
        write_euroc_camera_csv(tmp_path / "x.csv", [-1.0, 1.0])
    with pytest.raises(InputFormatError, match=r"filenames has 1 entries for 2 stamps"):
        write_euroc_camera_csv(tmp_path / "x.csv", [1.0, 2.0], filenames=["a.png"])
    with pytest.raises(InputFormatError, match=r"velocities must be \(40, 3\)"):
        write_euroc_groundtruth(tmp_path / "x.csv", _traj(), velocities=np.zeros((3, 3)))
    with pytest.raises(InputFormatError, match=r"rate_hz must be > 0"):
        write_euroc_sensor_yaml(tmp_path / "x.yaml", CAM, np.eye(4), 0)
    assert not (tmp_path / "x.csv").exists() and not (tmp_path / "x.yaml").exists()


def test_evo_traj_cli_reads_written_groundtruth(tmp_path):
    import shutil
    import subprocess

    exe = shutil.which("evo_traj")
    if exe is None:
        pytest.skip("evo_traj not installed")
    traj = _traj(n=25, t0=100.0)
    p = write_euroc_groundtruth(tmp_path / "data.csv", traj)
    out = subprocess.run([exe, "euroc", str(p)], capture_output=True, text=True, timeout=60, check=True).stdout
    assert f"{len(traj)} poses, {traj.path_length:.3f}m path length, 1.200s duration" in out

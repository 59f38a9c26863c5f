"""Sequences: the real EuRoC and TUM folders, calibration parsing, bad layouts and calibration."""

import shutil

import numpy as np
import pytest

from geoexplore.errors import InputFormatError
from geoexplore.geometry import EUROC_CAM0, PinholeCamera, Trajectory, rotation_angle
from geoexplore.geometry.transforms import T_BODY_CAM, wxyz_to_xyzw
from geoexplore.io import (
    load_opencv_yaml,
    open_sequence,
    read_euroc_camera_yaml,
    read_tum,
    write_euroc_camera_csv,
    write_euroc_sensor_yaml,
    write_png,
)
from geoexplore.io.sequences import TUM_CAMERAS

EUROC_DIST = (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05, 0.0)
T_BS_CAM0 = np.array([
    [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975],
    [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768],
    [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949],
    [0.0, 0.0, 0.0, 1.0],
])


# --- real data ---------------------------------------------------------------------------
def test_real_euroc_static(shared_data):
    root = shared_data / "euroc_v101_static"
    seq = open_sequence(root)
    assert seq.name == "euroc_v101_static" and len(seq) == 95 and seq.rate_hz == 20.0
    cam = seq.camera
    assert (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy) == (752, 480, 458.654, 457.296, 367.215, 248.375)
    assert cam.dist == EUROC_DIST
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (EUROC_CAM0.fx, EUROC_CAM0.fy, EUROC_CAM0.cx, EUROC_CAM0.cy)
    np.testing.assert_array_equal(seq.T_body_cam, T_BS_CAM0)
    assert seq.timestamps[0] == pytest.approx(1403715273.262, abs=1e-3)
    assert seq.timestamps[-1] == pytest.approx(1403715277.962, abs=1e-3)
    assert np.all(np.diff(seq.timestamps) > 0.049) and seq.missing_images() == []
    assert seq.image_paths[0].name == "1403715273262142976.png"
    # ground truth: one body pose per frame (|dt| <= 256 ns, PROVENANCE.md), MAV at rest
    gt = seq.groundtruth
    assert seq.groundtruth_frame == "body" and len(gt) == 95
    np.testing.assert_allclose(gt.timestamps, seq.timestamps, atol=1e-6)
    np.testing.assert_allclose(seq.groundtruth_cam.poses_se3, gt.poses_se3 @ T_BS_CAM0)
    n, means = 0, []
    for t, img in seq:
        assert isinstance(t, float) and img.shape == (480, 752) and img.dtype == np.uint8
        means.append(float(img.mean()))
        n += 1
    assert n == 95
    assert 20 < np.mean(means) < 235 and np.std(means) < 5  # real, static, neither black nor saturated
    # the same folder through mav0/ and mav0/cam0/
    for sub in ("mav0", "mav0/cam0"):
        other = open_sequence(root / sub)
        assert other.name == seq.name and len(other) == 95
    np.testing.assert_array_equal(open_sequence(root / "mav0/cam0/data.csv").timestamps, seq.timestamps)


def test_real_euroc_yaml_agrees_with_opencv(shared_data):
    cv2 = pytest.importorskip("cv2")
    path = shared_data / "euroc_v101_static/mav0/cam0/sensor.yaml"
    cam, T, rate = read_euroc_camera_yaml(path)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        node = fs.getNode("T_BS").getNode("data")
        np.testing.assert_array_equal(T.reshape(-1), [node.at(i).real() for i in range(16)])
        d = fs.getNode("distortion_coefficients")
        assert cam.dist[:4] == tuple(d.at(i).real() for i in range(4))
    finally:
        fs.release()


def test_real_loop_pairs_calibration_and_poses(shared_data):
    root = shared_data / "euroc_v101_loop_pairs"
    cam, T_body_cam, rate = read_euroc_camera_yaml(root / "sensorLeft.yaml")
    cam0, T0, rate0 = read_euroc_camera_yaml(shared_data / "euroc_v101_static/mav0/cam0/sensor.yaml")
    assert cam == cam0 and rate == rate0 == 20.0
    np.testing.assert_array_equal(T_body_cam, T0)
    from geoexplore.io import read_image

    for i in range(4):
        img = read_image(root / f"left_img_{i}.png")
        assert img.shape == (cam.height, cam.width) and img.dtype == np.uint8
    # PROVENANCE.md: pair (0,1) is 37.5 deg / 0.43 m apart, pair (3,2) 15.6 deg / 0.32 m (camera centres).
    m = np.loadtxt(root / "poses_world_T_body.csv", delimiter=",")
    body = Trajectory.from_tum_arrays(m[:, 1] / 1e9, m[:, 2:5], wxyz_to_xyzw(m[:, 5:9])).poses_se3
    T_world_cam = body @ T_body_cam  # T_BS maps camera -> body
    for (a, b), deg, dist in [((0, 1), 37.5, 0.43), ((3, 2), 15.6, 0.32)]:
        rel = np.linalg.inv(T_world_cam[a]) @ T_world_cam[b]
        assert np.degrees(rotation_angle(rel[:3, :3])) == pytest.approx(deg, abs=0.1)
        assert np.linalg.norm(rel[:3, 3]) == pytest.approx(dist, abs=0.005)


def test_real_tum_fr3_subset(shared_data):
    root = shared_data / "tum_fr3_office_subset"
    seq = open_sequence(root)
    assert len(seq) == 20 and seq.groundtruth_frame == "cam"
    assert seq.camera == PinholeCamera(640, 480, 535.4, 539.2, 320.1, 247.6) == TUM_CAMERAS["fr3"]
    assert seq.rate_hz == 30.0
    np.testing.assert_array_equal(seq.T_body_cam, np.eye(4))
    assert seq.timestamps[0] == 1341847980.722988 and seq.image_paths[0].name == "1341847980.722988.png"
    assert len(seq.groundtruth) == 8710 and seq.groundtruth_cam is seq.groundtruth
    t, img = next(iter(seq))
    assert img.shape == (480, 640) and img.dtype == np.uint8  # colour PNG read as grey
    # the nearest ground-truth row per frame agrees with the derived table shipped beside it
    derived = np.loadtxt(root / "groundtruth_at_frames_nearest20ms.txt")
    gt = seq.groundtruth
    for row in derived:
        j = int(np.argmin(np.abs(gt.timestamps - row[1])))
        assert abs(gt.timestamps[j] - row[1]) < 1e-9
        np.testing.assert_allclose(gt.positions_xyz[j], row[2:5], atol=1e-12)
        assert np.abs(seq.timestamps - row[0]).min() < 1e-9


def test_tum_defaults_by_folder_name(shared_data, tmp_path):
    src = shared_data / "tum_fr3_office_subset"
    dst = tmp_path / "rgbd_dataset_freiburg1_xyz"
    dst.mkdir()
    shutil.copy(src / "rgb.txt", dst / "rgb.txt")
    (dst / "rgb").symlink_to(src / "rgb")
    seq = open_sequence(dst)
    assert seq.camera == TUM_CAMERAS["fr1"] and seq.camera.dist[0] == 0.262383
    assert seq.groundtruth is None
    plain = tmp_path / "my_sequence"
    shutil.copytree(dst, plain, symlinks=True)
    with pytest.raises(InputFormatError, match=r"my_sequence: no camera intrinsics"):
        open_sequence(plain)
    # a pyslam / ORB-SLAM style YAML beside rgb.txt is used
    (plain / "camera.yaml").write_text("%YAML:1.0\nCamera.fx: 500.0\nCamera.fy: 501.0\nCamera.cx: 320.0\n"
                                       "Camera.cy: 240.0\nCamera.k1: 0.1\nCamera.fps: 15.0\n")
    seq = open_sequence(plain)
    assert seq.camera == PinholeCamera(640, 480, 500.0, 501.0, 320.0, 240.0, (0.1, 0, 0, 0, 0))
    assert seq.rate_hz == 15.0


# --- synthetic EuRoC folders ---------------------------------------------------------------
def _euroc(tmp_path, n=5, images=None, yaml_text=None):
    cam_dir = tmp_path / "seq" / "mav0" / "cam0"
    stamps = 1.0 + 0.05 * np.arange(n)
    write_euroc_camera_csv(cam_dir / "data.csv", stamps)
    if yaml_text is None:
        write_euroc_sensor_yaml(cam_dir / "sensor.yaml", EUROC_CAM0, T_BODY_CAM, 20)
    else:
        (cam_dir / "sensor.yaml").write_text(yaml_text)
    names = [line.split(",")[1] for line in (cam_dir / "data.csv").read_text().splitlines()[1:]]
    for i in range(n) if images is None else images:
        write_png(cam_dir / "data" / names[i], np.full((480, 752), 100, np.uint8))
    return tmp_path / "seq"


def test_missing_images_and_skip_missing(tmp_path):
    root = _euroc(tmp_path, n=5, images=[0, 2, 4])
    with pytest.raises(InputFormatError, match=r"data\.csv: 2 of 5 listed images are missing \(first: .*1050000000"
                                               r"\.png\); pass skip_missing=True"):
        open_sequence(root)
    seq = open_sequence(root, skip_missing=True)
    assert len(seq) == 3 and [p.name for p in seq.missing_images()] == ["1050000000.png", "1150000000.png"]
    np.testing.assert_allclose(seq.timestamps, [1.0, 1.1, 1.2])
    assert seq.groundtruth is None
    assert len(list(seq)) == 3


def test_corrupt_image_raises_on_iteration(tmp_path):
    root = _euroc(tmp_path, n=2)
    seq = open_sequence(root)
    seq.image_paths[1].write_bytes(b"not a png")
    it = iter(seq)
    next(it)
    with pytest.raises(InputFormatError, match=r"1050000000\.png: cannot decode image"):
        next(it)


GOOD_YAML = """%YAML:1.0
T_BS:
  cols: 4
  rows: 4
  data: [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]
rate_hz: 20
resolution: [752, 480]
camera_model: pinhole
intrinsics: [458.654, 457.296, 367.215, 248.375]
distortion_model: radial-tangential
distortion_coefficients: [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
"""


@pytest.mark.parametrize(
    "edit, pattern",
    [
        (("intrinsics: [458.654, 457.296, 367.215, 248.375]\n", ""), r"sensor\.yaml: missing field 'intrinsics'"),
        (("intrinsics: [458.654, 457.296, 367.215, 248.375]", "intrinsics: [458.654, 457.296, 367.215]"),
         r"field 'intrinsics' must have 4 values, got 3"),
        (("[-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]", "[-0.28340811, 0.07395907, 0.00019359]"),
         r"field 'distortion_coefficients' must have 4 or 5 values, got 3"),
        (("resolution: [752, 480]\n", ""), r"missing field 'resolution'"),
        (("resolution: [752, 480]", "resolution: [752.5, 480]"), r"'resolution' must be two integers"),
        (("rate_hz: 20\n", ""), r"missing field 'rate_hz'"),
        (("  cols: 4\n  rows: 4\n", "  cols: 3\n  rows: 3\n"), r"field 'T_BS' must be 4x4, got 3x3"),
        (("0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]", "0.0, 0.0, 2.0, 0.0, 0.0, 0.0, 0.0, 1.0]"),
         r"field 'T_BS' is not a rigid transform"),
        (("distortion_model: radial-tangential", "distortion_model: equidistant"),
         r"distortion_model 'equidistant' not supported"),
        (("camera_model: pinhole", "camera_model: omni"), r"camera_model 'omni' not supported"),
        (("intrinsics: [458.654,", "intrinsics: [-458.654,"), r"sensor\.yaml: fx must be finite and > 0"),
        (("rate_hz: 20\n", "rate_hz: [20\n"), r"sensor\.yaml line \d+: not valid YAML"),
        (("intrinsics: [458.654, 457.296, 367.215, 248.375]", "intrinsics: [a, b, c, d]"),
         r"field 'intrinsics' must be a list of numbers"),
    ],
)
def test_bad_sensor_yaml(tmp_path, edit, pattern):
    old, new = edit
    assert old in GOOD_YAML
    root = _euroc(tmp_path, n=2, yaml_text=GOOD_YAML.replace(old, new))
    with pytest.raises(InputFormatError, match=pattern) as info:
        open_sequence(root)
    assert "\n" not in str(info.value)


def test_opencv_written_yaml_with_matrix_tags(tmp_path):
    cv2 = pytest.importorskip("cv2")
    p = tmp_path / "sensor.yaml"
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    fs.write("T_BS", T_BS_CAM0)  # written as a tagged !!opencv-matrix
    fs.write("rate_hz", 20.0)
    fs.write("resolution", np.array([[752, 480]], dtype=np.int32))
    fs.write("intrinsics", np.array([458.654, 457.296, 367.215, 248.375]))
    fs.write("distortion_coefficients", np.array(EUROC_DIST[:4]))
    fs.release()
    text = p.read_text()
    assert text.startswith("%YAML") and "!!opencv-matrix" in text  # OpenCV 5 writes "%YAML 1.2"
    cam, T, rate = read_euroc_camera_yaml(p)
    np.testing.assert_array_equal(T, T_BS_CAM0)
    assert (cam.width, cam.height, cam.fx, cam.dist) == (752, 480, 458.654, EUROC_DIST) and rate == 20.0
    assert load_opencv_yaml(p)["T_BS"]["rows"] == 4


@pytest.mark.parametrize(
    "csv, pattern",
    [
        ("#timestamp [ns],filename\n", r"data\.csv: empty file"),
        ("#timestamp [ns],filename\n1000000000,a.png\n1050000000\n",
         r"data\.csv line 3: expected 'timestamp_ns,filename'"),
        ("#timestamp [ns],filename\n1.5,a.png\n", r"line 2: timestamp is not an integer \(ns\): '1\.5'"),
        ("#timestamp [ns],filename\n2000000000,a.png\n1000000000,b.png\n",
         r"timestamps not increasing at line 3 \(1000000000 ns after 2000000000 ns\)"),
    ],
)
def test_bad_camera_csv(tmp_path, csv, pattern):
    root = _euroc(tmp_path, n=1)
    (root / "mav0/cam0/data.csv").write_text(csv)
    with pytest.raises(InputFormatError, match=pattern):
        open_sequence(root)


def test_bad_layouts(tmp_path):
    with pytest.raises(InputFormatError, match="no such sequence folder"):
        open_sequence(tmp_path / "nothing")
    with pytest.raises(InputFormatError, match=r"not a EuRoC ASL sequence \(no mav0/cam0/data\.csv\) nor a TUM"):
        open_sequence(tmp_path)
    root = _euroc(tmp_path, n=1)
    (root / "mav0/cam0/sensor.yaml").unlink()
    with pytest.raises(InputFormatError, match=r"sensor\.yaml: no such file \(EuRoC camera calibration\)"):
        open_sequence(root)
    tum = tmp_path / "fr3"
    tum.mkdir()
    (tum / "rgb.txt").write_text("# c\n1.0 rgb/1.png\n0.5 rgb/2.png\n")
    with pytest.raises(InputFormatError, match=r"rgb\.txt: timestamps not increasing at line 3"):
        open_sequence(tum)
    (tum / "rgb.txt").write_text("1.0 rgb/1.png extra\n")
    with pytest.raises(InputFormatError, match=r"rgb\.txt line 1: expected 'timestamp filename'"):
        open_sequence(tum)


def test_tum_groundtruth_is_read_with_tum_rules(shared_data):
    gt = read_tum(shared_data / "tum_fr3_office_subset/groundtruth.txt")
    seq = open_sequence(shared_data / "tum_fr3_office_subset")
    np.testing.assert_array_equal(seq.groundtruth.poses_se3, gt.poses_se3)


def test_subset_and_groundtruth_sensor_offset(tmp_path):
    from geoexplore.geometry.transforms import make_T, yaw_matrix
    from geoexplore.io import write_euroc_groundtruth

    root = _euroc(tmp_path, n=5)
    t = 1.0 + 0.05 * np.arange(5)
    T_world_s = np.stack([make_T(yaw_matrix(0.1 * i), [i, 0.0, 1.0]) for i in range(5)])
    write_euroc_groundtruth(root / "mav0/state_groundtruth_estimate0/data.csv", Trajectory(t, T_world_s))
    T_body_s = make_T(yaw_matrix(0.5), [0.1, 0.2, 0.3])  # the ground-truth sensor sits off the body
    data = ", ".join(map(repr, T_body_s.reshape(-1).tolist()))
    (root / "mav0/state_groundtruth_estimate0/sensor.yaml").write_text(
        f"%YAML:1.0\nT_BS:\n  cols: 4\n  rows: 4\n  data: [{data}]\n")
    seq = open_sequence(root)
    np.testing.assert_allclose(seq.groundtruth.poses_se3, T_world_s @ np.linalg.inv(T_body_s), atol=1e-12)
    sub = seq.subset(slice(1, 4))
    assert len(sub) == 3 and sub.image_paths == seq.image_paths[1:4]
    np.testing.assert_array_equal(sub.timestamps, seq.timestamps[1:4])
    assert len(seq.subset([0, 4])) == 2
    with pytest.raises(InputFormatError, match="increasing order"):
        seq.subset([3, 1])


def test_bundled_real_sensor_yaml():
    from pathlib import Path

    data = Path(__file__).resolve().parents[1] / "data" / "io"
    cam, T, rate = read_euroc_camera_yaml(data / "euroc_cam0_sensor.yaml")
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.dist) == (458.654, 457.296, 367.215, 248.375, EUROC_DIST)
    np.testing.assert_array_equal(T, T_BS_CAM0)
    assert rate == 20.0

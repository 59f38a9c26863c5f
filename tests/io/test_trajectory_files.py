"""Trajectory files: TUM/EuRoC/KITTI readers, the TUM writer, format detection, bad input."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from geoexplore.errors import InputFormatError
from geoexplore.geometry import Trajectory
from geoexplore.io import (
    check_same_length,
    detect_format,
    ns_to_seconds,
    read_euroc_groundtruth,
    read_kitti,
    read_trajectory,
    read_tum,
    seconds_to_ns,
    write_tum,
)


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def _random_traj(n, seed=0, t0=1403715273.262143):
    rng = np.random.default_rng(seed)
    t = t0 + np.cumsum(rng.uniform(0.001, 0.1, n))
    q = Rotation.random(n, random_state=seed).as_quat()
    return Trajectory.from_tum_arrays(t, rng.normal(scale=10, size=(n, 3)), q)


TUM_OK = "# timestamp tx ty tz qx qy qz qw\n1.0 0 0 0 0 0 0 1\n2.0 1 0 0 0 0 0 1\n3.0 2 0 0 0 0 0 1\n"


# --- TUM round trips -------------------------------------------------------------------
def test_tum_round_trip_exact(tmp_path):
    traj = _random_traj(200)
    p = write_tum(tmp_path / "out" / "traj.txt", traj)
    back = read_tum(p)
    np.testing.assert_array_equal(back.timestamps, traj.timestamps)
    np.testing.assert_array_equal(back.positions_xyz, traj.positions_xyz)
    np.testing.assert_allclose(back.poses_se3, traj.poses_se3, atol=1e-15, rtol=0)
    assert p.read_text().startswith("# timestamp tx ty tz qx qy qz qw\n")
    assert not list(p.parent.glob(".*tmp"))  # atomic write leaves no temp file


def test_tum_written_file_reads_in_evo(tmp_path):
    fi = pytest.importorskip("evo.tools.file_interface")
    traj = _random_traj(50, seed=3)
    evo_traj = fi.read_tum_trajectory_file(str(write_tum(tmp_path / "t.txt", traj)))
    np.testing.assert_array_equal(evo_traj.timestamps, traj.timestamps)
    np.testing.assert_allclose(evo_traj.poses_se3, traj.poses_se3, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(
    t0=st.floats(0.0, 2e9, allow_nan=False),
    steps=st.lists(st.floats(1e-3, 100.0), min_size=1, max_size=30),
    scale=st.floats(1e-6, 1e4),
    seed=st.integers(0, 2**31 - 1),
)
def test_tum_round_trip_property(tmp_path_factory, t0, steps, scale, seed):
    t = t0 + np.cumsum(steps)
    if np.any(np.diff(t) <= 0):  # float rounding at large t0 may merge tiny steps
        return
    rng = np.random.default_rng(seed)
    traj = Trajectory.from_tum_arrays(t, rng.normal(scale=scale, size=(len(t), 3)),
                                      Rotation.random(len(t), random_state=seed).as_quat())
    p = write_tum(tmp_path_factory.mktemp("tum") / "t.txt", traj)
    back = read_tum(p)
    np.testing.assert_array_equal(back.timestamps, traj.timestamps)
    np.testing.assert_array_equal(back.positions_xyz, traj.positions_xyz)
    np.testing.assert_allclose(back.orientations_quat_xyzw, traj.orientations_quat_xyzw, atol=1e-15)


def test_write_tum_rejects_nonfinite(tmp_path):
    traj = Trajectory.from_positions([0.0, 1.0], [[0, 0, 0], [np.nan, 0, 0]])
    with pytest.raises(InputFormatError, match="non-finite pose"):
        write_tum(tmp_path / "x.txt", traj)
    assert not (tmp_path / "x.txt").exists()


# --- TUM bad input -----------------------------------------------------------------------
@pytest.mark.parametrize(
    "text, pattern",
    [
        ("", r"empty file"),
        ("# only a comment\n\n", r"empty file"),
        ("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 1\n", r"t\.txt line 2: expected 8 numbers, got 7"),
        ("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 0 1 9\n", r"line 2: expected 8 numbers, got 9"),
        ("# c\n1.0 0 0 0 0 0 0 1\n2.0 0 0 x 0 0 0 1\n", r"line 3: not a number: 'x'"),
        ("1.0 0 0 0 0 0 0 1\n2.0 0 nan 0 0 0 0 1\n", r"line 2: NaN value"),
        ("1.0 0 0 0 0 0 0 1\n2.0 0 0 inf 0 0 0 1\n", r"line 2: inf value"),
        ("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 0 0\n", r"line 2: quaternion has zero norm"),
        ("1403715273262142976 0 0 0 0 0 0 1\n", r"line 1: timestamp 1403715273262142976 looks like nanoseconds; "
                                                r"TUM wants seconds"),
        ("1403.5 0 0 0 0 0 0 1\n1403.2 0 0 0 0 0 0 1\n",
         r"t\.txt: timestamps not increasing at line 2 \(1403\.2 after 1403\.5\); pass sort=True / --sort to sort"),
        ("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 0 1\n",
         r"duplicate timestamp 2 at line 3 \(same as line 2\); pass sort=True / --sort to drop identical"),
        ("1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 0 1\n2.0 5 0 0 0 0 0 1\n",
         r"duplicate timestamp 2 at line 3 \(same as line 2\) with a different pose"),
    ],
)
def test_tum_bad_input(tmp_path, text, pattern):
    p = _write(tmp_path, "t.txt", text)
    with pytest.raises(InputFormatError, match=pattern) as info:
        read_tum(p)
    msg = str(info.value)
    assert "\n" not in msg and str(p) in msg


def test_tum_sort_sorts_and_drops_identical_duplicates(tmp_path):
    p = _write(tmp_path, "t.txt", "3.0 3 0 0 0 0 0 1\n1.0 1 0 0 0 0 0 1\n2.0 2 0 0 0 0 0 1\n1.0 1 0 0 0 0 0 1\n")
    traj = read_tum(p, sort=True)
    np.testing.assert_array_equal(traj.timestamps, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(traj.positions_xyz[:, 0], [1.0, 2.0, 3.0])


def test_tum_sort_still_rejects_conflicting_duplicates(tmp_path):
    p = _write(tmp_path, "t.txt", "3.0 3 0 0 0 0 0 1\n1.0 1 0 0 0 0 0 1\n1.0 7 0 0 0 0 0 1\n")
    with pytest.raises(InputFormatError, match=r"duplicate timestamp 1 at lines 2 and 3 with different poses"):
        read_tum(p, sort=True)


def test_tum_comments_blank_lines_crlf_and_unnormalised_quaternion(tmp_path):
    p = tmp_path / "t.txt"
    p.write_bytes(b"# header\r\n\r\n1.0 1 2 3 0 0 0 2\r\n# mid comment\r\n2.0 4 5 6 0 0 1 1\r\n")
    traj = read_tum(p)
    np.testing.assert_array_equal(traj.positions_xyz, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_allclose(traj.poses_se3[0, :3, :3], np.eye(3))
    np.testing.assert_allclose(traj.orientations_quat_xyzw[1], [0, 0, np.sqrt(0.5), np.sqrt(0.5)])


def test_missing_directory_and_binary_files(tmp_path):
    with pytest.raises(InputFormatError, match="no such file"):
        read_tum(tmp_path / "nope.txt")
    with pytest.raises(InputFormatError, match="is a directory"):
        read_trajectory(tmp_path)
    b = tmp_path / "b.txt"
    b.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
    with pytest.raises(InputFormatError, match="not a text file"):
        read_tum(b)
    with pytest.raises(InputFormatError, match="not a text file"):
        read_trajectory(b)  # through detect_format


# --- EuRoC -------------------------------------------------------------------------------
ASL_HEADER = ("#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
              "v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1]\n")


def test_euroc_quaternion_order_and_ns(tmp_path):
    # q_RS in w, x, y, z: 90 degrees about z
    c = np.sqrt(0.5)
    p = _write(tmp_path, "data.csv", ASL_HEADER + f"1403715273262142976,1,2,3,{c},0,0,{c},0,0,0\n"
               f"1403715273312143104,1,2,3,1,0,0,0,0,0,0\n")
    traj = read_euroc_groundtruth(p)
    np.testing.assert_allclose(traj.poses_se3[0, :3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
    np.testing.assert_array_equal(traj.positions_xyz[0], [1, 2, 3])
    assert traj.timestamps[0] == 1403715273.262143  # nearest double to 1403715273.262142976
    assert abs(traj.timestamps[1] - traj.timestamps[0] - 0.050000128) < 1e-6


@pytest.mark.parametrize(
    "rows, pattern",
    [
        ("", r"empty file"),
        ("1,0,0,0,1,0,0\n", r"line 2: expected at least 8 comma-separated values, got 7"),
        ("1,0,0,0,1,0,0,0,\n", r"line 2: trailing ','"),
        ("1,0,0,0,1,0,0,0\n2,0,nan,0,1,0,0,0\n", r"line 3: NaN value"),
        ("5,0,0,0,1,0,0,0\n4,0,0,0,1,0,0,0\n", r"timestamps not increasing at line 3 \(4 ns after 5 ns\)"),
    ],
)
def test_euroc_bad_input(tmp_path, rows, pattern):
    p = _write(tmp_path, "data.csv", ASL_HEADER + rows)
    with pytest.raises(InputFormatError, match=pattern):
        read_euroc_groundtruth(p)


def test_euroc_duplicates_compare_integer_nanoseconds(tmp_path):
    # 1 ns apart: distinct as integers, so not "duplicates", but equal as float64 seconds
    rows = "1403715273262142976,0,0,0,1,0,0,0\n1403715273262142977,1,0,0,1,0,0,0\n"
    p = _write(tmp_path, "data.csv", ASL_HEADER + rows)
    with pytest.raises(InputFormatError, match=r"lines 2 and 3 are too close to tell apart in float64 seconds"):
        read_euroc_groundtruth(p)
    rows = "1403715273262142976,0,0,0,1,0,0,0\n1403715273262143976,1,0,0,1,0,0,0\n"  # 1 us apart: fine
    assert len(read_euroc_groundtruth(_write(tmp_path, "ok.csv", ASL_HEADER + rows))) == 2


def test_ns_seconds_helpers():
    ns = np.array([0, 1, 999_999_999, 1_000_000_000, 1403715273262142976], dtype=np.int64)
    t = ns_to_seconds(ns)
    np.testing.assert_allclose(t[:4], [0, 1e-9, 0.999999999, 1.0], rtol=0, atol=1e-18)
    np.testing.assert_array_equal(seconds_to_ns(t[:4]), ns[:4])
    assert abs(int(seconds_to_ns(t[4:])[0]) - 1403715273262142976) <= 256


# --- KITTI -------------------------------------------------------------------------------
def test_kitti_read_and_checks(tmp_path):
    R = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    rows = [np.c_[R, [i, 2 * i, 0]].reshape(-1) for i in range(4)]
    p = _write(tmp_path, "k.txt", "\n".join(" ".join(f"{v:.9e}" for v in r) for r in rows) + "\n")
    traj = read_kitti(p)
    np.testing.assert_array_equal(traj.timestamps, np.arange(4.0))
    np.testing.assert_allclose(traj.poses_se3[2, :3, :3], R, atol=1e-9)
    np.testing.assert_array_equal(traj.positions_xyz[3], [3, 6, 0])
    np.testing.assert_array_equal(traj.poses_se3[:, 3], np.tile([0, 0, 0, 1.0], (4, 1)))
    assert detect_format(p) == "kitti"
    check_same_length(traj, traj, ("gt", "est"))
    with pytest.raises(InputFormatError, match=r"gt has 4 poses but est has 2; KITTI files have no timestamps"):
        check_same_length(traj, traj.subset([0, 1]), ("gt", "est"))


def test_kitti_bad_input(tmp_path):
    with pytest.raises(InputFormatError, match=r"line 1: expected 12 numbers, got 8"):
        read_kitti(_write(tmp_path, "a.txt", "1 0 0 0 0 1 0 0\n"))
    with pytest.raises(InputFormatError, match=r"line 2: the 3x3 block is not a rotation matrix"):
        read_kitti(_write(tmp_path, "b.txt", "1 0 0 0 0 1 0 0 0 0 1 0\n2 0 0 0 0 1 0 0 0 0 1 0\n"))
    with pytest.raises(InputFormatError, match=r"line 1: inf value"):
        read_kitti(_write(tmp_path, "c.txt", "1 0 0 inf 0 1 0 0 0 0 1 0\n"))


# --- detection ---------------------------------------------------------------------------
def test_detect_format(tmp_path):
    assert detect_format(_write(tmp_path, "a.txt", TUM_OK)) == "tum"
    assert detect_format(_write(tmp_path, "b.csv", ASL_HEADER)) == "euroc"  # header alone is unambiguous
    assert detect_format(_write(tmp_path, "c.csv", "1403715273262142976,0,0,0,1,0,0,0\n")) == "euroc"
    assert read_trajectory(tmp_path / "a.txt").positions_xyz[2, 0] == 2.0
    for name, text, what in [
        ("d.txt", "1.0 2 3 4 5 6 7\n", "7 fields"),
        ("e.txt", "1.0,2,3,4,5,6,7,8\n", "8 comma-separated fields"),  # seconds with commas: not ASL
        ("f.txt", "1.0 2 3 4 5 6 7 8 9\n", "9 fields"),
    ]:
        with pytest.raises(InputFormatError, match=rf"{name} line 1: cannot tell .*\({what};.*pass --format"):
            read_trajectory(_write(tmp_path, name, text))
    with pytest.raises(InputFormatError, match="empty file"):
        detect_format(_write(tmp_path, "g.txt", "# nothing\n"))
    with pytest.raises(InputFormatError, match="format must be one of auto, tum, euroc, kitti, got 'csv'"):
        read_trajectory(tmp_path / "a.txt", fmt="csv")
    # explicit format bypasses detection
    assert len(read_trajectory(tmp_path / "a.txt", fmt="tum")) == 3


# --- real data ---------------------------------------------------------------------------
def test_real_euroc_tum_trajectories_match_evo(shared_data):
    fi = pytest.importorskip("evo.tools.file_interface")
    files = sorted((shared_data / "euroc_trajectories").glob("*.txt"))
    assert files
    for f in files:
        assert detect_format(f) == "tum"
        traj = read_trajectory(f)
        ref = fi.read_tum_trajectory_file(str(f))
        assert len(traj) == len(ref.timestamps) > 1000
        np.testing.assert_array_equal(traj.timestamps, ref.timestamps)
        np.testing.assert_array_equal(traj.positions_xyz, ref.positions_xyz)
        # evo keeps the file's quaternions (w, x, y, z); ours are normalised with w >= 0
        q_ref = ref.orientations_quat_wxyz[:, [1, 2, 3, 0]]
        q_ref = q_ref / np.linalg.norm(q_ref, axis=1, keepdims=True) * np.sign(q_ref[:, 3:4])
        np.testing.assert_allclose(traj.orientations_quat_xyzw, q_ref, atol=1e-12)
        assert np.all(np.diff(traj.timestamps) > 0)


def test_real_euroc_groundtruth_matches_evo(shared_data):
    fi = pytest.importorskip("evo.tools.file_interface")
    for f in [shared_data / "euroc_v101_static/mav0/state_groundtruth_estimate0/data.csv",
              shared_data / "euroc_v101_static/groundtruth_original_euroc_segment.csv"]:
        assert detect_format(f) == "euroc"
        traj = read_trajectory(f)
        ref = fi.read_euroc_csv_trajectory(str(f))
        np.testing.assert_allclose(traj.timestamps, ref.timestamps, rtol=0, atol=5e-7)
        np.testing.assert_allclose(traj.poses_se3, ref.poses_se3, atol=1e-12)
    static = read_euroc_groundtruth(shared_data / "euroc_v101_static/mav0/state_groundtruth_estimate0/data.csv")
    assert len(static) == 95
    assert static.path_length < 0.02  # the MAV sits still for these frames (PROVENANCE.md: 2.5 mm drift)


def test_real_tum_groundtruth(shared_data):
    traj = read_trajectory(shared_data / "tum_fr3_office_subset/groundtruth.txt")
    assert len(traj) == 8710
    assert traj.timestamps[0] == pytest.approx(1341847980.79)
    assert traj.timestamps[-1] == pytest.approx(1341848067.88)
    # the 9-column derived table is not a trajectory format: detection must refuse it
    with pytest.raises(InputFormatError, match="pass --format"):
        read_trajectory(shared_data / "tum_fr3_office_subset/groundtruth_at_frames_nearest20ms.txt")


def test_bundled_real_euroc_groundtruth():
    from pathlib import Path

    p = Path(__file__).resolve().parents[1] / "data" / "io" / "euroc_groundtruth_head.csv"
    assert detect_format(p) == "euroc"
    traj = read_trajectory(p)
    assert len(traj) == 5
    np.testing.assert_allclose(np.diff(traj.timestamps), 0.005, atol=1e-6)  # 200 Hz
    np.testing.assert_array_equal(traj.positions_xyz[0], [0.878612, 2.142470, 0.947262])
    # q_RS_wxyz = (0.060514, -0.828459, -0.058956, -0.553641), sign-normalised to w >= 0
    q = np.array([-0.828459, -0.058956, -0.553641, 0.060514])
    np.testing.assert_allclose(traj.orientations_quat_xyzw[0], q / np.linalg.norm(q), atol=1e-12)

"""Write EuRoC ASL files: camera ``data.csv``, camera ``sensor.yaml`` and ground-truth ``data.csv``.

The simulator's recorder uses these so that a recorded flight reads back through
:func:`geoexplore.io.open_sequence`, OpenCV's FileStorage and evo (``evo_traj euroc``).
Stamps are float64 seconds in, integer nanoseconds out (``round(t * 1e9)``); write the
camera CSV and the ground truth from the same stamps and their nanoseconds agree.
"""

import json
from pathlib import Path

import numpy as np

from geoexplore.errors import InputFormatError
from geoexplore.geometry.camera import PinholeCamera
from geoexplore.geometry.trajectory import Trajectory
from geoexplore.geometry.transforms import xyzw_to_wxyz
from geoexplore.io.atomic import atomic_write_text
from geoexplore.io.trajectory_files import _format_table, seconds_to_ns

ASL_GROUNDTRUTH_HEADER = (
    "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
    "v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], "
    "b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]"
)
ASL_CAMERA_HEADER = "#timestamp [ns],filename"


def _ns(stamps_s, name: str) -> np.ndarray:
    t = np.asarray(stamps_s, dtype=np.float64)
    if t.ndim != 1:
        raise InputFormatError(f"{name} must be (n,), got {t.shape}")
    if not np.isfinite(t).all():
        raise InputFormatError(f"{name} has a non-finite value at index {int(np.flatnonzero(~np.isfinite(t))[0])}")
    if (t < 0).any():
        raise InputFormatError(f"{name} must be >= 0 s (EuRoC stamps are unsigned ns)")
    ns = seconds_to_ns(t)
    bad = np.flatnonzero(np.diff(ns) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise InputFormatError(f"{name} not strictly increasing in ns at index {i} ({ns[i]} after {ns[i - 1]})")
    return ns


def image_filenames(stamps_s) -> list[str]:
    """EuRoC image names ``<ns>.png`` for float64 stamps in seconds."""
    return [f"{v}.png" for v in _ns(stamps_s, "stamps_s").tolist()]


def write_euroc_camera_csv(path, stamps_s, filenames=None) -> Path:
    """Write ``mav0/camN/data.csv``: ``#timestamp [ns],filename`` then one ``ns,name`` row per image.

    Parameters
    ----------
    stamps_s : (n,) float64
        Seconds, strictly increasing (after rounding to ns).
    filenames : list of str, optional
        Names inside ``camN/data/``; default ``<ns>.png`` (see :func:`image_filenames`).
    """
    ns = _ns(stamps_s, "stamps_s")
    names = [f"{v}.png" for v in ns.tolist()] if filenames is None else [str(f) for f in filenames]
    if len(names) != len(ns):
        raise InputFormatError(f"filenames has {len(names)} entries for {len(ns)} stamps")
    bad = [f for f in names if not f or "," in f or "\n" in f]
    if bad:
        raise InputFormatError(f"filename {bad[0]!r} cannot be written to a EuRoC CSV")
    rows = [ASL_CAMERA_HEADER] + [f"{a},{b}" for a, b in zip(ns.tolist(), names)]
    return atomic_write_text(path, "\n".join(rows) + "\n")


def _yaml_list(values, indent: int) -> str:
    return "[" + (",\n" + " " * indent).join(", ".join(repr(float(v)) for v in row) for row in values) + "]"


def write_euroc_sensor_yaml(path, camera: PinholeCamera, T_body_cam, rate_hz: float, comment: str = "") -> Path:
    """Write a EuRoC camera ``sensor.yaml`` in the dataset's own style (``%YAML:1.0`` first line).

    The file reads back with :func:`geoexplore.io.sequences.read_euroc_camera_yaml` and with
    ``cv2.FileStorage``. Four distortion coefficients are written, five when ``k3 != 0``.

    Parameters
    ----------
    camera : PinholeCamera
    T_body_cam : (4, 4) float64
        Camera -> body (EuRoC ``T_BS``).
    rate_hz : float
    comment : str
        One line of free text.
    """
    T = np.asarray(T_body_cam, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise InputFormatError(f"T_body_cam must be a finite (4, 4) array, got {T.shape}")
    rate = float(rate_hz)
    if not (np.isfinite(rate) and rate > 0):
        raise InputFormatError(f"rate_hz must be > 0, got {rate_hz}")
    dist = camera.dist if camera.dist[4] != 0.0 else camera.dist[:4]
    rate_text = str(int(rate)) if rate.is_integer() else repr(rate)
    # json.dumps gives a double-quoted string that both YAML and OpenCV's parser accept
    comment_text = json.dumps(" ".join(str(comment).split()), ensure_ascii=True)
    text = (
        "%YAML:1.0\n"
        "# General sensor definitions.\n"
        "sensor_type: camera\n"
        f"comment: {comment_text}\n"
        "\n"
        "# Sensor extrinsics wrt. the body-frame.\n"
        "T_BS:\n"
        "  cols: 4\n"
        "  rows: 4\n"
        f"  data: {_yaml_list(T, 9)}\n"
        "\n"
        "# Camera specific definitions.\n"
        f"rate_hz: {rate_text}\n"
        f"resolution: [{camera.width}, {camera.height}]\n"
        "camera_model: pinhole\n"
        f"intrinsics: {_yaml_list([[camera.fx, camera.fy, camera.cx, camera.cy]], 0)} #fu, fv, cu, cv\n"
        "distortion_model: radial-tangential\n"
        f"distortion_coefficients: {_yaml_list([dist], 0)}\n"
    )
    return atomic_write_text(path, text)


def write_euroc_groundtruth(path, traj: Trajectory, velocities=None) -> Path:
    """Write ``state_groundtruth_estimate0/data.csv`` with the 17 ASL columns.

    Parameters
    ----------
    traj : Trajectory
        ``T_world_body`` poses, stamps in seconds.
    velocities : (n, 3) float64, optional
        World-frame body velocities, m/s (zeros when absent). IMU biases are written as zeros.
    """
    ns = _ns(traj.timestamps, "trajectory timestamps")
    n = len(ns)
    v = np.zeros((n, 3)) if velocities is None else np.asarray(velocities, dtype=np.float64)
    if v.shape != (n, 3):
        raise InputFormatError(f"velocities must be ({n}, 3), got {v.shape}")
    vals = np.concatenate([traj.positions_xyz, xyzw_to_wxyz(traj.orientations_quat_xyzw), v], axis=1)
    ok = np.isfinite(vals).all(axis=1)
    if not ok.all():
        raise InputFormatError(f"cannot write a non-finite pose or velocity (row {int(np.flatnonzero(~ok)[0])})")
    zeros = ",0,0,0,0,0,0"  # IMU biases: not simulated
    rows = [ASL_GROUNDTRUTH_HEADER]
    rows += _format_table([str(v) for v in ns.tolist()], vals, sep=",", suffix=zeros)
    return atomic_write_text(path, "\n".join(rows) + "\n")

"""Image sequences with calibration and ground truth: EuRoC ASL folders and TUM RGB-D folders.

EuRoC ASL (``<seq>/mav0/cam0/{data.csv, data/*.png, sensor.yaml}``)
    The camera is read from ``sensor.yaml`` (OpenCV-flavoured YAML: a ``%YAML:1.0`` first
    line and possibly ``!!opencv-matrix`` tags, both handled here): ``intrinsics``
    ``[fu, fv, cu, cv]``, ``distortion_coefficients`` (radial-tangential), ``resolution``
    ``[w, h]``, ``T_BS`` (sensor -> body, i.e. ``T_body_cam``) and ``rate_hz``. Ground
    truth (``mav0/state_groundtruth_estimate0/data.csv``) is ``T_world_body``.
TUM RGB-D (``<seq>/{rgb.txt, groundtruth.txt, rgb/*.png}``)
    Intrinsics come from a YAML file beside ``rgb.txt`` (``fx``/``Camera.fx`` style or
    EuRoC style) or, failing that, from the published freiburg1/2/3 calibration chosen by
    the folder name. Ground truth is ``T_world_cam`` (colour optical centre), so
    ``T_body_cam`` is the identity.

Images are read lazily, one per iteration step, as (h, w) uint8 grey.
"""

import logging
import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from geoexplore.errors import GeometryError, InputFormatError, require
from geoexplore.geometry.camera import PinholeCamera
from geoexplore.geometry.trajectory import Trajectory
from geoexplore.geometry.transforms import invert
from geoexplore.io.images import read_image
from geoexplore.io.trajectory_files import (
    _data_lines,
    _order_rows,
    _read_text,
    ns_to_seconds,
    read_euroc_groundtruth,
    read_tum,
)

log = logging.getLogger(__name__)

# Published TUM RGB-D colour-camera calibrations (fx, fy, cx, cy, k1, k2, p1, p2, k3), 640x480, 30 Hz.
# fr3 images are already undistorted, hence zero distortion.
TUM_CAMERAS = {
    "fr1": PinholeCamera(640, 480, 517.306408, 516.469215, 318.643040, 255.313989,
                         (0.262383, -0.953104, -0.005358, 0.002628, 1.163314)),
    "fr2": PinholeCamera(640, 480, 520.908620, 521.007327, 325.141442, 249.701764,
                         (0.231222, -0.784899, -0.003257, -0.000105, 0.917205)),
    "fr3": PinholeCamera(640, 480, 535.4, 539.2, 320.1, 247.6),
}
TUM_RATE_HZ = 30.0


class Sequence:
    """A camera image sequence with its calibration and (optional) ground truth.

    Attributes
    ----------
    name : str
        Folder name of the sequence.
    camera : PinholeCamera
        Intrinsics and distortion of the images as stored (distorted).
    T_body_cam : (4, 4) float64
        Camera -> body transform (EuRoC ``T_BS``; identity for TUM).
    timestamps : (n,) float64
        Image stamps, seconds, strictly increasing.
    image_paths : list of Path
        One file per stamp.
    groundtruth : Trajectory or None
        EuRoC: ``T_world_body``; TUM: ``T_world_cam``. See ``groundtruth_frame``.
    groundtruth_frame : str
        ``"body"`` or ``"cam"``: which frame ``groundtruth`` poses.
    rate_hz : float
        Nominal camera rate from the calibration (or the stamps when it has none).
    """

    def __init__(self, name, camera, T_body_cam, timestamps, image_paths, groundtruth, groundtruth_frame,
                 rate_hz, missing=(), root=None):
        self.name = str(name)
        self.camera = camera
        T = np.array(T_body_cam, dtype=np.float64)
        T.flags.writeable = False
        self.T_body_cam = T
        t = np.array(timestamps, dtype=np.float64)
        t.flags.writeable = False
        self.timestamps = t
        self.image_paths = [Path(p) for p in image_paths]
        if len(self.image_paths) != len(t):
            raise InputFormatError(f"{name}: {len(t)} stamps but {len(self.image_paths)} image paths")
        self.groundtruth = groundtruth
        self.groundtruth_frame = groundtruth_frame
        self.rate_hz = float(rate_hz)
        self.root = Path(root) if root is not None else None
        self._missing = [Path(p) for p in missing]

    def __len__(self) -> int:
        return len(self.image_paths)

    def __repr__(self) -> str:
        gt = f"{len(self.groundtruth)} gt poses ({self.groundtruth_frame})" if self.groundtruth is not None else "no gt"
        return (f"Sequence({self.name!r}, {len(self)} frames, {self.camera.width}x{self.camera.height}, "
                f"{self.rate_hz:g} Hz, {gt})")

    def image(self, i: int) -> np.ndarray:
        """The i-th image, (h, w) uint8 grey."""
        return read_image(self.image_paths[i])

    def __iter__(self) -> Iterator[tuple[float, np.ndarray]]:
        """Yield ``(timestamp s, (h, w) uint8 grey image)`` in time order."""
        for t, p in zip(self.timestamps.tolist(), self.image_paths):
            yield t, read_image(p)

    def subset(self, index) -> "Sequence":
        """A new sequence with the frames at ``index`` (slice, int array or bool mask); ground truth is kept whole."""
        idx = np.arange(len(self))[index]
        if idx.ndim != 1 or (idx.size > 1 and np.any(np.diff(idx) <= 0)):
            raise InputFormatError(f"{self.name}: subset index must select frames in increasing order")
        return Sequence(self.name, self.camera, self.T_body_cam, self.timestamps[idx],
                        [self.image_paths[i] for i in idx.tolist()], self.groundtruth, self.groundtruth_frame,
                        self.rate_hz, self._missing, self.root)

    def missing_images(self) -> list[Path]:
        """Files listed in the sequence index but absent on disk (dropped with ``skip_missing``)."""
        return list(self._missing)

    @property
    def groundtruth_cam(self) -> Trajectory | None:
        """Ground truth of the camera, ``T_world_cam = T_world_body @ T_body_cam``."""
        if self.groundtruth is None or self.groundtruth_frame == "cam":
            return self.groundtruth
        return Trajectory(self.groundtruth.timestamps, self.groundtruth.poses_se3 @ self.T_body_cam)


# --- OpenCV-flavoured YAML ---------------------------------------------------------------
def load_opencv_yaml(path) -> dict:
    """Load an OpenCV FileStorage YAML file (``%YAML:1.0`` header, ``!!opencv-matrix`` tags) as a dict.

    ``!!opencv-matrix`` nodes become plain mappings with ``rows``, ``cols``, ``data``.
    """
    yaml = require("yaml", "pyyaml")
    p, text = _read_text(path)
    lines = text.splitlines()
    # yaml.safe_load rejects OpenCV's "%YAML:1.0" directive (PyYAML wants "%YAML 1.1"); blank it,
    # keeping the line so YAML error line numbers still match the file.
    if lines and lines[0].startswith("%YAML"):
        lines[0] = ""

    class _Loader(yaml.SafeLoader):
        pass

    def _as_mapping(loader, suffix, node):
        return loader.construct_mapping(node, deep=True)

    _Loader.add_multi_constructor("tag:yaml.org,2002:opencv-", _as_mapping)
    try:
        data = yaml.load("\n".join(lines), Loader=_Loader)  # noqa: S506 - SafeLoader subclass
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise InputFormatError(f"{p}{where}: not valid YAML ({problem})") from None
    if not isinstance(data, dict):
        raise InputFormatError(f"{p}: expected a YAML mapping at the top level")
    return data


def _numbers(p, data, field, count=None, counts=None) -> list[float]:
    if field not in data:
        raise InputFormatError(f"{p}: missing field '{field}'")
    v = data[field]
    if isinstance(v, dict) and "data" in v:  # opencv-matrix
        v = v["data"]
    if not isinstance(v, list | tuple):
        raise InputFormatError(f"{p}: field '{field}' must be a list of numbers, got {v!r}")
    try:
        vals = [float(x) for x in np.asarray(v, dtype=np.float64).reshape(-1)]
    except (TypeError, ValueError):
        raise InputFormatError(f"{p}: field '{field}' must be a list of numbers, got {v!r}") from None
    if count is not None and len(vals) != count:
        raise InputFormatError(f"{p}: field '{field}' must have {count} values, got {len(vals)}")
    if counts is not None and len(vals) not in counts:
        raise InputFormatError(
            f"{p}: field '{field}' must have {' or '.join(map(str, counts))} values, got {len(vals)}")
    if not np.isfinite(vals).all():
        raise InputFormatError(f"{p}: field '{field}' has a non-finite value")
    return vals


def _transform(p, data, field) -> np.ndarray:
    """A 4x4 rigid transform from ``{rows, cols, data}``, a flat list of 16 or a nested 4x4 list."""
    v = data.get(field)
    if isinstance(v, dict):
        rows, cols = v.get("rows", 4), v.get("cols", 4)
        if (rows, cols) != (4, 4):
            raise InputFormatError(f"{p}: field '{field}' must be 4x4, got {rows}x{cols}")
    T = np.array(_numbers(p, data, field, count=16)).reshape(4, 4)
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1]) or np.abs(R.T @ R - np.eye(3)).max() > 1e-5 or np.linalg.det(R) < 0:
        raise InputFormatError(f"{p}: field '{field}' is not a rigid transform")
    return T


def read_euroc_camera_yaml(path) -> tuple[PinholeCamera, np.ndarray, float]:
    """Read a EuRoC camera ``sensor.yaml``.

    Returns
    -------
    camera : PinholeCamera
        From ``resolution`` [w, h], ``intrinsics`` [fu, fv, cu, cv] and
        ``distortion_coefficients`` (4 or 5, radial-tangential).
    T_body_cam : (4, 4) float64
        ``T_BS`` (the sensor-to-body transform).
    rate_hz : float

    Raises
    ------
    InputFormatError
        A missing field, a field of the wrong shape, or an unsupported camera or distortion model.
    """
    p = Path(path)
    data = load_opencv_yaml(p)
    model = str(data.get("camera_model", "pinhole"))
    if model != "pinhole":
        raise InputFormatError(f"{p}: camera_model '{model}' not supported (only pinhole)")
    dmodel = str(data.get("distortion_model", "radial-tangential"))
    if dmodel not in ("radial-tangential", "radtan", "plumb_bob"):
        raise InputFormatError(f"{p}: distortion_model '{dmodel}' not supported (only radial-tangential)")
    fu, fv, cu, cv = _numbers(p, data, "intrinsics", count=4)
    dist = _numbers(p, data, "distortion_coefficients", counts=(4, 5)) if "distortion_coefficients" in data else ()
    w, h = _numbers(p, data, "resolution", count=2)
    if w != int(w) or h != int(h):
        raise InputFormatError(f"{p}: field 'resolution' must be two integers, got {w}, {h}")
    try:
        camera = PinholeCamera(int(w), int(h), fu, fv, cu, cv, tuple(dist))
    except GeometryError as exc:
        raise InputFormatError(f"{p}: {exc}") from None
    T_body_cam = _transform(p, data, "T_BS")
    rate = data.get("rate_hz")
    if rate is None:
        raise InputFormatError(f"{p}: missing field 'rate_hz'")
    try:
        rate = float(rate)
    except (TypeError, ValueError):
        raise InputFormatError(f"{p}: field 'rate_hz' must be a number, got {rate!r}") from None
    if not rate > 0:
        raise InputFormatError(f"{p}: field 'rate_hz' must be > 0, got {rate}")
    return camera, T_body_cam, rate


# --- indices -------------------------------------------------------------------------------
def _check_files(name, stamps, paths, skip_missing, index_file):
    exists = np.array([p.is_file() for p in paths], dtype=bool)
    missing = [p for p, e in zip(paths, exists) if not e]
    if missing and not skip_missing:
        raise InputFormatError(
            f"{index_file}: {len(missing)} of {len(paths)} listed images are missing (first: {missing[0]}); "
            "pass skip_missing=True to drop them")
    if missing:
        log.warning("%s: dropping %d listed but missing images", name, len(missing))
        stamps = stamps[exists]
        paths = [p for p, e in zip(paths, exists) if e]
    if not paths:
        raise InputFormatError(f"{index_file}: no images")
    return stamps, paths, missing


def _read_euroc_image_csv(csv: Path) -> tuple[np.ndarray, list[Path]]:
    p, text = _read_text(csv)
    lines, nums = _data_lines(text)
    if not lines:
        raise InputFormatError(f"{p}: empty file (no image rows)")
    ns, names = [], []
    for line, lineno in zip(lines, nums.tolist()):
        fields = [f.strip() for f in line.split(",")]
        if len(fields) != 2 or not fields[1]:
            raise InputFormatError(f"{p} line {lineno}: expected 'timestamp_ns,filename', got {line.strip()[:60]!r}")
        try:
            ns.append(int(fields[0]))
        except ValueError:
            raise InputFormatError(f"{p} line {lineno}: timestamp is not an integer (ns): {fields[0][:30]!r}") from None
        names.append(fields[1])
    ns = np.array(ns, dtype=np.int64)
    _order_rows(p, ns, ns[:, None], nums, sort=False, fmt=lambda v: f"{int(v)} ns")
    return ns_to_seconds(ns), [csv.parent / "data" / n for n in names]


def _read_tum_list(txt: Path) -> tuple[np.ndarray, list[Path]]:
    p, text = _read_text(txt)
    lines, nums = _data_lines(text)
    if not lines:
        raise InputFormatError(f"{p}: empty file (no image rows)")
    stamps, names = [], []
    for line, lineno in zip(lines, nums.tolist()):
        fields = line.split()
        if len(fields) != 2:
            raise InputFormatError(f"{p} line {lineno}: expected 'timestamp filename', got {line.strip()[:60]!r}")
        try:
            t = float(fields[0])
        except ValueError:
            raise InputFormatError(f"{p} line {lineno}: timestamp is not a number: {fields[0][:30]!r}") from None
        if not np.isfinite(t):
            raise InputFormatError(f"{p} line {lineno}: non-finite timestamp")
        stamps.append(t)
        names.append(fields[1])
    t = np.array(stamps)
    _order_rows(p, t, t[:, None], nums, sort=False)
    return t, [txt.parent / n for n in names]


# --- EuRoC -----------------------------------------------------------------------------------
def _euroc_root(p: Path, cam: str) -> Path | None:
    """The ``mav0`` folder for ``p`` = sequence root, mav0, or the camera folder."""
    for mav0 in (p / "mav0", p, p.parent):
        if (mav0 / cam / "data.csv").is_file():
            return mav0
    return None


def _open_euroc(mav0: Path, cam: str, skip_missing: bool) -> Sequence:
    cam_dir = mav0 / cam
    yaml_path = cam_dir / "sensor.yaml"
    if not yaml_path.is_file():
        raise InputFormatError(f"{yaml_path}: no such file (EuRoC camera calibration)")
    camera, T_body_cam, rate = read_euroc_camera_yaml(yaml_path)
    stamps, paths = _read_euroc_image_csv(cam_dir / "data.csv")
    stamps, paths, missing = _check_files(mav0.parent.name, stamps, paths, skip_missing, cam_dir / "data.csv")
    gt = None
    gt_dir = mav0 / "state_groundtruth_estimate0"
    if (gt_dir / "data.csv").is_file():
        gt = read_euroc_groundtruth(gt_dir / "data.csv")
        if (gt_dir / "sensor.yaml").is_file():
            T_body_gt = _transform(gt_dir / "sensor.yaml", load_opencv_yaml(gt_dir / "sensor.yaml"), "T_BS")
            if not np.allclose(T_body_gt, np.eye(4)):
                # the file poses the ground-truth sensor frame; re-express as the body: T_w_b = T_w_s T_s_b
                gt = Trajectory(gt.timestamps, gt.poses_se3 @ invert(T_body_gt))
    name = mav0.parent.name if mav0.name == "mav0" else mav0.name
    return Sequence(name, camera, T_body_cam, stamps, paths, gt, "body", rate, missing, root=mav0.parent)


# --- TUM RGB-D -------------------------------------------------------------------------------
def _camera_from_tum_yaml(p: Path) -> tuple[PinholeCamera, float | None] | None:
    """Camera from a YAML beside rgb.txt (``fx`` / ``Camera.fx`` keys or EuRoC style); None if it has none."""
    data = load_opencv_yaml(p)
    if "intrinsics" in data:
        camera, _, rate = read_euroc_camera_yaml(p)
        return camera, rate
    for prefix in ("", "Camera.", "Camera1."):
        if f"{prefix}fx" in data:
            break
    else:
        return None

    def num(key, default=None):
        v = data.get(prefix + key, default)
        if v is None:
            raise InputFormatError(f"{p}: missing field '{prefix}{key}'")
        try:
            return float(v)
        except (TypeError, ValueError):
            raise InputFormatError(f"{p}: field '{prefix}{key}' must be a number, got {v!r}") from None

    dist = tuple(num(k, 0.0) for k in ("k1", "k2", "p1", "p2", "k3"))
    try:
        camera = PinholeCamera(int(num("width", 640)), int(num("height", 480)), num("fx"), num("fy"), num("cx"),
                               num("cy"), dist)
    except GeometryError as exc:
        raise InputFormatError(f"{p}: {exc}") from None
    fps = data.get(prefix + "fps")
    return camera, (float(fps) if fps is not None else None)


def _tum_camera(root: Path, name: str) -> tuple[PinholeCamera, float, str]:
    for y in sorted(root.glob("*.yaml")) + sorted(root.glob("*.yml")):
        found = _camera_from_tum_yaml(y)
        if found is not None:
            camera, fps = found
            return camera, (fps or TUM_RATE_HZ), str(y)
    m = re.search(r"(?:freiburg|fr)([123])", name)
    if m:
        return TUM_CAMERAS[f"fr{m.group(1)}"], TUM_RATE_HZ, f"TUM fr{m.group(1)} defaults"
    raise InputFormatError(
        f"{root}: no camera intrinsics: put a YAML with fx, fy, cx, cy beside rgb.txt, or name the folder "
        "after its TUM camera (freiburg1/2/3)")


def _open_tum(root: Path, skip_missing: bool) -> Sequence:
    stamps, paths = _read_tum_list(root / "rgb.txt")
    stamps, paths, missing = _check_files(root.name, stamps, paths, skip_missing, root / "rgb.txt")
    camera, rate, source = _tum_camera(root, root.name)
    log.debug("%s: intrinsics from %s", root, source)
    gt = read_tum(root / "groundtruth.txt") if (root / "groundtruth.txt").is_file() else None
    return Sequence(root.name, camera, np.eye(4), stamps, paths, gt, "cam", rate, missing, root=root)


def open_sequence(path, skip_missing: bool = False, camera: str = "cam0") -> Sequence:
    """Open a EuRoC ASL or TUM RGB-D sequence folder, detected from its files.

    Parameters
    ----------
    path : str or Path
        EuRoC: the sequence folder (containing ``mav0``), ``mav0`` itself or the camera
        folder. TUM: the folder containing ``rgb.txt``.
    skip_missing : bool
        Drop listed images that are absent (see :meth:`Sequence.missing_images`) instead
        of raising.
    camera : str
        EuRoC camera folder (``cam0`` or ``cam1``).

    Raises
    ------
    InputFormatError
        Not a known layout, a calibration problem (named file and field), a malformed
        index, or missing images without ``skip_missing``.
    """
    p = Path(path)
    if p.is_file():
        p = p.parent
    if not p.is_dir():
        raise InputFormatError(f"{p}: no such sequence folder")
    mav0 = _euroc_root(p, camera)
    if mav0 is not None:
        return _open_euroc(mav0, camera, skip_missing)
    if (p / "rgb.txt").is_file():
        return _open_tum(p, skip_missing)
    raise InputFormatError(
        f"{p}: not a EuRoC ASL sequence (no mav0/{camera}/data.csv) nor a TUM RGB-D sequence (no rgb.txt)")

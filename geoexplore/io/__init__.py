"""Input and output: trajectory files (TUM, EuRoC ASL, KITTI), PLY clouds, EuRoC/TUM sequences.

Importing this package is cheap (numpy only): cv2 and yaml are imported inside the
functions that read images and calibration files. Bad input raises
:class:`~geoexplore.errors.InputFormatError` with one line naming the file and the problem.
See docs/io.md.
"""

from geoexplore.io.atomic import atomic_directory, atomic_write_bytes, atomic_write_text
from geoexplore.io.euroc_writer import (
    image_filenames,
    write_euroc_camera_csv,
    write_euroc_groundtruth,
    write_euroc_sensor_yaml,
)
from geoexplore.io.images import read_image, write_png
from geoexplore.io.ply import read_ply, write_ply
from geoexplore.io.sequences import Sequence, load_opencv_yaml, open_sequence, read_euroc_camera_yaml
from geoexplore.io.trajectory_files import (
    FORMATS,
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

__all__ = [
    "FORMATS",
    "Sequence",
    "atomic_directory",
    "atomic_write_bytes",
    "atomic_write_text",
    "check_same_length",
    "detect_format",
    "image_filenames",
    "load_opencv_yaml",
    "ns_to_seconds",
    "open_sequence",
    "read_euroc_camera_yaml",
    "read_euroc_groundtruth",
    "read_image",
    "read_kitti",
    "read_ply",
    "read_trajectory",
    "read_tum",
    "seconds_to_ns",
    "write_euroc_camera_csv",
    "write_euroc_groundtruth",
    "write_euroc_sensor_yaml",
    "write_png",
    "write_ply",
    "write_tum",
]

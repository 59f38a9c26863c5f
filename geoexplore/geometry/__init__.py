"""Geometry: numpy/scipy only. SE(3)/Sim(3), Umeyama, pinhole camera, time association."""

from geoexplore.geometry.association import (
    Association,
    associate_greedy,
    associate_keyframes,
    associate_nearest,
)
from geoexplore.geometry.camera import ARDRONE_FRONT, EUROC_CAM0, PinholeCamera
from geoexplore.geometry.cuboid import Cuboid
from geoexplore.geometry.sim3 import Sim3
from geoexplore.geometry.trajectory import Trajectory
from geoexplore.geometry.transforms import (
    compose,
    invert,
    make_T,
    matrix_to_quat_xyzw,
    quat_xyzw_to_matrix,
    rotation_angle,
    to_Rt,
    transform_points,
)
from geoexplore.geometry.umeyama import umeyama

__all__ = [
    "ARDRONE_FRONT",
    "EUROC_CAM0",
    "Association",
    "Cuboid",
    "PinholeCamera",
    "Sim3",
    "Trajectory",
    "associate_greedy",
    "associate_keyframes",
    "associate_nearest",
    "compose",
    "invert",
    "make_T",
    "matrix_to_quat_xyzw",
    "quat_xyzw_to_matrix",
    "rotation_angle",
    "to_Rt",
    "transform_points",
    "umeyama",
]

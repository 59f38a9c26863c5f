"""Immutable messages passed between the loop's stages.

They keep the field meanings of the thesis' ROS topics, so a ROS 2 bridge can
map each one to its topic later: ``/cmd_vel`` (Twist), ``/ardrone/navdata``,
``/gazebo/model_states`` (here stamped), ``/orb/pose``.
This module depends on numpy only, so every layer may use it.
"""

import enum
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class VelocityCommand:
    """The thesis' Twist on /cmd_vel.

    Attributes
    ----------
    vx, vy, vz : float
        Linear velocity in the drone body frame (x forward, y left, z up), m/s.
    yaw_rate : float
        Angular velocity about body z, rad/s (positive turns left).
    """

    vx: float = 0.0
    vy: float = 0.0
    vz: float = 0.0
    yaw_rate: float = 0.0

    @staticmethod
    def hover() -> "VelocityCommand":
        return VelocityCommand()

    def as_array(self) -> np.ndarray:
        """(4,) float64: vx, vy, vz, yaw_rate."""
        return np.array([self.vx, self.vy, self.vz, self.yaw_rate], dtype=np.float64)

    def linear_world(self, yaw: float) -> np.ndarray:
        """(3,) float64 the linear velocity in the world frame of a drone heading ``yaw`` rad, m/s
        (turned about z only: the drone levels itself)."""
        c, s = np.cos(yaw), np.sin(yaw)
        return np.array([c * self.vx - s * self.vy, s * self.vx + c * self.vy, self.vz], dtype=np.float64)


class DroneState(enum.Enum):
    """AR.Drone-style flight states."""

    LANDED = "landed"
    TAKING_OFF = "taking_off"
    HOVERING = "hovering"
    FLYING = "flying"
    LANDING = "landing"


@dataclass(frozen=True)
class Navdata:
    """The AR.Drone's /ardrone/navdata: body-frame velocities in **mm/s**, altitude and state.

    Attributes
    ----------
    stamp : float
        Seconds, simulated clock.
    vx_mm_s, vy_mm_s, vz_mm_s : float
        Body-frame velocity, mm/s (as the AR.Drone reports it).
    altitude_m : float
        Height above the ground, metres.
    yaw : float
        Heading about world z, radians (the magnetometer/gyro estimate).
    state : DroneState
    """

    stamp: float
    vx_mm_s: float
    vy_mm_s: float
    vz_mm_s: float
    altitude_m: float
    yaw: float
    state: DroneState

    @property
    def velocity_body(self) -> np.ndarray:
        """(3,) float64 body-frame velocity in m/s (the reported mm/s over 1000)."""
        return np.array([self.vx_mm_s, self.vy_mm_s, self.vz_mm_s], dtype=np.float64) / 1000.0


@dataclass(frozen=True)
class PoseStamped:
    """A stamped pose ``T_world_body`` (4, 4) float64."""

    stamp: float
    T_world_body: np.ndarray

"""Fixtures for the planning tests: the scanned room of :mod:`geoexplore.planning.scenes`."""

import pytest

from geoexplore.planning.scenes import ROOM, room_boxes, scanned_map


@pytest.fixture(scope="session")
def room_map():
    """The room with its wall, scanned from both sides and several heights."""
    origins = [(1.5, 1.5, 1.0), (1.5, 6.5, 2.0), (6.5, 1.5, 1.0), (6.5, 6.5, 2.0), (4.0, 7.0, 1.5),
               (2.0, 4.0, 3.0), (6.0, 4.0, 3.0), (2.5, 2.5, 2.5), (5.5, 2.5, 2.5)]
    return scanned_map(room_boxes(), origins, n_rays=20000)


@pytest.fixture(scope="session")
def room():
    return ROOM

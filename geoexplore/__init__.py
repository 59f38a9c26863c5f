"""geoexplore: evaluate monocular SLAM and explore unknown 3D spaces with a simulated drone.

Importing the package is cheap: heavy dependencies (cv2, gtsam, ompl, fcl, moderngl)
are imported lazily inside the layers that need them.
"""

import logging

from geoexplore.errors import GeoexploreError

__version__ = "0.1.0"
__all__ = ["GeoexploreError", "__version__"]

logging.getLogger(__name__).addHandler(logging.NullHandler())

"""Shape aliases used in signatures and docstrings (after trimesh's ``typed.py``).

They are documentation: numpy does not check shapes, the public boundaries do
(see :mod:`geoexplore.geometry.checks`).
"""

from typing import TypeAlias

import numpy as np
from numpy.typing import NDArray

FloatArray: TypeAlias = NDArray[np.float64]
Points3: TypeAlias = NDArray[np.float64]  # (n, 3) metres
Points2: TypeAlias = NDArray[np.float64]  # (n, 2) pixels
Matrix3: TypeAlias = NDArray[np.float64]  # (3, 3)
Matrix4: TypeAlias = NDArray[np.float64]  # (4, 4) homogeneous transform T_a_b
Poses4: TypeAlias = NDArray[np.float64]  # (n, 4, 4) stack of T_a_b
Stamps: TypeAlias = NDArray[np.float64]  # (n,) seconds
Image8: TypeAlias = NDArray[np.uint8]  # (h, w) grey

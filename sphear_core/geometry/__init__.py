"""Geometry: rotations, linear blend skinning and surface landmarks (NumPy).

The torch twins, with the same names and signatures, are in
:mod:`sphear_core.geometry.lbs_torch`; import that module explicitly (it imports torch).
"""

from sphear_core.geometry.lbs import (
    WEIGHT_SUM_TOL,
    LbsOutput,
    batch_rigid_transform,
    check_parents,
    check_weights,
    lbs,
    skinning,
    vertices_to_landmarks,
)
from sphear_core.geometry.rotations import (
    EULER_ORDERS,
    axis_angle_to_matrix,
    euler_to_matrix,
    matrix_to_axis_angle,
    matrix_to_rotation_6d,
    rotation_6d_to_matrix,
)

__all__ = [
    "WEIGHT_SUM_TOL",
    "LbsOutput",
    "batch_rigid_transform",
    "check_parents",
    "check_weights",
    "lbs",
    "skinning",
    "vertices_to_landmarks",
    "EULER_ORDERS",
    "axis_angle_to_matrix",
    "euler_to_matrix",
    "matrix_to_axis_angle",
    "matrix_to_rotation_6d",
    "rotation_6d_to_matrix",
]

"""Geometry: rotations, linear blend skinning, surface landmarks and the geometry model G (NumPy).

The torch twins, with the same names and signatures, are in
:mod:`sphear_core.geometry.lbs_torch` and :mod:`sphear_core.geometry.model_torch`; import those
modules explicitly (they import torch). Training lives in :mod:`sphear_core.geometry.vae` (torch,
imported lazily), data generation in :mod:`sphear_core.geometry.data`.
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
from sphear_core.geometry.model import HeadModel, HeadOutput, HeadParams
from sphear_core.geometry.rotations import (
    EULER_ORDERS,
    axis_angle_to_matrix,
    euler_to_matrix,
    matrix_to_axis_angle,
    matrix_to_rotation_6d,
    rotation_6d_to_matrix,
)

__all__ = [
    "HeadModel",
    "HeadOutput",
    "HeadParams",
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

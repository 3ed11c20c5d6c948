"""Mesh operations used across SPHEAR, one operation per module, re-exported flat."""

from sphear_core.ops.proximity import SurfaceProjector, closest_point_on_triangles  # noqa: F401
from sphear_core.ops.topology import (  # noqa: F401
    boundary_loops,
    edge_face_counts,
    euler_characteristic,
    face_normals,
    manifold_report,
    triangle_areas,
    unique_edges,
    vertex_normals,
)

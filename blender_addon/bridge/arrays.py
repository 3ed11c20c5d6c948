"""NumPy <-> bpy transfer of mesh arrays, with dtype and shape checks.

SPHEAR is +Y up, face toward +Z; Blender is +Z up, face toward -Y. The conversion
(x, y, z) -> (x, -z, y) happens here and nowhere else.
"""

from __future__ import annotations

import numpy as np

from sphear_core.errors import ShapeError

# SPHEAR (x, y, z) -> Blender (x, -z, y)
TO_BLENDER = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]], np.float32)


def to_blender_axes(points: np.ndarray) -> np.ndarray:
    """(..., 3) SPHEAR coordinates -> Blender coordinates."""
    return np.asarray(points, np.float32) @ TO_BLENDER.T


def from_blender_axes(points: np.ndarray) -> np.ndarray:
    """(..., 3) Blender coordinates -> SPHEAR coordinates."""
    return np.asarray(points, np.float32) @ TO_BLENDER


def new_mesh(name: str, vertices: np.ndarray, faces: np.ndarray):
    """A new bpy mesh datablock from SPHEAR-axis ``vertices (V, 3)`` and ``faces (F, 3)``."""
    import bpy

    V = np.asarray(vertices, np.float32)
    F = np.asarray(faces, np.int32)
    if V.ndim != 2 or V.shape[1] != 3:
        raise ShapeError(f"vertices must have shape (V, 3), got {V.shape}")
    if F.ndim != 2 or F.shape[1] != 3:
        raise ShapeError(f"faces must have shape (F, 3), got {F.shape}")
    me = bpy.data.meshes.new(name)
    me.vertices.add(len(V))
    me.vertices.foreach_set("co", to_blender_axes(V).ravel())
    me.loops.add(F.size)
    me.loops.foreach_set("vertex_index", F.ravel())
    me.polygons.add(len(F))
    me.polygons.foreach_set("loop_start", np.arange(0, F.size, 3, dtype=np.int32))
    me.update(calc_edges=True)
    me.validate(verbose=False)
    return me


def set_vertices(mesh, vertices: np.ndarray) -> None:
    """Overwrite the vertex positions of ``mesh`` from SPHEAR-axis ``vertices (V, 3)``."""
    V = np.asarray(vertices, np.float32)
    if V.shape != (len(mesh.vertices), 3):
        raise ShapeError(f"vertices must have shape ({len(mesh.vertices)}, 3), got {V.shape}")
    mesh.vertices.foreach_set("co", to_blender_axes(V).ravel())
    mesh.update()


def get_vertices(mesh) -> np.ndarray:
    """Vertex positions (V, 3) of ``mesh`` in SPHEAR axes."""
    out = np.empty(len(mesh.vertices) * 3, np.float32)
    mesh.vertices.foreach_get("co", out)
    return from_blender_axes(out.reshape(-1, 3))

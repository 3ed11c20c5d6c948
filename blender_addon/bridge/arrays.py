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
    check_finite(V, "vertices")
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
    check_finite(V, "vertices")
    mesh.vertices.foreach_set("co", to_blender_axes(V).ravel())
    mesh.update()


def get_vertices(mesh) -> np.ndarray:
    """Vertex positions (V, 3) of ``mesh`` in SPHEAR axes."""
    out = np.empty(len(mesh.vertices) * 3, np.float32)
    mesh.vertices.foreach_get("co", out)
    return from_blender_axes(out.reshape(-1, 3))


def get_evaluated_vertices(obj, depsgraph) -> np.ndarray:
    """Vertex positions (V, 3), SPHEAR axes, of ``obj`` after modifiers and shape keys.

    In the object's local space (the armature deform included), the space LBS works in.
    """
    ob_eval = obj.evaluated_get(depsgraph)
    mesh = ob_eval.to_mesh()
    try:
        return get_vertices(mesh)
    finally:
        ob_eval.to_mesh_clear()


def check_finite(arr: np.ndarray, name: str) -> np.ndarray:
    """Refuse NaN/inf before anything reaches bpy data: a bad value never corrupts a mesh."""
    from sphear_core.errors import InputError

    a = np.asarray(arr)
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name} contains NaN or inf ({int((~np.isfinite(a)).sum())} entries); nothing was written")
    return a


def set_corner_uv(mesh, name: str, uv: np.ndarray):
    """Create or overwrite the UV map ``name`` from per-corner UVs (F * 3, 2) in loop order."""
    uvs = np.asarray(uv, np.float32)
    if uvs.shape != (len(mesh.loops), 2):
        raise ShapeError(f"uv must have shape ({len(mesh.loops)}, 2), got {uvs.shape}")
    layer = mesh.uv_layers.get(name) or mesh.uv_layers.new(name=name)
    layer.data.foreach_set("uv", uvs.ravel())
    return layer


def set_int_attribute(mesh, name: str, domain: str, values: np.ndarray):
    """Create or overwrite an INT attribute on ``domain`` ('POINT' or 'FACE')."""
    vals = np.asarray(values, np.int32).ravel()
    n = len(mesh.vertices) if domain == "POINT" else len(mesh.polygons)
    if vals.shape != (n,):
        raise ShapeError(f"{name} must have {n} values on {domain}, got {vals.shape}")
    attr = mesh.attributes.get(name) or mesh.attributes.new(name=name, type="INT", domain=domain)
    attr.data.foreach_set("value", vals)
    return attr


def get_int_attribute(mesh, name: str) -> np.ndarray:
    attr = mesh.attributes[name]
    out = np.empty(len(attr.data), np.int32)
    attr.data.foreach_get("value", out)
    return out


def set_face_materials(mesh, material_index: np.ndarray) -> None:
    """Per-face material slot indices (F,)."""
    idx = np.asarray(material_index, np.int32).ravel()
    if idx.shape != (len(mesh.polygons),):
        raise ShapeError(f"material_index must have shape ({len(mesh.polygons)},), got {idx.shape}")
    mesh.polygons.foreach_set("material_index", idx)


def get_face_materials(mesh) -> np.ndarray:
    out = np.empty(len(mesh.polygons), np.int32)
    mesh.polygons.foreach_get("material_index", out)
    return out


def set_smooth(mesh, smooth: bool = True) -> None:
    mesh.polygons.foreach_set("use_smooth", np.full(len(mesh.polygons), smooth, bool))

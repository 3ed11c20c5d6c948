"""The head's mesh object: geometry, part labels, UV maps, material slots and rest-shape updates."""

from __future__ import annotations

import numpy as np

from sphear_core.errors import ShapeError

from .. import material_layout as layout
from . import arrays

PART_ATTRIBUTE = "sphear_part"  # per face: template part label (segmentation, generators)
VERTEX_PART_ATTRIBUTE = "sphear_vertex_part"


def create_head_mesh(name: str, template, vertices: np.ndarray, collection):
    """A mesh object for ``template`` with rest ``vertices (V, 3)`` (SPHEAR axes), linked to ``collection``.

    Faces keep the template's order, so face i is template face i; material slots are left
    to :mod:`.materials` but every face already carries its slot index.
    """
    import bpy

    me = arrays.new_mesh(name, vertices, template.faces)
    if len(me.polygons) != len(template.faces) or len(me.vertices) != template.n_vertices:
        raise ShapeError(f"mesh validation changed the template topology ({len(me.polygons)} faces, "
                         f"expected {len(template.faces)})")
    slots = layout.face_slots(template.part_names, template.face_part)
    arrays.set_corner_uv(me, layout.UV_RENDER, layout.render_uv(template.uv, template.face_uv, slots))
    arrays.set_corner_uv(me, layout.UV_UDIM, layout.udim_uv(template.uv, template.face_uv))
    me.uv_layers.active = me.uv_layers[layout.UV_RENDER]
    me.uv_layers[layout.UV_RENDER].active_render = True
    arrays.set_face_materials(me, slots)
    arrays.set_int_attribute(me, PART_ATTRIBUTE, "FACE", template.face_part)
    arrays.set_int_attribute(me, VERTEX_PART_ATTRIBUTE, "POINT", template.vertex_part)
    arrays.set_smooth(me, True)
    obj = bpy.data.objects.new(name, me)
    collection.objects.link(obj)
    return obj


def set_rest_vertices(obj, vertices: np.ndarray) -> None:
    """Write new rest vertices (V, 3); with shape keys, move the basis and keep every key's offset.

    Raises InputError for NaN/inf and ShapeError for a wrong shape before touching the mesh.
    """
    me = obj.data
    V = np.asarray(vertices, np.float32)
    if V.shape != (len(me.vertices), 3):
        raise ShapeError(f"vertices must have shape ({len(me.vertices)}, 3), got {V.shape}")
    arrays.check_finite(V, "vertices")
    keys = me.shape_keys
    if keys is None or len(keys.key_blocks) == 0:
        arrays.set_vertices(me, V)
        return
    basis = keys.reference_key
    old = _key_coords(basis)
    new = arrays.to_blender_axes(V)
    delta = new - old
    for kb in keys.key_blocks:
        kb.data.foreach_set("co", (_key_coords(kb) + delta).ravel())
    arrays.set_vertices(me, V)
    me.update()


def _key_coords(key_block) -> np.ndarray:
    """Blender-axis coordinates (V, 3) of one shape key."""
    out = np.empty(len(key_block.data) * 3, np.float32)
    key_block.data.foreach_get("co", out)
    return out.reshape(-1, 3)

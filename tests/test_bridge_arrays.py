"""The bpy bridge moves arrays in and out losslessly, converting axes (bpy module)."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.blender


def test_axes_round_trip():
    from blender_addon.bridge.arrays import from_blender_axes, to_blender_axes

    p = np.array([[1.0, 2.0, 3.0]], np.float32)
    assert np.allclose(to_blender_axes(p), [[1.0, -3.0, 2.0]])  # +Y up -> +Z up, face +Z -> -Y
    assert np.allclose(from_blender_axes(to_blender_axes(p)), p)


def test_template_mesh_through_bpy(template):
    bpy = pytest.importorskip("bpy")
    from blender_addon.bridge.arrays import get_vertices, new_mesh, set_vertices

    bpy.ops.wm.read_factory_settings(use_empty=True)
    me = new_mesh("sphear_template", template.vertices, template.faces)
    assert len(me.vertices) == template.n_vertices and len(me.polygons) == len(template.faces)
    assert np.allclose(get_vertices(me), template.vertices, atol=1e-7)
    moved = template.vertices + np.float32(0.01)
    set_vertices(me, moved)
    assert np.allclose(get_vertices(me), moved, atol=1e-7)
    with pytest.raises(ValueError):
        set_vertices(me, moved[:10])

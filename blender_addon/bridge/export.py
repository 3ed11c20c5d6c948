"""Export a head (armature + mesh) with Blender's own USD, glTF and Alembic exporters.

Only options that exist from Blender 4.2 on are passed: each call keeps the keywords the
running exporter knows, so a renamed option (``export_textures`` became
``export_textures_mode`` in 4.4... ) degrades to the exporter's default instead of failing.
The selection is set to the head for the export and restored afterwards.
"""

from __future__ import annotations

import logging
import os
from contextlib import contextmanager

log = logging.getLogger(__name__)


def _known(op, kwargs: dict) -> dict:
    props = op.get_rna_type().properties.keys()
    dropped = sorted(k for k in kwargs if k not in props)
    if dropped:
        log.debug("%s: options not in this Blender: %s", op.idname(), dropped)
    return {k: v for k, v in kwargs.items() if k in props}


@contextmanager
def _selected(objects):
    import bpy

    view_layer = bpy.context.view_layer
    before = [o for o in view_layer.objects if o.select_get()]
    active = view_layer.objects.active
    for o in before:
        o.select_set(False)
    for o in objects:
        o.select_set(True)
    view_layer.objects.active = objects[0]
    try:
        yield
    finally:
        for o in objects:
            o.select_set(False)
        for o in before:
            if o.name in view_layer.objects:
                o.select_set(True)
        view_layer.objects.active = active


def _prepare(path: str) -> str:
    path = os.path.abspath(path)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    return path


def export_usd(objects, path: str) -> str:
    """USD(A/C/Z) with the skeleton (SkelRoot, Skeleton, joint weights), blend shapes and
    UsdPreviewSurface materials whose textures are written next to the file."""
    import bpy

    path = _prepare(path)
    op = bpy.ops.wm.usd_export
    kwargs = _known(op, dict(
        filepath=path, selected_objects_only=True, export_animation=False, export_hair=True,
        export_uvmaps=True, export_normals=True, export_materials=True, generate_preview_surface=True,
        export_textures=True, export_textures_mode="NEW", overwrite_textures=True, relative_paths=True,
        export_armatures=True, only_deform_bones=True, export_shapekeys=True, export_curves=True,
        evaluation_mode="RENDER", export_custom_properties=False,
    ))
    with _selected(objects):
        op(**kwargs)
    return path


def export_gltf(objects, path: str) -> str:
    """Binary glTF with the skin (15 joints), morph targets from shape keys and PBR textures."""
    import bpy

    path = _prepare(path)
    op = bpy.ops.export_scene.gltf
    kwargs = _known(op, dict(
        filepath=path, export_format="GLB", use_selection=True, export_yup=True, export_apply=False,
        export_texcoords=True, export_normals=True, export_materials="EXPORT", export_image_format="AUTO",
        export_skins=True, export_all_influences=False, export_influence_nb=4, export_def_bones=True,
        export_morph=True, export_morph_normal=False, export_animations=False, export_extras=False,
        export_cameras=False, export_lights=False, export_rest_position_armature=True,
    ))
    with _selected(objects):
        op(**kwargs)
    return path


def export_alembic(objects, path: str) -> str:
    """Alembic of the selected objects (hair curves included), for the hair once it exists."""
    import bpy

    path = _prepare(path)
    op = bpy.ops.wm.alembic_export
    kwargs = _known(op, dict(filepath=path, selected=True, uvs=True, normals=True, export_hair=True,
                             as_background_job=False, start=1, end=1))
    with _selected(objects):
        op(**kwargs)
    return path

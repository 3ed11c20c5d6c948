"""The SPHEAR Blender extension (UI -> bridge -> sphear_core); see blender_manifest.toml and docs/addon.md.

Layers: ``panels`` draw; ``operators`` and the property updates in ``properties`` call
``controller``, which asks the core (through ``model_adapter`` for the geometry model) and
writes through ``bridge/``, the only code that moves arrays into and out of bpy. The pure
NumPy helpers (``posing``, ``skeleton``, ``material_layout``, ``model_adapter``) import no bpy.

Vendoring: the built extension carries ``sphear_core`` in ``_vendor/`` and puts that folder
on ``sys.path`` when the package is imported, so ``import sphear_core`` works in a Blender
without the pip package while the core keeps its absolute imports (see docs/addon.md for
why this and not a relative-import subpackage). In a source checkout there is no
``_vendor/`` and the installed ``sphear_core`` is used. Nothing here imports bpy, so the
bridge can be imported by the generators and ``python -m blender_addon.build`` needs no bpy.
"""

from __future__ import annotations

import logging
import os
import sys

log = logging.getLogger(__name__)

VENDOR_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "_vendor")


def _use_vendored_core() -> bool:
    """Put the bundled ``sphear_core`` on sys.path (first, so it wins over another copy)."""
    if not os.path.isdir(VENDOR_DIR):
        return False
    if VENDOR_DIR not in sys.path:
        sys.path.insert(0, VENDOR_DIR)
    loaded = sys.modules.get("sphear_core")
    if loaded is not None and not os.path.abspath(getattr(loaded, "__file__", "")).startswith(VENDOR_DIR):
        log.warning("sphear_core was already imported from %s; the extension uses that copy", loaded.__file__)
    return True


_VENDORED = _use_vendored_core()


def _classes() -> tuple:
    """Every class the extension registers, in registration order (property groups first)."""
    from . import operators as ops
    from . import panels as ui
    from . import properties as props

    return (
        props.SPHEAR_PG_shape_value,
        props.SPHEAR_PG_expression_value,
        props.SPHEAR_PG_attribute,
        props.SPHEAR_PG_preset,
        props.SPHEAR_PG_head,
        props.SPHEAR_PG_scene,
        ops.SPHEAR_OT_new_head,
        ops.SPHEAR_OT_randomize,
        ops.SPHEAR_OT_expression_neutral,
        ops.SPHEAR_OT_pose_reset,
        ops.SPHEAR_OT_gaze_target_add,
        ops.SPHEAR_OT_bake_expressions,
        ops.SPHEAR_OT_load_model,
        ops.SPHEAR_OT_export_usd,
        ops.SPHEAR_OT_export_gltf,
        ops.SPHEAR_OT_export_alembic,
        ui.SPHEAR_UL_expression_presets,
        ui.SPHEAR_PT_head,
        ui.SPHEAR_PT_identity,
        ui.SPHEAR_PT_expression,
        ui.SPHEAR_PT_expression_latent,
        ui.SPHEAR_PT_pose,
        ui.SPHEAR_PT_hair,
        ui.SPHEAR_PT_appearance,
        ui.SPHEAR_PT_export,
    )


def register() -> None:
    import bpy

    from . import properties as props

    if _VENDORED and VENDOR_DIR not in sys.path:  # re-enabled after unregister
        sys.path.insert(0, VENDOR_DIR)
    for cls in _classes():
        bpy.utils.register_class(cls)
    bpy.types.Object.sphear = bpy.props.PointerProperty(type=props.SPHEAR_PG_head)
    bpy.types.Scene.sphear = bpy.props.PointerProperty(type=props.SPHEAR_PG_scene)


def unregister() -> None:
    import bpy

    del bpy.types.Scene.sphear
    del bpy.types.Object.sphear
    for cls in reversed(_classes()):
        bpy.utils.unregister_class(cls)
    # Modules already imported stay in sys.modules (unloading live modules is unsafe); only
    # stop new imports from finding the bundled copy once the extension is off.
    if _VENDORED and VENDOR_DIR in sys.path:
        sys.path.remove(VENDOR_DIR)

"""Operators: read properties, call the controller (core + bridge), report errors in the status bar."""

from __future__ import annotations

import bpy
from bpy.props import EnumProperty, IntProperty, StringProperty
from bpy_extras.io_utils import ExportHelper, ImportHelper

from sphear_core.errors import SphearError

from . import controller, model_adapter

COMPONENT_ITEMS = (
    ("SHAPE", "Shape", "Redraw the identity from the geometry model"),
    ("EXPRESSION", "Expression", "Redraw the expression from the geometry model"),
    ("APPEARANCE", "Appearance", "Redraw the skin and eyes from the appearance model"),
    ("HAIR", "Hair", "Redraw the hairstyle from the hair model"),
    ("ALL", "All", "Redraw every installed component"),
)


class _HeadOperator:
    """Operators that act on the active head."""

    @classmethod
    def poll(cls, context):
        return controller.active_head(context) is not None

    def run(self, context, head):  # pragma: no cover - overridden
        raise NotImplementedError

    def execute(self, context):
        head = controller.active_head(context)
        try:
            controller.check_template(head)
            return self.run(context, head)
        except SphearError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}


class SPHEAR_OT_new_head(bpy.types.Operator):
    """Build a complete rigged head (mesh, armature, materials) sampled with a seed"""

    bl_idname = "sphear.new_head"
    bl_label = "New Head"
    bl_options = {"REGISTER", "UNDO"}

    seed: IntProperty(name="Seed", default=0, min=0)
    model_path: StringProperty(name="Geometry model", subtype="FILE_PATH", default="")

    def execute(self, context):
        if context.mode != "OBJECT":
            bpy.ops.object.mode_set(mode="OBJECT")
        try:
            head = controller.build_head(context, self.seed, self.model_path)
        except SphearError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        if not controller.has_geometry(head):
            self.report({"INFO"}, f"{head.name}: template head (geometry model not installed)")
        return {"FINISHED"}


class SPHEAR_OT_randomize(_HeadOperator, bpy.types.Operator):
    """Redraw one component of the active head from its model"""

    bl_idname = "sphear.randomize"
    bl_label = "Randomize"
    bl_options = {"REGISTER", "UNDO"}

    component: EnumProperty(name="Component", items=COMPONENT_ITEMS, default="ALL")

    def run(self, context, head):
        done, missing = controller.randomize(head, self.component)
        for comp in missing:
            self.report({"WARNING"}, model_adapter.not_installed_message(comp))
        return {"FINISHED"} if done else {"CANCELLED"}


class SPHEAR_OT_expression_neutral(_HeadOperator, bpy.types.Operator):
    """Set every expression preset weight and latent to zero"""

    bl_idname = "sphear.expression_neutral"
    bl_label = "Neutral"
    bl_options = {"REGISTER", "UNDO"}

    def run(self, context, head):
        controller.neutral_expression(head)
        return {"FINISHED"}


class SPHEAR_OT_pose_reset(_HeadOperator, bpy.types.Operator):
    """Reset neck, head, jaw, gaze, lids and tongue to rest"""

    bl_idname = "sphear.pose_reset"
    bl_label = "Reset Pose"
    bl_options = {"REGISTER", "UNDO"}

    def run(self, context, head):
        controller.reset_pose(head)
        return {"FINISHED"}


class SPHEAR_OT_gaze_target_add(_HeadOperator, bpy.types.Operator):
    """Add an empty in front of the eyes; the eyes follow it as you move it"""

    bl_idname = "sphear.gaze_target_add"
    bl_label = "Add Gaze Target"
    bl_options = {"REGISTER", "UNDO"}

    def run(self, context, head):
        empty = controller.add_gaze_target(context, head)
        self.report({"INFO"}, f"eyes follow {empty.name}")
        return {"FINISHED"}


class SPHEAR_OT_bake_expressions(_HeadOperator, bpy.types.Operator):
    """Bake the ARKit expression presets to shape keys (they travel to USD blend shapes and glTF morph targets)"""

    bl_idname = "sphear.bake_expressions"
    bl_label = "Bake Expressions to Shape Keys"
    bl_options = {"REGISTER", "UNDO"}

    def run(self, context, head):
        names = controller.bake_expressions(head)
        self.report({"INFO"}, f"baked {len(names)} shape keys")
        return {"FINISHED"}


class SPHEAR_OT_load_model(_HeadOperator, ImportHelper, bpy.types.Operator):
    """Use a SPHEAR geometry model file for the active head (it must match the template)"""

    bl_idname = "sphear.load_model"
    bl_label = "Load Geometry Model"
    bl_options = {"REGISTER", "UNDO"}

    filename_ext = ".npz"
    filter_glob: StringProperty(default="*.npz", options={"HIDDEN"})

    def run(self, context, head):
        controller.load_model(head, bpy.path.abspath(self.filepath))
        return {"FINISHED"}


class _Export(_HeadOperator, ExportHelper):
    kind = ""

    def run(self, context, head):
        path = controller.export(head, self.kind, bpy.path.abspath(self.filepath))
        self.report({"INFO"}, f"wrote {path}")
        return {"FINISHED"}


# Exports change no data, so they push no undo step; the selection they need is restored.
class SPHEAR_OT_export_usd(_Export, bpy.types.Operator):
    """Export the active head (skeleton, weights, blend shapes, UsdPreviewSurface materials) to USD"""

    bl_idname = "sphear.export_usd"
    bl_label = "Export USD"
    bl_options = {"REGISTER"}
    kind = "USD"
    filename_ext = ".usdc"
    filter_glob: StringProperty(default="*.usd;*.usdc;*.usda;*.usdz", options={"HIDDEN"})


class SPHEAR_OT_export_gltf(_Export, bpy.types.Operator):
    """Export the active head (skin, morph targets, PBR textures) to binary glTF"""

    bl_idname = "sphear.export_gltf"
    bl_label = "Export glTF (GLB)"
    bl_options = {"REGISTER"}
    kind = "GLB"
    filename_ext = ".glb"
    filter_glob: StringProperty(default="*.glb", options={"HIDDEN"})


class SPHEAR_OT_export_alembic(_Export, bpy.types.Operator):
    """Export the active head's hair curves to Alembic"""

    bl_idname = "sphear.export_alembic"
    bl_label = "Export Hair (Alembic)"
    bl_options = {"REGISTER"}
    kind = "ABC"
    filename_ext = ".abc"
    filter_glob: StringProperty(default="*.abc", options={"HIDDEN"})

"""The SPHEAR tab of the View3D sidebar. Panels only draw: every change goes through properties or operators."""

from __future__ import annotations

import bpy

from . import controller, model_adapter

NOT_INSTALLED = "{} model not installed"


class _SpherePanel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "SPHEAR"


class _HeadPanel(_SpherePanel):
    @classmethod
    def poll(cls, context):
        return controller.active_head(context) is not None


def _not_installed(layout, what: str) -> None:
    layout.label(text=NOT_INSTALLED.format(what), icon="INFO")


class SPHEAR_UL_expression_presets(bpy.types.UIList):
    """ARKit presets with their weights; the list's filter field searches the names."""

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index=0):
        row = layout.row(align=True)
        row.label(text=item.name)
        row.prop(item, "weight", text="", slider=True)


class SPHEAR_PT_head(_SpherePanel, bpy.types.Panel):
    bl_label = "SPHEAR Head"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.sphear
        row = layout.row(align=True)
        row.prop(settings, "new_seed")
        op = row.operator("sphear.new_head", icon="ADD")
        op.seed = settings.new_seed
        op.model_path = settings.model_path
        layout.prop(settings, "model_path")
        head = controller.active_head(context)
        if head is None:
            layout.label(text="Select a SPHEAR head, or add one")
            return
        pg = head.sphear
        box = layout.box()
        box.label(text=f"{head.name}  (seed {pg.seed})", icon="USER")
        col = box.column(align=True)
        col.label(text="Randomize")
        grid = col.grid_flow(columns=3, align=True)
        for comp, label in (("SHAPE", "Shape"), ("EXPRESSION", "Expression"), ("APPEARANCE", "Appearance"),
                            ("HAIR", "Hair"), ("ALL", "All")):
            installed = comp == "ALL" or (controller.has_geometry(head) if comp in ("SHAPE", "EXPRESSION")
                                          else model_adapter.component_installed(comp))
            grid.operator("sphear.randomize", text=label, icon="FILE_REFRESH" if installed else "ERROR").component = comp
        box.operator("sphear.load_model", icon="FILE_FOLDER")
        if pg.last_error:
            box.label(text=pg.last_error, icon="ERROR")


class SPHEAR_PT_identity(_HeadPanel, bpy.types.Panel):
    bl_label = "Identity"
    bl_parent_id = "SPHEAR_PT_head"

    def draw(self, context):
        layout = self.layout
        pg = controller.active_head(context).sphear
        if len(pg.shape) == 0:
            _not_installed(layout, "Geometry")
            return
        if len(pg.attributes):
            col = layout.column(align=True)
            col.label(text="Attributes")
            for item in pg.attributes:
                col.prop(item, "value", text=item.name.replace("_", " ").title(), slider=True)
        col = layout.column(align=True)
        col.label(text="Shape latent")
        col.prop(pg, "shape_sliders")
        for k, item in enumerate(pg.shape[: pg.shape_sliders]):
            col.prop(item, "value", text=f"β{k}", slider=True)


class SPHEAR_PT_expression(_HeadPanel, bpy.types.Panel):
    bl_label = "Expression"
    bl_parent_id = "SPHEAR_PT_head"

    def draw(self, context):
        layout = self.layout
        pg = controller.active_head(context).sphear
        if len(pg.expression) == 0:
            _not_installed(layout, "Geometry")
            return
        if len(pg.presets):
            layout.template_list("SPHEAR_UL_expression_presets", "", pg, "presets", pg, "presets_index", rows=6)
        else:
            layout.label(text="This geometry model has no expression presets", icon="INFO")
        row = layout.row(align=True)
        row.operator("sphear.expression_neutral", icon="LOOP_BACK")
        row.operator("sphear.bake_expressions", icon="SHAPEKEY_DATA")


class SPHEAR_PT_expression_latent(_HeadPanel, bpy.types.Panel):
    bl_label = "Expression Latent"
    bl_parent_id = "SPHEAR_PT_expression"
    bl_options = {"DEFAULT_CLOSED"}

    @classmethod
    def poll(cls, context):
        head = controller.active_head(context)
        return head is not None and len(head.sphear.expression) > 0

    def draw(self, context):
        col = self.layout.column(align=True)
        for k, item in enumerate(controller.active_head(context).sphear.expression):
            col.prop(item, "value", text=f"ψ{k}", slider=True)


class SPHEAR_PT_pose(_HeadPanel, bpy.types.Panel):
    bl_label = "Pose"
    bl_parent_id = "SPHEAR_PT_head"

    def draw(self, context):
        layout = self.layout
        pg = controller.active_head(context).sphear
        for title, names in (("Neck", ("neck_pitch", "neck_yaw", "neck_roll")),
                             ("Head", ("head_pitch", "head_yaw", "head_roll")),
                             ("Jaw", ("jaw_open", "jaw_side"))):
            col = layout.column(align=True)
            col.label(text=title)
            for n in names:
                col.prop(pg, n, slider=True)
        col = layout.column(align=True)
        col.label(text="Gaze")
        sub = col.column(align=True)
        sub.active = not (pg.gaze_follow and pg.gaze_target is not None)
        sub.prop(pg, "gaze_yaw", slider=True)
        sub.prop(pg, "gaze_pitch", slider=True)
        row = col.row(align=True)
        row.prop(pg, "gaze_target", text="")
        row.prop(pg, "gaze_follow", text="", icon="HIDE_OFF")
        col.operator("sphear.gaze_target_add", icon="EMPTY_AXIS")
        col = layout.column(align=True)
        col.label(text="Eyelids and tongue")
        for n in ("lid_upper", "lid_lower", "tongue_curl", "tongue_side"):
            col.prop(pg, n, slider=True)
        layout.operator("sphear.pose_reset", icon="ARMATURE_DATA")


class SPHEAR_PT_hair(_HeadPanel, bpy.types.Panel):
    bl_label = "Hair"
    bl_parent_id = "SPHEAR_PT_head"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        _not_installed(self.layout, "Hair")


class SPHEAR_PT_appearance(_HeadPanel, bpy.types.Panel):
    bl_label = "Appearance"
    bl_parent_id = "SPHEAR_PT_head"

    def draw(self, context):
        layout = self.layout
        pg = controller.active_head(context).sphear
        if not model_adapter.appearance_installed():
            _not_installed(layout, "Appearance")
            layout.label(text="Plain materials:")
        layout.prop(pg, "skin_tone")
        layout.prop(pg, "iris_color")


class SPHEAR_PT_export(_HeadPanel, bpy.types.Panel):
    bl_label = "Export"
    bl_parent_id = "SPHEAR_PT_head"

    def draw(self, context):
        col = self.layout.column(align=True)
        col.operator("sphear.export_usd", icon="EXPORT")
        col.operator("sphear.export_gltf", icon="EXPORT")
        row = col.row()
        row.enabled = model_adapter.hair_installed()
        row.operator("sphear.export_alembic", icon="EXPORT")
        if not model_adapter.hair_installed():
            col.label(text=NOT_INSTALLED.format("Hair") + ": no Alembic hair", icon="INFO")

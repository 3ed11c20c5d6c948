"""Property groups: a head's codes, pose controls and plain look, stored on its mesh object.

Everything that defines a head lives here, so a saved .blend reopens editable. Updates call
into :mod:`.controller`, which sanitises values (NaN is reset, Blender clamps the range)
and re-evaluates the mesh through the bridge.
"""

from __future__ import annotations

import math

import bpy
from bpy.props import (
    BoolProperty,
    CollectionProperty,
    FloatProperty,
    FloatVectorProperty,
    IntProperty,
    PointerProperty,
    StringProperty,
)
from bpy.types import PropertyGroup

from . import controller

CODE_LIMIT = 5.0  # |beta| beyond 5 sigma is out of distribution (issue 4): the hard range
DEG = math.pi / 180.0


def _on_pose(self, context):
    controller.on_pose_changed(controller.head_of(self.id_data))


def _on_codes(self, context):
    controller.on_codes_changed(controller.head_of(self.id_data))


def _on_look(self, context):
    controller.on_look_changed(controller.head_of(self.id_data))


def _angle(name: str, limit_deg: float, description: str):
    return FloatProperty(name=name, description=description, subtype="ANGLE", default=0.0,
                         min=-limit_deg * DEG, max=limit_deg * DEG, update=_on_pose)


def _factor(name: str, lo: float, description: str):
    return FloatProperty(name=name, description=description, subtype="FACTOR", default=0.0, min=lo, max=1.0,
                         update=_on_pose)


def _is_empty(self, obj) -> bool:
    return obj.type == "EMPTY"


class SPHEAR_PG_shape_value(PropertyGroup):
    value: FloatProperty(name="Value", default=0.0, min=-CODE_LIMIT, max=CODE_LIMIT, soft_min=-3.0,
                         soft_max=3.0, update=_on_codes)


class SPHEAR_PG_expression_value(PropertyGroup):
    value: FloatProperty(name="Value", default=0.0, min=-CODE_LIMIT, max=CODE_LIMIT, soft_min=-3.0,
                         soft_max=3.0, update=_on_codes)


class SPHEAR_PG_attribute(PropertyGroup):
    """A semantic shape direction of the geometry model (``name``: age, gender, weight, ...)."""

    value: FloatProperty(name="Value", default=0.0, min=-CODE_LIMIT, max=CODE_LIMIT, soft_min=-3.0,
                         soft_max=3.0, update=_on_codes)


class SPHEAR_PG_preset(PropertyGroup):
    """An ARKit-named expression preset (``name``) and its weight in the mix."""

    weight: FloatProperty(name="Weight", default=0.0, min=0.0, max=1.0, subtype="FACTOR", update=_on_codes)


class SPHEAR_PG_head(PropertyGroup):
    is_head: BoolProperty(name="SPHEAR head", default=False, options={"HIDDEN"})
    seed: IntProperty(name="Seed", default=0, min=0, description="Seed the head was sampled with")
    randomize_step: IntProperty(name="Randomize step", default=0, min=0, options={"HIDDEN"})
    template_hash: StringProperty(name="Template", options={"HIDDEN"})
    model_path: StringProperty(name="Geometry model", subtype="FILE_PATH",
                               description="Geometry model file ('' = the embedded default)")
    armature: PointerProperty(name="Armature", type=bpy.types.Object)
    last_error: StringProperty(name="Last error", description="Last problem met while updating the head")

    shape: CollectionProperty(type=SPHEAR_PG_shape_value)
    expression: CollectionProperty(type=SPHEAR_PG_expression_value)
    attributes: CollectionProperty(type=SPHEAR_PG_attribute)
    presets: CollectionProperty(type=SPHEAR_PG_preset)
    presets_index: IntProperty(name="Preset", default=0, min=0)
    shape_sliders: IntProperty(name="Shown", default=10, min=1, max=64, description="Latent sliders shown")

    neck_pitch: _angle("Neck pitch", 40, "Neck pitch, + looks up")
    neck_yaw: _angle("Neck yaw", 60, "Neck yaw, + turns to the head's left")
    neck_roll: _angle("Neck roll", 30, "Neck roll, + tilts toward the left shoulder")
    head_pitch: _angle("Head pitch", 40, "Head pitch, + looks up")
    head_yaw: _angle("Head yaw", 60, "Head yaw, + turns to the head's left")
    head_roll: _angle("Head roll", 30, "Head roll, + tilts toward the left shoulder")
    jaw_open: _factor("Jaw open", 0.0, "Opens the jaw (1 = 20 degrees)")
    jaw_side: _factor("Jaw side", -1.0, "Shifts the chin to the head's left (+) or right (-)")
    gaze_yaw: _angle("Gaze yaw", 35, "Eye yaw, + looks to the head's left")
    gaze_pitch: _angle("Gaze pitch", 25, "Eye pitch, + looks up")
    lid_upper: _factor("Upper lids", 0.0, "Closes the upper lids")
    lid_lower: _factor("Lower lids", 0.0, "Raises the lower lids")
    tongue_curl: _factor("Tongue curl", -1.0, "Curls the tongue tip up (+) or down (-)")
    tongue_side: _factor("Tongue side", -1.0, "Points the tongue to the head's left (+) or right (-)")
    gaze_follow: BoolProperty(name="Follow target", default=False, update=_on_pose,
                              description="Eyes track the gaze target object")
    gaze_target: PointerProperty(name="Gaze target", type=bpy.types.Object, poll=_is_empty, update=_on_pose)

    skin_tone: FloatVectorProperty(name="Skin tone", subtype="COLOR_GAMMA", size=3, min=0.0, max=1.0,
                                   default=(0.80, 0.60, 0.50), update=_on_look)
    iris_color: FloatVectorProperty(name="Iris colour", subtype="COLOR_GAMMA", size=3, min=0.0, max=1.0,
                                    default=(0.30, 0.20, 0.12), update=_on_look)


class SPHEAR_PG_scene(PropertyGroup):
    new_seed: IntProperty(name="Seed", default=0, min=0, description="Seed for the next New Head")
    model_path: StringProperty(name="Geometry model", subtype="FILE_PATH",
                               description="Geometry model file for new heads ('' = the embedded default)")

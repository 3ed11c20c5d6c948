"""What operators and property updates do to a head: read its properties, ask the core, write through the bridge.

No bpy data arrays here (that is ``bridge/``) and no UI (that is ``panels``/``operators``).
Property-update callbacks must never raise into Blender, so they go through
:func:`guarded`, which turns a SPHEAR error into ``head.sphear.last_error`` plus a log line;
operators call the same functions directly and report errors with ``self.report``.
"""

from __future__ import annotations

import logging
from contextlib import contextmanager

import numpy as np

from sphear_core.errors import InputError, SphearError

from . import material_layout, model_adapter, posing, skeleton
from .bridge import codes as code_io
from .bridge import export as exporters
from .bridge import head as head_io
from .bridge import materials, rig, shapekeys

log = logging.getLogger(__name__)

HEAD_NAME = "SPHEAR_Head"
EYE_BONES = ("eye_left", "eye_right")
GAZE_TARGET_NAME = "SPHEAR_gaze_target"
GAZE_TARGET_DISTANCE = 0.6  # m in front of the eyes
WIRED_COMPONENTS = ("SHAPE", "EXPRESSION")  # components the add-on can drive once their model exists
LOOK_PROPS = ("skin_tone", "iris_color")

_suppress = 0  # >0 while we write properties ourselves: their update callbacks must not re-enter


@contextmanager
def suppressed():
    """Write properties without triggering the update callbacks."""
    global _suppress
    _suppress += 1
    try:
        yield
    finally:
        _suppress -= 1


def updates_suppressed() -> bool:
    return _suppress > 0


# ---------------------------------------------------------------------------- finding heads
def head_of(obj):
    """The head mesh object for ``obj`` (the mesh itself, its armature, or a child of either)."""
    seen = 0
    while obj is not None and seen < 4:
        if obj.type == "MESH" and obj.sphear.is_head:
            return obj
        if obj.type == "ARMATURE":
            for child in obj.children:
                if child.type == "MESH" and child.sphear.is_head:
                    return child
        obj = obj.parent
        seen += 1
    return None


def active_head(context):
    return head_of(getattr(context, "active_object", None))


def source_for(head) -> model_adapter.HeadSource:
    return model_adapter.get_source(head.sphear.model_path)


def head_objects(head) -> list:
    """Everything that makes up the head, armature first (the export set)."""
    objs = [head.sphear.armature] if head.sphear.armature is not None else []
    return objs + [head]


# ---------------------------------------------------------------------------- sanitising
def _default(pg, name: str):
    prop = pg.bl_rna.properties[name]
    return tuple(prop.default_array) if getattr(prop, "is_array", False) else prop.default


def sanitize(head) -> list[str]:
    """Reset every non-finite control of ``head`` to its default; return what was reset.

    Blender clamps out-of-range values itself (hard min/max) but lets NaN through, so NaN
    set from Python would otherwise reach the mesh.
    """
    pg = head.sphear
    fixed = []
    with suppressed():
        for name in posing.PoseControls.names() + LOOK_PROPS:
            value = getattr(pg, name)
            vals = np.asarray(tuple(value) if hasattr(value, "__len__") else (value,), np.float64)
            if not np.all(np.isfinite(vals)):
                setattr(pg, name, _default(pg, name))
                fixed.append(name)
        for coll_name, attr in (("shape", "value"), ("expression", "value"), ("attributes", "value"),
                                ("presets", "weight")):
            coll = getattr(pg, coll_name)
            vals = code_io.read_values(coll, attr)
            bad = ~np.isfinite(vals)
            if bad.any():
                vals[bad] = 0.0
                code_io.write_values(coll, vals, attr)
                fixed.append(f"{coll_name}[{', '.join(map(str, np.nonzero(bad)[0].tolist()))}]")
    if fixed:
        pg.last_error = f"non-finite values reset to defaults: {', '.join(fixed)}"
        log.warning("%s: %s", head.name, pg.last_error)
    return fixed


def guarded(head, fn) -> bool:
    """Run ``fn(head)`` from a property update: sanitize first, keep errors off the mesh."""
    if updates_suppressed() or head is None or not head.sphear.is_head:
        return False
    fixed = sanitize(head)
    try:
        fn(head)
    except SphearError as exc:
        head.sphear.last_error = str(exc)
        log.warning("%s: %s", head.name, exc)
        return False
    if not fixed:
        head.sphear.last_error = ""
    return True


# ---------------------------------------------------------------------------- reading controls
def pose_controls(head) -> posing.PoseControls:
    pg = head.sphear
    return posing.PoseControls(**{n: float(getattr(pg, n)) for n in posing.PoseControls.names()})


def look_of(head) -> materials.Look:
    pg = head.sphear
    return materials.Look(skin_tone=tuple(pg.skin_tone), iris_color=tuple(pg.iris_color))


def effective_codes(head, source) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(shape (S,), expression (E,), preset pose (J, 3) or None): latents plus attribute and preset contributions."""
    pg = head.sphear
    shape = source.shape_with_attributes(code_io.read_values(pg.shape), code_io.read_named(pg.attributes, "value"))
    presets = code_io.read_named(pg.presets)
    expression = code_io.read_values(pg.expression)
    pose = None
    if source.has_geometry and any(presets.values()):
        expression = expression + source.expression_from_presets(presets)
        pose = source.preset_pose(presets)
    return shape, expression, pose


# ---------------------------------------------------------------------------- applying
def apply_rest(head) -> None:
    """Re-evaluate the rest mesh (and rest joints) from the head's codes."""
    source = source_for(head)
    shape, expression, preset_pose = effective_codes(head, source)
    rest = source.rest(shape, expression, preset_pose)
    head_io.set_rest_vertices(head, rest.vertices)
    arm = head.sphear.armature
    if arm is not None and source.has_geometry:
        tpl = source.template
        if np.abs(rig.rest_heads(arm, tpl.joint_names) - rest.joints).max() > 1e-6:
            tails = skeleton.bone_tails(tpl.joint_names, rest.joints, tpl.joint_parents, _eye_radius(tpl))
            rig.set_rest_joints(arm, tpl.joint_names, rest.joints, tails,
                                skeleton.roll_references(rest.joints, tails))
            apply_pose(head)


def apply_pose(head) -> None:
    """Pose the armature from the Pose controls (and the gaze target when following one)."""
    arm = head.sphear.armature
    if arm is None:
        raise InputError(f"head {head.name!r} has lost its armature")
    tpl = source_for(head).template
    rot = posing.pose_rotations(pose_controls(head), tpl.joint_names)
    rig.set_pose_rotations(arm, tpl.joint_names, rot)
    apply_gaze(head)


def apply_gaze(head) -> None:
    pg = head.sphear
    rig.set_gaze_target(pg.armature, EYE_BONES, pg.gaze_target, pg.gaze_follow and pg.gaze_target is not None)


def apply_look(head) -> None:
    materials.apply_look(head, look_of(head))


def on_pose_changed(head) -> None:
    guarded(head, apply_pose)


def on_codes_changed(head) -> None:
    guarded(head, apply_rest)


def on_look_changed(head) -> None:
    guarded(head, apply_look)


# ---------------------------------------------------------------------------- building
def _eye_radius(template) -> float:
    return float(template.meta.get("eye_radius_m", skeleton.FORWARD_LENGTH))


def _write_code_slots(head, source, codes: model_adapter.Codes | None) -> None:
    pg = head.sphear
    code_io.write_values(pg.shape, codes.shape if codes is not None else np.zeros(source.shape_dim))
    code_io.write_values(pg.expression, codes.expression if codes is not None else np.zeros(source.expression_dim))
    code_io.write_named(pg.presets, source.preset_names)
    code_io.write_named(pg.attributes, source.attribute_names, attr="value")


def build_head(context, seed: int, model_path: str = ""):
    """Build a complete head (mesh, rig, materials, codes) and make it active. Returns the mesh object."""
    import bpy

    if seed < 0:
        raise InputError(f"seed must be >= 0, got {seed}")
    source = model_adapter.get_source(model_path)
    tpl = source.template
    codes = source.sample(np.random.default_rng(seed))
    rest = source.rest(codes.shape, codes.expression)
    collection = getattr(context, "collection", None) or context.scene.collection
    head = head_io.create_head_mesh(HEAD_NAME, tpl, rest.vertices, collection)
    tails = skeleton.bone_tails(tpl.joint_names, rest.joints, tpl.joint_parents, _eye_radius(tpl))
    arm = rig.create_armature(f"{head.name}_rig", tpl.joint_names, tpl.joint_parents, rest.joints, tails,
                              skeleton.roll_references(rest.joints, tails), collection)
    rig.add_vertex_groups(head, tpl.joint_names, tpl.weights)
    rig.bind(head, arm)
    pg = head.sphear
    with suppressed():
        pg.is_head = True
        pg.seed = seed
        pg.template_hash = tpl.hash
        pg.model_path = model_path
        pg.armature = arm
        _write_code_slots(head, source, codes)
    materials.create_head_materials(head, head.name, look_of(head))
    apply_pose(head)
    view_layer = context.view_layer
    for o in view_layer.objects:
        o.select_set(False)
    head.select_set(True)
    view_layer.objects.active = head
    bpy.context.view_layer.update()
    return head


def check_template(head) -> None:
    """Refuse to edit a head saved with another template than the one installed."""
    tpl = source_for(head).template
    if head.sphear.template_hash and head.sphear.template_hash != tpl.hash:
        from sphear_core.errors import TemplateMismatchError

        raise TemplateMismatchError(
            f"{head.name}: built on template {head.sphear.template_hash[:12]}..., but the installed template is "
            f"{tpl.hash[:12]}...; rebuild the head with New Head")


# ---------------------------------------------------------------------------- editing
def randomize(head, component: str) -> tuple[list[str], list[str]]:
    """Redraw ``component`` (SHAPE, EXPRESSION, APPEARANCE, HAIR or ALL) from the prior.

    Returns (randomized, not installed). Draw k of a head uses the generator seeded with
    ``(seed, k)``, so a head's history is reproducible.
    """
    wanted = model_adapter.COMPONENTS if component == "ALL" else (component,)
    done, missing = [], []
    pg = head.sphear
    source = source_for(head)
    rng = np.random.default_rng([int(pg.seed), int(pg.randomize_step)])
    for comp in wanted:
        # shape and expression need this head's geometry model; the rest need their model and wiring
        available = source.has_geometry if comp in WIRED_COMPONENTS else False
        if not available:
            missing.append(comp)
            continue
        codes = source.sample(rng)
        with suppressed():
            if comp == "SHAPE":
                code_io.write_values(pg.shape, codes.shape)
            else:
                code_io.write_values(pg.expression, codes.expression)
                code_io.write_values(pg.presets, np.zeros(len(pg.presets)), "weight")
        done.append(comp)
    if done:
        pg.randomize_step += 1
        apply_rest(head)
    return done, missing


def neutral_expression(head) -> None:
    pg = head.sphear
    with suppressed():
        code_io.write_values(pg.expression, np.zeros(len(pg.expression)))
        code_io.write_values(pg.presets, np.zeros(len(pg.presets)), "weight")
    apply_rest(head)


def reset_pose(head) -> None:
    pg = head.sphear
    with suppressed():
        for name in posing.PoseControls.names():
            setattr(pg, name, _default(pg, name))
    apply_pose(head)


def add_gaze_target(context, head):
    """An empty in front of the eyes that the eyes follow; move it to steer the gaze."""
    import bpy

    tpl = source_for(head).template
    names = list(tpl.joint_names)
    eyes = np.mean([tpl.joint_positions[names.index(n)] for n in EYE_BONES], axis=0)
    target_sphear = eyes + np.array([0.0, 0.0, GAZE_TARGET_DISTANCE], np.float32)
    from .bridge.arrays import to_blender_axes

    empty = bpy.data.objects.new(f"{head.name}_{GAZE_TARGET_NAME}", None)
    empty.empty_display_type = "SPHERE"
    empty.empty_display_size = 0.02
    arm = head.sphear.armature
    empty.location = (arm.matrix_world @ _vector(to_blender_axes(target_sphear))) if arm else to_blender_axes(target_sphear)
    (getattr(context, "collection", None) or context.scene.collection).objects.link(empty)
    with suppressed():
        head.sphear.gaze_target = empty
        head.sphear.gaze_follow = True
    apply_gaze(head)
    return empty


def _vector(v):
    from mathutils import Vector

    return Vector(tuple(float(x) for x in v))


# ---------------------------------------------------------------------------- shape keys
def bake_expressions(head) -> list[str]:
    """Bake every ARKit preset of the geometry model to a shape key (needs G)."""
    source = source_for(head)
    if not source.has_geometry:
        raise SphearError("geometry model not installed: there are no expression presets to bake")
    if not source.preset_names:
        raise SphearError(f"the geometry model {source.path or '(default)'} has no expression presets to bake")
    shape, _, _ = effective_codes(head, source)
    names = list(source.preset_names)
    return bake_shape_keys(head, names, source.preset_offsets(shape, names))


def bake_shape_keys(head, names, offsets) -> list[str]:
    """Shape keys ``names`` from ``offsets (K, V, 3)`` relative to the current rest mesh."""
    return shapekeys.bake_offsets(head, names, offsets)


# ---------------------------------------------------------------------------- loading / export
def load_model(head, path: str) -> None:
    """Switch ``head`` to the geometry model file ``path`` (checked against the template first)."""
    source = model_adapter.get_source(path)  # raises ModelFileError / TemplateMismatchError
    pg = head.sphear
    with suppressed():
        pg.model_path = path
        _write_code_slots(head, source, None)
    apply_rest(head)


def export(head, kind: str, path: str) -> str:
    """Write the head as ``kind`` ('USD', 'GLB' or 'ABC') to ``path``."""
    if kind == "USD":
        return exporters.export_usd(head_objects(head), path)
    if kind == "GLB":
        return exporters.export_gltf(head_objects(head), path)
    if kind == "ABC":
        hair = [c for c in head.children if c.type == "CURVES"]
        if not hair:
            raise SphearError("hair model not installed: the head has no hair curves to export as Alembic")
        return exporters.export_alembic(hair, path)
    raise InputError(f"unknown export kind {kind!r}")


def slot_names() -> tuple[str, ...]:
    return material_layout.SLOT_NAMES


def has_geometry(head) -> bool:
    """Whether ``head`` was built with a geometry model (it then has latent codes)."""
    return len(head.sphear.shape) > 0

"""The head's armature: 15 bones at the template joints, skin weights, the deform, posing and gaze.

Posing must match :func:`sphear_core.geometry.lbs.lbs`. Our rotations are axis-angle in
world-aligned joint frames (SPHEAR axes); Blender's pose rotation is in the bone's rest
frame ``B`` (the 3x3 of ``bone.matrix_local``, armature space). Blender composes the deform
of bone j as ``P_parent @ (L_j @ basis_j @ L_j^-1)`` with ``L_j`` the rest matrix, which is a
rotation about the bone head by ``B basis B^T``; LBS composes ``T_parent @ (rotation about
c_j by R_j)``. With bone heads at the joints, the two agree when
``B basis B^T = C R C^T`` (``C`` the SPHEAR -> Blender axis change), i.e. the local
axis-angle is ``B^T C r``. So bones may point any sensible way; nothing assumes they are
aligned with the world axes.
"""

from __future__ import annotations

from contextlib import contextmanager

import numpy as np

from sphear_core.errors import ShapeError

from . import arrays

GAZE_CONSTRAINT = "SPHEAR gaze"
MODIFIER = "SPHEAR armature"


@contextmanager
def _edit_mode(arm_obj):
    """Enter edit mode on ``arm_obj`` (edit bones exist only there) and restore the previous state."""
    import bpy

    view_layer = bpy.context.view_layer
    previous = view_layer.objects.active
    previous_mode = previous.mode if previous is not None else "OBJECT"
    if previous is not None and previous_mode != "OBJECT":
        bpy.ops.object.mode_set(mode="OBJECT")
    view_layer.objects.active = arm_obj
    bpy.ops.object.mode_set(mode="EDIT")
    try:
        yield arm_obj.data
    finally:
        bpy.ops.object.mode_set(mode="OBJECT")
        view_layer.objects.active = previous
        if previous is not None and previous_mode != "OBJECT":  # e.g. an artist posing in Pose mode
            bpy.ops.object.mode_set(mode=previous_mode)


def create_armature(name: str, joint_names, joint_parents, heads, tails, roll_refs, collection):
    """An armature object (linked to ``collection``) with one deform bone per joint.

    heads, tails, roll_refs: (J, 3) SPHEAR axes; bone j's head is joint j exactly.
    """
    import bpy

    names = list(joint_names)
    _check_joints(names, heads, tails, roll_refs)
    arm = bpy.data.armatures.new(name)
    arm.display_type = "STICK"
    arm_obj = bpy.data.objects.new(name, arm)
    arm_obj.show_in_front = True
    collection.objects.link(arm_obj)
    with _edit_mode(arm_obj) as data:
        bones = []
        for j, n in enumerate(names):
            eb = data.edit_bones.new(n)
            bones.append(eb)
            eb.use_connect = False
            if joint_parents[j] >= 0:
                eb.parent = bones[int(joint_parents[j])]
        _place_edit_bones(data, names, heads, tails, roll_refs)
    for pb in arm_obj.pose.bones:
        pb.rotation_mode = "QUATERNION"
    return arm_obj


def set_rest_joints(arm_obj, joint_names, heads, tails, roll_refs) -> None:
    """Move the rest joints (a shape-dependent joint regressor moves them with the identity)."""
    names = list(joint_names)
    _check_joints(names, heads, tails, roll_refs)
    with _edit_mode(arm_obj) as data:
        _place_edit_bones(data, names, heads, tails, roll_refs)


def _check_joints(names, *arrs) -> None:
    for a in arrs:
        a = np.asarray(a)
        if a.shape != (len(names), 3):
            raise ShapeError(f"joint arrays must have shape ({len(names)}, 3), got {a.shape}")
        arrays.check_finite(a, "joint positions")


def _place_edit_bones(data, names, heads, tails, roll_refs) -> None:
    h, t, r = (arrays.to_blender_axes(np.asarray(a, np.float32)) for a in (heads, tails, roll_refs))
    for j, n in enumerate(names):
        eb = data.edit_bones[n]
        eb.head = h[j].tolist()
        eb.tail = t[j].tolist()
        eb.align_roll(r[j].tolist())


def rest_rotations(arm_obj, joint_names) -> np.ndarray:
    """(J, 3, 3) rest rotation of each bone in armature space, in ``joint_names`` order."""
    bones = arm_obj.data.bones
    flat = np.empty(len(bones) * 16, np.float32)
    bones.foreach_get("matrix_local", flat)
    # bpy flattens matrices column by column
    mats = flat.reshape(-1, 4, 4).transpose(0, 2, 1)
    order = [bones.find(n) for n in joint_names]
    if min(order) < 0:
        raise ShapeError(f"armature {arm_obj.name!r} lacks bones {[n for n, i in zip(joint_names, order, strict=True) if i < 0]}")
    return mats[order, :3, :3].astype(np.float64)


def rest_heads(arm_obj, joint_names) -> np.ndarray:
    """(J, 3) rest bone heads (= joint positions) in SPHEAR axes, in ``joint_names`` order."""
    bones = arm_obj.data.bones
    flat = np.empty(len(bones) * 3, np.float32)
    bones.foreach_get("head_local", flat)
    order = [bones.find(n) for n in joint_names]
    return arrays.from_blender_axes(flat.reshape(-1, 3)[order])


def _axis_angle_to_quaternion(aa: np.ndarray) -> np.ndarray:
    """(J, 3) -> (J, 4) unit quaternions (w, x, y, z), accurate at zero angle."""
    theta = np.linalg.norm(aa, axis=1, keepdims=True)
    half = 0.5 * theta
    small = theta < 1e-8
    k = np.where(small, 0.5 - theta**2 / 48.0, np.sin(half) / np.where(small, 1.0, theta))
    return np.concatenate([np.cos(half), aa * k], axis=1)


def set_pose_rotations(arm_obj, joint_names, rotations: np.ndarray) -> None:
    """Pose the bones with LBS rotations (J, 3) axis-angle in world-aligned SPHEAR joint frames."""
    names = list(joint_names)
    rot = np.asarray(rotations, np.float64)
    if rot.shape != (len(names), 3):
        raise ShapeError(f"rotations must have shape ({len(names)}, 3), got {rot.shape}")
    arrays.check_finite(rot, "rotations")
    B = rest_rotations(arm_obj, names)
    C = arrays.TO_BLENDER.astype(np.float64)
    local = np.einsum("jba,bc,jc->ja", B, C, rot)  # B^T C r
    quat = _axis_angle_to_quaternion(local)
    pose = arm_obj.pose.bones
    order = [names.index(pb.name) for pb in pose]
    pose.foreach_set("rotation_quaternion", quat[order].astype(np.float32).ravel())
    arm_obj.update_tag(refresh={"OBJECT", "DATA"})


def get_pose_quaternions(arm_obj, joint_names) -> np.ndarray:
    """(J, 4) pose-bone quaternions (w, x, y, z) in ``joint_names`` order."""
    pose = arm_obj.pose.bones
    flat = np.empty(len(pose) * 4, np.float32)
    pose.foreach_get("rotation_quaternion", flat)
    by_name = {pb.name: i for i, pb in enumerate(pose)}
    return flat.reshape(-1, 4)[[by_name[n] for n in joint_names]]


def add_vertex_groups(obj, joint_names, weights: np.ndarray) -> None:
    """One vertex group per joint holding the non-zero skinning weights (V, J)."""
    w = np.asarray(weights, np.float32)
    if w.shape != (len(obj.data.vertices), len(joint_names)):
        raise ShapeError(f"weights must have shape ({len(obj.data.vertices)}, {len(joint_names)}), got {w.shape}")
    arrays.check_finite(w, "weights")
    for j, name in enumerate(joint_names):
        vg = obj.vertex_groups.get(name) or obj.vertex_groups.new(name=name)
        idx = np.nonzero(w[:, j] > 0)[0]
        vals = w[idx, j]
        uniq, inv = np.unique(vals, return_inverse=True)
        if len(uniq) * 4 < len(vals):  # rigid parts: few distinct values, one call per value
            for k, val in enumerate(uniq.tolist()):
                vg.add(idx[inv == k].tolist(), val, "REPLACE")
        else:  # vertex groups have no bulk setter; a call per vertex is ~2 us
            for i, val in zip(idx.tolist(), vals.tolist(), strict=True):
                vg.add([i], val, "REPLACE")


def get_vertex_weights(obj, joint_names) -> np.ndarray:
    """(V, J) weights read back from the vertex groups (for checks)."""
    n_v = len(obj.data.vertices)
    out = np.zeros((n_v, len(joint_names)), np.float32)
    col = {obj.vertex_groups[n].index: j for j, n in enumerate(joint_names) if n in obj.vertex_groups}
    for v in obj.data.vertices:
        for g in v.groups:
            j = col.get(g.group)
            if j is not None:
                out[v.index, j] = g.weight
    return out


def bind(obj, arm_obj) -> None:
    """Parent ``obj`` to ``arm_obj`` and deform it with an Armature modifier (vertex groups, linear)."""
    obj.parent = arm_obj
    obj.matrix_parent_inverse.identity()
    mod = obj.modifiers.get(MODIFIER) or obj.modifiers.new(MODIFIER, "ARMATURE")
    mod.object = arm_obj
    mod.use_vertex_groups = True
    mod.use_bone_envelopes = False
    mod.use_deform_preserve_volume = False  # LBS, like sphear_core.geometry.lbs


def set_gaze_target(arm_obj, eye_bones, target, follow: bool) -> None:
    """Eyes track ``target`` (an object) with a Damped Track on their Y (gaze) axis; None removes it."""
    for name in eye_bones:
        pb = arm_obj.pose.bones[name]
        con = pb.constraints.get(GAZE_CONSTRAINT)
        if target is None:
            if con is not None:
                pb.constraints.remove(con)
            continue
        if con is None:
            con = pb.constraints.new("DAMPED_TRACK")
            con.name = GAZE_CONSTRAINT
        con.target = target
        con.track_axis = "TRACK_Y"
        con.mute = not follow
    arm_obj.update_tag(refresh={"OBJECT", "DATA"})

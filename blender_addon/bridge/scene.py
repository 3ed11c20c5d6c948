"""Scene furniture for rendering heads: the camera from an OpenCV camera, the world (an HDRI),
extra area lights, exposure, and plain material colours of a head's slots.

Everything comes in SPHEAR axes (+Y up, face toward +Z) and OpenCV camera conventions and is
converted here (``arrays.TO_BLENDER`` for points; Blender cameras look down their local -Z with
+Y up, OpenCV cameras down +Z with +Y down). Objects are created once and updated in place, so
a generator can re-pose and re-light a scene per sample without rebuilding it.
"""

from __future__ import annotations

import math

import numpy as np

from sphear_core.errors import InputError

from . import arrays

SENSOR_MM = 36.0
WORLD_NAME = "SPHEAR_world"
LIGHT_PREFIX = "SPHEAR_light_"
_C = arrays.TO_BLENDER.astype(np.float64)


# ---------------------------------------------------------------------------- camera
def blender_camera_params(K, R, t, width: int, height: int, sensor_mm: float = SENSOR_MM) -> dict:
    """Blender camera settings equivalent to the OpenCV camera ``K, R, t`` (world = SPHEAR axes).

    Returns ``{"matrix_world": (4, 4) Blender world matrix, "lens", "sensor_width", "sensor_height",
    "sensor_fit", "shift_x", "shift_y"}``. Needs square pixels (``K[0, 0] == K[1, 1]``, no skew).
    Blender renders pixel ``i`` over ``[i, i + 1)`` like the OpenCV convention used here, so
    ``u = K[0, 0] x / z + K[0, 2]`` lands on the same spot in both.
    """
    K = np.asarray(K, np.float64)
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64)
    if abs(K[0, 0] - K[1, 1]) > 1e-9 * K[0, 0] or abs(K[0, 1]) > 1e-12:
        raise InputError(f"Blender cameras need square pixels and no skew; got fx={K[0, 0]}, fy={K[1, 1]}, skew={K[0, 1]}")
    big = max(width, height)
    fit = "HORIZONTAL" if width >= height else "VERTICAL"
    lens = K[0, 0] * sensor_mm / big
    centre = -R.T @ t
    M = np.eye(4)
    # Blender camera axes in SPHEAR world: x = right, y = up = -down, z = backward = -forward
    M[:3, 0] = _C @ R[0]
    M[:3, 1] = _C @ -R[1]
    M[:3, 2] = _C @ -R[2]
    M[:3, 3] = _C @ centre
    return {"matrix_world": M, "lens": float(lens), "sensor_width": float(sensor_mm), "sensor_height": float(sensor_mm),
            "sensor_fit": fit, "shift_x": float((width / 2.0 - K[0, 2]) / big),
            "shift_y": float((K[1, 2] - height / 2.0) / big)}


def create_camera(name: str, collection):
    import bpy

    data = bpy.data.cameras.new(name)
    obj = bpy.data.objects.new(name, data)
    collection.objects.link(obj)
    return obj


def set_camera(cam_obj, K, R, t, width: int, height: int, *, clip=(0.01, 100.0), content=None) -> dict:
    """Point the Blender camera object ``cam_obj`` like the OpenCV camera; returns what was set.

    ``content``: (4, 4) Blender matrix of the scene content (:func:`content_matrix`); the camera
    moves with it, so its view of the head is the OpenCV camera's.
    """
    from mathutils import Matrix

    p = blender_camera_params(K, R, t, width, height)
    if content is not None:
        p = dict(p, matrix_world=np.asarray(content, np.float64) @ p["matrix_world"])
    cam = cam_obj.data
    cam.type = "PERSP"
    cam.lens_unit = "MILLIMETERS"
    cam.sensor_fit = p["sensor_fit"]
    cam.sensor_width = p["sensor_width"]
    cam.sensor_height = p["sensor_height"]
    cam.lens = p["lens"]
    cam.shift_x = p["shift_x"]
    cam.shift_y = p["shift_y"]
    cam.clip_start, cam.clip_end = clip
    cam_obj.matrix_world = Matrix(p["matrix_world"].tolist())
    return p


# ---------------------------------------------------------------------------- world
def setup_world(scene, name: str = WORLD_NAME):
    """A world lit by one environment image: Texture Coordinate -> Environment Texture -> Background.

    Nothing in it changes per sample except the image itself (see :func:`set_world_image`):
    Cycles re-evaluates the whole world (about 1-2 s on a CPU, whatever the map resolution) and
    EEVEE re-bakes its world probe after any change to the world's node values. HDRI rotation
    and strength are therefore applied elsewhere: rotation as a rotation of the scene content
    (:func:`content_matrix`), strength as film exposure (:func:`set_exposure`).
    """
    import bpy

    world = bpy.data.worlds.get(name) or bpy.data.worlds.new(name)
    if world.node_tree is None:  # Blender < 5 creates worlds without nodes
        world.use_nodes = True
    nt = world.node_tree
    nt.nodes.clear()
    coord = nt.nodes.new("ShaderNodeTexCoord")
    env = nt.nodes.new("ShaderNodeTexEnvironment")
    env.name = "sphear_env"
    bg = nt.nodes.new("ShaderNodeBackground")
    bg.name = "sphear_hdri"
    bg.inputs["Strength"].default_value = 1.0
    out = nt.nodes.new("ShaderNodeOutputWorld")
    nt.links.new(coord.outputs["Generated"], env.inputs["Vector"])
    nt.links.new(env.outputs["Color"], bg.inputs["Color"])
    nt.links.new(bg.outputs["Background"], out.inputs["Surface"])
    scene.world = world
    return world


def load_image(path: str):
    """The image datablock for ``path`` (loaded once; later calls reuse it)."""
    import bpy

    return bpy.data.images.load(str(path), check_existing=True)


def set_world_image(world, image) -> bool:
    """Light the world with ``image``; returns whether it changed (only then does the engine redo the world)."""
    node = world.node_tree.nodes["sphear_env"]
    if node.image == image:
        return False
    node.image = image
    return True


def content_matrix(rotation_deg: float) -> np.ndarray:
    """(4, 4) Blender world matrix of the scene content for an HDRI turned by ``rotation_deg``.

    Turning the environment by R about the vertical (a Mapping node's rotation: radiance
    ``L'(d) = L(R d)``) lights the content exactly as turning the content (head, camera and
    lights together) by R in a fixed environment, so the labels, which live in the content's
    own frame, do not change.
    """
    a = math.radians(float(rotation_deg))
    c, s = math.cos(a), math.sin(a)
    M = np.eye(4)
    M[:2, :2] = [[c, -s], [s, c]]  # about Blender +Z, the vertical
    return M


def set_exposure(scene, strength: float) -> None:
    """Scale all light by ``strength`` (> 0) through the film exposure (EV = log2 strength).

    Light transport is linear, so this equals an HDRI strength of ``strength`` with the other
    lights' powers divided by it (see :func:`set_area_lights`' ``power_scale``).
    """
    if not strength > 0:
        raise InputError(f"exposure strength must be > 0, got {strength}")
    scene.view_settings.exposure = float(math.log2(strength))


# ---------------------------------------------------------------------------- lights
def _look_matrix(position_b: np.ndarray, target_b: np.ndarray) -> np.ndarray:
    """4x4 Blender matrix at ``position_b`` whose local -Z points at ``target_b``."""
    z = position_b - target_b
    z /= np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.99 else np.array([0.0, 1.0, 0.0])
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    M = np.eye(4)
    M[:3, 0], M[:3, 1], M[:3, 2], M[:3, 3] = x, y, z, position_b
    return M


def set_area_lights(scene, lights, collection=None, *, content=None, power_scale: float = 1.0) -> list:
    """Show exactly ``lights``: dicts with position / target (SPHEAR axes, m), power (W), size (m), color (linear RGB).

    ``content``: (4, 4) Blender matrix the positions are carried by (:func:`content_matrix`);
    ``power_scale`` multiplies every power. Light objects named ``SPHEAR_light_k`` are created
    on first need and reused; the unused ones are hidden from the render.
    """
    import bpy
    from mathutils import Matrix

    collection = collection or scene.collection
    objs = sorted((o for o in bpy.data.objects if o.name.startswith(LIGHT_PREFIX)), key=lambda o: o.name)
    while len(objs) < len(lights):
        name = f"{LIGHT_PREFIX}{len(objs)}"
        data = bpy.data.lights.new(name, "AREA")
        obj = bpy.data.objects.new(name, data)
        collection.objects.link(obj)
        objs.append(obj)
    for k, obj in enumerate(objs):
        on = k < len(lights)
        obj.hide_render = not on
        obj.hide_viewport = not on
        if not on:
            continue
        spec = lights[k]
        pos = arrays.to_blender_axes(np.asarray(spec["position"], np.float32)).astype(np.float64)
        tgt = arrays.to_blender_axes(np.asarray(spec["target"], np.float32)).astype(np.float64)
        M = _look_matrix(pos, tgt)
        if content is not None:
            M = np.asarray(content, np.float64) @ M
        obj.matrix_world = Matrix(M.tolist())
        obj.data.energy = float(spec["power"]) * float(power_scale)
        obj.data.size = float(spec["size"])
        obj.data.color = tuple(float(c) for c in spec["color"])
    return objs[:len(lights)]


# ---------------------------------------------------------------------------- materials
def set_slot_color(head_obj, slot: str, rgb_srgb, roughness: float | None = None) -> None:
    """Set the Principled base colour (sRGB in [0, 1]) and roughness of the head material ``slot``."""
    from .materials import slot_materials, srgb_to_linear

    mats = slot_materials(head_obj)
    if slot not in mats:
        raise InputError(f"head {head_obj.name!r} has no material slot {slot!r}; slots are {sorted(mats)}")
    mat = mats[slot]
    bsdf = next(n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
    lin = srgb_to_linear(rgb_srgb)
    bsdf.inputs["Base Color"].default_value = (*(float(c) for c in lin), 1.0)
    mat.diffuse_color = (*(float(c) for c in lin), 1.0)
    if roughness is not None:
        bsdf.inputs["Roughness"].default_value = float(roughness)


def _socket(sockets, identifier: str):
    """A node socket by identifier (the Mix node has several sockets named "A" / "B")."""
    return next(s for s in sockets if s.identifier == identifier)


def _skin_factor_nodes(head_obj):
    """Multiply nodes between the skin's albedo / roughness images and the BSDF (created once).

    Per-sample skin colour and roughness go through these node values rather than through the
    images' pixels: Cycles' persistent data re-syncs a changed node value but keeps a packed
    image's old pixels, so image edits between renders would be lost.
    """
    from .materials import slot_materials

    mat = slot_materials(head_obj)["skin"]
    nt = mat.node_tree
    bsdf = next(n for n in nt.nodes if n.type == "BSDF_PRINCIPLED")
    tint = nt.nodes.get("sphear_albedo_tint")
    if tint is None:
        tint = nt.nodes.new("ShaderNodeMix")
        tint.name = "sphear_albedo_tint"
        tint.data_type = "RGBA"
        tint.blend_type = "MULTIPLY"
        _socket(tint.inputs, "Factor_Float").default_value = 1.0
        link = next(lk for lk in nt.links if lk.to_socket == bsdf.inputs["Base Color"])
        nt.links.new(link.from_socket, _socket(tint.inputs, "A_Color"))
        nt.links.new(_socket(tint.outputs, "Result_Color"), bsdf.inputs["Base Color"])
        _socket(tint.inputs, "B_Color").default_value = (1.0, 1.0, 1.0, 1.0)
    rough = nt.nodes.get("sphear_roughness_factor")
    if rough is None:
        rough = nt.nodes.new("ShaderNodeMath")
        rough.name = "sphear_roughness_factor"
        rough.operation = "MULTIPLY"
        link = next(lk for lk in nt.links if lk.to_socket == bsdf.inputs["Roughness"])
        nt.links.new(link.from_socket, rough.inputs[0])
        nt.links.new(rough.outputs["Value"], bsdf.inputs["Roughness"])
        rough.inputs[1].default_value = 1.0
    return mat, tint, rough


def prepare_skin_factors(head_obj, base_rgb_srgb=(1.0, 1.0, 1.0), base_roughness: float = 1.0) -> None:
    """Fill the flat skin images once with ``base_rgb`` / ``base_roughness`` and add the factor nodes.

    After this, :func:`set_skin_factors` sets colour and roughness as multiples of those bases
    (white and 1.0 by default, i.e. the values themselves).
    """
    from . import images
    from .materials import IMG_ALBEDO, IMG_ROUGHNESS, skin_image

    mat, _, _ = _skin_factor_nodes(head_obj)
    for which, val in ((IMG_ALBEDO, base_rgb_srgb), (IMG_ROUGHNESS, (base_roughness,) * 3)):
        img = skin_image(mat, which)
        w, h = img.size
        images.fill_packed_image(img, np.broadcast_to(np.asarray(val, np.float32), (h, w, 3)))


def set_skin_factors(head_obj, rgb_srgb, roughness: float) -> None:
    """Skin colour (sRGB) and roughness through the factor nodes (see :func:`prepare_skin_factors`)."""
    from .materials import srgb_to_linear

    mat, tint, rough = _skin_factor_nodes(head_obj)
    lin = srgb_to_linear(rgb_srgb)
    _socket(tint.inputs, "B_Color").default_value = (*(float(c) for c in lin), 1.0)
    rough.inputs[1].default_value = float(np.clip(roughness, 0.0, 1.0))
    mat.diffuse_color = (*(float(c) for c in lin), 1.0)


# ---------------------------------------------------------------------------- painted eyebrows
BROW_ATTRIBUTE = "sphear_eyebrow"
BROW_EDGE = (0.3, 0.7)  # the mask (0/1 per vertex, interpolated) is ramped over this range: 0.5 = the label's edge


def set_float_attribute(mesh, name: str, values) -> None:
    """A per-vertex FLOAT attribute ``name`` (created or overwritten) from ``values`` (V,)."""
    arr = arrays.check_finite(np.ascontiguousarray(np.asarray(values, np.float32).reshape(-1)), name)
    if arr.shape != (len(mesh.vertices),):
        raise InputError(f"attribute {name!r} needs {len(mesh.vertices)} values, got {arr.shape}")
    attr = mesh.attributes.get(name)
    if attr is None or attr.data_type != "FLOAT" or attr.domain != "POINT":
        if attr is not None:
            mesh.attributes.remove(attr)
        attr = mesh.attributes.new(name, "FLOAT", "POINT")
    attr.data.foreach_set("value", arr)
    mesh.update()


def _brow_nodes(head_obj):
    """Attribute -> Map Range -> Mix (after the albedo tint) painting brows over the skin (created once)."""
    mat, tint, _ = _skin_factor_nodes(head_obj)
    nt = mat.node_tree
    mix = nt.nodes.get("sphear_brow_mix")
    if mix is None:
        bsdf = next(n for n in nt.nodes if n.type == "BSDF_PRINCIPLED")
        attr = nt.nodes.new("ShaderNodeAttribute")
        attr.name = "sphear_brow_attr"
        attr.attribute_type = "GEOMETRY"
        attr.attribute_name = BROW_ATTRIBUTE
        ramp = nt.nodes.new("ShaderNodeMapRange")
        ramp.name = "sphear_brow_ramp"
        ramp.clamp = True
        ramp.interpolation_type = "SMOOTHSTEP"
        ramp.inputs["From Min"].default_value, ramp.inputs["From Max"].default_value = BROW_EDGE
        density = nt.nodes.new("ShaderNodeMath")
        density.name = "sphear_brow_density"
        density.operation = "MULTIPLY"
        density.inputs[1].default_value = 0.0
        mix = nt.nodes.new("ShaderNodeMix")
        mix.name = "sphear_brow_mix"
        mix.data_type = "RGBA"
        mix.blend_type = "MIX"
        nt.links.new(attr.outputs["Fac"], ramp.inputs["Value"])
        nt.links.new(ramp.outputs["Result"], density.inputs[0])
        nt.links.new(density.outputs["Value"], _socket(mix.inputs, "Factor_Float"))
        nt.links.new(_socket(tint.outputs, "Result_Color"), _socket(mix.inputs, "A_Color"))
        nt.links.new(_socket(mix.outputs, "Result_Color"), bsdf.inputs["Base Color"])
    return mix, nt.nodes["sphear_brow_density"]


def prepare_brows(head_obj, mask) -> None:
    """Store the template's eyebrow mask (V,) on the head and add the brow nodes (no brows until :func:`set_brows`)."""
    set_float_attribute(head_obj.data, BROW_ATTRIBUTE, mask)
    _brow_nodes(head_obj)


def set_brows(head_obj, rgb_srgb, density: float) -> None:
    """Brow colour (sRGB) and opacity in [0, 1] over the skin inside the eyebrow mask."""
    from .materials import srgb_to_linear

    mix, dens = _brow_nodes(head_obj)
    _socket(mix.inputs, "B_Color").default_value = (*(float(c) for c in srgb_to_linear(rgb_srgb)), 1.0)
    dens.inputs[1].default_value = float(np.clip(density, 0.0, 1.0))

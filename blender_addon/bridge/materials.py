"""PBR materials of a head, one per material slot (see ``material_layout.SLOTS``).

Every material is a Principled BSDF, the node both the glTF and the USD exporters translate
(to glTF PBR and UsdPreviewSurface). The skin reads albedo, roughness and normal images
through the ``UVMap`` render UVs; with no appearance model those images are generated, flat
and packed, so the texture path is real and exports carry textures. An appearance model
fills the same images. The cornea is a clear, refractive (transmission, IOR 1.376) layer
that is also partly transparent, so viewers without transmission support still show the iris.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import material_layout as layout
from . import images

SKIN_TEXTURE_HEIGHT = 256  # flat placeholders; an appearance model brings its own resolution
IMG_ALBEDO, IMG_ROUGHNESS, IMG_NORMAL = "albedo", "roughness", "normal"
CORNEA_IOR = 1.376
CORNEA_ALPHA = 0.25


@dataclass(frozen=True)
class Look:
    """Plain material colours (sRGB in [0, 1]) used while no appearance model is installed."""

    skin_tone: tuple[float, float, float] = (0.80, 0.60, 0.50)
    iris_color: tuple[float, float, float] = (0.30, 0.20, 0.12)
    skin_roughness: float = 0.45


# (base colour sRGB, roughness) of the plain slots
PLAIN = {
    "sclera": ((0.93, 0.91, 0.88), 0.25),
    "teeth": ((0.92, 0.89, 0.80), 0.30),
    "gums": ((0.72, 0.33, 0.35), 0.35),
    "tongue": ((0.70, 0.32, 0.33), 0.45),
    "lashes": ((0.03, 0.025, 0.02), 0.60),
}


def srgb_to_linear(c) -> np.ndarray:
    c = np.clip(np.asarray(c, np.float64), 0.0, 1.0)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _principled(mat):
    if mat.node_tree is None:  # Blender < 5 creates materials without nodes
        mat.use_nodes = True
    nt = mat.node_tree
    bsdf = next((n for n in nt.nodes if n.type == "BSDF_PRINCIPLED"), None)
    if bsdf is None:
        bsdf = nt.nodes.new("ShaderNodeBsdfPrincipled")
        out = next(n for n in nt.nodes if n.type == "OUTPUT_MATERIAL")
        nt.links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    return bsdf


def _set_base(mat, bsdf, rgb, roughness: float) -> None:
    lin = srgb_to_linear(rgb)
    bsdf.inputs["Base Color"].default_value = (*lin, 1.0)
    bsdf.inputs["Roughness"].default_value = roughness
    mat.diffuse_color = (*lin, 1.0)  # solid viewport colour
    mat.roughness = roughness


def _image_node(nt, img, uv_node, x: float, y: float, which: str):
    node = nt.nodes.new("ShaderNodeTexImage")
    node.name = node.label = f"sphear_{which}"
    node.image = img
    node.location = (x, y)
    node.interpolation = "Linear"
    node.extension = "REPEAT"
    nt.links.new(uv_node.outputs["UV"], node.inputs["Vector"])
    return node


def skin_images(head_name: str, look: Look) -> dict:
    """Flat, packed skin images (2:1: the skin spans two UDIM tiles, see material_layout)."""
    h = SKIN_TEXTURE_HEIGHT
    w = 2 * h
    rough = np.full((h, w, 3), look.skin_roughness, np.float32)
    normal = np.broadcast_to(np.array([0.5, 0.5, 1.0], np.float32), (h, w, 3))
    return {
        IMG_ALBEDO: images.new_packed_image(f"{head_name}_skin_{IMG_ALBEDO}", flat_albedo(look.skin_tone, h, w),
                                            non_color=False),
        IMG_ROUGHNESS: images.new_packed_image(f"{head_name}_skin_{IMG_ROUGHNESS}", rough, non_color=True),
        IMG_NORMAL: images.new_packed_image(f"{head_name}_skin_{IMG_NORMAL}", normal, non_color=True),
    }


def flat_albedo(rgb, h: int, w: int) -> np.ndarray:
    return np.broadcast_to(np.clip(np.asarray(rgb, np.float32), 0, 1), (h, w, 3))


def _skin_material(name: str, imgs: dict):
    import bpy

    mat = bpy.data.materials.new(name)
    bsdf = _principled(mat)
    nt = mat.node_tree
    uv = nt.nodes.new("ShaderNodeUVMap")
    uv.uv_map = layout.UV_RENDER
    uv.location = (-900, 0)
    albedo = _image_node(nt, imgs[IMG_ALBEDO], uv, -600, 300, IMG_ALBEDO)
    rough = _image_node(nt, imgs[IMG_ROUGHNESS], uv, -600, 0, IMG_ROUGHNESS)
    normal = _image_node(nt, imgs[IMG_NORMAL], uv, -600, -300, IMG_NORMAL)
    nmap = nt.nodes.new("ShaderNodeNormalMap")
    nmap.uv_map = layout.UV_RENDER
    nmap.location = (-300, -300)
    nt.links.new(albedo.outputs["Color"], bsdf.inputs["Base Color"])
    # glTF packs roughness into the green channel; a Separate Color node says which channel
    sep = nt.nodes.new("ShaderNodeSeparateColor")
    sep.location = (-300, 0)
    nt.links.new(rough.outputs["Color"], sep.inputs["Color"])
    nt.links.new(sep.outputs["Green"], bsdf.inputs["Roughness"])
    nt.links.new(normal.outputs["Color"], nmap.inputs["Color"])
    nt.links.new(nmap.outputs["Normal"], bsdf.inputs["Normal"])
    bsdf.inputs["Subsurface Weight"].default_value = 0.1
    bsdf.inputs["Subsurface Scale"].default_value = 0.004
    mat.diffuse_color = (*srgb_to_linear(_image_mean(imgs[IMG_ALBEDO])), 1.0)
    return mat


def _image_mean(img) -> np.ndarray:
    return images.get_pixels(img)[..., :3].reshape(-1, 3).mean(0)


def create_head_materials(obj, head_name: str, look: Look) -> dict:
    """Create and assign one material per slot on ``obj`` (slot order = material_layout.SLOTS)."""
    import bpy

    mats = {}
    for slot in layout.SLOT_NAMES:
        name = f"{head_name}_{slot}"
        if slot == "skin":
            mat = _skin_material(name, skin_images(head_name, look))
        else:
            mat = bpy.data.materials.new(name)
            bsdf = _principled(mat)
            if slot == "iris":
                _set_base(mat, bsdf, look.iris_color, 0.4)
            elif slot == "cornea":
                _set_base(mat, bsdf, (1.0, 1.0, 1.0), 0.02)
                bsdf.inputs["Transmission Weight"].default_value = 1.0
                bsdf.inputs["IOR"].default_value = CORNEA_IOR
                bsdf.inputs["Alpha"].default_value = CORNEA_ALPHA
                mat.surface_render_method = "BLENDED"
                mat.use_transparency_overlap = False
            else:
                rgb, rough = PLAIN[slot]
                _set_base(mat, bsdf, rgb, rough)
        obj.data.materials.append(mat)
        mats[slot] = mat
    return mats


def _bsdf(mat):
    return next(n for n in mat.node_tree.nodes if n.type == "BSDF_PRINCIPLED")


def skin_image(mat, which: str):
    """The skin material's albedo / roughness / normal image."""
    node = mat.node_tree.nodes.get(f"sphear_{which}")
    if node is None or node.image is None:
        raise KeyError(f"material {mat.name!r} has no {which} image")
    return node.image


def slot_materials(obj) -> dict:
    """{slot name: material} of a head mesh object (slots in material_layout order)."""
    return {slot: obj.data.materials[k] for k, slot in enumerate(layout.SLOT_NAMES)
            if k < len(obj.data.materials) and obj.data.materials[k] is not None}


def apply_look(obj, look: Look) -> None:
    """Update the plain colours of an existing head (skin albedo image, iris)."""
    mats = slot_materials(obj)
    if "skin" in mats:
        img = skin_image(mats["skin"], IMG_ALBEDO)
        images.fill_packed_image(img, flat_albedo(look.skin_tone, img.size[1], img.size[0]))
        mats["skin"].diffuse_color = (*srgb_to_linear(look.skin_tone), 1.0)
    if "iris" in mats:
        _set_base(mats["iris"], _bsdf(mats["iris"]), look.iris_color, 0.4)

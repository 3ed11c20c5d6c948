"""The generator's Blender scene: built once through the extension's bridge, updated per sample.

Building a head (mesh, 15-bone armature, vertex groups, materials), the camera, the world and
the render settings happens once in :class:`SceneRuntime`. Each sample then only writes what
changes: rest vertices / joints when the identity or expression changes, pose-bone rotations,
material colours (skin tint and roughness, painted brows, iris, teeth), the camera matrix and lens, the extra lights, exposure, film transparency and
the Cycles seed. Cycles keeps its scene between renders (persistent data), EEVEE keeps its
compiled shaders.

The world's node values never change per sample: any change makes Cycles re-evaluate the
world (1-2 s per sample on a CPU, whatever the importance-map size) and EEVEE re-bake its world
probe. So the HDRI's rotation turns the content instead (head, camera and lights together; see
``bridge/scene.content_matrix``), its strength is film exposure with the extra lights' powers
divided by it (exact: light transport is linear), a plain background is the film made
transparent and composited in NumPy (:func:`composite_background`), and runs render their
samples grouped by HDRI (``make_dataset.render_order``), so the world image itself changes at most
once per HDRI and run. ``rebuild()`` is the per-sample rebuild the benchmark compares against.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from blender_addon import skeleton
from blender_addon.bridge import arrays, materials, render_outputs, rig
from blender_addon.bridge import head as head_io
from blender_addon.bridge import scene as scene_io

log = logging.getLogger(__name__)

HEAD_NAME = "SPHEAR_Head"
CAMERA_NAME = "SPHEAR_camera"


@dataclass(frozen=True)
class RenderSettings:
    engine: str = "cycles"
    resolution: int = 256
    samples: int = 32
    denoise: bool = True
    device: str = "auto"
    threads: int = 0
    transparent: bool = False
    view_transform: str = "AgX"
    eevee_shadows: bool = True
    eevee_probe_resolution: str = "256"
    world_map_resolution: int = 256
    denoise_prefilter: str = "fast"
    denoise_quality: str = "high"
    quiet: bool = True


def builtin_hdris() -> list[Path]:
    """Blender's CC0 studio-light world HDRIs (``datafiles/studiolights/world``), sorted by name."""
    import bpy

    d = Path(bpy.utils.system_resource("DATAFILES")) / "studiolights" / "world"
    return sorted(p for p in d.glob("*.exr")) if d.is_dir() else []


def list_hdris(cfg: dict, extra_dirs=()) -> list[Path]:
    """The HDRIs a config lights with: the built-in ones (if enabled), then each folder's .exr/.hdr sorted."""
    out = builtin_hdris() if cfg["lighting"]["builtin_hdris"] else []
    for d in list(cfg["lighting"]["hdri_dirs"]) + list(extra_dirs):
        folder = Path(os.path.expanduser(d))
        if not folder.is_dir():
            raise FileNotFoundError(f"HDRI folder {folder} does not exist")
        out += sorted(p for p in folder.iterdir() if p.suffix.lower() in (".exr", ".hdr"))
    return out


def light_specs(draw, target) -> list[dict]:
    """Extra lights of a sample as positions (SPHEAR axes) around ``target``, aimed at it."""
    out = []
    for L in draw.lights:
        az, el = math.radians(L.azimuth_deg), math.radians(L.elevation_deg)
        d = np.array([math.sin(az) * math.cos(el), math.sin(el), math.cos(az) * math.cos(el)])
        out.append({"position": (np.asarray(target) + L.distance_m * d).tolist(), "target": list(map(float, target)),
                    "power": L.power_w, "size": L.size_m, "color": list(L.color)})
    return out


def _matrix(m):
    from mathutils import Matrix

    return Matrix(np.asarray(m, np.float64).tolist())


def composite_background(rgba: np.ndarray, color_srgb) -> np.ndarray:
    """(H, W, 3) uint8: a straight-alpha RGBA render (H, W, 4) uint8 over a plain sRGB colour.

    Both are display-referred (after the view transform), so the background shows exactly the
    drawn sRGB colour.
    """
    rgba = np.asarray(rgba)
    if rgba.ndim != 3 or rgba.shape[2] != 4 or rgba.dtype != np.uint8:
        raise ValueError(f"expected an (H, W, 4) uint8 RGBA image, got {rgba.shape} {rgba.dtype}")
    a = rgba[..., 3:].astype(np.float32) / 255.0
    bg = np.asarray(color_srgb, np.float32).reshape(1, 1, 3) * 255.0
    out = rgba[..., :3].astype(np.float32) * a + bg * (1.0 - a)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


class SceneRuntime:
    """One Blender scene with one head, updated per sample."""

    def __init__(self, template, settings: RenderSettings):
        self.template = template
        self.settings = settings
        self.build()

    # ------------------------------------------------------------------ building
    def build(self) -> None:
        import bpy

        tpl = self.template
        bpy.ops.wm.read_factory_settings(use_empty=True)
        scene = bpy.context.scene
        self.scene = scene
        col = scene.collection
        self.head = head_io.create_head_mesh(HEAD_NAME, tpl, tpl.vertices, col)
        radius = float(tpl.meta.get("eye_radius_m", skeleton.FORWARD_LENGTH))
        tails = skeleton.bone_tails(tpl.joint_names, tpl.joint_positions, tpl.joint_parents, radius)
        self.arm = rig.create_armature(f"{HEAD_NAME}_rig", tpl.joint_names, tpl.joint_parents, tpl.joint_positions,
                                       tails, skeleton.roll_references(tpl.joint_positions, tails), col)
        rig.add_vertex_groups(self.head, tpl.joint_names, tpl.weights)
        rig.bind(self.head, self.arm)
        materials.create_head_materials(self.head, HEAD_NAME, materials.Look())
        scene_io.prepare_skin_factors(self.head)  # white albedo, roughness 1: per-sample values are node factors
        scene_io.prepare_brows(self.head, np.asarray(tpl.arrays["eyebrow_mask"], np.float32))
        self.camera = scene_io.create_camera(CAMERA_NAME, col)
        scene.camera = self.camera
        self.world = scene_io.setup_world(scene)
        s = self.settings
        self.info = render_outputs.configure(
            scene, engine=s.engine, width=s.resolution, height=s.resolution, samples=s.samples, denoise=s.denoise,
            device=s.device, threads=s.threads, transparent=s.transparent, view_transform=s.view_transform,
            eevee_shadows=s.eevee_shadows, eevee_probe_resolution=s.eevee_probe_resolution,
            world_map_resolution=s.world_map_resolution, denoise_prefilter=s.denoise_prefilter,
            denoise_quality=s.denoise_quality)
        self._rest_vertices = np.asarray(tpl.vertices, np.float32)
        self._rest_joints = np.asarray(tpl.joint_positions, np.float32)
        self._look = None
        self._teeth = None
        self._brows = None
        self.content = np.eye(4)
        self.film_transparent = s.transparent
        self.world_changes = 0

    def rebuild(self) -> None:
        """Throw the scene away and build it again (the baseline the update path is measured against)."""
        self.build()

    # ------------------------------------------------------------------ per sample
    def update(self, draw, rest_vertices, rest_joints, rotations, camera, lights) -> None:
        """Write one sample's state into the scene (see the module docstring)."""
        tpl = self.template
        rv = np.asarray(rest_vertices, np.float32)
        if not np.array_equal(rv, self._rest_vertices):
            head_io.set_rest_vertices(self.head, rv)
            self._rest_vertices = rv
        rj = np.asarray(rest_joints, np.float32)
        if not np.array_equal(rj, self._rest_joints):
            radius = float(tpl.meta.get("eye_radius_m", skeleton.FORWARD_LENGTH))
            tails = skeleton.bone_tails(tpl.joint_names, rj, tpl.joint_parents, radius)
            rig.set_rest_joints(self.arm, tpl.joint_names, rj, tails, skeleton.roll_references(rj, tails))
            self._rest_joints = rj
        rig.set_pose_rotations(self.arm, tpl.joint_names, rotations)
        look = (tuple(draw.skin_tone), tuple(draw.iris_color), float(draw.skin_roughness))
        if look != self._look:
            scene_io.set_skin_factors(self.head, look[0], look[2])
            scene_io.set_slot_color(self.head, "iris", look[1])
            self._look = look
        brows = (tuple(draw.brow_color), float(draw.brow_density))
        if brows != self._brows:
            scene_io.set_brows(self.head, *brows)
            self._brows = brows
        if tuple(draw.teeth_color) != self._teeth:
            scene_io.set_slot_color(self.head, "teeth", draw.teeth_color)
            self._teeth = tuple(draw.teeth_color)
        content = scene_io.content_matrix(draw.hdri_rotation_deg)
        self.content = content
        self.arm.matrix_world = _matrix(content)  # the head mesh is the armature's child
        scene_io.set_camera(self.camera, camera.K, camera.R, camera.t, camera.width, camera.height, content=content)
        if scene_io.set_world_image(self.world, scene_io.load_image(draw.hdri)):
            self.world_changes += 1
        scene_io.set_exposure(self.scene, draw.hdri_strength)
        scene_io.set_area_lights(self.scene, lights, content=content, power_scale=1.0 / draw.hdri_strength)
        self.film_transparent = self.settings.transparent or draw.background == "color"
        render_outputs.set_transparent(self.scene, self.film_transparent)
        render_outputs.set_seed(self.scene, draw.render_seed)

    def render(self, path) -> Path:
        """Render to the PNG ``path``: RGBA when the film is transparent (a plain background is added later)."""
        return render_outputs.render_still(self.scene, path, rgba=self.film_transparent, quiet=self.settings.quiet)

    # ------------------------------------------------------------------ checks
    def evaluated_vertices(self) -> np.ndarray:
        """(V, 3) SPHEAR-axis vertices after Blender's armature deform (what the engine renders)."""
        import bpy

        depsgraph = bpy.context.evaluated_depsgraph_get()
        return arrays.get_evaluated_vertices(self.head, depsgraph)

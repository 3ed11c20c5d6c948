"""Render three heads built by the extension side by side (Cycles, headless), as a PNG.

    python -m blender_addon.render --out out/addon_heads.png [--samples 64] [--width 1500]

Build-time helper, not shipped in the zip. With only the template installed the three heads
share one identity; they differ in what exists without the geometry and appearance models:
pose (head turn, jaw, gaze, lids), and the plain skin tone and iris colour.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
from pathlib import Path

# (skin tone sRGB, iris sRGB, pose controls)
HEADS = (
    ((0.88, 0.71, 0.61), (0.28, 0.42, 0.58), dict(neck_yaw=0.15, head_yaw=0.40, gaze_yaw=-0.35, head_pitch=0.05)),
    ((0.70, 0.50, 0.38), (0.35, 0.25, 0.14), dict(jaw_open=0.65, head_pitch=0.12, lid_upper=0.2, tongue_curl=0.5)),
    ((0.40, 0.27, 0.19), (0.16, 0.10, 0.06), dict(neck_yaw=-0.15, head_yaw=-0.40, head_roll=-0.12,
                                                  gaze_pitch=0.2, gaze_yaw=0.3)),
)
SPACING = 0.30  # m between heads along X


def _light(bpy, name, kind, loc, rot, energy, size=None, color=(1, 1, 1)):
    data = bpy.data.lights.new(name, kind)
    data.energy = energy
    data.color = color
    if size is not None:
        data.size = size
    obj = bpy.data.objects.new(name, data)
    obj.location = loc
    obj.rotation_euler = rot
    bpy.context.scene.collection.objects.link(obj)
    return obj


def render(out: Path, samples: int, width: int) -> Path:
    os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="sphear-render-"))
    import bpy

    repo = Path(__file__).resolve().parents[1]
    sys.path.insert(0, str(repo))
    import blender_addon

    bpy.ops.wm.read_factory_settings(use_empty=True)
    blender_addon.register()
    try:
        scene = bpy.context.scene
        for i, (tone, iris, pose) in enumerate(HEADS):
            bpy.ops.sphear.new_head(seed=i)
            head = bpy.context.active_object
            head.sphear.armature.location.x = (i - 1) * SPACING
            head.sphear.skin_tone = tone
            head.sphear.iris_color = iris
            for k, v in pose.items():
                setattr(head.sphear, k, v)
        cam_data = bpy.data.cameras.new("camera")
        cam_data.lens = 60
        cam = bpy.data.objects.new("camera", cam_data)
        cam.location = (0.0, -1.6, -0.01)
        cam.rotation_euler = (math.radians(90), 0.0, 0.0)
        scene.collection.objects.link(cam)
        scene.camera = cam
        _light(bpy, "key", "AREA", (-0.9, -1.2, 0.8), (math.radians(60), 0, math.radians(-35)), 120, 0.8,
               (1.0, 0.96, 0.92))
        _light(bpy, "fill", "AREA", (1.1, -1.0, 0.2), (math.radians(80), 0, math.radians(48)), 40, 1.2,
               (0.9, 0.95, 1.0))
        _light(bpy, "rim", "AREA", (0.0, 1.0, 0.7), (math.radians(-55), 0, 0), 80, 0.8)
        world = bpy.data.worlds.new("world")
        world.color = (0.05, 0.055, 0.06)
        if world.node_tree is None:
            world.use_nodes = True
        bg = world.node_tree.nodes.get("Background")
        if bg is not None:
            bg.inputs["Color"].default_value = (0.05, 0.055, 0.06, 1.0)
            bg.inputs["Strength"].default_value = 1.0
        scene.world = world
        scene.render.engine = "CYCLES"
        scene.cycles.device = "CPU"
        scene.cycles.samples = samples
        scene.cycles.use_denoising = True
        scene.render.resolution_x = width
        scene.render.resolution_y = int(width * 0.45)
        scene.render.resolution_percentage = 100
        scene.view_settings.view_transform = "AgX" if "AgX" in {
            v.name for v in type(scene.view_settings).bl_rna.properties["view_transform"].enum_items} else "Filmic"
        scene.render.image_settings.file_format = "PNG"
        out = out.resolve()
        out.parent.mkdir(parents=True, exist_ok=True)
        scene.render.filepath = str(out)
        bpy.ops.render.render(write_still=True)
    finally:
        blender_addon.unregister()
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/addon_heads.png")
    ap.add_argument("--samples", type=int, default=32)
    ap.add_argument("--width", type=int, default=1200)
    args = ap.parse_args(argv)
    path = render(Path(args.out), args.samples, args.width)
    sys.stdout.write(f"{path}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

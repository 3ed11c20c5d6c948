"""Responsiveness of the Blender extension, headless on the bpy module.

    python benchmarks/addon.py [--repeats 50] [--out benchmarks/results/addon.json]

Measures, at the template's resolution (19,500 vertices, 15 bones):
- slider -> updated mesh: set a Pose property (its update callback poses the armature), then
  evaluate the depsgraph and read the deformed vertices back; target <= 50 ms (median);
- rest-shape update: what a shape/expression slider does after the geometry model has
  decoded (write the rest mesh through the bridge, evaluate, read back); G's own decode time
  (issue 4 targets <= 10 ms) comes on top and is not measured here while G is missing;
- build: a complete head (mesh, UVs, part attributes, 15-bone armature, vertex groups,
  8 materials with 3 packed images) from New Head.
The add-on is registered from the source tree (the same code the zip ships).
Prints a table and writes JSON (seed, versions, timings).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TARGET_SLIDER_MS = 50.0


def _isolate() -> None:
    """bpy writes caches and user resources under HOME: keep them out of the real home."""
    tmp = tempfile.mkdtemp(prefix="sphear-bench-")
    os.environ.setdefault("BLENDER_USER_RESOURCES", os.path.join(tmp, "user"))
    os.environ.setdefault("XDG_CACHE_HOME", os.path.join(tmp, "cache"))


def _ms(samples: list[float]) -> dict:
    ms = sorted(1e3 * s for s in samples)
    return {"median_ms": statistics.median(ms), "p90_ms": ms[int(0.9 * (len(ms) - 1))], "min_ms": ms[0],
            "n": len(ms)}


def run(repeats: int, builds: int) -> dict:
    import bpy
    import numpy as np

    sys.path.insert(0, str(REPO))
    import blender_addon
    from blender_addon import controller
    from blender_addon.bridge import arrays

    bpy.ops.wm.read_factory_settings(use_empty=True)
    blender_addon.register()
    try:
        build_s = []
        for i in range(builds):
            for o in list(bpy.data.objects):
                bpy.data.objects.remove(o)
            t0 = time.perf_counter()
            bpy.ops.sphear.new_head(seed=i)
            bpy.context.view_layer.update()
            build_s.append(time.perf_counter() - t0)
        head = bpy.context.active_object
        dg = bpy.context.evaluated_depsgraph_get()
        arrays.get_evaluated_vertices(head, dg)  # warm up

        values = np.linspace(0.0, 1.0, repeats)
        slider_s, check = [], 0.0
        for v in values:
            t0 = time.perf_counter()
            head.sphear.jaw_open = float(v)
            dg.update()
            verts = arrays.get_evaluated_vertices(head, dg)
            slider_s.append(time.perf_counter() - t0)
            check += float(verts[0, 1])
        gaze_s = []
        for v in np.linspace(-0.5, 0.5, repeats):
            t0 = time.perf_counter()
            head.sphear.gaze_yaw = float(v)
            dg.update()
            arrays.get_evaluated_vertices(head, dg)
            gaze_s.append(time.perf_counter() - t0)
        rest_s = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            controller.apply_rest(head)
            dg.update()
            arrays.get_evaluated_vertices(head, dg)
            rest_s.append(time.perf_counter() - t0)
        sizes = {"vertices": len(head.data.vertices), "bones": len(head.sphear.armature.data.bones)}
    finally:
        blender_addon.unregister()
    return {
        "slider_jaw_to_mesh": _ms(slider_s),
        "slider_gaze_to_mesh": _ms(gaze_s),
        "rest_shape_update_to_mesh": _ms(rest_s),
        "build_head": _ms(build_s),
        **sizes,
        "geometry_model_installed": controller.model_adapter.geometry_installed(),
        "_checksum": check,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--builds", type=int, default=5)
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "addon.json"))
    args = ap.parse_args(argv)
    _isolate()
    import bpy
    import numpy as np

    res = run(args.repeats, args.builds)
    res.pop("_checksum")
    res["target_slider_ms"] = TARGET_SLIDER_MS
    res["meets_slider_target"] = res["slider_jaw_to_mesh"]["median_ms"] <= TARGET_SLIDER_MS
    res["versions"] = {"bpy": bpy.app.version_string, "numpy": np.__version__, "python": platform.python_version()}
    res["machine"] = {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count()}
    res["seed"] = "builds use seeds 0..builds-1"
    print(f"{'measure':34s} {'median ms':>10s} {'p90 ms':>9s} {'min ms':>9s} {'n':>4s}")
    for key in ("slider_jaw_to_mesh", "slider_gaze_to_mesh", "rest_shape_update_to_mesh", "build_head"):
        r = res[key]
        print(f"{key:34s} {r['median_ms']:10.2f} {r['p90_ms']:9.2f} {r['min_ms']:9.2f} {r['n']:4d}")
    print(f"slider target {TARGET_SLIDER_MS:.0f} ms: {'met' if res['meets_slider_target'] else 'MISSED'}; "
          f"{res['vertices']} vertices, {res['bones']} bones; geometry model installed: "
          f"{res['geometry_model_installed']}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(res, indent=1))
    os.replace(tmp, out)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Reading and checking a large textured scan: OBJ parsing (the bulk path against the line parser,
the baseline, in the same run), GLB reading, ``manifold_report`` and ``prepare_scan``.

The scan is the template's skin with its UV seams split (as glTF writes every textured mesh),
subdivided ``--levels`` times (3: 1.59 M faces), in millimetres, written as OBJ (with an
``mtllib`` and a texture) and as GLB. Each step is timed ``--repeats`` times; the table gives
medians and the ratio to the baseline, and the JSON every time.

    python benchmarks/scan_io.py --levels 3 --repeats 3 --out benchmarks/results/scan_io.json
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sphear_core.io import mesh as mesh_io  # noqa: E402
from sphear_core.io.gltf import save_glb  # noqa: E402
from sphear_core.io.png import encode_png, write_png  # noqa: E402
from sphear_core.ops.topology import manifold_report  # noqa: E402
from sphear_core.registration.pipeline import prepare_scan  # noqa: E402
from sphear_core.template.template import load_template  # noqa: E402


def big_scan(levels: int):
    """(vertices mm, faces, uv): the template skin, split along its UV seams and subdivided."""
    import trimesh

    t = load_template()
    F, FU = t.faces[t.skin_faces], t.face_uv[t.skin_faces]
    pairs, inv = np.unique(np.stack([F.ravel(), FU.ravel()], 1), axis=0, return_inverse=True)
    X = np.hstack([t.vertices[pairs[:, 0]].astype(np.float64) * 1000.0, t.uv[pairs[:, 1]].astype(np.float64)])
    faces = inv.reshape(-1, 3)
    for _ in range(levels):
        X, faces = trimesh.remesh.subdivide(X, faces)
    return X[:, :3], faces, X[:, 3:]


def timed(fn, repeats: int) -> tuple[list[float], object]:
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return times, out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--levels", type=int, default=3, help="subdivisions of the template skin (3: 1.59 M faces)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "scan_io.json"))
    args = ap.parse_args(argv)

    V, F, uv = big_scan(args.levels)
    rows = []
    with tempfile.TemporaryDirectory(prefix="sphear-scan-io-") as tmp:
        tmp = Path(tmp)
        mesh_io.save_mesh(tmp / "scan.obj", V, F, uv=uv)
        body = (tmp / "scan.obj").read_bytes()
        (tmp / "scan.obj").write_bytes(b"mtllib scan.mtl\nusemtl skin\n" + body)
        (tmp / "scan.mtl").write_text("newmtl skin\nmap_Kd skin.png\n")
        write_png(tmp / "skin.png", np.full((64, 64, 3), 200, np.uint8))
        save_glb(tmp / "scan.glb", V, F, uv=uv, base_color_png=encode_png(np.full((64, 64, 3), 200, np.uint8)))
        obj, data = tmp / "scan.obj", (tmp / "scan.obj").read_bytes()

        def lines():
            return mesh_io._obj_mesh(obj, mesh_io._parse_obj_lines(obj, data))

        def bulk():
            tables = mesh_io._parse_obj_bulk(obj, data)
            assert tables is not None, "the bulk path declined the benchmark's OBJ"
            return mesh_io._obj_mesh(obj, tables)

        t_lines, ref = timed(lines, args.repeats)
        t_bulk, got = timed(bulk, args.repeats)
        same = all(np.array_equal(getattr(got, k), getattr(ref, k)) for k in ("vertices", "faces", "uv", "face_uv"))
        rows.append(("OBJ parse, line by line (baseline)", t_lines, None))
        rows.append(("OBJ parse, bulk (load_mesh's path)", t_bulk, float(np.median(t_bulk) / np.median(t_lines))))
        t_glb, glb = timed(lambda: mesh_io.load_mesh(tmp / "scan.glb"), args.repeats)
        rows.append(("GLB load", t_glb, None))
        sizes = {"obj_mb": len(data) / 2**20, "glb_mb": (tmp / "scan.glb").stat().st_size / 2**20}
    t_rep, rep = timed(lambda: manifold_report(glb.faces), args.repeats)
    rows.append(("manifold_report (GLB faces)", t_rep, None))
    t_prep, (_, F2, srep) = timed(lambda: prepare_scan(glb.vertices, glb.faces, name="scan.glb"), args.repeats)
    rows.append(("prepare_scan (weld, components, units)", t_prep, None))

    print(f"scan: {len(glb.vertices)} GLB vertices, {len(F)} faces; OBJ {sizes['obj_mb']:.0f} MB, "
          f"GLB {sizes['glb_mb']:.0f} MB; bulk == line parser: {same}")
    print(f"GLB before prepare_scan: {rep.components} components; after: {srep.components}, {len(F2)} faces kept")
    print(f"{'step':42s} {'median s':>9s} {'ratio':>6s}")
    for name, times, ratio in rows:
        print(f"{name:42s} {np.median(times):9.2f} {'' if ratio is None else f'{ratio:6.2f}'}")
    result = {
        "levels": args.levels, "repeats": args.repeats, "faces": int(len(F)), "glb_vertices": int(len(glb.vertices)),
        **sizes, "bulk_equals_line_parser": bool(same), "components_before_weld": int(rep.components),
        "components_after_prepare": int(srep.components), "faces_kept": int(len(F2)),
        "steps": {name: {"seconds": times, "median_s": float(np.median(times)), "ratio_to_baseline": ratio}
                  for name, times, ratio in rows},
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {out}")
    return 0 if same and srep.components == 1 else 1


if __name__ == "__main__":
    raise SystemExit(main())

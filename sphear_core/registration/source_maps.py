"""Register the template once to each open source topology and store the dense maps (issue: geometry).

    python -m sphear_core.registration.source_maps --shared ../shared/data --out sphear_core/assets/geometry/maps

For ICT-FaceKit Light (neutral) and the MakeHuman hm08 head, the template's outer skin is
registered with the spherical registration (automatic landmarks, template prior). Each
registered vertex is then projected onto the source's own triangles, which gives the dense
template -> source map (triangle, barycentric) that carries every identity and expression of
that source onto the template. Sockets: ICT has them, so socket vertices are projected onto
ICT's socket triangles; MakeHuman has none (its map marks them -1, they follow the outer skin).

The ICT map can be compared with the exact one (the template was built on ICT's surface):
that comparison is the registration quality recorded in the map file's header.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np

from sphear_core.io.modelfile import save_model_file
from sphear_core.ops.proximity import SurfaceProjector
from sphear_core.registration.prior import close_openings, outer_skin

log = logging.getLogger(__name__)


def ict_scan(ict):
    """ICT's outer skin, openings closed: what the registration sees; plus its triangle ids."""
    tri_ids = ict.part_triangles("face", "head_and_neck")
    tri = ict.triangles[tri_ids]
    used = np.unique(tri)
    remap = -np.ones(len(ict.vertices), np.int64)
    remap[used] = np.arange(len(used))
    V, F = close_openings(ict.vertices[used].astype(np.float64), remap[tri])
    return V, F


def mh_scan(mh):
    """The MakeHuman head (body group), its neck closed."""
    tri = mh.triangles[mh.triangle_group == mh.group_names.index("body")]
    used = np.unique(tri)
    remap = -np.ones(len(mh.vertices), np.int64)
    remap[used] = np.arange(len(used))
    return close_openings(mh.vertices[used].astype(np.float64), remap[tri])


def project_map(points: np.ndarray, normals: np.ndarray, V: np.ndarray, tris: np.ndarray, tri_ids: np.ndarray):
    """(triangle ids into the source's triangle list, bary, distance) of points projected on ``tris``."""
    _, f, b, d = SurfaceProjector(V, tris).project(points, normals, min_cos=0.0)
    return tri_ids[f], b, d


def build_maps(shared=None, *, steps: int = 6000, seed: int = 0, out: Path | None = None) -> dict:
    from sphear_core.ops.topology import vertex_normals
    from sphear_core.registration.pipeline import register
    from sphear_core.template.sources import load_ict, load_makehuman
    from sphear_core.template.template import default_template

    tpl = default_template()
    ict, mh = load_ict(shared), load_makehuman(shared)
    n_skin = tpl.n_skin_vertices
    skin_F = tpl.faces[tpl.skin_faces]
    outer_ids, _ = outer_skin(tpl)
    socket = np.setdiff1d(np.arange(n_skin), outer_ids)
    report = {}
    maps = {}
    for name, (V, F) in (("ict", ict_scan(ict)), ("makehuman", mh_scan(mh))):
        t0 = time.time()
        reg = register(V, F, template=tpl, steps=steps, seed=seed, name=name)
        R = reg.vertices
        N = vertex_normals(R, skin_F)
        tri = np.full(n_skin, -1, np.int64)
        bary = np.zeros((n_skin, 3))
        dist = np.full(n_skin, np.nan)
        if name == "ict":
            outer_tris = ict.part_triangles("face", "head_and_neck")
            sock_tris = ict.part_triangles("mouth_socket", "eye_socket_left", "eye_socket_right")
            for ids, tris in ((outer_ids, outer_tris), (socket, sock_tris)):
                t, b, d = project_map(R[ids], N[ids], ict.vertices, ict.triangles[tris], tris)
                tri[ids], bary[ids], dist[ids] = t, b, d
            exact_tri = tpl.arrays["ict_source_triangle"][:n_skin]
            exact_bary = tpl.arrays["ict_source_bary"][:n_skin].astype(np.float64)
            ok = exact_tri >= 0
            truth = np.einsum("vk,vkd->vd", exact_bary[ok], ict.vertices[ict.triangles[exact_tri[ok]]])
            mapped = np.einsum("vk,vkd->vd", bary[ok], ict.vertices[ict.triangles[tri[ok]]])
            e = np.linalg.norm(mapped - truth, axis=1) * 1e3
            face_ids = tpl.part_vertices("face", "lips", "ear_left", "ear_right")
            face_ok = np.isin(np.nonzero(ok)[0], face_ids)
            quality = {"vs_exact_map_mm_mean": float(e.mean()), "vs_exact_map_mm_median": float(np.median(e)),
                       "vs_exact_map_face_mm_mean": float(e[face_ok].mean())}
        else:
            body = np.nonzero(mh.triangle_group == mh.group_names.index("body"))[0]
            t, b, d = project_map(R[outer_ids], N[outer_ids], mh.vertices, mh.triangles[body], body)
            tri[outer_ids], bary[outer_ids], dist[outer_ids] = t, b, d
            quality = {}
        quality.update({
            "template_to_scan_mm_mean": reg.metrics["template_to_scan_mm"]["mean"],
            "scan_to_template_mm_mean": reg.metrics["scan_to_template_mm"]["mean"],
            "projection_mm_mean": float(np.nanmean(dist) * 1e3),
            "landmarks_used": reg.metrics["landmarks"]["used"], "seconds": round(time.time() - t0, 1),
            "steps": steps,
        })
        report[name] = quality
        maps[name] = (tri, bary)
        log.info("%s map: %s", name, quality)
        if out is not None:
            save_model_file(Path(out) / f"{name}_map.npz", {"triangle": tri.astype(np.int32),
                                                            "bary": bary.astype(np.float32)},
                            component="source_map", dims={"vertices": n_skin}, template_hash=tpl.hash,
                            attribution=[f"template -> {name} correspondence by SPHEAR's spherical registration"],
                            extra={"source": name, "quality": quality})
            reg.save(Path(out) / f"{name}_registration")
    return report


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shared", default=None)
    ap.add_argument("--out", default="sphear_core/assets/geometry/maps")
    ap.add_argument("--steps", type=int, default=6000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    rep = build_maps(args.shared, steps=args.steps, seed=args.seed, out=Path(args.out))
    print(json.dumps(rep, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

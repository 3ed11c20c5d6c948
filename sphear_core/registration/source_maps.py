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

from sphear_core.ops.proximity import ExactSurfaceProjector as SurfaceProjector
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


def _alignment_matrix(sim) -> np.ndarray:
    """(4, 4) matrix of a Similarity (source/scan coordinates -> template frame)."""
    M = np.eye(4)
    M[:3, :3] = sim.scale * np.asarray(sim.rotation, np.float64)
    M[:3, 3] = np.asarray(sim.translation, np.float64)
    return M


def _map_points(tri, bary, V, T):
    ok = tri >= 0
    out = np.full((len(tri), 3), np.nan)
    out[ok] = np.einsum("vk,vkd->vd", bary[ok], V[T[tri[ok]]])
    return out


def build_maps(shared=None, *, steps: int = 6000, seed: int = 0, out: Path | None = None, sources=("ict", "makehuman"),
               progress_callback=None) -> dict:
    """Register the template to each source and write ``<source>_map.npz`` (a :class:`SourceMap` file) per source.

    Template vertices without a counterpart get -1: the neck cap everywhere, the sockets on
    MakeHuman (it has none). Returns the quality report per source (also in each file's header).
    """
    from sphear_core.geometry.data import SourceMap
    from sphear_core.ops.topology import vertex_normals
    from sphear_core.registration.pipeline import register
    from sphear_core.template.sources import load_ict, load_makehuman
    from sphear_core.template.template import default_template

    tpl = default_template()
    ict, mh = load_ict(shared), load_makehuman(shared)
    n_skin = tpl.n_skin_vertices
    skin_F = tpl.faces[tpl.skin_faces]
    outer_ids, _ = outer_skin(tpl)
    socket = tpl.part_vertices("mouth_socket", "eye_socket_left", "eye_socket_right")
    socket = socket[socket < n_skin]
    face_ids = tpl.part_vertices("face", "lips", "ear_left", "ear_right")
    report = {}
    scans = {"ict": ict_scan, "makehuman": mh_scan}
    for name in sources:
        V, F = scans[name](ict if name == "ict" else mh)
        t0 = time.time()
        reg = register(V, F, template=tpl, steps=steps, seed=seed, name=name, progress_callback=progress_callback)
        R = reg.vertices
        N = vertex_normals(R, skin_F)
        tri = np.full(tpl.n_vertices, -1, np.int64)
        bary = np.zeros((tpl.n_vertices, 3))
        dist = np.full(n_skin, np.nan)
        if name == "ict":
            SV, ST = ict.vertices, ict.triangles
            groups = ((outer_ids, ict.part_triangles("face", "head_and_neck")),
                      (socket, ict.part_triangles("mouth_socket", "eye_socket_left", "eye_socket_right")))
        else:
            SV, ST = mh.vertices, mh.triangles
            groups = ((outer_ids, np.nonzero(mh.triangle_group == mh.group_names.index("body"))[0]),)
        for ids, tris in groups:
            t, b, d = project_map(R[ids], N[ids], SV, ST[tris], tris)
            tri[ids], bary[ids], dist[ids] = t, b, d
        mapped = _map_points(tri[:n_skin], bary[:n_skin], SV, ST)
        if name == "ict":  # the template was built on ICT's surface: its exact map is the ground truth
            ref = SourceMap.from_template_ict(tpl)
            ref_label = "exact map"
        else:  # no ground truth: compare with the NR-ICP stand-in the current training data used
            from sphear_core.geometry.makehuman import crude_template_map

            ref = crude_template_map(tpl, mh)
            ref_label = "NR-ICP stand-in map"
        truth = _map_points(ref.triangle[:n_skin], ref.bary[:n_skin], SV, ST)
        ok = np.isfinite(truth[:, 0]) & np.isfinite(mapped[:, 0])
        e = np.linalg.norm(mapped[ok] - truth[ok], axis=1) * 1e3
        face_ok = np.isin(np.nonzero(ok)[0], face_ids)
        quality = {"compared_with": ref_label, "vs_reference_mm_mean": float(e.mean()),
                   "vs_reference_mm_median": float(np.median(e)), "vs_reference_face_mm_mean": float(e[face_ok].mean()),
                   "template_to_scan_mm_mean": reg.metrics["template_to_scan_mm"]["mean"],
                   "scan_to_template_mm_mean": reg.metrics["scan_to_template_mm"]["mean"],
                   "projection_mm_mean": float(np.nanmean(dist) * 1e3),
                   "mapped_vertices": int((tri >= 0).sum()), "landmarks_used": reg.metrics["landmarks"]["used"],
                   "seconds": round(time.time() - t0, 1), "steps": steps}
        report[name] = quality
        log.info("%s map: %s", name, quality)
        if out is not None:
            out = Path(out)
            out.mkdir(parents=True, exist_ok=True)
            smap = SourceMap(tri, bary, {"ict": "ict_facekit_light", "makehuman": "makehuman_hm08"}[name],
                             _alignment_matrix(reg.alignment))
            smap.save(out / f"{name}_map.npz", tpl.hash)
            (out / f"{name}_map_quality.json").write_text(json.dumps(quality, indent=1))
            reg.save(out / f"{name}_registration")
    return report


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shared", default=None)
    ap.add_argument("--out", default="sphear_core/assets/geometry/maps")
    ap.add_argument("--steps", type=int, default=6000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sources", default="ict,makehuman")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    rep = build_maps(args.shared, steps=args.steps, seed=args.seed, out=Path(args.out),
                     sources=tuple(x for x in args.sources.split(",") if x))
    print(json.dumps(rep, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

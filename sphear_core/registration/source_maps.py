"""Register the template once to each open source topology and store the dense maps (issue: geometry).

    python -m sphear_core.registration.source_maps --steps 3000 --out sphear_core/assets/geometry/maps

For ICT-FaceKit Light (neutral) and the MakeHuman hm08 head, the template's outer skin is
registered with the spherical registration (automatic landmarks, template prior), refined by
non-rigid ICP against the source's own triangles (which takes out the registration's local
folds), and projected onto them: the dense template -> source map (triangle, barycentric) that
carries every identity and expression of that source onto the template. Faces the map still
folds are left unmapped (they follow the skin around them). Sockets: ICT has them, so socket
vertices are projected onto ICT's socket triangles; MakeHuman has none (its map marks them -1).

The ICT map can be compared with the exact one (the template was built on ICT's surface), the
MakeHuman map only with the older NR-ICP stand-in: ``<source>_map_quality.json`` records both,
and ``benchmarks/source_maps.py`` renders and measures the maps side by side.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np

from sphear_core.ops.proximity import ExactSurfaceProjector as SurfaceProjector
from sphear_core.ops.topology import compact, face_components
from sphear_core.registration.prior import close_openings, outer_skin

log = logging.getLogger(__name__)


def _transform(M: np.ndarray, X) -> np.ndarray:
    """Points (N, 3) under the (4, 4) homogeneous map ``M``."""
    return np.asarray(X, np.float64) @ M[:3, :3].T + M[:3, 3]


def ict_scan(ict, vertices: np.ndarray | None = None):
    """ICT's outer skin (face and head-and-neck), openings closed: what the registration sees, as
    (V, F); ``vertices`` (V_ict, 3) are a deformed ICT head's (default: ICT's neutral)."""
    X = ict.vertices if vertices is None else vertices
    used, F = compact(ict.triangles[ict.part_triangles("face", "head_and_neck")], len(X))
    return close_openings(X[used].astype(np.float64), F)


def mh_scan(mh, template=None):
    """The MakeHuman head (body group), its openings closed.

    With ``template``, the body is cut at the plane of the template's neck cap (after the anchor
    similarity :func:`~sphear_core.geometry.makehuman.makehuman_alignment`), so the scan reaches
    no further down than the template (on hm08 this drops the lowest ~30 of 4,419 vertices, at
    the start of the shoulders), and its largest piece is kept.
    """
    tri = mh.triangles[mh.triangle_group == mh.group_names.index("body")]
    if template is not None:
        from sphear_core.geometry.makehuman import makehuman_alignment

        align = makehuman_alignment(template, mh)
        X = _transform(align, mh.vertices)
        cap = template.vertices[template.part_vertices("neck_cap")].astype(np.float64)
        c = cap.mean(0)
        n = np.linalg.svd(cap - c)[2][2]
        if n @ (template.vertices.mean(0) - c) < 0:
            n = -n
        tri = tri[(((X - c) @ n)[tri] > 0).all(1)]
        label = face_components(tri, len(mh.vertices))  # per triangle, as prepare_scan keeps a scan's largest piece
        tri = tri[label == np.bincount(label).argmax()]
    used, F = compact(tri, len(mh.vertices))
    return close_openings(mh.vertices[used].astype(np.float64), F)


def project_map(points: np.ndarray, normals: np.ndarray, V: np.ndarray, tris: np.ndarray, tri_ids: np.ndarray):
    """(triangle ids into the source's triangle list, bary, distance) of points projected on ``tris``."""
    _, f, b, d = SurfaceProjector(V, tris).project(points, normals, min_cos=0.0)
    return tri_ids[f], b, d


def folded_faces(P: np.ndarray, rest: np.ndarray, faces: np.ndarray, align: np.ndarray,
                 min_area_ratio: float = 0.05) -> np.ndarray:
    """(F,) bool: template faces that the map folds over or collapses.

    ``P`` are the mapped template vertices on the source (source coordinates, NaN = unmapped),
    carried into the template frame by ``align``. A face is folded when its normal points against
    the same face of the template at rest (no identity turns a face of the head inside out), and
    collapsed when its area shrinks below ``min_area_ratio`` of the rest area.
    """
    Q = _transform(align, P)
    ok = np.isfinite(Q[faces]).all(axis=(1, 2))
    Qz = np.nan_to_num(Q)
    n1 = np.cross(Qz[faces[:, 1]] - Qz[faces[:, 0]], Qz[faces[:, 2]] - Qz[faces[:, 0]])
    n0 = np.cross(rest[faces[:, 1]] - rest[faces[:, 0]], rest[faces[:, 2]] - rest[faces[:, 0]])
    s = float(np.cbrt(abs(np.linalg.det(align[:3, :3]))))
    a1, a0 = np.linalg.norm(n1, axis=1) * s ** -2, np.linalg.norm(n0, axis=1)
    flipped = (n1 * n0).sum(1) <= 0
    return ok & (flipped | (a1 < min_area_ratio * a0))


def prune_folds(tri: np.ndarray, bary: np.ndarray, SV: np.ndarray, ST: np.ndarray, rest: np.ndarray,
                faces: np.ndarray, align: np.ndarray, rings: int = 1) -> tuple[int, int]:
    """Unmap (triangle -1, in place) the vertices of folded or collapsed map faces and ``rings``
    rings of vertices around them.

    Where the registration folds (nostrils, lid and lip margins rolling into the sockets, an
    ear's rim), its projection onto the source folds too. A sample carried through the map would
    be read from the wrong places there; unmapped, those vertices move with the surrounding skin
    instead (:class:`~sphear_core.geometry.data.MapTransfer`: the affine motion of the mapped skin
    around a region plus a harmonic extension). Returns (folded faces, vertices unmapped).
    """
    n = len(rest)
    bad = folded_faces(map_points(tri[:n], bary[:n], SV, ST), rest, faces, align)
    sel = np.zeros(n, bool)
    sel[faces[bad].ravel()] = True
    for _ in range(rings):
        sel |= np.bincount(faces[sel[faces].any(1)].ravel(), minlength=n) > 0
    sel &= tri[:n] >= 0
    tri[:n][sel] = -1
    bary[:n][sel] = 0.0
    return int(bad.sum()), int(sel.sum())


def map_points(tri, bary, V, T):
    """(N, 3) points of a map (triangle ids (N,), -1 = unmapped; bary (N, 3)) on the mesh (V, T); NaN where unmapped."""
    ok = tri >= 0
    out = np.full((len(tri), 3), np.nan)
    out[ok] = np.einsum("vk,vkd->vd", bary[ok], V[T[tri[ok]]])
    return out


def build_maps(shared=None, *, steps: int = 6000, seed: int = 0, out: Path | None = None, sources=("ict", "makehuman"),
               refine_iterations: int = 12, progress_callback=None) -> dict:
    """Register the template to each source and write ``<source>_map.npz`` (a :class:`SourceMap` file) per source.

    The spherical registration gives the global correspondence; ``refine_iterations`` rounds of
    non-rigid ICP (:func:`~sphear_core.registration.nricp.nricp_deform`, started from the
    registration, the template's own shape as the smoothness prior) then take out its local
    folds (at the nostrils, lid and lip margins, ears) before the projection onto the source;
    0 skips it. Faces still folded after that are unmapped (:func:`prune_folds`).
    Template vertices without a counterpart get -1: the neck cap everywhere, the sockets on
    MakeHuman (it has none). Returns the quality report per source (also written beside each
    map as ``<source>_map_quality.json``; the registration itself goes to ``<source>_registration/``).
    """
    from sphear_core.geometry.data import SourceMap
    from sphear_core.ops.topology import vertex_normals
    from sphear_core.registration.nricp import nricp_deform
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
    for name in sources:
        V, F = ict_scan(ict) if name == "ict" else mh_scan(mh, tpl)
        t0 = time.time()
        # the refinement runs below, against the source's own triangles (not the closed scan); the landmarks as
        # detected, as the committed maps were built (before the learned correction, stop 23)
        reg = register(V, F, template=tpl, steps=steps, seed=seed, name=name, refine_iterations=0,
                       progress_callback=progress_callback, landmark_correction=False)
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
        align = reg.alignment.matrix()
        scale = float(reg.alignment.scale)
        rest = tpl.vertices[:n_skin].astype(np.float64)
        # everything in the template frame from here (barycentric coordinates do not change under a similarity)
        SV = np.asarray(SV, np.float64)
        SVt = _transform(align, SV)
        R = _transform(align, reg.vertices)[:n_skin]
        folds_registered = int(folded_faces(R, rest, skin_F, np.eye(4)).sum())
        if refine_iterations:
            R = nricp_deform(tpl, SurfaceProjector(SVt, ST[groups[0][1]]), R, outer_ids[outer_ids < n_skin],
                             iterations=refine_iterations)
        N = vertex_normals(R, skin_F)
        for ids, tris in groups:
            t, b, d = project_map(R[ids], N[ids], SVt, ST[tris], tris)
            tri[ids], bary[ids], dist[ids] = t, b, d / scale

        mapped = map_points(tri[:n_skin], bary[:n_skin], SV, ST)
        n_folded, n_pruned = prune_folds(tri, bary, SV, ST, rest, skin_F, align)
        log.info("%s map: %d folded or collapsed faces, %d vertices unmapped around them", name, n_folded, n_pruned)
        kept = tri[:n_skin] >= 0
        if name == "ict":  # the template was built on ICT's surface: its exact map is the ground truth
            ref = SourceMap.from_template_ict(tpl)
            ref_label = "exact map"
        else:  # no ground truth: compare with the NR-ICP stand-in the current training data used
            from sphear_core.geometry.makehuman import crude_template_map

            ref = crude_template_map(tpl, mh)
            ref_label = "NR-ICP stand-in map"
        truth = map_points(ref.triangle[:n_skin], ref.bary[:n_skin], SV, ST)
        ok = np.isfinite(truth[:, 0]) & np.isfinite(mapped[:, 0])
        e = np.linalg.norm(mapped[ok] - truth[ok], axis=1) * 1e3
        face_ok = np.isin(np.nonzero(ok)[0], face_ids)
        kept_ok = kept[ok]
        ref_folded = int(folded_faces(truth, rest, skin_F, ref.alignment).sum())
        quality = {"compared_with": ref_label, "vs_reference_mm_mean": float(e.mean()),
                   "vs_reference_mm_median": float(np.median(e)), "vs_reference_face_mm_mean": float(e[face_ok].mean()),
                   "vs_reference_kept_mm_mean": float(e[kept_ok].mean()),
                   "vs_reference_kept_face_mm_mean": float(e[kept_ok & face_ok].mean()),
                   "reference_folded_faces": ref_folded,
                   "template_to_scan_mm_mean": reg.metrics["template_to_scan_mm"]["mean"],
                   "scan_to_template_mm_mean": reg.metrics["scan_to_template_mm"]["mean"],
                   "projection_mm_mean": float(np.nanmean(dist) * 1e3),
                   "mapped_vertices": int((tri >= 0).sum()), "landmarks_used": reg.metrics["landmarks"]["used"],
                   "folded_faces_registration": folds_registered, "refine_iterations": refine_iterations,
                   "folded_faces": n_folded, "unmapped_around_folds": n_pruned,
                   "seconds": round(time.time() - t0, 1), "steps": steps}
        report[name] = quality
        log.info("%s map: %s", name, quality)
        if out is not None:
            out = Path(out)
            out.mkdir(parents=True, exist_ok=True)
            smap = SourceMap(tri, bary, {"ict": "ict_facekit_light", "makehuman": "makehuman_hm08"}[name], align)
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
    ap.add_argument("--refine-iterations", type=int, default=12,
                    help="non-rigid ICP rounds after the registration that take out its local folds (0: none)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    rep = build_maps(args.shared, steps=args.steps, seed=args.seed, out=Path(args.out),
                     sources=tuple(x for x in args.sources.split(",") if x), refine_iterations=args.refine_iterations)
    print(json.dumps(rep, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Checks of the template's invariants, collected into one JSON-friendly report."""

from __future__ import annotations

import numpy as np

from sphear_core.errors import InputError
from sphear_core.ops.topology import manifold_report
from sphear_core.template.uv import overlapping_faces, signed_uv_areas


def mean_edge_mm(V, F) -> float:
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    return float(np.linalg.norm(V[e[:, 0]] - V[e[:, 1]], axis=1).mean() * 1e3)


def template_report(t, landmarks: bool = True, shared=None) -> dict:
    """Counts, topology, density, UV, rig and landmark figures of template ``t``."""
    rep: dict = {"template_hash": t.hash}
    skin = manifold_report(t.faces[t.skin_faces])
    rep["vertices"] = int(t.n_vertices)
    rep["faces"] = int(len(t.faces))
    rep["joints"] = int(t.n_joints)
    rep["skin"] = {"vertices": skin.n_vertices, "faces": skin.n_faces, "euler": skin.euler,
                   "boundary_edges": skin.boundary_edges, "nonmanifold_edges": skin.nonmanifold_edges,
                   "inconsistent_edges": skin.inconsistent_edges, "components": skin.components}
    V = t.vertices.astype(np.float64)
    rep["mean_edge_mm"] = {p: round(mean_edge_mm(V, t.faces[t.part_faces(p)]), 2)
                           for p in ("face", "lips", "ear_left", "scalp", "neck")}
    area = signed_uv_areas(t.uv.astype(np.float64), t.face_uv)
    rep["uv"] = {"flipped_or_degenerate": int((area <= 0).sum()),
                 "face_chart_faces": int(len(t.arrays["face_chart_faces"])),
                 "overlap_fraction": round(overlapping_faces(t.uv, t.face_uv, 1024)[1], 6)}
    w = t.weights
    rep["weights"] = {"max_sum_error": float(np.abs(w.sum(1) - 1).max()), "min": float(w.min())}
    rep["part_counts"] = {n: int(len(t.part_vertices(n))) for n in t.part_names}
    ok = (skin.euler == 2 and skin.closed_manifold and 10000 <= skin.n_vertices <= 14000
          and rep["uv"]["flipped_or_degenerate"] == 0 and rep["weights"]["max_sum_error"] < 1e-5)
    if shared is not None or landmarks:
        from sphear_core.template.sources import load_ict

        try:
            from sphear_core.template.validate import check_landmarks68

            e68 = check_landmarks68(t, load_ict(shared))
            rep["landmarks68_error_mm"] = {"median": float(np.median(e68)), "max": float(e68.max())}
            ok &= float(e68.max()) <= 1.0
        except InputError as exc:  # source data missing: report it instead of failing
            rep["landmarks68_error_mm"] = f"not checked: {exc}"
    if landmarks:
        from sphear_core.template.validate import check_landmarks478

        chk = check_landmarks478(t)
        rep["landmarks478_error_mm"] = {"median": chk.median_mm, "p90": float(np.nanpercentile(chk.error_mm, 90)),
                                        "groups": {k: round(v, 2) for k, v in chk.group_median_mm.items()},
                                        "views_detected": f"{chk.detected_views}/{chk.n_views}"}
        ok &= chk.median_mm <= 5.0
    rep["ok"] = bool(ok)
    return rep

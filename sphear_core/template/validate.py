"""Independent checks of the template's embedded landmarks.

The 478 FaceMesh landmarks are placed geometrically (canonical-face fit, see
:mod:`sphear_core.template.landmark_fit`). Here they are checked against what MediaPipe's
FaceMesh actually detects on renders of the template, triangulated from several views.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sphear_core.template.sheet import PART_COLORS


@dataclass(frozen=True)
class LandmarkCheck:
    error_mm: np.ndarray  # (478,) distance embedded <-> triangulated detection, NaN where not triangulated
    median_mm: float
    group_median_mm: dict
    detected_views: int
    n_views: int
    result: object  # the MultiViewLandmarks


def render_colors(template) -> np.ndarray:
    """Vertex colours that give the detector a face to read: skin, darker lips, white sclera, dark iris."""
    cols = dict(PART_COLORS)
    skin = (0.80, 0.62, 0.52)
    for p in ("face", "ear_left", "ear_right", "scalp", "neck", "neck_cap"):
        cols[p] = skin
    cols["lips"] = (0.68, 0.40, 0.38)
    cols["iris_left"] = cols["iris_right"] = (0.28, 0.18, 0.12)
    lut = np.array([cols.get(n, (0.7, 0.7, 0.7)) for n in template.part_names])
    c = lut[template.vertex_part].copy()
    brow = template.arrays["eyebrow_mask"]
    c[brow] = (0.35, 0.25, 0.2)
    return c


def check_landmarks478(template, vertices=None, n_views: int = 16, size: int = 512) -> LandmarkCheck:
    """Render ``n_views`` views, detect FaceMesh, triangulate, and compare with the embedded 478 points."""
    from sphear_core.landmarks.multiview import default_views, detect_landmarks_multiview

    V = template.vertices if vertices is None else vertices
    hide = [template.part_id(p) for p in ("cornea_left", "cornea_right")]
    F = template.faces[~np.isin(template.face_part, hide)]
    cams = default_views(V[template.part_vertices("face", "lips", "scalp", "ear_left", "ear_right")], n_views,
                         width=size, height=size)
    res = detect_landmarks_multiview(V, F, cams, vertex_colors=render_colors(template))
    emb = template.landmark_points(V, "478")
    err = np.linalg.norm(res.points3d - emb, axis=1) * 1e3
    err[~res.valid] = np.nan
    groups = {k: float(np.nanmedian(err[v])) for k, v in template.landmark_groups.items()}
    return LandmarkCheck(err, float(np.nanmedian(err)), groups, int(res.detected.sum()), len(cams), res)


def check_landmarks68(template, ict) -> np.ndarray:
    """Distances (68,) in mm between the embedded iBUG-68 points and ICT-FaceKit's own landmark vertices."""
    emb = template.landmark_points(template.vertices, "68")
    return np.linalg.norm(emb - ict.vertices[ict.landmarks68_vertex], axis=1) * 1e3

"""The template's landmarks as FaceMesh sees them: the template side of automatic registration.

A scan's automatic landmarks come from FaceMesh on renders of the scan. FaceMesh has its own
systematic offsets from the template's defined 478 points (on these untextured, hairless
renders it puts the brows 6-9 mm and the face oval about 7 mm away from them). Registering
FaceMesh points on the scan to the *defined* points on the template builds those offsets into
the correspondence. The detector-consistent template landmarks are found by the same pipeline
as a scan's (16 renders of the template's outer skin, FaceMesh, robust triangulation) and then
snapped onto the template skin, so both sides of ``L_lmks`` carry the same detector bias and it
cancels. Measured on two clean ICT benchmark targets (snapped scan landmarks vs ground truth):
3.32 / 3.68 mm mean against these points, 4.21 / 3.66 mm against the defined ones; brows
2.0-3.2 mm instead of 5.2-8.8 mm.

The result is stored as (template face, barycentric) per landmark, computed once for a template
and committed (``assets/registration/template_facemesh_landmarks.npz``); a file for another
template is refused. Rebuild it with ``sphear template-landmarks`` (after a template rebuild).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sphear_core.errors import TemplateMismatchError

log = logging.getLogger(__name__)

ASSET = Path(__file__).resolve().parents[1] / "assets" / "registration" / "template_facemesh_landmarks.npz"
COMPONENT = "template_facemesh_landmarks"
# A FaceMesh point this far from the template's own definition of it is not anchored to a surface
# feature on these renders (19 of 468 points with the symmetric detector lights, mostly on the
# face oval; 41 with the renderer's one-sided key light, which misplaced the dim temple by
# 11-20 mm). On the benchmark scans such points were the worst detected (12-13 mm), so
# registration leaves them out.
RELIABLE_OFFSET_M = 0.010


@dataclass(frozen=True)
class SurfaceLandmarks:
    """Landmarks attached to the template: ``face`` (L,) template face ids, ``bary`` (L, 3), ``valid`` (L,)."""

    face: np.ndarray
    bary: np.ndarray
    valid: np.ndarray

    def reliable(self, template, max_offset_m: float = RELIABLE_OFFSET_M) -> "SurfaceLandmarks":
        """The same landmarks with ``valid`` False where a point lies more than ``max_offset_m``
        from the template's defined landmark of the same index."""
        P = self.points(template.vertices, template.faces)
        D = template.landmark_points(np.asarray(template.vertices, np.float64), "478")
        with np.errstate(invalid="ignore"):
            near = np.linalg.norm(P - D, axis=1) <= max_offset_m
        return SurfaceLandmarks(self.face, self.bary, self.valid & near)

    def points(self, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """(L, 3) positions on ``vertices`` (the template's or a registered copy), NaN where not valid."""
        P = np.einsum("lk,lkd->ld", self.bary, np.asarray(vertices, np.float64)[np.asarray(faces)[self.face]])
        return np.where(self.valid[:, None], P, np.nan)


def compute_template_facemesh_landmarks(template, vertex_colors=None) -> SurfaceLandmarks:
    """Run the automatic landmark pipeline on the template's outer skin and snap onto it (~15 s).

    ``vertex_colors``: a colour per vertex of the rendered surface (``prior.template_surface``'s V);
    by default the renders' uniform skin tone (the committed file)."""
    from sphear_core.landmarks.multiview import default_views, detect_landmarks_multiview
    from sphear_core.ops.proximity import snap_to_surface
    from sphear_core.registration.prior import template_surface
    from sphear_core.template.parts import OUTER_SKIN_PARTS

    V, F, _, _ = template_surface(template)
    mv = detect_landmarks_multiview(V, F, default_views(V), vertex_colors=vertex_colors)
    P = np.where(mv.valid[:, None], mv.points3d.astype(np.float64), np.nan)
    fid = template.part_faces(*OUTER_SKIN_PARTS)
    _, f, b, _ = snap_to_surface(P, template.vertices, template.faces[fid])
    valid = np.isfinite(P).all(1)
    face = np.where(valid, fid[np.maximum(f, 0)], 0)
    bary = np.where(valid[:, None], b, 1.0 / 3.0)
    log.info("template FaceMesh landmarks: %d of %d triangulated", int(valid.sum()), len(valid))
    return SurfaceLandmarks(face.astype(np.int64), bary.astype(np.float64), valid)


def save_template_facemesh_landmarks(path, template, lm: SurfaceLandmarks) -> Path:
    from sphear_core.io.modelfile import save_model_file

    return save_model_file(path, {"face": lm.face, "bary": lm.bary, "valid": lm.valid}, component=COMPONENT,
                           template_hash=template.hash,
                           extra={"how": "16 renders of the outer skin, FaceMesh 0.10.21, triangulation, snap"})


def template_facemesh_landmarks(template, path=None) -> SurfaceLandmarks:
    """The detector-consistent landmarks of ``template``: the committed file when it was made for
    this template, else computed now (and not written). A given ``path`` must match the template."""
    from sphear_core.io.modelfile import load_model_file

    p = Path(path) if path is not None else ASSET
    if p.is_file() or path is not None:  # a given path that does not exist is an error
        try:
            mf = load_model_file(p, component=COMPONENT, template_hash=template.hash)
        except TemplateMismatchError:
            if path is not None:
                raise
            log.warning("%s was made for another template; computing its FaceMesh landmarks now", p)
        else:
            return SurfaceLandmarks(np.asarray(mf["face"], np.int64), np.asarray(mf["bary"], np.float64),
                                    np.asarray(mf["valid"], bool))
    return compute_template_facemesh_landmarks(template)


def reliable_points(template) -> np.ndarray:
    """(478, 3) the template's detector-consistent landmarks (:func:`template_facemesh_landmarks`)
    at its own vertices, NaN where FaceMesh did not find them or they are not reliable
    (:meth:`SurfaceLandmarks.reliable`): the template side of automatic registration."""
    return template_facemesh_landmarks(template).reliable(template).points(template.vertices, template.faces)

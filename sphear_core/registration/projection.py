"""Final surface projection of a registration onto its scan (a post-process; not in the paper).

The spherical registration R = g(f(V_t, c_t), c_s) lies on the decoder's surface, which matches
the scan only as well as the embedding reconstructs it (a few tenths of a millimetre, more at the
nostrils and ears). :func:`project_onto_scan` moves each registered vertex to the closest scan
point when that point is near (``max_distance``), on a compatibly oriented face and not at a hole's
border; every other vertex (over holes, or too far) follows by a harmonic extension of its
neighbours' displacements, so the mesh stays smooth. The correspondence barely moves (the shift is
along the normal, a fraction of a millimetre); the surface fit becomes the scan's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sphear_core._checks import check_shape
from sphear_core.errors import InputError

MAX_DISTANCE_M = 2e-3
MIN_COS = 0.5
PASSES = 3
PROJECT_MODES = ("scan", "none")


@dataclass(frozen=True)
class ProjectionReport:
    snapped: int  # vertices moved onto the scan
    extended: int  # vertices moved by the harmonic extension (too far, on a hole border, facing away)
    mean_shift_mm: float
    max_shift_mm: float

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def _border_faces(F: np.ndarray, n: int) -> np.ndarray:
    """(M,) bool: faces touching a boundary vertex of the scan (an edge used by one face)."""
    from sphear_core.ops.topology import unique_edges

    edges, counts = unique_edges(F)
    border = np.zeros(n, bool)
    border[edges[counts == 1].ravel()] = True
    return border[F].any(1)


def project_onto_scan(R, faces, scan_V, scan_F, *, max_distance: float = MAX_DISTANCE_M,
                      min_cos: float = MIN_COS, passes: int = PASSES) -> tuple[np.ndarray, ProjectionReport]:
    """Snap registered vertices onto the scan surface, extending the snaps smoothly elsewhere.

    R (N, 3) registered vertices and ``faces`` (M, 3) their triangles (outward normals); scan_V
    (S, 3), scan_F (K, 3). ``max_distance`` in the units of R (metres). A vertex snaps when its
    closest scan point, among faces whose normal is within ``min_cos`` of the vertex normal, is
    nearer than ``max_distance`` and not on a face touching a hole's border. Vertices that no face
    uses do not move. Each of ``passes`` rounds starts from the previous one's result, so a vertex
    that the extension brought within reach snaps in the next (clean ICT target: scan->template
    0.49 mm unprojected, 0.30 / 0.27 / 0.25 mm after 1 / 2 / 3 passes; correspondence error
    3.33 -> 3.29 mm). Returns ``(projected (N, 3), ProjectionReport)`` (report of the last pass;
    shifts measured from the input).
    """
    from sphear_core.ops.proximity import ExactSurfaceProjector
    from sphear_core.ops.topology import face_normals

    R = np.asarray(R, np.float64)
    check_shape(R, "R", (None, 3))
    F = np.asarray(faces, np.int64)
    check_shape(F, "faces", (None, 3))
    sV, sF = np.asarray(scan_V, np.float64), np.asarray(scan_F, np.int64)
    if not max_distance > 0 or not -1.0 <= min_cos < 1.0 or int(passes) < 1:
        raise InputError(f"need max_distance > 0, -1 <= min_cos < 1 and passes >= 1, got {max_distance}, "
                         f"{min_cos}, {passes}")
    if not np.isfinite(R).all():
        raise InputError("R has NaN or inf vertices")
    used = np.zeros(len(R), bool)
    used[F.ravel()] = True
    proj = ExactSurfaceProjector(sV, sF)
    scan_n = face_normals(sV, sF)
    border = _border_faces(sF, len(sV))
    X, signs = R, (1.0, -1.0)  # a scan with inward normals is handled like an outward one
    for _ in range(int(passes)):
        X, ok, free, sign = _project_once(X, F, used, proj, scan_n, border, max_distance, min_cos, signs)
        signs = (sign,)  # the scan's orientation, found in the first pass
    shift = np.linalg.norm(X - R, axis=1)[used] * 1e3
    report = ProjectionReport(snapped=int(ok.sum()), extended=int(len(free)),
                              mean_shift_mm=float(shift.mean()) if len(shift) else 0.0,
                              max_shift_mm=float(shift.max()) if len(shift) else 0.0)
    return X, report


def _project_once(R, F, used, proj, scan_n, border, max_distance, min_cos, signs):
    """One snap + harmonic-extension round, trying the scan normals times each of ``signs``;
    returns (moved R, snapped mask, extended ids, the sign that snapped most)."""
    from sphear_core.ops.topology import vertex_normals
    from sphear_core.template.rig import cotangent_laplacian, harmonic_fill

    nrm = vertex_normals(R, F)
    best = None
    for sign in signs:
        p, f, _, d = proj.project(R, normals=sign * nrm, min_cos=min_cos)
        ok = used & (d < max_distance) & ~border[f] & ((scan_n[f] * sign * nrm).sum(1) > min_cos)
        if best is None or ok.sum() > best[1].sum():
            best = (p, ok, sign)
    p, ok, sign = best
    D = np.zeros_like(R)
    D[ok] = p[ok] - R[ok]
    free = np.nonzero(used & ~ok)[0]
    if len(free) and ok.any():
        # harmonic extension (cotangent Laplacian on R), slightly damped so a region with no snapped
        # vertex nearby relaxes to no shift instead of being singular
        D[free] = harmonic_fill(cotangent_laplacian(R, F), np.nonzero(ok)[0], free, D[ok], damping=1e-6)
    return R + D, ok, free, sign

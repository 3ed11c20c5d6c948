"""Non-rigid ICP of the template skin onto a surface, with the template's own shape as the prior.

Used after the spherical registration (:func:`sphear_core.registration.pipeline.refine_nricp`,
:mod:`sphear_core.registration.source_maps`) and, from the template at rest, for the older
MakeHuman stand-in map (:func:`sphear_core.geometry.makehuman.crude_template_map`).
"""

from __future__ import annotations

import numpy as np

COVER_GATE_M = 1e-3  # a scan point farther than this from the deformed skin pulls it (the coverage term)
COVER_MAX_M = 1e-2  # ... unless it is farther than this (a part of the scan the template does not model)


def nricp_deform(template, proj, x: np.ndarray, ids: np.ndarray, *, iterations: int = 12,
                 stiffness=(30.0, 1.0), exclude_faces: np.ndarray | None = None,
                 cover: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Non-rigid ICP of the template skin ``x`` (Vs, 3) onto a surface (``proj``: a surface
    projector, in the template frame), its vertices ``ids`` pulled to their closest points.

    Each iteration takes normal-compatible, distance-gated closest points and solves
    ``min sum_v w_v |x_v - c_v|^2 + lam |L (x - x_rest)|^2`` (uniform Laplacian of the template
    skin, so the template's own detail is the prior) with ``lam`` decaying from ``stiffness[0]``
    to ``stiffness[1]``, plus a weak pull to the previous iterate. ``exclude_faces`` (bool per
    face of ``proj``): closest points on those faces do not pull (a scan's hole borders).
    Returns the deformed skin.
    """
    from scipy.sparse import diags
    from scipy.sparse.linalg import factorized

    from sphear_core.geometry.data import skin_adjacency
    from sphear_core.ops.topology import vertex_normals
    from sphear_core.registration.projection import _border_faces

    faces = template.faces[template.skin_faces]
    n = template.n_skin_vertices
    A = skin_adjacency(faces, n)
    deg = np.asarray(A.sum(1)).ravel()
    L = (diags(deg) - A).tocsr()
    x0 = template.vertices[:n].astype(np.float64)
    if cover is not None:
        inside = np.zeros(n, bool)
        inside[ids] = True
        outer_F = faces[inside[faces].all(1)]
        interior = ~_border_faces(outer_F, n)  # outer-skin faces off its border (neck, openings)
    for it in range(iterations):
        lam = stiffness[0] * (stiffness[1] / stiffness[0]) ** (it / max(iterations - 1, 1))
        nrm = vertex_normals(x, faces)
        cp, f, _, dist = proj.project(x[ids], nrm[ids], min_cos=0.2)
        gate = dist < max(0.02, 3.0 * np.median(dist))
        if exclude_faces is not None:
            gate &= ~exclude_faces[f]
        w = np.zeros(n)
        w[ids[gate]] = 1.0
        target = x.copy()
        target[ids] = cp
        M = diags(w + 1e-3) + lam * (L.T @ L)
        rhs = w[:, None] * target + 1e-3 * x + lam * (L.T @ (L @ x0))
        if cover is not None:
            C, points = _coverage_rows(x, outer_F, interior, *cover)
            M = M + C.T @ C
            rhs = rhs + C.T @ points
        solve = factorized(M.tocsc())
        x = np.stack([solve(rhs[:, k]) for k in range(3)], 1)
    return x


def _coverage_rows(x, outer_F, interior, points, normals):
    """(C (K', n) sparse, targets (K', 3)): the barycentric rows of the skin points that the scan
    points not yet covered pull, and those scan points (see :func:`nricp_deform`'s ``cover``)."""
    from scipy.sparse import csr_matrix

    from sphear_core.ops.proximity import ExactSurfaceProjector
    from sphear_core.ops.topology import face_normals

    _, f, bary, dist = ExactSurfaceProjector(x, outer_F).project(points, normals, min_cos=0.5)
    fn = face_normals(x, outer_F[f])
    k = np.nonzero((dist > COVER_GATE_M) & (dist < COVER_MAX_M) & interior[f]
                   & ((fn * normals).sum(1) > 0.5))[0]  # projection falls back to any face
    rows = np.repeat(np.arange(len(k)), 3)
    C = csr_matrix((bary[k].ravel(), (rows, outer_F[f[k]].ravel())), shape=(len(k), len(x)))
    return C, points[k]

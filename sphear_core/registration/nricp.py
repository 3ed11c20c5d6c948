"""Non-rigid ICP of the template skin onto a surface, with the template's own shape as the prior.

Used after the spherical registration (:func:`sphear_core.registration.pipeline.refine_nricp`,
:mod:`sphear_core.registration.source_maps`) and, from the template at rest, for the older
MakeHuman stand-in map (:func:`sphear_core.geometry.makehuman.crude_template_map`).
"""

from __future__ import annotations

import numpy as np


def nricp_deform(template, proj, x: np.ndarray, ids: np.ndarray, *, iterations: int = 12,
                 stiffness=(30.0, 1.0), exclude_faces: np.ndarray | None = None) -> np.ndarray:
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

    faces = template.faces[template.skin_faces]
    n = template.n_skin_vertices
    A = skin_adjacency(faces, n)
    deg = np.asarray(A.sum(1)).ravel()
    L = (diags(deg) - A).tocsr()
    x0 = template.vertices[:n].astype(np.float64)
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
        M = (diags(w + 1e-3) + lam * (L.T @ L)).tocsc()
        solve = factorized(M)
        rhs = w[:, None] * target + 1e-3 * x + lam * (L.T @ (L @ x0))
        x = np.stack([solve(rhs[:, k]) for k in range(3)], 1)
    return x

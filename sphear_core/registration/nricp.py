"""Non-rigid ICP of the template skin onto a surface, with the template's own shape as the prior.

Used after the spherical registration (:func:`sphear_core.registration.pipeline.refine_nricp`,
:mod:`sphear_core.registration.source_maps`) and, from the template at rest, for the older
MakeHuman stand-in map (:func:`sphear_core.geometry.makehuman.crude_template_map`).
"""

from __future__ import annotations

import logging

import numpy as np

from sphear_core.errors import InputError

log = logging.getLogger(__name__)

COVER_GATE_M = 1e-3  # a scan point farther than this from the deformed skin pulls it (the coverage term)
COVER_MAX_M = 1e-2  # ... unless it is farther than this (a part of the scan the template does not model)


def nricp_deform(template, proj, x: np.ndarray, ids: np.ndarray, *, iterations: int = 12,
                 stiffness=(30.0, 1.0), exclude_faces: np.ndarray | None = None,
                 cover: tuple[np.ndarray, np.ndarray] | None = None, point_weight: float | None = None) -> np.ndarray:
    """Non-rigid ICP of the template skin ``x`` (Vs, 3) onto a surface (``proj``: a surface
    projector, in the template frame), its vertices ``ids`` pulled to their closest points.

    Each iteration takes normal-compatible, distance-gated closest points and solves
    ``min sum_v w_v |x_v - c_v|^2 + lam |L (x - x_rest)|^2`` (uniform Laplacian of the template
    skin, so the template's own detail is the prior) with ``lam`` decaying from ``stiffness[0]``
    to ``stiffness[1]``, plus a weak pull to the previous iterate. ``exclude_faces`` (bool per
    face of ``proj``): closest points on those faces do not pull (a scan's hole borders).
    ``point_weight``: None pulls each vertex to its closest point, ``w_v |d_v|^2`` with ``d_v = x_v
    - c_v`` (point-to-point); a number ``b`` pulls it to the plane there instead, ``w_v ((n_v .
    d_v)^2 + b |d_v|^2)`` with ``n_v`` the surface's normal at ``c_v`` (point-to-plane): a move
    along the surface costs b of what it costs point-to-point, so the prior sets where the vertex
    lies on it.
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
    LtL = (L.T @ L).tocsr()  # the prior's operator, the same every round
    if point_weight is not None:
        try:
            ok = not isinstance(point_weight, bool) and np.isfinite(float(point_weight)) and float(point_weight) >= 0
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise InputError(f"point_weight must be None or a number >= 0, got {point_weight!r}")
        point_weight = float(point_weight)
        from sphear_core.ops.topology import face_normals

        surface_normals = face_normals(proj.vertices, proj.faces)
    else:
        prior_rhs = L.T @ (L @ x0)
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
        C, points = _coverage_rows(x, outer_F, interior, *cover) if cover is not None else (None, None)
        if point_weight is None:
            w = np.zeros(n)
            w[ids[gate]] = 1.0
            target = x.copy()
            target[ids] = cp
            M = diags(w + 1e-3) + lam * LtL
            rhs = w[:, None] * target + 1e-3 * x + lam * prior_rhs
            if C is not None:
                M = M + C.T @ C
                rhs = rhs + C.T @ points
            solve = factorized(M.tocsc())
            x = np.stack([solve(rhs[:, k]) for k in range(3)], 1)
        else:
            x = _plane_step(x, x0, LtL, lam, ids[gate], cp[gate], surface_normals[f[gate]], point_weight, C, points)
    return x


def _plane_step(x, x0, LtL, lam, v, c, normals, point_weight, C, points, *, rtol: float = 1e-10,
                max_rounds: int = 1000):
    """One round of :func:`nricp_deform` with the point-to-plane data term. Each pulled vertex's
    3 x 3 block ``n n^T + b I`` couples its coordinates, so the system is solved by conjugate
    gradients from the current skin, preconditioned by the per-coordinate system with the block
    replaced by its mean eigenvalue (a factorisation of the size point-to-point uses; the prior,
    which dominates, is exact in it). Relative residual ``rtol``."""
    from scipy.sparse import diags
    from scipy.sparse.linalg import factorized

    n = len(x)
    K = 1e-3 * diags(np.ones(n)) + lam * LtL
    rhs = 1e-3 * x + lam * (LtL @ x0)
    if C is not None:
        K = K + C.T @ C
        rhs = rhs + C.T @ points
    def block(Y):  # each pulled vertex's 3 x 3 block (n n^T + b I) applied to its row of Y
        return normals * (normals * Y).sum(1, keepdims=True) + point_weight * Y

    rhs[v] += block(c)

    def apply(X):
        out = K @ X
        out[v] += block(X[v])
        return out

    mean = np.zeros(n)
    mean[v] = (1.0 + 3.0 * point_weight) / 3.0
    solve = factorized((K + diags(mean)).tocsc())

    def precondition(R):
        return np.stack([solve(R[:, k]) for k in range(3)], 1)

    X = x.copy()
    r = rhs - apply(X)
    z = precondition(r)
    p = z.copy()
    rz = (r * z).sum()
    stop = rtol * np.linalg.norm(rhs)
    for _ in range(max_rounds):
        if np.linalg.norm(r) <= stop:
            break
        Ap = apply(p)
        alpha = rz / (p * Ap).sum()
        X += alpha * p
        r -= alpha * Ap
        z = precondition(r)
        rz, rz_old = (r * z).sum(), rz
        p = z + (rz / rz_old) * p
    else:
        log.warning("non-rigid ICP: the point-to-plane round stopped after %d conjugate-gradient steps at a relative "
                    "residual of %.1e (asked for %.0e)", max_rounds, np.linalg.norm(r) / np.linalg.norm(rhs), rtol)
    return X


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

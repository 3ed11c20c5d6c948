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


PRIORS = ("laplacian", "deformation", "rigid")
# The deformation prior's pull of each triangle's deformation gradient to the identity, relative to the pull
# of neighbouring gradients to each other. Chosen at stop 24 on two ICT heads that are no benchmark target
# (clean_neutral_100, clean_expr_100) from their SR results: face correspondence after register()'s ICP
# 0.003 / 0.01 / 0.03 / 0.1 / 0.3: 1.357 / 1.259 / 1.198 / 1.251 / 1.381 mm (the Laplacian prior 1.448).
IDENTITY_WEIGHT = 0.03
# The rigid prior's pull of each gradient to its nearest rotation, on the same scale. Chosen at stop 31 on the
# six tuning heads of index 100 (noise, holes, clean; neutral and expression; no benchmark target) from their SR
# results: face correspondence after register()'s ICP, mean of the six, 0.03 / 0.1 / 0.3: 1.494 / 1.418 / 1.429 mm
# (the deformation prior 1.519; docs/registration.md, *Its prior*).
ROTATION_WEIGHT = 0.1


def check_weight(w, name: str) -> None:
    """Refuse, by ``name``, a weight that is not a finite number >= 0 (a bool or a string is not one)."""
    number = not isinstance(w, bool) and isinstance(w, (int, float, np.integer, np.floating))
    if not (number and np.isfinite(w) and w >= 0):
        raise InputError(f"{name} must be a number >= 0, got {w!r}")


def _per_landmark(a, k: int, name: str, ok, rule: str) -> np.ndarray:
    """``a`` as k floats, one per landmark; refused, by ``name``, unless it is k numbers each passing ``ok``."""
    a = np.asarray(a)
    if a.shape != (k,) or not np.issubdtype(a.dtype, np.number) or a.dtype == bool or not np.all(ok(a)):
        raise InputError(f"{name} must be {k} numbers {rule}, one per landmark, got shape {a.shape} {a.dtype}")
    return a.astype(np.float64)


def check_weights(w, k: int, name: str) -> np.ndarray:
    """``w`` as k float weights, one per item; refused, by ``name``, unless it is k finite numbers >= 0."""
    return _per_landmark(w, k, name, lambda a: np.isfinite(a) & (a >= 0), ">= 0")


def check_scales(s, k: int, name: str) -> np.ndarray:
    """``s`` as k float scales, one per landmark; refused, by ``name``, unless each is a number > 0 (inf: none)."""
    return _per_landmark(s, k, name, lambda a: ~np.isnan(a) & (a > 0), "> 0 (inf: not down-weighted)")


def nricp_deform(template, proj, x: np.ndarray, ids: np.ndarray, *, iterations: int = 12,
                 stiffness=(30.0, 1.0), exclude_faces: np.ndarray | None = None,
                 cover: tuple[np.ndarray, np.ndarray] | None = None, point_weight: float | None = None,
                 prior: str = "laplacian", identity_weight: float | None = None,
                 landmarks: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                 landmark_weight: float | np.ndarray = 1.0,
                 landmark_scale: float | np.ndarray | None = None) -> np.ndarray:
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
    ``prior``: "laplacian" is the above; "deformation" replaces ``|L (x - x_rest)|^2`` by the
    deformation-gradient prior of Sumner & Popovic (2004) (:func:`deformation_prior`): the
    gradients of adjacent triangles alike, each pulled to the identity by ``identity_weight``. A
    similarity of the template costs it nothing but that pull, where the Laplacian prior charges
    each vertex its turned and scaled Laplacian coordinate; so, free to slide along the scan, the
    skin drifts less from where a correspondence that changes the head's shape smoothly puts it.
    "rigid" is that prior with each gradient pulled, by ``identity_weight``, to its nearest rotation
    instead of the identity, found anew each round from the current skin (the as-rigid-as-possible
    local step of Sorkine & Alexa 2007, on deformation gradients): a turned patch (a cheek that faces
    another way on this head, an open jaw) costs nothing, a stretched or sheared one does.
    ``identity_weight`` None: :data:`IDENTITY_WEIGHT` for "deformation", :data:`ROTATION_WEIGHT` for "rigid".
    ``landmarks`` ``(vertex_ids (K, 3), bary (K, 3), points (K, 3))``: points on the template skin
    (barycentric in the skin triangles ``vertex_ids``) each pulled to its point (same frame as
    ``x``) every round, ``landmark_weight * |sum_i bary_i x_i - point|^2`` (a vertex's own
    point-to-point pull is 1; ``landmark_weight`` one number, or one per landmark (K,)), where the
    closest points cannot say where on the scan a part goes (an open mouth's lips,
    :func:`sphear_core.registration.pipeline.refine_nricp`).
    ``landmark_scale`` (m; one number, or one per landmark, ``inf`` for none; None: none): each round
    a landmark's weight is multiplied by ``1 / (1 + (r / s)^2)``, ``r`` its distance from its point
    at the current skin (iteratively reweighted least squares of a Cauchy loss), so that a landmark
    the scan and the prior keep far from its point pulls less than one they agree with.
    Returns the deformed skin.
    """
    from scipy.sparse import csr_matrix, diags, hstack, vstack
    from scipy.sparse.linalg import factorized

    from sphear_core.geometry.data import skin_adjacency
    from sphear_core.ops.topology import vertex_normals
    from sphear_core.registration.projection import _border_faces

    faces = template.faces[template.skin_faces]
    n = template.n_skin_vertices
    x0 = template.vertices[:n].astype(np.float64)
    if prior in ("deformation", "rigid"):
        if identity_weight is None:
            identity_weight = IDENTITY_WEIGHT if prior == "deformation" else ROTATION_WEIGHT
        check_weight(identity_weight, "identity_weight")
    pull = None  # the rigid prior's (gradient rows, triangle sizes): its rest moves every round
    if prior == "laplacian":
        A = skin_adjacency(faces, n)
        L = (diags(np.asarray(A.sum(1)).ravel()) - A).tocsr()
        Q, z0 = (L.T @ L).tocsr(), x0  # the prior's operator and rest, the same every round
        z = np.asarray(x, np.float64)
    elif prior in ("deformation", "rigid"):
        Q, z0, Id, h = _deformation_prior(x0, faces, identity_weight)
        pull = (Id, h) if prior == "rigid" else None
        z = np.concatenate([x, _fourth_vertices(np.asarray(x, np.float64), faces)])  # each triangle's fourth vertex
    else:
        raise InputError(f"prior must be one of {PRIORS}, got {prior!r}")
    N = len(z0)  # unknowns: the skin's n vertices first, then any the prior adds
    prior_rhs = Q @ z0 if pull is None else None  # the prior's linear term: it is least at z0 (rigid: each round)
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
    if cover is not None:
        inside = np.zeros(n, bool)
        inside[ids] = True
        outer_F = faces[inside[faces].all(1)]
        interior = ~_border_faces(outer_F, n)  # outer-skin faces off its border (neck, openings)
    marks = _landmark_rows(landmarks, landmark_weight, n)
    robust = None
    if marks is not None and landmark_scale is not None:
        k = len(marks[1])
        scale = check_scales(np.broadcast_to(landmark_scale, (k,)) if np.ndim(landmark_scale) == 0 else landmark_scale,
                             k, "landmark_scale")
        robust = (marks, np.sqrt(np.broadcast_to(np.asarray(landmark_weight, np.float64), (k,))), scale)
    reuse: dict = {}  # the point-to-plane rounds' preconditioner
    for it in range(iterations):
        lam = stiffness[0] * (stiffness[1] / stiffness[0]) ** (it / max(iterations - 1, 1))
        if pull is not None:
            # each gradient's pull to its nearest rotation (the gradients' differences are 0 at the rest, so
            # that is all of the linear term)
            prior_rhs = identity_weight * (pull[0].T @ _rotation_rows(pull[0] @ z, pull[1]))
        x = z[:n]
        nrm = vertex_normals(x, faces)
        cp, f, _, dist = proj.project(x[ids], nrm[ids], min_cos=0.2)
        gate = dist < max(0.02, 3.0 * np.median(dist))
        if exclude_faces is not None:
            gate &= ~exclude_faces[f]
        C, points = _coverage_rows(x, outer_F, interior, *cover) if cover is not None else (None, None)
        if marks is not None:
            rows = marks if robust is None else _robust_rows(x, *robust)
            C, points = rows if C is None else (vstack([C, rows[0]]).tocsr(), np.concatenate([points, rows[1]]))
        if C is not None and N > n:
            C = hstack([C, csr_matrix((C.shape[0], N - n))]).tocsr()
        if point_weight is None:
            w = np.zeros(N)
            w[ids[gate]] = 1.0
            target = z.copy()
            target[ids] = cp
            M = diags(w + 1e-3) + lam * Q
            rhs = w[:, None] * target + 1e-3 * z + lam * prior_rhs
            if C is not None:
                M = M + C.T @ C
                rhs = rhs + C.T @ points
            solve = factorized(M.tocsc())
            z = np.stack([solve(rhs[:, k]) for k in range(3)], 1)
        else:
            z = _plane_step(z, prior_rhs, Q, lam, ids[gate], cp[gate], surface_normals[f[gate]], point_weight, C, points,
                            reuse=reuse)
    return z[:n]


def _landmark_rows(landmarks, weight, n: int):
    """(rows (K, n) sparse, targets (K, 3)) of :func:`nricp_deform`'s landmark term, each scaled by
    the root of its ``weight`` (one number, or one per landmark (K,); so that the normal equations
    carry ``weight``); None without landmarks."""
    from scipy.sparse import csr_matrix

    if landmarks is None:
        return None
    if np.ndim(weight) == 0:
        check_weight(weight, "landmark_weight")
    if len(landmarks) != 3:
        raise InputError("landmarks must be (vertex_ids (K, 3), bary (K, 3), points (K, 3))")
    vid, bary, pts = (np.asarray(a) for a in landmarks)
    k = len(pts)
    if vid.shape != (k, 3) or bary.shape != (k, 3) or pts.shape != (k, 3):
        raise InputError(f"landmarks: vertex_ids, bary and points must all be (K, 3), got {vid.shape}, {bary.shape}, "
                         f"{pts.shape}")
    if not (np.issubdtype(vid.dtype, np.integer) and (k == 0 or (vid.min() >= 0 and vid.max() < n))):
        raise InputError(f"landmarks: vertex_ids must be integer indices of the {n} skin vertices")
    if not (np.isfinite(bary).all() and np.isfinite(pts).all()):
        raise InputError("landmarks: bary and points must be finite (leave missing landmarks out)")
    if np.ndim(weight) != 0:
        weight = check_weights(weight, k, "landmark_weight")
    w = np.broadcast_to(np.sqrt(np.asarray(weight, np.float64)), (k,))[:, None]
    rows = csr_matrix(((w * bary).ravel(), (np.repeat(np.arange(k), 3), vid.ravel())), shape=(k, n))
    return rows, w * pts.astype(np.float64)


def _robust_rows(x: np.ndarray, marks, root_weight: np.ndarray, scale: np.ndarray):
    """The landmark term's rows and targets for the skin ``x``: the weighted ones ``marks`` (as
    :func:`_landmark_rows` gives them, each scaled by ``root_weight``, the root of its weight) scaled
    again by the root of each landmark's Cauchy weight ``1 / (1 + (r / scale)^2)`` at its distance
    ``r`` (``scale`` inf: 1; a landmark of weight 0 stays 0)."""
    from scipy.sparse import diags

    r = np.linalg.norm(marks[0] @ x - marks[1], axis=1) / np.where(root_weight > 0, root_weight, 1.0)
    f = 1.0 / np.sqrt(1.0 + (r / scale) ** 2)
    return (diags(f) @ marks[0]).tocsr(), f[:, None] * marks[1]


def _fourth_vertices(x: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) each triangle's fourth vertex off its first, along its normal, as far as the square
    root of twice its area (Sumner & Popovic 2004), so that a similarity maps it as the triangle."""
    e1, e2 = x[faces[:, 1]] - x[faces[:, 0]], x[faces[:, 2]] - x[faces[:, 0]]
    c = np.cross(e1, e2)
    return x[faces[:, 0]] + c / np.sqrt(np.maximum(np.linalg.norm(c, axis=1, keepdims=True), 1e-20))


def _rotation_rows(G: np.ndarray, h: np.ndarray) -> np.ndarray:
    """The rigid prior's rest for the gradient rows ``G`` (3 m, 3) of the current skin (the identity
    pull's rows of :func:`_deformation_prior`, each gradient column j of triangle t at row j m + t,
    scaled by the triangle's size ``h`` (m,)): the same rows of each triangle's nearest rotation
    (polar decomposition, no reflection)."""
    m = len(h)
    Fg = (G.reshape(3, m, 3) / h[None, :, None]).transpose(1, 2, 0)  # (m, 3, 3): F_t[k, j]
    U, _, Vt = np.linalg.svd(Fg)
    U[:, :, 2] *= np.where(np.linalg.det(U @ Vt) < 0, -1.0, 1.0)[:, None]
    return (h[None, :, None] * (U @ Vt).transpose(2, 0, 1)).reshape(3 * m, 3)


def deformation_prior(x0: np.ndarray, faces: np.ndarray, identity_weight: float = IDENTITY_WEIGHT):
    """The deformation-gradient prior of :func:`nricp_deform` on a triangle mesh at rest (``x0``
    (n, 3), ``faces`` (F, 3)): ``(Q, z0)``, Q the (n + F, n + F) sparse matrix of the quadratic
    form ``z^T Q z`` over the vertices and the triangles' fourth vertices (z, per coordinate: the
    gradients decouple by coordinate) and z0 its rest. The form sums, over triangle pairs that share
    an edge, ``|F_s - F_t|^2`` (F_t = the 3 x 3 gradient of triangle t's affine map from rest,
    fourth vertex included), plus ``identity_weight * |F_t - I|^2`` over the triangles, each term
    scaled by the squared mean side (root of twice the area) of its triangles, so that it is in
    square metres as the data term is; ``Q z0`` is its linear term (the form is least at the rest)."""
    return _deformation_prior(x0, faces, identity_weight)[:2]


def _deformation_prior(x0: np.ndarray, faces: np.ndarray, identity_weight: float):
    """:func:`deformation_prior`'s ``(Q, z0)``, and the identity pull's rows ``Id`` (3 m, n + m) and
    each triangle's size ``h`` (m,): ``Id @ z`` is every triangle's gradient, column by column, times h."""
    from scipy.sparse import coo_matrix, diags, vstack

    from sphear_core.ops.topology import face_pairs

    faces = np.asarray(faces, np.int64)
    n, m = len(x0), len(faces)
    v4 = _fourth_vertices(x0, faces)
    E = np.stack([x0[faces[:, 1]] - x0[faces[:, 0]], x0[faces[:, 2]] - x0[faces[:, 0]], v4 - x0[faces[:, 0]]], 2)
    det = np.linalg.det(E)
    if not np.all(np.abs(det) > 1e-30):
        raise InputError(f"the deformation prior needs triangles of non-zero area; {int((np.abs(det) <= 1e-30).sum())} "
                         "of the template's skin faces have none")
    Ei = np.linalg.inv(E)
    cols = np.stack([faces[:, 0], faces[:, 1], faces[:, 2], n + np.arange(m)], 1).ravel()
    rows = np.repeat(np.arange(m), 4)
    # D[j] @ z (per coordinate k) is column j of every triangle's gradient, row k
    D = [coo_matrix((np.stack([-Ei[:, :, j].sum(1), Ei[:, 0, j], Ei[:, 1, j], Ei[:, 2, j]], 1).ravel(),
                     (rows, cols)), shape=(m, n + m)).tocsr() for j in range(3)]
    _, a, b = face_pairs(faces)  # triangles that share an edge
    h = np.sqrt(np.linalg.norm(np.cross(E[:, :, 0], E[:, :, 1]), axis=1))
    hp = 0.5 * (h[a] + h[b])
    k = len(a)
    diff = coo_matrix((np.concatenate([hp, -hp]), (np.tile(np.arange(k), 2), np.concatenate([a, b]))),
                      shape=(k, m)).tocsr()
    S = vstack([diff @ d for d in D]).tocsr()
    Id = vstack([diags(h) @ d for d in D]).tocsr()
    Q = (S.T @ S + float(identity_weight) * (Id.T @ Id)).tocsr()
    return Q, np.concatenate([np.asarray(x0, np.float64), v4]), Id, h


def _plane_step(x, prior_rhs, LtL, lam, v, c, normals, point_weight, C, points, *, rtol: float = 1e-10,
                max_rounds: int = 1000, reuse: dict | None = None):
    """One round of :func:`nricp_deform` with the point-to-plane data term, over its unknowns ``x``
    (the skin, then any the prior adds), ``LtL`` the prior's operator and ``prior_rhs`` its linear term
    (``LtL`` times its rest). Each pulled vertex's 3 x 3 block ``n n^T + b I`` couples its
    coordinates, so the system is solved by conjugate
    gradients from the current skin, preconditioned by the per-coordinate system with the block
    replaced by its mean eigenvalue (a factorisation of the size point-to-point uses; the prior,
    which dominates, is exact in it). Relative residual ``rtol``. ``reuse``: a dict kept across
    rounds; the factorisation it holds is used as the preconditioner while the stiffness is within
    a quarter of the one it was made at (a preconditioner need not be exact: the pulled vertices and
    the coverage rows change from round to round anyway), else it is made anew and kept there."""
    from scipy.sparse import diags
    from scipy.sparse.linalg import splu

    n = len(x)
    K = 1e-3 * diags(np.ones(n)) + lam * LtL
    rhs = 1e-3 * x + lam * prior_rhs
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

    reuse = {} if reuse is None else reuse
    if "solve" not in reuse or abs(lam - reuse["lam"]) > 0.25 * reuse["lam"]:
        mean = np.zeros(n)
        mean[v] = (1.0 + 3.0 * point_weight) / 3.0
        reuse.update(solve=splu((K + diags(mean)).tocsc()).solve, lam=lam)
    precondition = reuse["solve"]  # all three coordinates at once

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

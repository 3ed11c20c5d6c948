"""Robust multi-view triangulation of 2D point tracks seen by calibrated pinhole cameras.

All N points are solved at once: a linear (DLT) hypothesis from all views plus one from every
pair of views is scored with a truncated quadratic (MSAC), the best one is refined by a
vectorised Levenberg-Marquardt / IRLS on a robust reprojection loss, views whose error exceeds
``max(outlier_px, outlier_factor * median)`` are dropped and the point is solved again.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from sphear_core._checks import check_shape
from sphear_core.errors import InputError, ShapeError
from sphear_core.render.camera import Camera

__all__ = ["Triangulation", "triangulate", "reprojection_errors"]

log = logging.getLogger(__name__)

_LOSSES = ("linear", "soft_l1", "cauchy")


@dataclass(frozen=True, eq=False)
class Triangulation:
    """Result of :func:`triangulate`.

    Attributes:
        points: (N, 3) float32 world points, NaN where not valid.
        valid: (N,) bool, True where at least ``min_views`` inlier views agree.
        n_views: (N,) int32 number of inlier views.
        reproj_error_px: (N,) float32 RMS reprojection error over the inlier views (NaN if invalid).
        inlier: (C, N) bool views used for the final solution.
        view_error_px: (C, N) float32 reprojection error of the final point in every observing
            view, inlier or not (NaN where unobserved or invalid).
    """

    points: np.ndarray
    valid: np.ndarray
    n_views: np.ndarray
    reproj_error_px: np.ndarray
    inlier: np.ndarray
    view_error_px: np.ndarray


def _stack_cameras(cameras: Sequence[Camera]):
    """(C, 3, 3) intrinsics and (C, 3, 4) projection matrices of the cameras."""
    if isinstance(cameras, Camera) or not all(isinstance(c, Camera) for c in cameras):
        raise InputError("cameras must be a sequence of Camera")
    if not len(cameras):
        raise InputError("cameras is empty")
    K = np.stack([c.K for c in cameras])
    P = np.stack([c.P for c in cameras])
    return K, P


def _project(P, X):
    """Pixels (..., C, N, 2) and depths (..., C, N) of points X (..., N, 3) in cameras P (C, 3, 4)."""
    x, y, w = (X[..., None, :, k] for k in range(3))  # (..., 1, N), broadcast against cameras
    h = [x * P[:, None, r, 0] + y * P[:, None, r, 1] + w * P[:, None, r, 2] + P[:, None, r, 3] for r in range(3)]
    z = h[2]  # K[2] = (0, 0, 1), so the homogeneous scale is the camera depth
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([h[0] / z, h[1] / z], axis=-1)
    return uv, z


def _solve3(A, b):
    """Solve batched 3x3 systems A (..., 3, 3) x = b (..., 3) by Cramer's rule; NaN when singular."""
    c0 = np.cross(A[..., 1, :], A[..., 2, :])
    c1 = np.cross(A[..., 2, :], A[..., 0, :])
    c2 = np.cross(A[..., 0, :], A[..., 1, :])
    det = np.sum(A[..., 0, :] * c0, axis=-1)
    scale = np.prod(np.linalg.norm(A, axis=-1), axis=-1)
    adj_b = c0 * b[..., 0:1] + c1 * b[..., 1:2] + c2 * b[..., 2:3]  # adj(A) @ b: the cofactor columns
    with np.errstate(divide="ignore", invalid="ignore"):
        x = adj_b / det[..., None]
    return np.where((np.abs(det) > 1e-12 * scale)[..., None], x, np.nan)


def _rho(s, loss: str, f2: float):
    """Robust loss rho(s) of squared residual norms s and its derivative d rho / d s."""
    if loss == "linear":
        return s, np.ones_like(s)
    z = s / f2
    if loss == "soft_l1":
        root = np.sqrt(1.0 + z)
        return 2.0 * f2 * (root - 1.0), 1.0 / root
    return f2 * np.log1p(z), 1.0 / (1.0 + z)


def _dlt_blocks(obs, mask, K, P):
    """Per view and point, the (4, 4) normal-matrix block of the DLT rows, in normalised coordinates."""
    Kinv = np.linalg.inv(K)
    ones = np.ones(obs.shape[:2] + (1,))
    xn = np.einsum("cij,cnj->cni", Kinv, np.concatenate([np.nan_to_num(obs), ones], axis=-1))
    xn = xn[..., :2] / xn[..., 2:3]
    Pn = Kinv @ P  # [R | t]
    r1 = xn[..., 0:1] * Pn[:, None, 2] - Pn[:, None, 0]  # (C, N, 4)
    r2 = xn[..., 1:2] * Pn[:, None, 2] - Pn[:, None, 1]
    r1 /= np.linalg.norm(r1, axis=-1, keepdims=True)
    r2 /= np.linalg.norm(r2, axis=-1, keepdims=True)
    Q = r1[..., :, None] * r1[..., None, :] + r2[..., :, None] * r2[..., None, :]
    return Q * mask[..., None, None]


def _solve_dlt(Q):
    """Minimise [X 1] Q [X 1]^T for summed DLT blocks Q (..., 4, 4) -> points (..., 3), NaN if degenerate."""
    return _solve3(Q[..., :3, :3], -Q[..., :3, 3])


def _initialise(obs, mask, K, P, tau2: float, max_pairs: int):
    """Best of the all-view DLT and the pairwise DLTs per point, by truncated quadratic score."""
    C, N = mask.shape
    Q = _dlt_blocks(obs, mask, K, P)
    pairs = np.array([(a, b) for a in range(C) for b in range(a + 1, C)], np.int64).reshape(-1, 2)
    if len(pairs) > max_pairs:
        pairs = pairs[np.linspace(0, len(pairs) - 1, max_pairs).round().astype(np.int64)]
    hyps = [_solve_dlt(Q.sum(axis=0))[None]]
    pair_ok = [np.ones((1, N), bool)]
    for chunk in np.array_split(pairs, max(1, -(-len(pairs) // 64))):
        if not len(chunk):
            continue
        hyps.append(_solve_dlt(Q[chunk[:, 0]] + Q[chunk[:, 1]]))
        pair_ok.append(mask[chunk[:, 0]] & mask[chunk[:, 1]])
    X = np.concatenate(hyps)  # (Hy, N, 3)
    ok = np.concatenate(pair_ok)
    uv, z = _project(P, X)  # (Hy, C, N, 2)
    s = np.sum((uv - obs) ** 2, axis=-1)
    s = np.where((z > 0) & np.isfinite(s), np.minimum(s, tau2), tau2)
    score = np.sum(np.where(mask, s, 0.0), axis=1)  # (Hy, N)
    score = np.where(ok & np.all(np.isfinite(X), axis=-1), score, np.inf)
    best = np.argmin(score, axis=0)
    return X[best, np.arange(N)]


def _refine(X, obs, mask, K, P, loss: str, f2: float, n_iter: int):
    """Vectorised Levenberg-Marquardt on sum_c rho(|pi_c(X) - obs_c|^2) for every point."""
    N = len(X)
    lam = np.full(N, 1e-3)

    def cost_of(Xp):
        uv, z = _project(P, Xp)
        s = np.sum((uv - obs) ** 2, axis=-1)
        bad = mask & ~((z > 0) & np.isfinite(s))
        rho, _ = _rho(np.where(mask & ~bad, s, 0.0), loss, f2)
        return np.sum(np.where(mask, rho, 0.0), axis=0) + np.where(bad.any(axis=0), np.inf, 0.0)

    cost = cost_of(X)
    for _ in range(n_iter):
        uv, z = _project(P, X)
        r = np.where(mask[..., None], uv - obs, 0.0)
        s = np.sum(r * r, axis=-1)
        _, w = _rho(s, loss, f2)
        w = np.where(mask & (z > 0), w, 0.0)
        zs = np.where(z > 0, z, 1.0)
        # d(u, v)/dX = (P[:2, :3] - (u, v) P[2, :3]) / z
        J = (P[:, None, :2, :3] - uv[..., :, None] * P[:, None, None, 2, :3]) / zs[..., None, None]
        # stack every view's two rows per point: (N, 2C, 3)
        Jn = np.moveaxis(J, 1, 0).reshape(N, -1, 3)
        wJn = Jn * np.repeat(w.T, 2, axis=1)[..., None]
        A = np.matmul(np.swapaxes(wJn, 1, 2), Jn)
        g = np.matmul(np.swapaxes(wJn, 1, 2), np.moveaxis(r, 1, 0).reshape(N, -1, 1))[..., 0]
        diag = np.einsum("nii->ni", A)
        damped = A + (lam[:, None] * np.maximum(diag, 1e-12))[:, :, None] * np.eye(3)
        step = np.nan_to_num(_solve3(damped, -g))
        X_new = X + step
        cost_new = cost_of(X_new)
        better = cost_new <= cost
        X = np.where(better[:, None], X_new, X)
        cost = np.where(better, cost_new, cost)
        lam = np.clip(np.where(better, lam * 0.3, lam * 10.0), 1e-9, 1e9)
        if np.all(np.linalg.norm(step, axis=1) < 1e-9):
            break
    return X


def reprojection_errors(points, points2d, cameras: Sequence[Camera]) -> np.ndarray:
    """(C, N) float64 pixel distance between the projections of ``points`` (N, 3) and ``points2d``
    (C, N, 2); NaN where either is NaN or the point is behind the camera."""
    _, P = _stack_cameras(cameras)
    X = np.asarray(points, np.float64)
    obs = np.asarray(points2d, np.float64)
    check_shape(X, "points", (None, 3))
    check_shape(obs, "points2d", (len(cameras), len(X), 2))
    uv, z = _project(P, X)
    e = np.linalg.norm(uv - obs, axis=-1)
    return np.where(z > 0, e, np.nan)


def triangulate(
    points2d,
    cameras: Sequence[Camera],
    *,
    visibility=None,
    min_views: int = 2,
    loss: str = "soft_l1",
    f_scale_px: float = 2.0,
    outlier_px: float = 3.0,
    outlier_factor: float = 3.0,
    n_iter: int = 20,
    max_pairs: int = 256,
) -> Triangulation:
    """Triangulate N points observed in C views.

    Args:
        points2d: (C, N, 2) pixel observations, NaN where a view did not observe a point.
        cameras: C cameras.
        visibility: (C, N) bool; False drops an observation (e.g. a self-occluded landmark).
        min_views: inlier views a point needs to be valid (at least 2).
        loss: robust loss on each view's squared pixel error: "soft_l1", "cauchy" or "linear".
        f_scale_px: residual (pixels) where the robust loss starts to flatten.
        outlier_px, outlier_factor: after a first solve, a view is dropped when its error exceeds
            ``max(outlier_px, outlier_factor * median error over the point's views)``.
        n_iter: Levenberg-Marquardt iterations per solve.
        max_pairs: pairwise hypotheses tried per point (evenly spread over all view pairs).
    Returns:
        :class:`Triangulation`.
    """
    K, P = _stack_cameras(cameras)
    C = len(cameras)
    obs = np.asarray(points2d, np.float64)
    if obs.ndim != 3 or obs.shape[0] != C or obs.shape[2] != 2:
        raise ShapeError(f"points2d must have shape ({C}, N, 2) for {C} cameras, got {obs.shape}")
    N = obs.shape[1]
    mask = np.all(np.isfinite(obs), axis=-1)
    if visibility is not None:
        vis = np.asarray(visibility)
        check_shape(vis, "visibility", (C, N))
        if vis.dtype != np.bool_:
            raise ShapeError(f"visibility must be a bool array, got {vis.dtype}")
        mask &= vis
    if isinstance(min_views, bool) or not isinstance(min_views, (int, np.integer)) or min_views < 2:
        raise InputError(f"min_views must be an int >= 2, got {min_views!r}")
    if loss not in _LOSSES:
        raise InputError(f"loss must be one of {_LOSSES}, got {loss!r}")
    if not (f_scale_px > 0 and outlier_px > 0 and outlier_factor > 0):
        raise InputError("f_scale_px, outlier_px and outlier_factor must be positive")
    f2 = float(f_scale_px) ** 2
    obs = np.where(mask[..., None], obs, 0.0)

    solvable = mask.sum(axis=0) >= min_views
    X = np.full((N, 3), np.nan)
    inlier = mask & solvable
    if solvable.any():
        cols = np.nonzero(solvable)[0]
        o, m = obs[:, cols], mask[:, cols]
        tau = 4.0 * float(f_scale_px) + float(outlier_px)
        Xs = _initialise(o, m, K, P, tau * tau, max_pairs)
        # points with no usable hypothesis (all views degenerate) stay NaN and invalid
        good = np.all(np.isfinite(Xs), axis=1)
        Xs = np.where(good[:, None], Xs, 0.0)
        cur = m & good
        for _ in range(2):
            Xs = _refine(Xs, o, cur, K, P, loss, f2, n_iter)
            uv, z = _project(P, Xs)
            e = np.where(m & (z > 0), np.linalg.norm(uv - o, axis=-1), np.nan)
            with np.errstate(all="ignore"):
                med = np.nanmedian(np.where(cur, e, np.nan), axis=0)
            thr = np.maximum(outlier_px, outlier_factor * np.nan_to_num(med, nan=np.inf))
            cur = m & good & (e <= thr)
        Xs = _refine(Xs, o, cur, K, P, loss, f2, n_iter)
        X[cols] = np.where(good[:, None], Xs, np.nan)
        inlier[:, cols] = cur

    uv, z = _project(P, np.nan_to_num(X))
    err = np.where(mask & (z > 0), np.linalg.norm(uv - obs, axis=-1), np.nan)
    err = np.where(np.all(np.isfinite(X), axis=1)[None], err, np.nan)
    inlier &= np.isfinite(err)
    n_views = inlier.sum(axis=0)
    valid = (n_views >= min_views) & np.all(np.isfinite(X), axis=1)
    with np.errstate(all="ignore"):
        rms = np.sqrt(np.sum(np.where(inlier, err, 0.0) ** 2, axis=0) / n_views)
    rms = np.where(valid, rms, np.nan)
    X = np.where(valid[:, None], X, np.nan)
    inlier &= valid[None]
    log.debug(
        "triangulated %d of %d points, median RMS %.3f px", int(valid.sum()), N,
        float(np.nanmedian(rms)) if valid.any() else float("nan"),
    )
    return Triangulation(
        points=X.astype(np.float32),
        valid=valid,
        n_views=n_views.astype(np.int32),
        reproj_error_px=rms.astype(np.float32),
        inlier=inlier,
        view_error_px=err.astype(np.float32),
    )

"""Surface-constrained landmark triangulation through a scan's sphere embedding (Supp. A.1, eq. 7).

Plain triangulation lets a landmark sink below or float above the surface when the 2-D
detections disagree (the nose tip, the lips). Here each landmark is a point Q on the unit
sphere, mapped onto the scan by the trained decoder g; Q is optimised so that the projections
of g(Q) match the detections in every view that sees the point:

    argmin_Q  sum_c  v_c * rho(|| Pi_c(g(Q)) - p_c ||)

with a robust rho (soft-L1). Starting point: Q0 = f(P0) from the classical triangulation (or
from its closest scan points, when the scan is given). The result g(Q) lies on the learned
surface by construction, and on the scan itself when it is given.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from sphear_core._checks import check_shape
from sphear_core.errors import InputError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RefinedLandmarks:
    points: np.ndarray  # (L, 3) metres on the surface, NaN where not refined
    valid: np.ndarray  # (L,) bool
    reproj_error_px: np.ndarray  # (L,) RMS over the views used
    initial_reproj_error_px: np.ndarray  # (L,) same measure at the triangulated start


def refine_on_surface(embedding, points3d: np.ndarray, points2d: np.ndarray, cameras: Sequence,
                      visible: np.ndarray, *, iterations: int = 200, lr: float = 0.01,
                      f_scale_px: float = 2.0, surface=None) -> RefinedLandmarks:
    """Refine triangulated landmarks on the surface of a trained :class:`SurfaceEmbedding`.

    ``surface=(V, F)``, the scan itself, makes the refinement exact where the learned surface is
    only approximate: the solve starts from the closest scan points to the triangulation, its
    result is put back onto the scan, and a landmark whose reprojection error did not drop keeps
    its starting point. The step size decays (cosine) so Adam ends at rest.

    Args:
        embedding: the scan's single-surface embedding (``encode``/``decode`` accept torch tensors).
        points3d: (L, 3) initial landmarks (NaN rows are left out).
        points2d: (C, L, 2) detections in pixels (NaN where missing).
        cameras: C :class:`sphear_core.render.Camera`.
        visible: (C, L) bool, the observations to use (detected and not occluded).
    """
    import torch

    P0 = np.asarray(points3d, np.float64)
    check_shape(P0, "points3d", (None, 3))
    obs = np.asarray(points2d, np.float64)
    C, L = len(cameras), len(P0)
    check_shape(obs, "points2d", (C, L, 2))
    vis = np.asarray(visible, bool)
    check_shape(vis, "visible", (C, L))
    vis = vis & np.isfinite(obs).all(-1)
    ok = np.isfinite(P0).all(1) & (vis.sum(0) >= 2)
    if not ok.any():
        raise InputError("no landmark has a finite start and two usable views")
    idx = np.nonzero(ok)[0]
    K = torch.tensor(np.stack([c.K for c in cameras]), dtype=torch.float64)
    R = torch.tensor(np.stack([c.R for c in cameras]), dtype=torch.float64)
    t = torch.tensor(np.stack([c.t for c in cameras]), dtype=torch.float64)
    o = torch.tensor(np.nan_to_num(obs[:, idx]), dtype=torch.float64)
    w = torch.tensor(vis[:, idx], dtype=torch.float64)

    def project(X):  # X (N, 3) -> (C, N, 2)
        Xc = torch.einsum("cij,nj->cni", R, X) + t[:, None]
        uv = torch.einsum("cij,cnj->cni", K, Xc)
        return uv[..., :2] / uv[..., 2:3].clamp_min(1e-9)

    def cost_terms(X):
        r = (project(X) - o).norm(dim=-1)
        return 2 * f_scale_px ** 2 * (torch.sqrt(1 + (r / f_scale_px) ** 2) - 1), r

    def rms(X):
        _, r = cost_terms(X)
        return torch.sqrt((w * r ** 2).sum(0) / w.sum(0).clamp_min(1))

    start = P0[idx]
    if surface is not None:
        from sphear_core.ops.proximity import snap_to_surface

        start = snap_to_surface(start, *surface)[0]
    q0 = embedding.encode(start.astype(np.float32))
    q = torch.tensor(q0, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.Adam([q], lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(iterations, 1))

    def surface_points(qq):
        y = qq / qq.norm(dim=-1, keepdim=True)
        return embedding.decode(y.to(torch.float32)).to(torch.float64)

    with torch.no_grad():
        e0 = rms(torch.tensor(P0[idx])).numpy()
    for _ in range(iterations):
        opt.zero_grad()
        cost, _ = cost_terms(surface_points(q))
        loss = (w * cost).sum() / w.sum()
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        X = surface_points(q).numpy()
    if surface is not None:
        X = snap_to_surface(X, *surface)[0]
        with torch.no_grad():
            e_start = rms(torch.tensor(start)).numpy()
            e1 = rms(torch.tensor(X)).numpy()
        worse = ~(e1 < e_start)
        X[worse], e1[worse] = start[worse], e_start[worse]
    else:
        with torch.no_grad():
            e1 = rms(torch.tensor(X)).numpy()
    out = np.full((L, 3), np.nan)
    out[idx] = X
    err = np.full(L, np.nan)
    err[idx] = e1
    err0 = np.full(L, np.nan)
    err0[idx] = e0
    log.info("surface refinement: median reprojection %.2f px -> %.2f px", np.nanmedian(err0), np.nanmedian(err))
    return RefinedLandmarks(out, ok, err, err0)

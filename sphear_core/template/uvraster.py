"""Rasterise triangles in a UV chart: which triangle and barycentrics cover each texel centre."""

from __future__ import annotations

import numpy as np


def rasterize_uv(uv: np.ndarray, faces: np.ndarray, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """Texel centres ((j + .5) / R, (i + .5) / R) of an (R, R) grid -> (tri (R, R), bary (R, R, 3)).

    ``tri`` is -1 where no triangle covers the texel. Vectorised per group of triangles with
    similar bounding boxes; ties on shared edges go to the lower triangle index.
    """
    R = int(resolution)
    t = np.asarray(uv, np.float64)[np.asarray(faces, np.int64)] * R - 0.5  # texel-centre coordinates
    tri_out = np.full((R, R), -1, np.int64)
    bary_out = np.zeros((R, R, 3))
    lo = np.floor(t.min(1)).astype(np.int64)
    hi = np.ceil(t.max(1)).astype(np.int64)
    size = np.maximum(hi - lo + 1, 1).max(1)
    for s in np.unique(size):
        sel = np.nonzero(size == s)[0]
        oy, ox = np.meshgrid(np.arange(s), np.arange(s), indexing="ij")
        px = lo[sel, 0][:, None] + ox.ravel()[None]
        py = lo[sel, 1][:, None] + oy.ravel()[None]
        a, b, c = t[sel, 0][:, None], t[sel, 1][:, None], t[sel, 2][:, None]
        v0, v1 = b - a, c - a
        den = v0[..., 0] * v1[..., 1] - v0[..., 1] * v1[..., 0]
        wx, wy = px - a[..., 0], py - a[..., 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            l1 = (wx * v1[..., 1] - wy * v1[..., 0]) / den
            l2 = (v0[..., 0] * wy - v0[..., 1] * wx) / den
            l0 = 1 - l1 - l2
        eps = -1e-9
        inside = (l0 >= eps) & (l1 >= eps) & (l2 >= eps) & (px >= 0) & (px < R) & (py >= 0) & (py < R) & np.isfinite(den)
        fi, pi = np.nonzero(inside)
        tri_ids = sel[fi]
        ix, iy = px[fi, pi], py[fi, pi]
        order = np.argsort(tri_ids, kind="stable")[::-1]  # later writes win -> lowest id last
        ix, iy, tri_ids, fi, pi = ix[order], iy[order], tri_ids[order], fi[order], pi[order]
        free = tri_out[iy, ix] < 0
        better = free | (tri_ids < tri_out[iy, ix])
        ix, iy, tri_ids, fi, pi = ix[better], iy[better], tri_ids[better], fi[better], pi[better]
        tri_out[iy, ix] = tri_ids
        bary_out[iy, ix] = np.stack([l0[fi, pi], l1[fi, pi], l2[fi, pi]], 1)
    return tri_out, np.clip(bary_out, 0, 1) / np.maximum(np.clip(bary_out, 0, 1).sum(-1, keepdims=True), 1e-12)

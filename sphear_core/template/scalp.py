"""The scalp's 2-D parametrisation for hair roots and the eyebrow region (build time).

The scalp is a topological disk. Its boundary (the hairline) is mapped onto the unit
square's perimeter by arc length, with corners at the front-left, front-right, back-right
and back-left, and the interior by a mean-value (Floater) embedding, which is guaranteed
bijective onto a convex boundary. ``v`` grows from the nape (0) to the forehead (1) and
``u`` from the head's left (+x, 0) to its right (-x, 1), so the chart is counter-clockwise
seen from outside the head.
"""

from __future__ import annotations

import numpy as np

from sphear_core.ops.topology import boundary_loops, compact


def mean_value_weights(V: np.ndarray, F: np.ndarray):
    """Sparse (n, n) matrix of Floater's mean-value weights (positive on every edge)."""
    from scipy.sparse import coo_matrix

    rows, cols, vals = [], [], []
    for k in range(3):
        i, j, l = F[:, k], F[:, (k + 1) % 3], F[:, (k + 2) % 3]
        eij = V[j] - V[i]
        eil = V[l] - V[i]
        nij = np.linalg.norm(eij, axis=1)
        nil = np.linalg.norm(eil, axis=1)
        cos = np.clip((eij * eil).sum(1) / (nij * nil), -1, 1)
        t = np.tan(np.arccos(cos) / 2)
        rows += [i, i]
        cols += [j, l]
        vals += [t / nij, t / nil]
    n = len(V)
    return coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()


def square_boundary(P: np.ndarray) -> np.ndarray:
    """UVs on the unit square's perimeter for an ordered closed loop ``P`` (N, 3) around +Y."""
    ang = np.degrees(np.arctan2(P[:, 0], P[:, 2]))  # 0 = front, +90 = left (+x)
    corners_deg = [45.0, -45.0, -135.0, 135.0]  # front-left, front-right, back-right, back-left
    corner_uv = np.array([[0.0, 1.0], [1.0, 1.0], [1.0, 0.0], [0.0, 0.0]])

    def nearest(a):
        return int(np.argmin(np.abs((ang - a + 180) % 360 - 180)))

    ci = [nearest(a) for a in corners_deg]
    n = len(P)
    seg = np.linalg.norm(P - np.roll(P, -1, axis=0), axis=1)
    uv = np.zeros((n, 2))
    # the loop may run either way round; follow it from corner to corner in its own order
    order = np.argsort([(c - ci[0]) % n for c in ci])
    ci = [ci[o] for o in order]
    cuv = corner_uv[order]
    for k in range(4):
        a, b = ci[k], ci[(k + 1) % 4]
        idx = [(a + m) % n for m in range((b - a) % n + 1)]
        s = np.concatenate([[0], np.cumsum(seg[idx[:-1]])])
        s = s / max(s[-1], 1e-12)
        uv[idx] = cuv[k] + s[:, None] * (cuv[(k + 1) % 4] - cuv[k])
    return uv


def parametrize_scalp(V: np.ndarray, F_scalp: np.ndarray, front=None) -> tuple[np.ndarray, np.ndarray]:
    """Return (scalp vertex ids (S,), uv (S, 2)) for the disk-shaped scalp faces ``F_scalp``."""
    from scipy.sparse import diags
    from scipy.sparse.linalg import spsolve

    del front
    used, F = compact(F_scalp, len(V))
    P = np.asarray(V, np.float64)[used]
    loops = boundary_loops(F)
    if len(loops) != 1:
        raise RuntimeError(f"scalp must be a disk (one boundary loop), found {len(loops)} loops")
    b = loops[0]
    uv_b = square_boundary(P[b])
    W = mean_value_weights(P, F)
    L = diags(np.asarray(W.sum(1)).ravel()) - W
    interior = np.setdiff1d(np.arange(len(P)), b)
    uv = np.zeros((len(P), 2))
    uv[b] = uv_b
    A = L[interior][:, interior].tocsc()
    rhs = -(L[interior][:, b] @ uv_b)
    uv[interior] = np.stack([spsolve(A, rhs[:, k]) for k in range(2)], 1)
    t = uv[F]
    area = (t[:, 1, 0] - t[:, 0, 0]) * (t[:, 2, 1] - t[:, 0, 1]) - (t[:, 1, 1] - t[:, 0, 1]) * (t[:, 2, 0] - t[:, 0, 0])
    if (area < 0).sum() > len(area) // 2:  # loop ran the other way: mirror to keep the chart CCW
        uv[:, 0] = 1.0 - uv[:, 0]
    return used, uv


def eyebrow_region(V, F, fpart, brow_pts, loops, skin_V) -> np.ndarray:
    """Vertex mask (V,) of the eyebrows: a band around each brow's landmark polyline."""
    del F, fpart, loops
    mask = np.zeros(len(V), bool)
    sv = np.asarray(skin_V)
    for side in (brow_pts[:5], brow_pts[5:]):
        # dense polyline through the 5 landmarks
        t = np.linspace(0, 4, 81)
        poly = np.stack([np.interp(t, np.arange(5), side[:, k]) for k in range(3)], 1)
        d = np.linalg.norm(sv[:, None] - poly[None], axis=2).min(1)
        mask[: len(sv)] |= d < 6.5e-3
    return mask

"""Vectorised NumPy triangle rasterizer (z-buffer, perspective-correct barycentrics) and interpolation.

Coverage follows a consistent tie rule: every edge function is evaluated from the edge's two
endpoints in one canonical order, so two triangles sharing an edge see bit-identical values, and
a pixel centre lying exactly on an edge (or vertex) is given to the triangle that would contain it
after an infinitesimal shift of the sample point by ``(eps, eps**2)``. A closed mesh therefore
renders without holes or double coverage along shared edges.

Triangles are grouped by their pixel bounding-box size (exact up to 8 px, then rounded up on a
1.25x ladder); each group is tested against its boxes' pixel centres in one broadcast operation,
and the covered samples are depth-resolved with ``np.minimum.at`` (ties to the lower face index).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from sphear_core._checks import as_float_array, as_index_array
from sphear_core.errors import InputError, ShapeError
from sphear_core.render.camera import Camera

__all__ = [
    "Fragments",
    "rasterize",
    "interpolate",
    "interpolate_covered",
    "pixel_positions",
    "pixel_normals",
    "face_normals",
    "vertex_normals",
]

log = logging.getLogger(__name__)

# Samples per broadcast coverage test and fragments per z-buffer merge (bounds peak memory).
_CHUNK = 1 << 20


@dataclass(frozen=True, eq=False)
class Fragments:
    """Per-pixel result of :func:`rasterize`.

    Attributes:
        face_id: (H, W) int32 index into ``faces`` of the nearest triangle, -1 for background.
        bary: (H, W, 3) float32 perspective-correct barycentric coordinates (0 for background).
        depth: (H, W) float32 camera-frame z of the surface, ``inf`` for background.
        faces: (F, 3) int64 the triangles that were rasterized.
        n_vertices: number of vertices the faces index into.
    """

    face_id: np.ndarray
    bary: np.ndarray
    depth: np.ndarray
    faces: np.ndarray
    n_vertices: int

    @property
    def mask(self) -> np.ndarray:
        """(H, W) bool, True where a triangle covers the pixel centre."""
        return self.face_id >= 0

    @property
    def height(self) -> int:
        return int(self.face_id.shape[0])

    @property
    def width(self) -> int:
        return int(self.face_id.shape[1])


def rasterize(vertices, faces, camera: Camera, *, cull_backfaces: bool = False, near: float = 1e-6) -> Fragments:
    """Rasterize a triangle mesh with a z-buffer, sampling at pixel centres.

    Args:
        vertices: (V, 3) world coordinates.
        faces: (F, 3) int vertex indices, counter-clockwise seen from the front (outside).
        camera: the :class:`Camera`; the output is ``camera.height x camera.width``.
        cull_backfaces: drop triangles that face away from the camera.
        near: triangles with any vertex at camera depth ``<= near`` are dropped (no clipping).
    Returns:
        :class:`Fragments`.
    """
    if not isinstance(camera, Camera):
        raise InputError(f"camera must be a Camera, got {type(camera).__name__}")
    V = as_float_array(vertices, "vertices", (None, 3), np.float64)
    F = as_index_array(faces, "faces", (None, 3), upper=len(V))
    W, H = camera.width, camera.height

    cam = V @ camera.R.T + camera.t
    hom = cam @ camera.K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = hom[:, :2] / hom[:, 2:3]
    fz = cam[F, 2]  # (F, 3)
    p = uv[F]  # (F, 3, 2)

    keep = np.all(fz > near, axis=1) & np.all(np.isfinite(p), axis=(1, 2))
    # Twice the signed area in pixel coordinates (x right, y down): negative when the triangle is
    # counter-clockwise seen from the camera, i.e. front-facing.
    area = (p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1]) - (p[:, 2, 0] - p[:, 0, 0]) * (p[:, 1, 1] - p[:, 0, 1])
    keep &= area != 0
    if cull_backfaces:
        keep &= area < 0

    # Pixel index range whose centres (i + 0.5) fall inside each triangle's bounding box.
    with np.errstate(invalid="ignore"):
        lo = np.ceil(p.min(axis=1) - 0.5)
        hi = np.floor(p.max(axis=1) - 0.5)
    lo = np.clip(np.nan_to_num(lo, nan=0.0), 0, [W, H])
    hi = np.clip(np.nan_to_num(hi, nan=-1.0), -1, [W - 1, H - 1])
    span = (hi - lo + 1).astype(np.int64)
    keep &= np.all(span > 0, axis=1)

    fids = np.nonzero(keep)[0]
    face_id = np.full(H * W, -1, np.int64)
    zbuf = np.full(H * W, np.inf)
    bbuf = np.zeros((H * W, 3))
    if len(fids):
        params = _edge_params(p[fids], area[fids])
        inv_z = 1.0 / fz[fids]
        # Group triangles by (rounded-up) bounding-box size; each group is one broadcast test.
        gw = np.minimum(_bucket(span[fids, 0]), W)
        gh = np.minimum(_bucket(span[fids, 1]), H)
        # widen boxes to the group size, shifting them back inside the image where needed
        ix0 = np.minimum(lo[fids, 0].astype(np.int64), W - gw)
        iy0 = np.minimum(lo[fids, 1].astype(np.int64), H - gh)
        key = gh * (W + 1) + gw
        order = np.argsort(key, kind="stable")
        starts = np.flatnonzero(np.r_[True, key[order][1:] != key[order][:-1]])
        pending, n_pending = [], 0
        for g0, g1 in zip(starts, np.r_[starts[1:], len(order)], strict=True):
            bh, bw = int(gh[order[g0]]), int(gw[order[g0]])
            step = max(1, _CHUNK // (bh * bw))
            strip = max(1, min(bh, _CHUNK // bw))  # rows per pass, for boxes larger than a batch
            for c0 in range(g0, g1, step):
                sel = order[c0:min(c0 + step, g1)]
                for r0 in range(0, bh, strip):
                    rows = min(strip, bh - r0)
                    frag = _raster_group(params[sel], ix0[sel], iy0[sel] + r0, rows, bw, W)
                    if frag is None:
                        continue
                    g, pix, w = frag
                    pending.append((pix, fids[sel][g], w, inv_z[sel][g]))
                    n_pending += len(pix)
                    if n_pending >= _CHUNK:
                        _merge(pending, face_id, zbuf, bbuf)
                        pending, n_pending = [], 0
        if pending:
            _merge(pending, face_id, zbuf, bbuf)
    log.debug("rasterized %d of %d faces into %dx%d, %d covered pixels", len(fids), len(F), W, H, int((face_id >= 0).sum()))
    return Fragments(
        face_id=face_id.reshape(H, W).astype(np.int32),
        bary=bbuf.reshape(H, W, 3).astype(np.float32),
        depth=zbuf.reshape(H, W).astype(np.float32),
        faces=F,
        n_vertices=len(V),
    )


def _edge_params(p: np.ndarray, area: np.ndarray) -> np.ndarray:
    """Canonical, inside-positive edge functions of triangles ``p`` (F, 3, 2).

    Edge k is the one opposite vertex k. It is evaluated as ``w = A * py - B * px + C`` where
    ``(A, B, C) = s * (dx, dy, dy * lo_x - dx * lo_y)`` from the lexicographically ordered
    endpoints ``lo -> hi``, so shared edges give bit-identical values up to the exact sign
    ``s = +-1`` that makes ``w`` positive inside. The fourth entry is the sign an on-edge
    sample (``w == 0``) gets after the ``(eps, eps**2)`` shift of the sample point.
    Returns (F, 3, 4) float64 ``[A, B, C, tie]``.
    """
    a = p[:, [1, 2, 0]]  # edge k runs a -> b
    b = p[:, [2, 0, 1]]
    swap = (a[..., 0] > b[..., 0]) | ((a[..., 0] == b[..., 0]) & (a[..., 1] > b[..., 1]))
    lo = np.where(swap[..., None], b, a)
    hi = np.where(swap[..., None], a, b)
    dx = hi[..., 0] - lo[..., 0]
    dy = hi[..., 1] - lo[..., 1]
    c0 = dy * lo[..., 0] - dx * lo[..., 1]
    # E_k(p) = cross(b - a, p - a) has the sign of the area inside; flip for swapped edges.
    sign = np.where(swap, -1.0, 1.0) * np.sign(area)[:, None]
    shifted = np.where(dy != 0, -np.sign(dy), np.sign(dx))
    return np.stack([sign * dx, sign * dy, sign * c0, sign * shifted], axis=-1)


def _bucket(n: np.ndarray) -> np.ndarray:
    """Round box sizes up: exact to 8, then to a ~1.25x geometric ladder (at most 25% waste)."""
    n = np.asarray(n, np.int64)
    k = np.ceil(np.log(np.maximum(n, 8) / 8.0) / np.log(1.25) - 1e-9)
    return np.where(n <= 8, n, np.maximum(np.ceil(8.0 * 1.25 ** k - 1e-6).astype(np.int64), n))


def _raster_group(prm, ix0, iy0, bh: int, bw: int, W: int):
    """Coverage of G triangles over their (bh, bw) pixel boxes at (ix0, iy0), by broadcasting.

    Returns (g, pix, w): for each covered sample the triangle's row in the group, the linear pixel
    index and the three inside-positive edge values (M, 3); or None when nothing is covered.
    """
    px = (ix0[:, None] + np.arange(bw)) + 0.5  # (G, bw)
    py = (iy0[:, None] + np.arange(bh)) + 0.5  # (G, bh)
    inside = None
    ws = []
    for k in range(3):
        A, B, C, tie = (prm[:, k, j] for j in range(4))
        # identical expression for both triangles of a shared edge (up to the exact +-1 sign)
        wk = (A[:, None] * py + C[:, None])[:, :, None] - (B[:, None] * px)[:, None, :]
        ok = np.where(wk == 0, tie[:, None, None], wk) > 0
        inside = ok if inside is None else inside & ok
        ws.append(wk)
    g, r, c = np.nonzero(inside)
    if not len(g):
        return None
    w = np.stack([wk[g, r, c] for wk in ws], axis=1)
    pix = (iy0[g] + r) * W + ix0[g] + c
    return g, pix, w


def _merge(pending, face_id, zbuf, bbuf) -> None:
    """Depth-test fragments against the buffers; equal depths go to the lower face index."""
    pix = np.concatenate([p[0] for p in pending])
    face = np.concatenate([p[1] for p in pending])
    w = np.concatenate([p[2] for p in pending])
    inv_z = np.concatenate([p[3] for p in pending])
    q = w * inv_z  # screen-space barycentrics (unnormalised) / z, perspective-correct after norm
    qs = q[:, 0] + q[:, 1] + q[:, 2]
    depth = (w[:, 0] + w[:, 1] + w[:, 2]) / qs

    zmin = np.full(zbuf.shape, np.inf)
    np.minimum.at(zmin, pix, depth)
    win = np.flatnonzero(depth == zmin[pix])
    fmin = np.full(zbuf.shape, np.iinfo(np.int64).max)
    np.minimum.at(fmin, pix[win], face[win])
    win = win[face[win] == fmin[pix[win]]]  # one fragment per pixel now
    p, d, f = pix[win], depth[win], face[win]
    better = (d < zbuf[p]) | ((d == zbuf[p]) & (f < face_id[p]))
    win, p = win[better], p[better]
    zbuf[p] = depth[win]
    face_id[p] = face[win]
    bbuf[p] = q[win] / qs[win, None]


# ---------------------------------------------------------------------- interpolation helpers
def interpolate(fragments: Fragments, attr, *, background: float = 0.0) -> np.ndarray:
    """Interpolate an attribute over the covered pixels with the fragments' barycentrics.

    Args:
        fragments: from :func:`rasterize`.
        attr: (V, C) per-vertex values or (F, 3, C) per-face-corner values.
        background: value written to uncovered pixels.
    Returns:
        (H, W, C) float32.
    """
    vals = interpolate_covered(fragments, attr)
    H, W = fragments.face_id.shape
    out = np.full((H, W, vals.shape[-1]), background, np.float32)
    out[fragments.mask] = vals
    return out


def interpolate_covered(fragments: Fragments, attr) -> np.ndarray:
    """Like :func:`interpolate` but only for the covered pixels, in ``fragments.mask`` order.

    Returns:
        (M, C) float64 with M = ``fragments.mask.sum()``.
    """
    if not isinstance(fragments, Fragments):
        raise InputError(f"fragments must be Fragments, got {type(fragments).__name__}")
    a = np.asarray(attr)
    n_faces = len(fragments.faces)
    if a.ndim == 2 and a.shape[0] == fragments.n_vertices:
        per_corner = False
    elif a.ndim == 3 and a.shape[:2] == (n_faces, 3):
        per_corner = True
    else:
        raise ShapeError(
            f"attr must have shape ({fragments.n_vertices}, C) or ({n_faces}, 3, C), got {a.shape}"
        )
    a = a.astype(np.float64, copy=False)
    m = fragments.mask
    fid = fragments.face_id[m]
    bary = fragments.bary[m].astype(np.float64)
    if per_corner:
        corners = a[fid]  # (M, 3, C)
        return corners[:, 0] * bary[:, 0:1] + corners[:, 1] * bary[:, 1:2] + corners[:, 2] * bary[:, 2:3]
    tri = fragments.faces[fid]
    return a[tri[:, 0]] * bary[:, 0:1] + a[tri[:, 1]] * bary[:, 1:2] + a[tri[:, 2]] * bary[:, 2:3]


def face_normals(vertices, faces) -> np.ndarray:
    """(F, 3) float32 unit face normals (right-hand rule on the winding; 0 for degenerate faces)."""
    V = as_float_array(vertices, "vertices", (None, 3), np.float64)
    F = as_index_array(faces, "faces", (None, 3), upper=len(V))
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    return _normalize(n).astype(np.float32)


def vertex_normals(vertices, faces) -> np.ndarray:
    """(V, 3) float32 area-weighted unit vertex normals (0 for unreferenced vertices)."""
    V = as_float_array(vertices, "vertices", (None, 3), np.float64)
    F = as_index_array(faces, "faces", (None, 3), upper=len(V))
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    acc = np.zeros_like(V)
    for k in range(3):
        np.add.at(acc, F[:, k], n)
    return _normalize(acc).astype(np.float32)


def pixel_positions(fragments: Fragments, vertices) -> np.ndarray:
    """(H, W, 3) float32 world position of the surface at each pixel centre (NaN for background)."""
    V = as_float_array(vertices, "vertices", (fragments.n_vertices, 3), np.float64)
    return interpolate(fragments, V, background=np.nan)


def pixel_normals(fragments: Fragments, vertices, *, smooth: bool = True) -> np.ndarray:
    """(H, W, 3) float32 unit world normals at each pixel (NaN for background).

    ``smooth`` interpolates area-weighted vertex normals; otherwise the flat face normal is used.
    """
    V = as_float_array(vertices, "vertices", (fragments.n_vertices, 3), np.float64)
    if smooth:
        n = interpolate(fragments, vertex_normals(V, fragments.faces), background=np.nan)
    else:
        fn = face_normals(V, fragments.faces)
        n = np.full(fragments.face_id.shape + (3,), np.nan, np.float32)
        m = fragments.mask
        n[m] = fn[fragments.face_id[m]]
    return _normalize(n).astype(np.float32)


def _normalize(v: np.ndarray) -> np.ndarray:
    """Unit vectors along the last axis; zero vectors stay zero and NaN stays NaN."""
    norm = np.sqrt(np.einsum("...i,...i->...", v, v))[..., None]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(norm > 0, v / np.where(norm > 0, norm, 1.0), np.where(np.isnan(norm), np.nan, 0.0))

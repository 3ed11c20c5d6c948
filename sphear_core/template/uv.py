"""UV layout of the template (build time).

Tiles (u in [tile, tile + 1], v in [0, 1]; UDIM 1001 + tile):

    0  face chart: one contiguous chart of the face, forehead, ears and front of the neck,
       carried over from ICT-FaceKit's face UV layout (a good layout for a CNN texture model)
    1  the rest of the skin: scalp, back of the neck, sockets, neck cap (xatlas charts)
    2  eyes: sclera + iris (azimuthal charts), back caps and corneas, left then right
    3  mouth: teeth, gums, tongue (xatlas charts)
    4  eyelashes: upper and lower ribbons, left then right
"""

from __future__ import annotations

import logging

import numpy as np

from sphear_core.ops.proximity import SurfaceProjector
from sphear_core.ops.topology import split_face_components
from sphear_core.template.parts import UV_TILES

log = logging.getLogger(__name__)
TILES = dict(UV_TILES)


def signed_uv_areas(uv: np.ndarray, face_uv: np.ndarray) -> np.ndarray:
    """Twice the signed area of each UV triangle (positive = counter-clockwise)."""
    t = uv[face_uv]
    a, b = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    return a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]


def atlas(V: np.ndarray, F: np.ndarray, padding: float = 0.004) -> tuple[np.ndarray, np.ndarray]:
    """Charts from xatlas, made counter-clockwise and shelf-packed into [0, 1]^2.

    Returns (uv (Vt, 2), face_uv (F, 3)). xatlas leaves about half of its charts mirrored and
    its packer mirrors them again, so SPHEAR only takes xatlas's charting and parametrisation,
    mirrors the clockwise charts, and packs the charts' bounding boxes itself (no overlaps by
    construction, ``padding`` between boxes). Positions go to xatlas in millimetres because it
    drops faces below an absolute area epsilon.
    """
    import xatlas

    P = np.asarray(V, np.float64) * 1e3
    F = np.asarray(F, np.int64)
    _, idx, uv = xatlas.parametrize(P.astype(np.float32), F.astype(np.uint32))
    uv = np.asarray(uv, np.float64)
    idx = np.asarray(idx, np.int64)
    area = signed_uv_areas(uv, idx)
    chart_faces = split_face_components(idx, len(uv))
    charts = [np.unique(idx[f]) for f in chart_faces]
    for c, faces in zip(charts, chart_faces, strict=True):
        if area[faces].sum() < 0:
            uv[c, 0] = -uv[c, 0]
    return shelf_pack(uv, charts, padding), idx


def shelf_pack(uv: np.ndarray, charts: list[np.ndarray], padding: float) -> np.ndarray:
    """Translate and uniformly scale charts (lists of uv ids) so their boxes tile [0, 1]^2 without overlap."""
    uv = uv.copy()
    lo = np.array([uv[c].min(0) for c in charts])
    size = np.array([np.ptp(uv[c], axis=0) for c in charts])
    order = np.argsort(-size[:, 1], kind="stable")

    def layout(scale):
        x = y = row_h = 0.0
        pos = np.zeros((len(charts), 2))
        for i in order:
            w, h = size[i] * scale + padding
            if x + w > 1.0 and x > 0:
                x, y, row_h = 0.0, y + row_h, 0.0
            pos[i] = (x, y)
            x += w
            row_h = max(row_h, h)
        return pos, y + row_h, (size * scale + padding)[:, 0].max()

    lo_s, hi_s = 0.0, 1.0 / max(size.max(), 1e-12)
    for _ in range(50):  # largest scale whose layout fits the unit square
        mid = 0.5 * (lo_s + hi_s)
        _, height, width = layout(mid)
        if height <= 1.0 and width <= 1.0:
            lo_s = mid
        else:
            hi_s = mid
    pos, _, _ = layout(lo_s)
    for i, c in enumerate(charts):
        uv[c] = (uv[c] - lo[i]) * lo_s + pos[i] + padding / 2
    return uv


def _inside_texels(t: np.ndarray, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """(face index, texel id) pairs of texel centres strictly inside each UV triangle t (F, 3, 2) in [0, 1]^2."""
    R = int(resolution)
    tt = t * R - 0.5
    lo = np.clip(np.floor(tt.min(1)).astype(np.int64), 0, R - 1)
    hi = np.clip(np.ceil(tt.max(1)).astype(np.int64), 0, R - 1)
    fs, ids = [], []
    for f in range(len(tt)):
        ys, xs = np.mgrid[lo[f, 1]:hi[f, 1] + 1, lo[f, 0]:hi[f, 0] + 1]
        a, b, c = tt[f]
        d = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
        if d == 0:
            continue
        l1 = ((xs - a[0]) * (c[1] - a[1]) - (ys - a[1]) * (c[0] - a[0])) / d
        l2 = ((b[0] - a[0]) * (ys - a[1]) - (b[1] - a[1]) * (xs - a[0])) / d
        inside = (l1 > 1e-6) & (l2 > 1e-6) & (1 - l1 - l2 > 1e-6)
        fs.append(np.full(int(inside.sum()), f))
        ids.append((ys[inside] * R + xs[inside]).ravel())
    if not fs:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(fs), np.concatenate(ids)


def overlapping_faces(uv: np.ndarray, face_uv: np.ndarray, resolution: int = 1024) -> tuple[np.ndarray, float]:
    """Faces whose UV triangle shares a texel centre with another face of the same tile, and the
    fraction of covered texels covered more than once."""
    uv = np.asarray(uv, np.float64)
    tile = np.floor(uv[face_uv].mean(1)[:, 0]).astype(np.int64)
    bad, over, covered = [], 0, 0
    for k in np.unique(tile):
        sel = np.nonzero(tile == k)[0]
        f, ids = _inside_texels(uv[face_uv[sel]] - [k, 0], resolution)
        uniq, inv, cnt = np.unique(ids, return_inverse=True, return_counts=True)
        multi = cnt[inv] > 1
        bad.append(sel[np.unique(f[multi])])
        over += int((cnt > 1).sum())
        covered += len(uniq)
    return np.unique(np.concatenate(bad)) if bad else np.zeros(0, np.int64), over / max(covered, 1)


def ict_face_uv(sV: np.ndarray, ict) -> tuple[np.ndarray, np.ndarray]:
    """ICT's face-tile UV at each skin vertex (V, 2), and whether the vertex lies on ICT's face region."""
    face_tris = ict.part_triangles("face")
    proj = SurfaceProjector(ict.vertices, ict.triangles[face_tris])
    _, f_loc, bary, dist = proj.project(sV)
    tri_uv = ict.uv[ict.triangle_uv[face_tris[f_loc]]]
    return np.einsum("vk,vkd->vd", bary, tri_uv), dist < 0.3e-3


def skin_uvs(sV, sF, flab, v_uv, on_face):
    """UVs of the skin: the face chart in tile 0 and xatlas charts for the rest in tile 1.

    ``v_uv, on_face`` come from :func:`ict_face_uv`. Returns ``(uv (Vt, 2) with tile offsets
    added, face_uv (F, 3), face_chart (F,) bool)``.
    """
    cand = on_face[sF].all(1)
    # sockets and cap never belong to the face chart, even where ICT's UV seam is fuzzy
    from sphear_core.template.parts import PART

    cand &= ~np.isin(flab, [PART["mouth_socket"], PART["eye_socket_left"], PART["eye_socket_right"], PART["neck_cap"]])
    comps = split_face_components(sF[cand], len(sV))
    idx_c = np.nonzero(cand)[0]
    main = idx_c[max(comps, key=len)]
    chart = np.zeros(len(sF), bool)
    chart[main] = True
    # drop faces that fold or overlap in UV (tight lip and eye corners), keep the largest component
    for _ in range(8):
        cf = sF[chart]
        area = signed_uv_areas(v_uv, cf)
        bad = area <= 1e-10
        if not bad.any():
            over, _ = overlapping_faces(v_uv, cf, 1024)
            bad[over] = True
        if not bad.any():
            break
        log.info("face chart: removing %d folded or overlapping UV faces", bad.sum())
        chart[np.nonzero(chart)[0][bad]] = False
        comps = split_face_components(sF[chart], len(sV))
        keep = np.nonzero(chart)[0][max(comps, key=len)]
        chart[:] = False
        chart[keep] = True
    chart_v = np.unique(sF[chart])
    uv_chart = v_uv[chart_v]
    # rest of the skin
    rest = np.nonzero(~chart)[0]
    rest_v = np.unique(sF[rest])
    remap = -np.ones(len(sV), np.int64)
    remap[rest_v] = np.arange(len(rest_v))
    uv_rest, fuv_rest = atlas(sV[rest_v], remap[sF[rest]])
    n_chart = len(chart_v)
    cmap = -np.ones(len(sV), np.int64)
    cmap[chart_v] = np.arange(n_chart)
    UV = np.vstack([uv_chart + [TILES["face_chart"], 0], uv_rest + [TILES["skin_rest"], 0]])
    FUV = np.zeros((len(sF), 3), np.int64)
    FUV[chart] = cmap[sF[chart]]
    FUV[rest] = fuv_rest + n_chart
    log.info("face chart: %d faces, %d vertices; rest: %d faces", chart.sum(), n_chart, len(rest))
    return UV, FUV, chart

"""Teeth, gums and tongue of the template (build time).

Teeth are ICT-FaceKit's 32 tooth shapes, cut below the gum (the roots are never seen),
capped and re-tessellated with SPHEAR's own vertices. Gums and tongue are procedural
sweeps fitted to the two dental arches.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sphear_core.ops.topology import boundary_loops, compact, split_face_components
from sphear_core.template.procedural import PartMesh, sweep
from sphear_core.template.sources import IctFaceKit

TOOTH_EDGE = 1.6e-3
KEEP_FRACTION = 0.5  # of each tooth's length, from the biting edge, kept above the cut
GUM_COVER = 0.35  # gum line position along the tooth, from the biting edge
GUM_HEIGHT = 10e-3
GUM_MARGIN = 1.2e-3  # gum wall beyond the tooth surface
N_ARCH = 28  # samples along each gum arch
N_PROFILE = 16


@dataclass(frozen=True)
class Tooth:
    vertices: np.ndarray
    faces: np.ndarray
    upper: bool
    centroid: np.ndarray
    bite: float  # y of the biting edge
    length: float  # full ICT tooth length (y extent)


def _cut_and_cap(V, F, keep):
    """Keep faces whose vertices all satisfy ``keep``; close each hole with a centroid fan."""
    fk = F[keep[F].all(1)]
    used, F2 = compact(fk, len(V))
    V2 = V[used]
    caps = []
    for loop in boundary_loops(F2):
        c = len(V2) + len(caps)
        caps.append(V2[loop].mean(0))
        F2 = np.vstack([F2, np.stack([np.roll(loop, -1), loop, np.full(len(loop), c)], 1)])
    return np.vstack([V2] + [np.atleast_2d(c) for c in caps]), F2


def build_teeth(ict: IctFaceKit) -> list[Tooth]:
    """The 32 teeth, crowns only, re-tessellated; ordered upper then lower, left to right."""
    import gpytoolbox as gp

    tri = ict.triangles[ict.part_triangles("teeth")]
    V = ict.vertices
    all_y = V[np.unique(tri), 1]
    occlusal = 0.5 * (np.median(all_y[all_y > np.median(all_y)]) + np.median(all_y[all_y <= np.median(all_y)]))
    teeth = []
    for comp in split_face_components(tri, len(V)):
        F = tri[comp]
        used, tf = compact(F, len(V))
        tv = V[used]
        upper = tv[:, 1].mean() > occlusal
        y = tv[:, 1]
        length = float(np.ptp(y))
        bite = float(y.min() if upper else y.max())
        cut = bite + KEEP_FRACTION * length * (1 if upper else -1)
        keep = y <= cut if upper else y >= cut
        cv, cf = _cut_and_cap(tv, tf, keep)
        U, G = gp.remesh_botsch(cv.astype(np.float64), cf.astype(np.int32), 10, TOOTH_EDGE, True)
        teeth.append(Tooth(np.asarray(U), np.asarray(G, np.int64), bool(upper), tv.mean(0), bite, length))
    teeth.sort(key=lambda t: (not t.upper, t.centroid[0]))
    return teeth


def _arch(centres: np.ndarray, n: int, extend: float) -> tuple[np.ndarray, np.ndarray]:
    """A smooth symmetric arch through tooth centres (xz), sampled at n points; returns (xz, tangent)."""
    z_c = centres[:, 1].min() - 0.02
    phi = np.arctan2(centres[:, 0], centres[:, 1] - z_c)
    r = np.hypot(centres[:, 0], centres[:, 1] - z_c)
    coef = np.polyfit(phi ** 2, r, 2)  # r(phi) even in phi
    lim = np.abs(phi).max() + extend / r.mean()
    ph = np.linspace(-lim, lim, n)
    rr = np.polyval(coef, ph ** 2)
    xz = np.stack([rr * np.sin(ph), z_c + rr * np.cos(ph)], 1)
    tan = np.gradient(xz, axis=0)
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    return xz, tan


def _rounded_rect(w: float, h: float, n: int, rounding: float = 0.45) -> np.ndarray:
    """Closed superellipse-like profile spanning n in [-w/2, w/2] and height in [0, h]."""
    t = 2 * np.pi * np.arange(n) / n
    p = 2.0 / (1.0 - rounding + 1e-6) if rounding < 1 else 2.0
    c, s = np.cos(t), np.sin(t)
    x = np.sign(c) * np.abs(c) ** (2 / p) * w / 2
    y = (np.sign(s) * np.abs(s) ** (2 / p) + 1) * h / 2
    return np.stack([x, y], 1)


def build_gums(teeth: list[Tooth]) -> PartMesh:
    """Upper and lower gum ridges swept along the arches, covering the teeth's necks."""
    verts, faces, parts, uvs, fuvs = [], [], [], [], []
    nv = nt = 0
    for upper in (True, False):
        ts = [t for t in teeth if t.upper == upper]
        cen = np.array([[t.centroid[0], t.centroid[2]] for t in ts])
        xz, tan = _arch(cen, N_ARCH, extend=4e-3)
        # local tooth thickness across the arch and gum line height, interpolated along the arch
        thick, line = [], []
        for t in ts:
            c2 = np.array([t.centroid[0], t.centroid[2]])
            k = np.argmin(np.linalg.norm(xz - c2, axis=1))
            nrm = np.array([tan[k, 1], -tan[k, 0]])
            proj = (t.vertices[:, [0, 2]] - c2) @ nrm
            thick.append(np.ptp(proj))
            line.append(t.bite + GUM_COVER * t.length * (1 if upper else -1))
        k_t = [int(np.argmin(np.linalg.norm(xz - [t.centroid[0], t.centroid[2]], axis=1))) for t in ts]
        order = np.argsort(k_t)
        ks = np.asarray(k_t)[order]
        s = np.arange(len(xz))
        w = np.interp(s, ks, np.asarray(thick)[order]) + 2 * GUM_MARGIN
        y0 = np.interp(s, ks, np.asarray(line)[order])
        up = 1.0 if upper else -1.0
        curve = np.stack([xz[:, 0], y0, xz[:, 1]], 1)
        normal3 = np.stack([tan[:, 1], np.zeros(len(xz)), -tan[:, 0]], 1)
        frames = np.stack([normal3, np.tile([0.0, up, 0.0], (len(xz), 1))], 1)
        profiles = np.stack([_rounded_rect(wi, GUM_HEIGHT, N_PROFILE) for wi in w])
        if not upper:  # mirrored frame: reverse the profile to keep outward normals
            profiles = profiles[:, ::-1]
        V, F, uv, fuv = sweep(curve, frames, profiles)
        V, F = _orient_outward(V, F)
        verts.append(V)
        faces.append(F + nv)
        uvs.append(uv * [0.5, 1.0] + [0.0 if upper else 0.5, 0.0])
        fuvs.append(fuv + nt)
        parts += ["gums_upper" if upper else "gums_lower"] * len(F)
        nv += len(V)
        nt += len(uv)
    return PartMesh(np.concatenate(verts), np.concatenate(faces), np.array(parts), np.concatenate(uvs),
                    np.concatenate(fuvs))


def _orient_outward(V, F):
    """Flip a closed surface's faces if its signed volume is negative."""
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    vol = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6
    return (V, F[:, ::-1].copy()) if vol < 0 else (V, F)


def build_tongue(teeth: list[Tooth], n_length: int = 16, n_profile: int = 16) -> tuple[PartMesh, np.ndarray]:
    """A tongue resting inside the lower arch; returns the mesh and its centre line (n_length, 3), root to tip."""
    lower = [t for t in teeth if not t.upper]
    upper = [t for t in teeth if t.upper]
    occlusal = 0.5 * (np.mean([t.bite for t in lower]) + np.mean([t.bite for t in upper]))
    inner = np.concatenate([t.vertices for t in lower])
    z_front = max(t.centroid[2] for t in lower)
    z_back = min(t.centroid[2] for t in lower) - 8e-3
    z_tip = z_front - 9e-3
    s = np.linspace(0, 1, n_length)
    z = z_back + (z_tip - z_back) * s
    # half width: just inside the lingual surfaces of the lower teeth at that depth
    half = []
    for zi in z:
        near = inner[np.abs(inner[:, 2] - zi) < 4e-3]
        if len(near) == 0:
            near = inner[np.argsort(np.abs(inner[:, 2] - zi))[:50]]
        half.append(max(np.abs(near[:, 0]).min() - 1.5e-3, 4e-3))
    half = np.asarray(half)
    tip = s > 0.7
    half[tip] *= np.sqrt(np.clip(1 - ((s[tip] - 0.7) / 0.3) ** 2, 0.04, 1))
    thick = 14e-3 + (6e-3 - 14e-3) * s
    thick[tip] *= np.sqrt(np.clip(1 - ((s[tip] - 0.7) / 0.3) ** 2, 0.15, 1))
    top = occlusal - 3e-3 - 2e-3 * s
    centre = np.stack([np.zeros_like(z), top - thick / 2, z], 1)
    t = 2 * np.pi * np.arange(n_profile) / n_profile
    p = 2.6
    c_, s_ = np.cos(t), np.sin(t)
    ux = np.sign(c_) * np.abs(c_) ** (2 / p)
    uy = np.sign(s_) * np.abs(s_) ** (2 / p)
    profiles = np.stack([np.stack([ux * hw, uy * th / 2], 1) for hw, th in zip(half, thick, strict=True)])
    frames = np.tile(np.array([[1.0, 0, 0], [0, 1.0, 0]]), (n_length, 1, 1))
    V, F, uv, fuv = sweep(centre, frames, profiles)
    V, F = _orient_outward(V, F)
    return PartMesh(V, F, np.array(["tongue"] * len(F)), uv, fuv), centre

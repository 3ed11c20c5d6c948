"""Procedural template parts of SPHEAR's own design: eyeballs, gums, tongue, eyelashes.

Each builder returns a :class:`PartMesh`: vertices in metres, faces, a per-face part name,
and UVs in the unit square (the template build places them into their UV tile).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PartMesh:
    vertices: np.ndarray  # (V, 3)
    faces: np.ndarray  # (F, 3)
    face_part: tuple[str, ...] | np.ndarray  # (F,) part names
    uv: np.ndarray  # (Vt, 2) in [0, 1]^2
    face_uv: np.ndarray  # (F, 3)


def _ring_strip(a: np.ndarray, b: np.ndarray, closed: bool = True) -> np.ndarray:
    """Triangles joining two vertex rings of equal length (a then b), oriented a->b->a'."""
    n = len(a)
    m = n if closed else n - 1
    i = np.arange(m)
    j = (i + 1) % n
    return np.concatenate([np.stack([a[i], b[i], b[j]], 1), np.stack([a[i], b[j], a[j]], 1)])


def _fan(center: int, ring: np.ndarray, flip: bool = False) -> np.ndarray:
    n = len(ring)
    i = np.arange(n)
    t = np.stack([np.full(n, center), ring[i], ring[(i + 1) % n]], 1)
    return t[:, [0, 2, 1]] if flip else t


# --------------------------------------------------------------------------- eyes
LIMBUS_RADIUS = 6.0e-3  # corneal diameter ~12 mm
CORNEA_RADIUS = 7.8e-3  # radius of curvature of the cornea
IRIS_RECESS = 0.6e-3  # iris cone depth at the pupil margin
N_AZIMUTH = 32


def eyeball(center: np.ndarray, radius: float, n_azimuth: int = N_AZIMUTH, n_sclera_rings: int = 13,
            n_iris_rings: int = 6, n_cornea_rings: int = 6) -> PartMesh:
    """One eyeball looking toward +Z: sclera + iris (a closed surface sharing the limbus ring) and a cornea cap.

    UVs: sclera and iris use an azimuthal-equidistant projection about the optical axis
    (the iris is the inner disk, radius ``theta_limbus / pi / 2`` around (0.5, 0.5) in the
    left half of the unit square); the back pole cap and the cornea get their own charts.
    """
    c = np.asarray(center, np.float64)
    r = float(radius)
    theta_l = np.arcsin(LIMBUS_RADIUS / r)
    phi = 2 * np.pi * np.arange(n_azimuth) / n_azimuth
    cphi, sphi = np.cos(phi), np.sin(phi)

    def sphere_ring(theta):
        s = np.sin(theta)
        return c + r * np.stack([s * cphi, s * sphi, np.full_like(phi, np.cos(theta))], 1)

    verts, uvs, faces, fuv, parts = [], [], [], [], []
    n_v = 0

    def add_v(p):
        nonlocal n_v
        verts.append(np.atleast_2d(p))
        idx = np.arange(n_v, n_v + len(verts[-1]))
        n_v += len(verts[-1])
        return idx

    n_t = 0

    def add_uv(q):
        nonlocal n_t
        uvs.append(np.atleast_2d(q))
        idx = np.arange(n_t, n_t + len(uvs[-1]))
        n_t += len(uvs[-1])
        return idx

    def uv_azimuthal(theta):  # front chart, left half of the unit square
        rho = 0.25 * theta / (np.pi * 0.8)
        return np.stack([0.25 + rho * cphi, 0.5 + rho * sphi], 1)

    # sclera rings from the limbus back to 0.8*pi, then a back cap to the pole
    thetas = np.linspace(theta_l, 0.8 * np.pi, n_sclera_rings)
    rings = [add_v(sphere_ring(t)) for t in thetas]
    uv_rings = [add_uv(uv_azimuthal(t)) for t in thetas]
    for k in range(len(rings) - 1):
        f = _ring_strip(rings[k], rings[k + 1])
        faces.append(f)
        fuv.append(_ring_strip(uv_rings[k], uv_rings[k + 1]))
        parts += ["sclera"] * len(f)
    back_thetas = np.linspace(0.8 * np.pi, np.pi, 4)[1:-1]
    back_rings = [rings[-1]] + [add_v(sphere_ring(t)) for t in back_thetas]
    pole = add_v(c + [0, 0, -r])[0]

    def uv_back(theta):  # back cap chart, centred at (0.75, 0.75)
        rho = 0.2 * (np.pi - theta) / (0.2 * np.pi)
        return np.stack([0.75 + rho * cphi, 0.75 - rho * sphi], 1)

    back_uv = [add_uv(uv_back(0.8 * np.pi))] + [add_uv(uv_back(t)) for t in back_thetas]
    pole_uv = add_uv([0.75, 0.75])[0]
    for k in range(len(back_rings) - 1):
        f = _ring_strip(back_rings[k], back_rings[k + 1])
        faces.append(f)
        fuv.append(_ring_strip(back_uv[k], back_uv[k + 1]))
        parts += ["sclera"] * len(f)
    f = _fan(pole, back_rings[-1], flip=True)
    faces.append(f)
    fuv.append(_fan(pole_uv, back_uv[-1], flip=True))
    parts += ["sclera"] * len(f)

    # iris: a shallow cone from the limbus ring inward to the centre, recessed toward the pupil
    z_l = r * np.cos(theta_l)
    iris_rings = [rings[0]]
    iris_uv = [uv_rings[0]]
    rho_uv_l = 0.25 * theta_l / (np.pi * 0.8)
    for k in range(1, n_iris_rings):
        f_r = 1.0 - k / n_iris_rings
        p = c + np.stack([LIMBUS_RADIUS * f_r * cphi, LIMBUS_RADIUS * f_r * sphi,
                          np.full_like(phi, z_l - IRIS_RECESS * (1 - f_r))], 1)
        iris_rings.append(add_v(p))
        iris_uv.append(add_uv(np.stack([0.25 + rho_uv_l * f_r * cphi, 0.5 + rho_uv_l * f_r * sphi], 1)))
    centre = add_v(c + [0, 0, z_l - IRIS_RECESS])[0]
    centre_uv = add_uv([0.25, 0.5])[0]
    for k in range(len(iris_rings) - 1):
        f = _ring_strip(iris_rings[k + 1], iris_rings[k])
        faces.append(f)
        fuv.append(_ring_strip(iris_uv[k + 1], iris_uv[k]))
        parts += ["iris"] * len(f)
    f = _fan(centre, iris_rings[-1])
    faces.append(f)
    fuv.append(_fan(centre_uv, iris_uv[-1]))
    parts += ["iris"] * len(f)

    # cornea: spherical cap through the limbus circle, apex in front
    zc = z_l - np.sqrt(CORNEA_RADIUS ** 2 - LIMBUS_RADIUS ** 2)  # cornea sphere centre on the axis
    cornea_rings, cornea_uv = [], []
    for k in range(n_cornea_rings, 0, -1):
        rho = LIMBUS_RADIUS * k / n_cornea_rings
        z = zc + np.sqrt(CORNEA_RADIUS ** 2 - rho ** 2)
        cornea_rings.append(add_v(c + np.stack([rho * cphi, rho * sphi, np.full_like(phi, z)], 1)))
        q = 0.2 * k / n_cornea_rings
        cornea_uv.append(add_uv(np.stack([0.75 + q * cphi, 0.25 + q * sphi], 1)))
    apex = add_v(c + [0, 0, zc + CORNEA_RADIUS])[0]
    apex_uv = add_uv([0.75, 0.25])[0]
    for k in range(len(cornea_rings) - 1):
        f = _ring_strip(cornea_rings[k + 1], cornea_rings[k])
        faces.append(f)
        fuv.append(_ring_strip(cornea_uv[k + 1], cornea_uv[k]))
        parts += ["cornea"] * len(f)
    f = _fan(apex, cornea_rings[-1])
    faces.append(f)
    fuv.append(_fan(apex_uv, cornea_uv[-1]))
    parts += ["cornea"] * len(f)

    return PartMesh(np.concatenate(verts), np.concatenate(faces), np.array(parts), np.concatenate(uvs),
                    np.concatenate(fuv))


# --------------------------------------------------------------------------- sweeps
def sweep(curve: np.ndarray, frames: np.ndarray, profiles: np.ndarray, cap_ends: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Sweep closed 2-D profiles along a curve.

    Args: curve (N, 3) points; frames (N, 2, 3) the two in-plane axes at each point;
    profiles (N, P, 2) closed profile coordinates in those axes. Returns (vertices, faces,
    uv, face_uv); uv runs along the curve (u) and around the profile (v), with a seam column.
    """
    N, P = profiles.shape[:2]
    V = curve[:, None, :] + profiles[..., :1] * frames[:, None, 0] + profiles[..., 1:] * frames[:, None, 1]
    V = V.reshape(-1, 3)
    idx = np.arange(N * P).reshape(N, P)
    F = np.concatenate([_ring_strip(idx[k], idx[k + 1]) for k in range(N - 1)])
    # uv grid with a duplicated seam column so the chart opens flat
    uu, vv = np.meshgrid(np.linspace(0, 1, N), np.linspace(0, 1, P + 1), indexing="ij")
    uv = np.stack([uu, vv], -1).reshape(-1, 2)
    uidx = np.arange(N * (P + 1)).reshape(N, P + 1)
    FUV = []
    for k in range(N - 1):
        a, b = uidx[k], uidx[k + 1]
        i = np.arange(P)
        FUV.append(np.concatenate([np.stack([a[i], b[i], b[i + 1]], 1), np.stack([a[i], b[i + 1], a[i + 1]], 1)]))
    FUV = np.concatenate(FUV)
    if cap_ends:
        caps_v, caps_f, caps_uv, caps_fuv = [], [], [], []
        n0 = len(V)
        t0 = len(uv)
        for end, ring, flip in ((0, idx[0], True), (N - 1, idx[-1], False)):
            centre = V[ring].mean(0)
            ci = n0 + len(caps_v)
            caps_v.append(centre)
            caps_f.append(_fan(ci, ring, flip=not flip))
            # end caps get a small polar chart each (in the upper corners, outside the strip)
            cu = t0 + len(caps_uv)
            ang = 2 * np.pi * np.arange(P) / P
            base = np.array([0.1 if end == 0 else 0.9, 1.08])
            caps_uv.append(base)
            ring_uv = base + 0.06 * np.stack([np.cos(ang), np.sin(ang)], 1)
            rstart = t0 + len(caps_uv)
            caps_uv.extend(ring_uv)
            caps_fuv.append(_fan(cu, np.arange(rstart, rstart + P), flip=not flip))
        V = np.vstack([V, np.asarray(caps_v)])
        F = np.vstack([F] + caps_f)
        uv = np.vstack([uv, np.asarray(caps_uv)])
        FUV = np.vstack([FUV] + caps_fuv)
        uv[:, 1] /= 1.16  # keep the cap charts inside [0, 1]
    return V, F, uv, FUV


# --------------------------------------------------------------------------- eyelashes
def eyelash_ribbon(roots: np.ndarray, outward: np.ndarray, lift: np.ndarray, length: np.ndarray,
                   curl: float, n_segments: int = 4) -> PartMesh:
    """A lash card: a ribbon from a root line along the lid margin, curling away from the eye.

    Args: roots (N, 3) along the margin; outward (N, 3) unit direction the lashes leave in
    (forward, away from the eyeball); lift (N, 3) unit direction they curl toward (up for the
    upper lid, down for the lower); length (N,) lash length per root; curl: radians of bend
    over the length. UV: u along the margin, v from root (0) to tip (1).
    """
    N = len(roots)
    t = np.linspace(0, 1, n_segments + 1)
    ang = curl * t  # bend angle grows along the lash
    # integrate a circular arc in the (outward, lift) plane
    step = np.diff(t, prepend=0)[:, None]
    d = np.cos(ang)[:, None, None] * outward[None] + np.sin(ang)[:, None, None] * lift[None]
    pts = roots[None] + np.cumsum(step[..., None] * d, axis=0) * length[None, :, None]
    V = pts.reshape(-1, 3)
    idx = np.arange(len(V)).reshape(n_segments + 1, N)
    F = np.concatenate([_ring_strip(idx[k], idx[k + 1], closed=False) for k in range(n_segments)])
    # u runs against the root order so that the chart is counter-clockwise like the faces
    uu, vv = np.meshgrid(np.linspace(1, 0, N), t, indexing="xy")
    uv = np.stack([uu.ravel(), vv.ravel()], 1)
    return PartMesh(V, F, np.array(["eyelashes"] * len(F)), uv, F.copy())

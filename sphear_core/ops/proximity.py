"""Closest points on triangle meshes, vectorised, with optional normal-compatibility filtering."""

from __future__ import annotations

import numpy as np

from sphear_core.ops.topology import face_normals


def closest_point_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray
                               ) -> tuple[np.ndarray, np.ndarray]:
    """Closest point to ``p`` on triangles ``(a, b, c)``, broadcasting over leading dims.

    Args: p, a, b, c: (..., 3). Returns ``(points (..., 3), bary (..., 3))`` (Ericson,
    Real-Time Collision Detection, 5.1.5, evaluated for every region and selected).
    """
    p, a, b, c = (np.asarray(x, dtype=np.float64) for x in (p, a, b, c))
    ab, ac, ap = b - a, c - a, p - a
    d1 = (ab * ap).sum(-1)
    d2 = (ac * ap).sum(-1)
    bp = p - b
    d3 = (ab * bp).sum(-1)
    d4 = (ac * bp).sum(-1)
    cp = p - c
    d5 = (ab * cp).sum(-1)
    d6 = (ac * cp).sum(-1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    shape = d1.shape
    v = np.zeros(shape)
    w = np.zeros(shape)  # bary = (1 - v - w, v, w) in terms of (a, b, c)
    done = np.zeros(shape, bool)

    def put(mask, vv, ww):
        m = mask & ~done
        v[m] = vv[m]
        w[m] = ww[m]
        done[m] = True

    eps = 1e-300
    zero = np.zeros(shape)

    def safe(x):
        return np.where(np.abs(x) > eps, x, eps)

    # Ericson's region tests, in his order; the first region that applies wins
    put((d1 <= 0) & (d2 <= 0), zero, zero)  # vertex a
    put((d3 >= 0) & (d4 <= d3), zero + 1.0, zero)  # vertex b
    put((vc <= 0) & (d1 >= 0) & (d3 <= 0), d1 / safe(d1 - d3), zero)  # edge ab
    put((d6 >= 0) & (d5 <= d6), zero, zero + 1.0)  # vertex c
    put((vb <= 0) & (d2 >= 0) & (d6 <= 0), zero, d2 / safe(d2 - d6))  # edge ac
    t_bc = (d4 - d3) / safe((d4 - d3) + (d5 - d6))
    put((va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0), 1.0 - t_bc, t_bc)  # edge bc
    denom = safe(va + vb + vc)
    put(np.ones(shape, bool), vb / denom, vc / denom)  # interior
    u = 1.0 - v - w
    bary = np.stack([u, v, w], axis=-1)
    pts = a * u[..., None] + b * v[..., None] + c * w[..., None]
    return pts, bary


class SurfaceProjector:
    """Projects points onto a triangle mesh, optionally only onto compatibly oriented faces.

    The normal filter keeps a point from jumping to a nearby, oppositely facing sheet (for
    example from the upper lip onto the lower lip, or into the mouth socket).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, k: int = 24):
        from scipy.spatial import cKDTree

        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        self.normals = face_normals(self.vertices, self.faces)
        tri = self.vertices[self.faces]
        # Index faces by sample points on a barycentric grid, fine enough that every point of a
        # face lies within ``_reach`` of one of its samples (big faces get more samples).
        edge = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max(1)
        target = max(float(np.median(edge)), 1e-12)
        n_sub = np.clip(np.ceil(edge / target), 1, 64).astype(np.int64)
        samples, owner = [tri.mean(1)], [np.arange(len(tri))]
        for n in np.unique(n_sub[n_sub > 1]):
            sel = np.nonzero(n_sub == n)[0]
            i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
            keep = (i + j) <= n
            w = np.stack([i[keep], j[keep]], 1) / n
            bary = np.column_stack([1 - w.sum(1), w])  # (S, 3)
            pts = np.einsum("sk,fkd->fsd", bary, tri[sel])
            samples.append(pts.reshape(-1, 3))
            owner.append(np.repeat(sel, len(bary)))
        self._samples = np.concatenate(samples)
        self._owner = np.concatenate(owner)
        self._reach = float((edge / n_sub).max())
        self._tree = cKDTree(self._samples)
        self.k = min(k, len(self._samples))

    def _facing(self, d2: np.ndarray, cand: np.ndarray, normals: np.ndarray, min_cos: float) -> np.ndarray:
        """Squared distances (n, k) to candidate faces ``cand`` (n, k), inf where a face's normal
        is not within ``min_cos`` of the point's ``normals`` (n, 3); rows with no such face keep all."""
        ok = (self.normals[cand] * normals[:, None]).sum(-1) > min_cos
        ok[~ok.any(1)] = True
        return np.where(ok, d2, np.inf)

    def project(self, points: np.ndarray, normals: np.ndarray | None = None, min_cos: float = 0.0,
                chunk: int = 8192) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Closest surface points.

        Args: points (N, 3); normals (N, 3) or None; min_cos: with normals given, only faces
        with dot(face normal, normal) > min_cos are candidates (falls back to any face when
        none qualifies). Returns ``(closest (N, 3), face (N,), bary (N, 3), dist (N,))``.

        Without normals the result is exact: candidates are the faces of the k nearest face
        samples, and points whose k-th sample is not provably beyond the best distance plus
        the sample reach are re-queried with a larger k.
        """
        pts = np.asarray(points, dtype=np.float64)
        nrm = None if normals is None else np.asarray(normals, dtype=np.float64)
        out_p = np.empty_like(pts)
        out_f = np.empty(len(pts), np.int64)
        out_b = np.empty((len(pts), 3))
        out_d = np.empty(len(pts))
        todo = np.arange(len(pts))
        k = self.k
        while len(todo):
            unresolved = []
            for s in range(0, len(todo), chunk):
                idx = todo[s:s + chunk]
                p = pts[idx]
                cdist, cand = self._tree.query(p, k=k)
                cand = self._owner[cand.reshape(len(p), -1)]
                cdist = cdist.reshape(len(p), -1)
                tri = self.vertices[self.faces[cand]]  # (n, k, 3, 3)
                cp, bary = closest_point_on_triangles(p[:, None], tri[:, :, 0], tri[:, :, 1], tri[:, :, 2])
                d2 = ((cp - p[:, None]) ** 2).sum(-1)
                if nrm is not None:
                    d2 = self._facing(d2, cand, nrm[idx], min_cos)
                j = np.argmin(d2, axis=1)
                r = np.arange(len(p))
                out_p[idx] = cp[r, j]
                out_f[idx] = cand[r, j]
                out_b[idx] = bary[r, j]
                out_d[idx] = np.sqrt(d2[r, j])
                if nrm is None and k < len(self._samples):
                    unresolved.append(idx[cdist[:, -1] - self._reach < out_d[idx]])
            todo = np.concatenate(unresolved) if unresolved else np.zeros(0, np.int64)
            k = min(4 * k, len(self._samples))
            chunk = max(64, chunk // 4)
        return out_p, out_f, out_b, out_d


def _closest_point_select(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray
                               ) -> tuple[np.ndarray, np.ndarray]:
    """As :func:`closest_point_on_triangles`, written with ``np.select`` (used by :class:`ExactSurfaceProjector`).

    Args: p, a, b, c: (..., 3). Returns ``(points (..., 3), bary (..., 3))`` (Ericson,
    Real-Time Collision Detection, 5.1.5: the first Voronoi region that applies wins).
    """
    p, a, b, c = (np.asarray(x, dtype=np.float64) for x in (p, a, b, c))
    ab, ac, ap = b - a, c - a, p - a
    d1 = np.einsum("...i,...i->...", ab, ap)
    d2 = np.einsum("...i,...i->...", ac, ap)
    bp = p - b
    d3 = np.einsum("...i,...i->...", ab, bp)
    d4 = np.einsum("...i,...i->...", ac, bp)
    cp = p - c
    d5 = np.einsum("...i,...i->...", ab, cp)
    d6 = np.einsum("...i,...i->...", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    eps = 1e-300

    def safe(x):
        return np.where(np.abs(x) > eps, x, eps)

    with np.errstate(divide="ignore", invalid="ignore"):
        t_ab = d1 / safe(d1 - d3)
        t_ac = d2 / safe(d2 - d6)
        t_bc = (d4 - d3) / safe((d4 - d3) + (d5 - d6))
        den = safe(va + vb + vc)
        v_in, w_in = vb / den, vc / den
    conds = [(d1 <= 0) & (d2 <= 0), (d3 >= 0) & (d4 <= d3), (vc <= 0) & (d1 >= 0) & (d3 <= 0),
             (d6 >= 0) & (d5 <= d6), (vb <= 0) & (d2 >= 0) & (d6 <= 0),
             (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)]
    zero, one = np.zeros_like(d1), np.ones_like(d1)
    v = np.select(conds, [zero, one, t_ab, zero, zero, 1.0 - t_bc], v_in)
    w = np.select(conds, [zero, zero, zero, one, t_ac, t_bc], w_in)
    u = 1.0 - v - w
    bary = np.stack([u, v, w], axis=-1)
    pts = a * u[..., None] + b * v[..., None] + c * w[..., None]
    return pts, bary


class ExactSurfaceProjector(SurfaceProjector):
    """Like :class:`SurfaceProjector`, but exact without normals and faster on big meshes.

    Faces are indexed by samples on a barycentric grid (big faces get more), a first pass looks
    at the faces of the k nearest samples, and a ball query then finds every face that could be
    closer. Used by the registration and the geometry data (their results were produced with it);
    :class:`SurfaceProjector` stays as it was because the template build's output depends on it.
    The face index (grid samples, k-d tree) is the parent's; only :meth:`project` differs.
    """

    def _closest_among(self, pts: np.ndarray, pid: np.ndarray, fid: np.ndarray):
        """Closest points of (point id, face id) pairs; returns per-pair (points, bary, squared distance)."""
        tri = self.vertices[self.faces[fid]]
        cp, bary = _closest_point_select(pts[pid], tri[:, 0], tri[:, 1], tri[:, 2])
        return cp, bary, ((cp - pts[pid]) ** 2).sum(-1)

    def project(self, points: np.ndarray, normals: np.ndarray | None = None, min_cos: float = 0.0,
                chunk: int = 8192) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Closest surface points.

        Args: points (N, 3); normals (N, 3) or None; min_cos: with normals given, only faces
        with dot(face normal, normal) > min_cos are candidates (falls back to any face when
        none qualifies). Returns ``(closest (N, 3), face (N,), bary (N, 3), dist (N,))``.

        Without normals the result is exact: a first pass over the faces of the k nearest face
        samples bounds the distance by d; every face that could be closer has a sample within
        d + reach of the point, so a ball query of that radius lists all candidates.
        """
        pts = np.asarray(points, dtype=np.float64)
        nrm = None if normals is None else np.asarray(normals, dtype=np.float64)
        n = len(pts)
        out_p = np.empty_like(pts)
        out_f = np.empty(n, np.int64)
        out_b = np.empty((n, 3))
        out_d = np.empty(n)
        kth = np.empty(n)
        for s in range(0, n, chunk):
            idx = np.arange(s, min(s + chunk, n))
            cdist, cand = self._tree.query(pts[idx], k=self.k)
            kth[idx] = cdist.reshape(len(idx), -1)[:, -1]
            cand = self._owner[cand.reshape(len(idx), -1)]
            pid = np.repeat(idx, cand.shape[1])
            cp, bary, d2 = self._closest_among(pts, pid, cand.ravel())
            d2 = d2.reshape(len(idx), -1)
            if nrm is not None:
                d2 = self._facing(d2, cand, nrm[idx], min_cos)
            j = np.argmin(d2, axis=1)
            r = np.arange(len(idx))
            flat = r * cand.shape[1] + j
            out_p[idx], out_f[idx], out_b[idx] = cp[flat], cand[r, j], bary[flat]
            out_d[idx] = np.sqrt(d2[r, j])
        if nrm is not None:
            return out_p, out_f, out_b, out_d
        # exact pass: every face with a sample inside the ball of radius d + reach, for the points
        # whose k-th nearest sample does not already lie beyond that ball
        todo = np.nonzero(kth < out_d + self._reach)[0] if self.k < len(self._samples) else np.zeros(0, np.int64)
        for s in range(0, len(todo), chunk):
            idx = todo[s:s + chunk]
            balls = self._tree.query_ball_point(pts[idx], out_d[idx] + self._reach)
            lens = np.fromiter((len(b) for b in balls), np.int64, len(balls))
            if lens.sum() == 0:
                continue
            pid = np.repeat(idx, lens)
            fid = self._owner[np.concatenate([np.asarray(b, np.int64) for b in balls])]
            key = np.unique(pid * len(self.faces) + fid)  # 1-D keys sort far faster than rows
            pid, fid = key // len(self.faces), key % len(self.faces)
            cp, bary, d2 = self._closest_among(pts, pid, fid)
            order = np.lexsort((d2, pid))
            pid, fid, cp, bary, d2 = pid[order], fid[order], cp[order], bary[order], d2[order]
            first = np.concatenate([[True], pid[1:] != pid[:-1]])
            better = np.sqrt(d2[first]) < out_d[pid[first]]
            sel = np.nonzero(first)[0][better]
            p_ids = pid[sel]
            out_p[p_ids], out_f[p_ids], out_b[p_ids], out_d[p_ids] = cp[sel], fid[sel], bary[sel], np.sqrt(d2[sel])
        return out_p, out_f, out_b, out_d


def snap_to_surface(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray):
    """Closest points on (vertices, faces) of (L, 3) ``points`` (NaN rows stay NaN).

    Returns ``(snapped (L, 3), face (L,), bary (L, 3), distance (L,))``.
    """
    P = np.asarray(points, np.float64)
    ok = np.isfinite(P).all(1)
    p, f, b, d = ExactSurfaceProjector(np.asarray(vertices, np.float64), np.asarray(faces)).project(np.where(
        ok[:, None], P, 0.0))
    p = np.where(ok[:, None], p, np.nan)
    return p, np.where(ok, f, -1), np.where(ok[:, None], b, np.nan), np.where(ok, d, np.nan)

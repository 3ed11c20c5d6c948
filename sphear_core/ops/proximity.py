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
                    ok = (self.normals[cand] * nrm[idx][:, None]).sum(-1) > min_cos
                    ok[~ok.any(1)] = True
                    d2 = np.where(ok, d2, np.inf)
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

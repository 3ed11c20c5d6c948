"""Topology and basic differential quantities of triangle meshes (NumPy)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def compact(faces: np.ndarray, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """(ids of the vertices ``faces`` use (U,), sorted; ``faces`` re-indexed into them): the
    vertices no face references are dropped."""
    used = np.unique(faces)
    remap = np.full(int(n_vertices), -1, np.int64)
    remap[used] = np.arange(len(used))
    return used, remap[faces]


def unique_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Undirected edges of ``faces (F, 3)``: ``(edges (E, 2) sorted pairs, counts (E,))``."""
    f = np.asarray(faces, dtype=np.int64)
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    edges, counts = np.unique(e, axis=0, return_counts=True)
    return edges, counts


def edge_face_counts(faces: np.ndarray) -> np.ndarray:
    """Number of faces incident to each undirected edge, in :func:`unique_edges` order."""
    return unique_edges(faces)[1]


def euler_characteristic(faces: np.ndarray, n_vertices: int | None = None) -> int:
    """V - E + F, counting only vertices referenced by ``faces`` unless ``n_vertices`` is given."""
    f = np.asarray(faces, dtype=np.int64)
    nv = len(np.unique(f)) if n_vertices is None else n_vertices
    return int(nv - len(unique_edges(f)[0]) + len(f))


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """Ordered vertex loops along boundary edges (edges with one incident face).

    Each loop follows the faces' orientation. Raises ValueError on a non-manifold boundary.
    """
    f = np.asarray(faces, dtype=np.int64)
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    key = np.sort(directed, axis=1)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    bnd = directed[counts[inv.ravel()] == 1]
    nxt = {}
    for a, b in bnd:
        if a in nxt:
            raise ValueError(f"vertex {a} starts two boundary edges (non-manifold boundary)")
        nxt[int(a)] = int(b)
    loops, seen = [], set()
    for start in sorted(nxt):
        if start in seen:
            continue
        loop, v = [], start
        while v not in seen:
            seen.add(v)
            loop.append(v)
            v = nxt[v]
        loops.append(np.asarray(loop, dtype=np.int64))
    return loops


def triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Areas (F,) of the triangles ``faces`` of ``vertices (V, 3)``."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    return 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit normals (F, 3) by the right-hand rule; degenerate faces get zeros."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, ln, out=np.zeros_like(n), where=ln > 0)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, f[:, k], fn)
    ln = np.linalg.norm(vn, axis=1, keepdims=True)
    return np.divide(vn, ln, out=np.zeros_like(vn), where=ln > 0)


@dataclass(frozen=True)
class ManifoldReport:
    """Summary of a triangle mesh's topology."""

    n_vertices: int
    n_faces: int
    n_edges: int
    euler: int
    boundary_edges: int
    nonmanifold_edges: int
    inconsistent_edges: int  # edges whose two faces traverse it in the same direction
    components: int

    @property
    def closed_manifold(self) -> bool:
        return self.boundary_edges == 0 and self.nonmanifold_edges == 0 and self.inconsistent_edges == 0

    @property
    def genus(self) -> float:
        return (2 * self.components - self.euler) / 2


def manifold_report(faces: np.ndarray, n_vertices: int | None = None) -> ManifoldReport:
    """Boundary, non-manifold and orientation counts, Euler characteristic and components."""
    f = np.asarray(faces, dtype=np.int64)
    edges, counts = unique_edges(f)
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    _, dcounts = np.unique(directed, axis=0, return_counts=True)
    nv = len(np.unique(f)) if n_vertices is None else n_vertices
    # connected components over vertices referenced by faces (union-find on edges)
    parent = np.arange(int(f.max()) + 1 if f.size else 0)

    def find(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for a, b in edges:
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    used = np.unique(f)
    comps = len({find(int(u)) for u in used})
    return ManifoldReport(
        n_vertices=int(nv), n_faces=len(f), n_edges=len(edges),
        euler=int(nv - len(edges) + len(f)),
        boundary_edges=int((counts == 1).sum()), nonmanifold_edges=int((counts > 2).sum()),
        inconsistent_edges=int((dcounts > 1).sum()), components=comps,
    )

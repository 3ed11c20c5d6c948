"""Topology and basic differential quantities of triangle meshes (NumPy; scipy's graph components where installed)."""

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
    n = int(f.max()) + 1 if f.size else 1
    keys, counts = np.unique(e[:, 0] * n + e[:, 1], return_counts=True)  # 1-D: far faster than axis=0
    return np.stack([keys // n, keys % n], axis=1), counts


def face_pairs(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Faces of ``faces (F, 3)`` that share an edge: ``(edges (P, 2) sorted vertex pairs, first (P,),
    second (P,) face indices)``, in the order of the edges; an edge of k faces gives its k - 1
    consecutive pairs."""
    f = np.asarray(faces, np.int64)
    key = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    fid = np.tile(np.arange(len(f)), 3)
    order = np.lexsort((key[:, 1], key[:, 0]))
    key, fid = key[order], fid[order]
    same = np.nonzero(np.all(key[:-1] == key[1:], axis=1))[0]
    return key[same], fid[same], fid[same + 1]


def component_labels(edges: np.ndarray, n: int) -> np.ndarray:
    """Connected components of a graph on ``n`` nodes with ``edges`` (E, 2): per node, the
    smallest node id of its component (NumPy only: hooking roots to the smaller root and pointer
    jumping, a few rounds for a mesh)."""
    parent = np.arange(int(n))
    a, b = np.asarray(edges, np.int64).reshape(-1, 2).T
    while True:
        pa, pb = parent[a], parent[b]
        cross = pa != pb
        if not cross.any():
            return parent
        np.minimum.at(parent, np.maximum(pa[cross], pb[cross]), np.minimum(pa[cross], pb[cross]))
        while True:  # every node straight to its root
            pp = parent[parent]
            if np.array_equal(pp, parent):
                break
            parent = pp


def face_components(faces: np.ndarray, n_vertices: int | None = None) -> np.ndarray:
    """(F,) per face its connected component (faces sharing a vertex are connected), numbered
    0 .. k-1 in the order of each component's smallest vertex id. Uses scipy's graph components
    when scipy is installed (5x faster on a 1.6 M-face scan: 0.48 vs 2.37 s), else
    :func:`component_labels`; the labels are the same."""
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    if not len(f):
        return np.zeros(0, np.int64)
    n = int(f.max()) + 1 if n_vertices is None else int(n_vertices)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]]])
    try:
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components
    except ImportError:
        label = component_labels(e, n)
    else:
        label = connected_components(coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)),
                                     directed=False)[1]
    label = label[f[:, 0]]
    present = np.bincount(label) > 0  # labels of components without faces (unused vertices) are skipped
    return label if present.all() else (np.cumsum(present) - 1)[label]


def split_face_components(faces: np.ndarray, n_vertices: int | None = None) -> list[np.ndarray]:
    """The face ids of each connected component of ``faces``, in :func:`face_components` order."""
    lab = face_components(faces, n_vertices)
    order = np.argsort(lab, kind="stable")
    return np.split(order, np.cumsum(np.bincount(lab))[:-1]) if len(lab) else []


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
    m = int(f.max()) + 1 if f.size else 1
    _, dcounts = np.unique(directed[:, 0] * m + directed[:, 1], return_counts=True)
    nv = len(np.unique(f)) if n_vertices is None else n_vertices
    # connected components over the vertices faces reference
    used = np.unique(f)
    comps = len(np.unique(component_labels(edges, m)[used]))
    return ManifoldReport(
        n_vertices=int(nv), n_faces=len(f), n_edges=len(edges),
        euler=int(nv - len(edges) + len(f)),
        boundary_edges=int((counts == 1).sum()), nonmanifold_edges=int((counts > 2).sum()),
        inconsistent_edges=int((dcounts > 1).sum()), components=comps,
    )

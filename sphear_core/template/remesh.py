"""Graded isotropic re-tessellation of a closed source surface (template build time only).

The template's topology is SPHEAR's own: vertices and faces are created here by isotropic
remeshing (Botsch & Kobbelt, via gpytoolbox) of an open source surface, at a spatially
varying target edge length. The source only supplies the geometry that new vertices are
projected onto.

Grading works in passes: the whole surface is remeshed at the finest length, then the
regions whose sizing field allows it are cut out and remeshed coarser with their boundary
held fixed, one level at a time, so the density falls off smoothly from the face to the
scalp and neck. Remeshing runs on an opened pose of the source (mouth and eyes slightly
open) so that projection never confuses the touching lips; the result is carried back to
the rest pose through each vertex's source face and barycentric coordinates.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from sphear_core.ops.proximity import SurfaceProjector
from sphear_core.ops.topology import compact, face_normals, manifold_report, vertex_normals

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RemeshResult:
    vertices: np.ndarray  # (V, 3)
    faces: np.ndarray  # (F, 3)
    face_source: np.ndarray  # (F,) source face under each face centroid
    vertex_source_face: np.ndarray  # (V,) source face under each vertex
    vertex_source_bary: np.ndarray  # (V, 3)


def feature_edges_between_labels(faces: np.ndarray, face_label: np.ndarray,
                                 ignore_pairs: set[tuple[int, int]] = frozenset()) -> np.ndarray:
    """Edges (E, 2) shared by two faces with different labels, except label pairs in ``ignore_pairs``."""
    from sphear_core.ops.topology import face_pairs

    edges, fa, fb = face_pairs(faces)
    la, lb = face_label[fa], face_label[fb]
    mask = la != lb
    for a, b in ignore_pairs:
        mask &= ~(((la == a) & (lb == b)) | ((la == b) & (lb == a)))
    return edges[mask]


def _remesh(V, F, h, features, iterations, keep=None):
    import gpytoolbox as gp

    fe = np.asarray(features, np.int32).reshape(-1, 2)
    kv = np.zeros(0, np.int32) if keep is None or len(keep) == 0 else np.asarray(keep, np.int32)
    U, G = gp.remesh_botsch(np.asarray(V, np.float64), np.asarray(F, np.int32), iterations, float(h), True,
                            feature=kv, feature_edges=fe)
    return np.asarray(U), np.asarray(G, np.int64)


def _find_points(U: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Indices of the rows of ``U`` equal to each of ``pts`` (-1 where absent)."""
    index = {tuple(p): i for i, p in enumerate(U)}
    return np.array([index.get(tuple(p), -1) for p in pts], np.int64)


def graded_remesh(V: np.ndarray, F: np.ndarray, face_label: np.ndarray, sizing: np.ndarray,
                  levels: list[float], *, V_rest: np.ndarray | None = None,
                  ignore_label_pairs: set[tuple[int, int]] = frozenset(),
                  iterations: int = 10, relax_iterations: int = 5,
                  keep_vertices: np.ndarray | None = None) -> RemeshResult:
    """Remesh the closed surface (V, F) with target edge lengths from ``sizing`` (per source vertex).

    ``levels`` are increasing edge lengths (metres); a region is coarsened to level ``l`` when
    the sizing field is >= ``l`` at all of its corners. Edges between differently labelled
    source faces (minus ``ignore_label_pairs``) are kept as feature lines (lip and lid margins).

    ``V`` may be an opened pose of the source (lips and lids apart), so that no new vertex can
    snap onto a touching, oppositely facing sheet; ``V_rest`` (same faces) is the pose the
    result is returned in: every new vertex keeps its source face and barycentric coordinates.

    ``keep_vertices`` are source vertex ids that must survive as vertices (landmark anchors).
    """
    V = np.asarray(V, np.float64)
    V_rest = V if V_rest is None else np.asarray(V_rest, np.float64)
    F = np.asarray(F, np.int64)
    src = SurfaceProjector(V, F)
    fe_src = feature_edges_between_labels(F, face_label, ignore_label_pairs)

    keep = np.zeros(0, np.int64) if keep_vertices is None else np.asarray(keep_vertices, np.int64)
    keep_pts = V[keep]
    U, G = _remesh(V, F, levels[0], fe_src, iterations, keep)
    log.info("remesh level %.4f: %d vertices", levels[0], len(U))
    for level in levels[1:]:
        # sizing and labels at the current vertices / faces
        _, vf, vb, _ = src.project(U, vertex_normals(U, G), min_cos=0.3)
        h_u = (sizing[F[vf]] * vb).sum(1)
        _, ff, _, _ = src.project(U[G].mean(1), face_normals(U, G), min_cos=0.3)
        lab = face_label[ff]
        coarse = h_u[G].min(1) >= level
        if not coarse.any():
            continue
        sub_f = G[coarse]
        keep_f = G[~coarse]
        used, sub_g = compact(sub_f, len(U))
        sub_v = U[used]
        fe_sub = feature_edges_between_labels(sub_g, lab[coarse], ignore_label_pairs)
        kept = _find_points(sub_v, keep_pts)
        R, RG = _remesh(sub_v, sub_g, level, fe_sub, iterations, kept[kept >= 0])
        # stitch: the boundary of the cut is fixed, so those vertices keep exact coordinates
        keep_used = np.unique(keep_f)
        index = {tuple(U[i]): i for i in keep_used}
        new_index = np.empty(len(R), np.int64)
        n_next = 0
        out_v = [U[keep_used]]
        ren = -np.ones(len(U), np.int64)
        ren[keep_used] = np.arange(len(keep_used))
        n_next = len(keep_used)
        extra = []
        for i, p in enumerate(map(tuple, R)):
            j = index.get(p)
            if j is not None:
                new_index[i] = ren[j]
            else:
                new_index[i] = n_next
                n_next += 1
                extra.append(R[i])
        out_v.append(np.asarray(extra).reshape(-1, 3))
        U = np.concatenate(out_v)
        G = np.concatenate([ren[keep_f], new_index[RG]])
        log.info("remesh level %.4f: %d vertices", level, len(U))

    U, G = _drop_unreferenced(U, G)
    _, ff, _, _ = src.project(U[G].mean(1), face_normals(U, G), min_cos=0.3)
    fixed = np.unique(feature_edges_between_labels(G, face_label[ff], ignore_label_pairs))
    anchors = _find_points(U, keep_pts)
    if (anchors < 0).any():
        raise RuntimeError(f"{int((anchors < 0).sum())} anchor vertices were lost while remeshing")
    fixed = np.union1d(fixed, anchors)
    U = relax(U, G, src, fixed, iterations=relax_iterations)
    _, vf, vb, _ = src.project(U, vertex_normals(U, G), min_cos=0.3)
    _, ff, _, _ = src.project(U[G].mean(1), face_normals(U, G), min_cos=0.3)
    U = np.einsum("vk,vkd->vd", vb, V_rest[F[vf]])
    if V_rest is not V:
        U, vf, vb = unfold(U, G, SurfaceProjector(V_rest, F), vf, ff, fixed)
        _, ff, _, _ = SurfaceProjector(V_rest, F).project(U[G].mean(1), face_normals(U, G), min_cos=0.3)
    rep = manifold_report(G, len(U))
    if not rep.closed_manifold:
        raise RuntimeError(f"graded remesh produced a broken surface: {rep}")
    return RemeshResult(U, G, ff, vf, vb)


def _drop_unreferenced(U, G):
    used, G = compact(G, len(U))
    return U[used], G


def flipped_faces(U: np.ndarray, G: np.ndarray, src: SurfaceProjector, min_dot: float = 0.2) -> np.ndarray:
    """Faces whose normal disagrees with the source normal under their centroid."""
    fn = face_normals(U, G)
    _, ff, _, _ = src.project(U[G].mean(1))
    return np.nonzero((fn * src.normals[ff]).sum(1) < min_dot)[0]


def relax(U: np.ndarray, G: np.ndarray, src: SurfaceProjector, fixed: np.ndarray, *, iterations: int = 5,
          step: float = 0.5) -> np.ndarray:
    """Tangential Laplacian relaxation with normal-compatible re-projection onto ``src``.

    Improves triangle shape (and unfolds the rare folded triangle at a lip corner) while
    keeping ``fixed`` vertices (feature lines) in place.
    """
    U = U.copy()
    n = len(U)
    e = np.concatenate([G[:, [0, 1]], G[:, [1, 2]], G[:, [2, 0]]])
    e = np.concatenate([e, e[:, ::-1]])
    deg = np.bincount(e[:, 0], minlength=n).astype(np.float64)
    move = np.ones(n, bool)
    move[fixed] = False
    for _ in range(iterations):
        cent = np.zeros_like(U)
        np.add.at(cent, e[:, 0], U[e[:, 1]])
        cent /= deg[:, None]
        vn = vertex_normals(U, G)
        d = cent - U
        d -= (d * vn).sum(1, keepdims=True) * vn  # tangential part only
        cand = U + step * d
        p, _, _, _ = src.project(cand, vn, min_cos=0.3)
        U[move] = p[move]
    return U


def unfold(U: np.ndarray, G: np.ndarray, rest: SurfaceProjector, vertex_face: np.ndarray,
           face_source: np.ndarray, fixed: np.ndarray, rounds: int = 10) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Smooth out triangles folded by the transfer from the opened pose back to rest.

    A face is folded when its normal disagrees with the normal of the source face found
    under it in the opened pose (``face_source``), where nothing is folded. Its
    neighbourhood is relaxed and re-projected onto the rest surface, each vertex only onto
    faces oriented like its own source face, so it stays on its own sheet (upper or lower lip).
    """
    U = U.copy()
    vf = vertex_face.copy()
    n = len(U)
    e = np.concatenate([G[:, [0, 1]], G[:, [1, 2]], G[:, [2, 0]]])
    e = np.concatenate([e, e[:, ::-1]])
    deg = np.bincount(e[:, 0], minlength=n).astype(np.float64)
    move = np.ones(n, bool)
    move[fixed] = False
    adj = [[] for _ in range(n)]
    for a, b in e:
        adj[a].append(b)
    for r in range(rounds):
        fn = face_normals(U, G)
        own = rest.normals[face_source]
        bad = np.nonzero((fn * own).sum(1) < 0.2)[0]
        log.info("unfold round %d: %d folded faces", r, len(bad))
        if len(bad) == 0:
            break
        region = set(G[bad].ravel().tolist())
        for _ in range(2):
            region |= {j for i in list(region) for j in adj[i]}
        region = np.array(sorted(i for i in region if move[i]), np.int64)
        for _ in range(3):
            cent = np.zeros_like(U)
            np.add.at(cent, e[:, 0], U[e[:, 1]])
            cent /= deg[:, None]
            U[region] = 0.5 * U[region] + 0.5 * cent[region]
            p, f, _, _ = rest.project(U[region], rest.normals[vf[region]], min_cos=0.5)
            U[region] = p
            vf[region] = f
    _, vf, vb, _ = rest.project(U, rest.normals[vf], min_cos=0.5)
    return U, vf, vb

"""Closest points on meshes: both projectors against brute force."""

import numpy as np
import pytest

from sphear_core.ops.proximity import ExactSurfaceProjector, SurfaceProjector, closest_point_on_triangles


def _bumpy_sphere(n=12):
    u, v = np.meshgrid(np.linspace(0, np.pi, n), np.linspace(0, 2 * np.pi, 2 * n, endpoint=False), indexing="ij")
    r = 1.0 + 0.15 * np.sin(3 * u) * np.cos(2 * v)
    V = np.stack([r * np.sin(u) * np.cos(v), r * np.cos(u), r * np.sin(u) * np.sin(v)], -1).reshape(-1, 3)
    idx = np.arange(n * 2 * n).reshape(n, 2 * n)
    F = []
    for i in range(n - 1):
        for j in range(2 * n):
            a, b, c, d = idx[i, j], idx[i, (j + 1) % (2 * n)], idx[i + 1, j], idx[i + 1, (j + 1) % (2 * n)]
            F += [[a, c, b], [b, c, d]]
    return V, np.array(F)


def _brute(V, F, P):
    tri = V[F]
    cp, _ = closest_point_on_triangles(P[:, None], tri[None, :, 0], tri[None, :, 1], tri[None, :, 2])
    return np.linalg.norm(cp - P[:, None], axis=2).min(1)


@pytest.mark.parametrize("cls", [SurfaceProjector, ExactSurfaceProjector])
def test_projectors_match_brute_force(cls):
    V, F = _bumpy_sphere()
    P = np.random.default_rng(0).normal(size=(300, 3)) * 0.9
    pts, face, bary, dist = cls(V, F).project(P)
    want = _brute(V, F, P)
    tol = 1e-9 if cls is ExactSurfaceProjector else 1e-2  # the k-nearest projector is approximate far away
    assert np.quantile(dist - want, 0.98) < tol and np.all(dist >= want - 1e-9)
    assert np.allclose(np.einsum("nk,nkd->nd", bary, V[F[face]]), pts, atol=1e-9)
    if cls is ExactSurfaceProjector:
        assert np.allclose(dist, want, atol=1e-9)


def test_compact_drops_unreferenced_vertices_and_keeps_the_faces_shape():
    from sphear_core.ops.topology import compact

    V = np.arange(8 * 3, dtype=np.float64).reshape(8, 3)
    F = np.array([[6, 2, 4], [4, 2, 7]])
    used, G = compact(F, len(V))
    assert used.tolist() == [2, 4, 6, 7] and G.tolist() == [[2, 0, 1], [1, 0, 3]]
    assert np.array_equal(V[used][G], V[F])  # the same triangles
    used, G = compact(np.zeros((0, 3), np.int64), 5)
    assert used.size == 0 and G.shape == (0, 3)

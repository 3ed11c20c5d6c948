"""Mesh topology helpers against independent references (scipy's graph components, row-wise unique)."""

from __future__ import annotations

import numpy as np
import pytest

from sphear_core.ops.topology import (
    component_labels,
    face_components,
    manifold_report,
    split_face_components,
    unique_edges,
)


def _random_graph(rng, n, m):
    return rng.integers(0, n, (m, 2))


@pytest.mark.parametrize("seed", range(6))
def test_component_labels_match_scipy(seed):
    sparse = pytest.importorskip("scipy.sparse")
    from scipy.sparse.csgraph import connected_components

    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 400))
    edges = _random_graph(rng, n, int(rng.integers(0, 2 * n)))
    if seed == 0:  # a long path in shuffled order: the worst case for hooking by id
        perm = rng.permutation(n)
        edges = np.stack([perm[:-1], perm[1:]], 1)[rng.permutation(n - 1)]
    lab = component_labels(edges, n)
    g = sparse.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    k, ref = connected_components(g, directed=False)
    # the same partition, each labelled by its smallest node
    assert len(np.unique(lab)) == k
    for c in range(k):
        members = np.nonzero(ref == c)[0]
        assert np.all(lab[members] == members.min())


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("with_scipy", [True, False])
def test_face_components_match_scipy_and_split_them_in_order(seed, with_scipy, monkeypatch):
    sparse = pytest.importorskip("scipy.sparse")
    from scipy.sparse.csgraph import connected_components

    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 300))
    F = rng.integers(0, n, (int(rng.integers(1, n)), 3))
    lab = face_components(F, n)
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]]])
    _, ref = connected_components(sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)), directed=False)
    ref = ref[F[:, 0]]
    if not with_scipy:  # the NumPy fallback
        monkeypatch.setitem(__import__("sys").modules, "scipy.sparse.csgraph", None)
    # numbered 0..k-1 in scipy's order (each component's smallest vertex), so the same labels once compacted
    np.testing.assert_array_equal(lab, np.unique(ref, return_inverse=True)[1].ravel())
    parts = split_face_components(F, n)
    assert [list(p) for p in parts] == [list(np.nonzero(lab == k)[0]) for k in range(lab.max() + 1)]
    assert face_components(np.zeros((0, 3), int)).shape == (0,) and split_face_components(np.zeros((0, 3), int)) == []


def test_unique_edges_and_manifold_counts_on_a_known_mesh():
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=2)
    F = np.asarray(s.faces)
    edges, counts = unique_edges(F)
    ref = np.unique(np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1), axis=0)
    np.testing.assert_array_equal(edges, ref)
    assert np.all(counts == 2)
    rep = manifold_report(F)
    assert (rep.euler, rep.components, rep.boundary_edges, rep.nonmanifold_edges, rep.inconsistent_edges) == (2, 1, 0, 0, 0)
    # two spheres, one with a face flipped and one face removed
    G = np.vstack([F, F + len(s.vertices)])
    G[0] = G[0, ::-1]
    G = G[:-1]
    rep = manifold_report(G)
    assert rep.components == 2 and rep.boundary_edges == 3 and rep.inconsistent_edges == 3
    assert rep.n_vertices == 2 * len(s.vertices)

"""Tests for robust multi-view triangulation, the head camera rings and the occlusion test."""

from __future__ import annotations

import numpy as np
import pytest

from sphear_core.errors import InputError, ShapeError
from sphear_core.landmarks import head_views, reprojection_errors, ring_sizes, triangulate
from sphear_core.landmarks.multiview import default_views, occluded_views, render_views
from sphear_core.render import look_at, rasterize

trimesh = pytest.importorskip("trimesh")


def synthetic_points(rng, n=300):
    """Points spread like a face: within a 12 cm ball around the origin."""
    return rng.normal(scale=0.05, size=(n, 3)).clip(-0.12, 0.12)


def observe(cams, X):
    return np.stack([c.project(X)[0] for c in cams])


@pytest.fixture(scope="module")
def cams():
    return head_views(np.zeros(3), 0.12, 16)


# ---------------------------------------------------------------------- views
def test_head_views_layout(cams):
    assert len(cams) == 16
    assert ring_sizes(16, (-20, 0, 20)) == [5, 6, 5]
    again = head_views(np.zeros(3), 0.12, 16)
    for a, b in zip(cams, again, strict=True):
        assert np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t) and np.array_equal(a.K, b.K)
    centres = np.stack([c.center for c in cams])
    dist = np.linalg.norm(centres, axis=1)
    assert np.allclose(dist, dist[0])
    assert np.all(centres[:, 2] > 0), "every camera sits in front of the face (+Z)"
    yaw = np.degrees(np.arctan2(centres[:, 0], centres[:, 2]))
    assert yaw.min() == pytest.approx(-70) and yaw.max() == pytest.approx(70)
    pitch = np.degrees(np.arcsin(centres[:, 1] / dist))
    assert sorted(set(np.round(pitch, 6))) == [-20, 0, 20]
    for c in cams:
        pix, _ = c.project(np.zeros((1, 3)))
        assert np.allclose(pix, [256, 256])
    # the enclosing sphere fills about 90% of the frame and stays inside it
    V = trimesh.creation.icosphere(3, radius=0.12).vertices
    pix, _ = cams[7].project(V)
    span = pix.max(axis=0) - pix.min(axis=0)
    assert np.all(span < 512) and np.all(span > 0.8 * 512)


def test_head_views_errors():
    with pytest.raises(InputError):
        head_views(np.zeros(3), -1.0)
    with pytest.raises(ShapeError):
        head_views(np.zeros(2), 0.1)
    with pytest.raises(InputError):
        head_views(np.zeros(3), 0.1, pitch_values_deg=(95,))


def test_default_views_frame_the_top_of_a_tall_mesh():
    # a "head" sphere on a long "neck": the views centre on the head, not the bounding box
    head = trimesh.creation.icosphere(2, radius=0.1).vertices + [0, 0.3, 0]
    neck = trimesh.creation.icosphere(2, radius=0.05).vertices * [1, 4, 1]
    cams = default_views(np.concatenate([head, neck]))
    target = cams[0].center + cams[0].forward * np.linalg.norm(cams[0].center - [0, 0.25, 0])
    assert len(cams) == 16 and abs(target[1] - 0.25) < 0.06


# ---------------------------------------------------------------------- triangulation
def test_exact_observations_are_recovered_exactly(cams):
    X = synthetic_points(np.random.default_rng(0))
    tri = triangulate(observe(cams, X), cams)
    assert tri.valid.all() and tri.points.dtype == np.float32
    assert np.abs(tri.points - X).max() < 1e-6
    assert np.nanmax(tri.reproj_error_px) < 1e-3
    assert tri.inlier.all() and (tri.n_views == 16).all()


@pytest.mark.parametrize("loss", ["soft_l1", "cauchy"])
def test_noise_outliers_and_missing_views(cams, loss):
    rng = np.random.default_rng(42)
    X = synthetic_points(rng, 478)
    obs = observe(cams, X) + rng.normal(scale=0.5, size=(16, 478, 2))
    r = rng.random((16, 478))
    outlier, missing = r < 0.1, (r >= 0.1) & (r < 0.2)  # 20% bad observations in all
    obs[outlier] += rng.uniform(-80, 80, size=(outlier.sum(), 2)) + np.sign(rng.normal(size=(outlier.sum(), 2))) * 10
    obs[missing] = np.nan
    tri = triangulate(obs, cams, loss=loss)
    assert tri.valid.all()
    err_mm = 1000 * np.linalg.norm(tri.points - X, axis=1)
    assert err_mm.max() < 1.0, f"worst point off by {err_mm.max():.3f} mm"
    assert not (tri.inlier & missing).any()
    assert (tri.inlier & outlier).sum() <= 0.02 * outlier.sum()
    assert (~tri.inlier & ~outlier & ~missing).sum() <= 0.01 * (~outlier & ~missing).sum()
    assert 0.3 < np.median(tri.reproj_error_px) < 1.0
    assert tri.view_error_px.shape == (16, 478)
    assert np.all(np.isnan(tri.view_error_px[missing]))


def test_too_few_views_gives_invalid_points(cams):
    X = synthetic_points(np.random.default_rng(1), 4)
    obs = observe(cams, X)
    obs[1:, 0] = np.nan  # point 0: one view only
    vis = np.ones((16, 4), bool)
    vis[2:, 1] = False  # point 1: two views -> valid with min_views=2, not with 3
    tri = triangulate(obs, cams, visibility=vis)
    assert tri.valid.tolist() == [False, True, True, True]
    assert np.all(np.isnan(tri.points[0])) and np.isnan(tri.reproj_error_px[0])
    assert tri.n_views[0] == 0 and not tri.inlier[:, 0].any()
    assert np.abs(tri.points[1] - X[1]).max() < 1e-6
    tri3 = triangulate(obs, cams, visibility=vis, min_views=3)
    assert tri3.valid.tolist() == [False, False, True, True]


def test_triangulate_shape_and_value_errors(cams):
    obs = observe(cams, synthetic_points(np.random.default_rng(2), 5))
    with pytest.raises(ShapeError):
        triangulate(obs[..., :1], cams)
    with pytest.raises(ShapeError):
        triangulate(obs, cams[:15])
    with pytest.raises(ShapeError):
        triangulate(obs[0], cams)
    with pytest.raises(ShapeError):
        triangulate(obs, cams, visibility=np.ones((16, 4), bool))
    with pytest.raises(ShapeError):
        triangulate(obs, cams, visibility=np.ones((16, 5)))
    with pytest.raises(InputError):
        triangulate(obs, cams, min_views=1)
    with pytest.raises(InputError):
        triangulate(obs, cams, loss="huber-ish")
    with pytest.raises(InputError):
        triangulate(obs, [None] * 16)


def test_reprojection_errors(cams):
    X = synthetic_points(np.random.default_rng(3), 6)
    obs = observe(cams, X)
    obs[0, 0] += [3.0, 4.0]
    e = reprojection_errors(X, obs, cams)
    assert e.shape == (16, 6)
    assert e[0, 0] == pytest.approx(5.0) and np.nanmax(np.delete(e.ravel(), 0)) < 1e-9


# ---------------------------------------------------------------------- occlusion and renders
def test_occluded_views_and_render_views():
    V = trimesh.creation.icosphere(3, radius=0.1).vertices.astype(np.float32)
    F = trimesh.creation.icosphere(3, radius=0.1).faces
    cam = look_at((0, 0, 0.5), (0, 0, 0), fov_deg=40, width=64, height=64)
    depth = rasterize(V, F, cam).depth
    pts = np.array([[0, 0, 0.1], [0, 0, -0.1], [0.3, 0.3, 0.0], [np.nan] * 3])
    occ = occluded_views(pts, [cam], [depth], tol_m=0.01)
    assert occ.tolist() == [[False, True, False, False]]
    images = render_views(V, F, [cam, cam], supersample=2)
    assert len(images) == 2 and images[0].shape == (64, 64, 3) and images[0].dtype == np.uint8
    assert np.array_equal(images[0], images[1])
    assert not np.array_equal(images[0][32, 32], images[0][0, 0])


def test_detector_renders_are_lit_symmetrically():
    """An off-centre key light darkens one side of the face and FaceMesh then misplaces that side's
    oval; the detector's renders of a mirror-symmetric mesh must be mirror-symmetric."""
    m = trimesh.creation.icosphere(subdivisions=4, radius=0.1)
    cam = look_at(np.array([0.0, 0.1, 0.6]), np.zeros(3), fov_deg=30, width=128, height=128)
    img = render_views(np.asarray(m.vertices), np.asarray(m.faces), [cam])[0].astype(np.float64)
    sphere = np.abs(img - img[0, 0]).sum(-1) > 0  # not background
    assert sphere.mean() > 0.2
    diff = np.abs(img - img[:, ::-1])[sphere & sphere[:, ::-1]]
    assert diff.mean() < 1.5, diff.mean()

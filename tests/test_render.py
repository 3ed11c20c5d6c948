"""Tests for sphear_core.render: camera maths, the rasterizer against a naive loop, shading, drawing."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sphear_core.errors import InputError, ShapeError
from sphear_core.render import (
    Camera,
    contact_sheet,
    draw_lines,
    draw_points,
    interpolate,
    look_at,
    pixel_normals,
    pixel_positions,
    rasterize,
    render_wireframe_overlay,
    shade,
)

trimesh = pytest.importorskip("trimesh")


def assert_close(actual, expected, atol=0.0, rtol=1e-7, what=""):
    """np.allclose that reports the largest difference and where it is."""
    actual, expected = np.asarray(actual, np.float64), np.asarray(expected, np.float64)
    assert actual.shape == expected.shape, f"{what}: shape {actual.shape} != {expected.shape}"
    diff = np.abs(actual - expected)
    tol = atol + rtol * np.abs(expected)
    if not np.all(diff <= tol):
        i = np.unravel_index(np.argmax(diff - tol), diff.shape)
        raise AssertionError(f"{what}: max diff {diff[i]:.3g} at {i}: {actual[i]} vs {expected[i]}")


def simple_camera(f=100.0, width=64, height=48) -> Camera:
    """Camera at the origin looking down +z (identity rotation)."""
    K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
    return Camera(K, np.eye(3), np.zeros(3), width, height)


def icosphere(subdivisions=3, radius=1.0, center=(0.0, 0.0, 0.0)):
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return (s.vertices + np.asarray(center)).astype(np.float32), s.faces.astype(np.int64)


# ---------------------------------------------------------------------- camera
@pytest.mark.parametrize("size", [(64, 64), (80, 50), (33, 17)])
def test_look_at_target_projects_to_image_centre(size):
    w, h = size
    rng = np.random.default_rng(1)
    for _ in range(5):
        eye, target = rng.normal(size=3), rng.normal(size=3)
        cam = look_at(eye, target, fov_deg=40, width=w, height=h)
        pix, depth = cam.project(target[None])
        assert_close(pix[0], [w / 2, h / 2], atol=1e-9, what="target pixel")
        assert_close(depth[0], np.linalg.norm(target - eye), rtol=1e-12, what="depth")
        assert_close(cam.center, eye, atol=1e-12, what="center")
        assert_close(cam.forward, (target - eye) / np.linalg.norm(target - eye), atol=1e-12)
        assert_close(np.linalg.det(cam.R), 1.0, atol=1e-12)


def test_look_at_axes_follow_conventions():
    # camera in front of a face looking at it (-Z): world +X is image right, world +Y is image up
    cam = look_at((0, 0, 1.0), (0, 0, 0), focal_px=100, width=100, height=100)
    pix, _ = cam.project(np.array([[0.1, 0, 0], [0, 0.1, 0]]))
    assert pix[0, 0] > 50 and abs(pix[0, 1] - 50) < 1e-9
    assert pix[1, 1] < 50 and abs(pix[1, 0] - 50) < 1e-9


def test_project_analytic():
    cam = simple_camera(f=100.0, width=64, height=48)
    pts = np.array([[0.1, 0.2, 2.0], [-0.5, 0.25, 1.0], [0.0, 0.0, 5.0]])
    pix, depth = cam.project(pts)
    expected = np.stack([100 * pts[:, 0] / pts[:, 2] + 32, 100 * pts[:, 1] / pts[:, 2] + 24], axis=1)
    assert_close(pix, expected, atol=1e-12, what="pixels")
    assert_close(depth, pts[:, 2], what="depth")
    # P agrees with project
    h = np.c_[pts, np.ones(3)] @ cam.P.T
    assert_close(h[:, :2] / h[:, 2:], expected, atol=1e-12, what="P")
    # batched input keeps the batch axis
    pix_b, depth_b = cam.project(np.stack([pts, pts * 2]))
    assert pix_b.shape == (2, 3, 2) and depth_b.shape == (2, 3)
    assert_close(pix_b[1], cam.project(pts * 2)[0], atol=1e-12)


def test_fov_and_scaled_camera():
    cam = look_at((0, 0, 1), (0, 0, 0), fov_deg=90, width=40, height=20)
    assert_close(cam.K[0, 0], 10.0, rtol=1e-12, what="focal from the smaller side")
    pts = np.random.default_rng(0).normal(size=(10, 3)) * 0.2
    big = cam.scaled(3)
    assert (big.width, big.height) == (120, 60)
    assert_close(big.project(pts)[0], 3 * cam.project(pts)[0], atol=1e-9, what="scaled pixels")


def test_ray_directions_hit_pixel_centres():
    cam = look_at((0.3, 0.2, 1.5), (0, 0, 0), fov_deg=50, width=12, height=9)
    d = cam.ray_directions()
    assert d.shape == (9, 12, 3)
    pix, depth = cam.project(cam.center + 2.0 * d.reshape(-1, 3))
    u, v = np.meshgrid(np.arange(12) + 0.5, np.arange(9) + 0.5)
    assert_close(pix, np.stack([u.ravel(), v.ravel()], 1), atol=1e-9, what="ray pixels")
    assert np.all(depth > 0)


def test_camera_dict_round_trip():
    cam = look_at((0.1, 0.3, 0.6), (0, 0.05, 0), focal_px=700.0, width=640, height=480)
    d = json.loads(json.dumps(cam.to_dict()))
    back = Camera.from_dict(d)
    for name in ("K", "R", "t"):
        assert_close(getattr(back, name), getattr(cam, name), what=name)
    assert (back.width, back.height) == (640, 480)
    with pytest.raises(InputError):
        Camera.from_dict({"K": cam.K.tolist()})


def test_camera_errors():
    with pytest.raises(ShapeError):
        Camera(np.eye(2), np.eye(3), np.zeros(3), 10, 10)
    with pytest.raises(InputError):
        Camera(np.diag([10.0, 10.0, 1.0]), 2 * np.eye(3), np.zeros(3), 10, 10)  # not a rotation
    with pytest.raises(InputError):
        Camera(np.diag([10.0, 10.0, 1.0]), np.diag([1.0, 1.0, -1.0]), np.zeros(3), 10, 10)  # reflection
    with pytest.raises(InputError):
        Camera(np.diag([10.0, 10.0, 1.0]), np.eye(3), np.zeros(3), 0, 10)
    with pytest.raises(InputError):
        look_at((0, 0, 1), (0, 0, 1))
    with pytest.raises(InputError):
        look_at((0, 1, 0), (0, 0, 0), up=(0, 1, 0))
    with pytest.raises(InputError):
        look_at((0, 0, 1), (0, 0, 0), focal_px=10, fov_deg=10)
    cam = simple_camera()
    with pytest.raises(InputError):
        cam.project(np.zeros(3))
    with pytest.raises(ShapeError):
        cam.project(np.zeros((4, 2)))
    with pytest.raises(InputError):
        cam.project(np.full((1, 3), np.nan))
    K = cam.K
    with pytest.raises(ValueError):  # frozen arrays
        K[0, 0] = 1.0


# ---------------------------------------------------------------------- rasterizer vs naive loop
def naive_rasterize(V, F, cam, cull_backfaces=False):
    """Per-pixel, per-triangle reference with inclusive edges and perspective-correct depth."""
    V = np.asarray(V, np.float64)
    pix, z = cam.project(V)
    face_id = np.full((cam.height, cam.width), -1)
    depth = np.full((cam.height, cam.width), np.inf)
    for y in range(cam.height):
        for x in range(cam.width):
            p = np.array([x + 0.5, y + 0.5])
            for f, (a, b, c) in enumerate(F):
                if min(z[a], z[b], z[c]) <= 1e-6:
                    continue
                pa, pb, pc = pix[a], pix[b], pix[c]
                area = (pb[0] - pa[0]) * (pc[1] - pa[1]) - (pc[0] - pa[0]) * (pb[1] - pa[1])
                if area == 0 or (cull_backfaces and area > 0):
                    continue
                w0 = (pc[0] - pb[0]) * (p[1] - pb[1]) - (pc[1] - pb[1]) * (p[0] - pb[0])
                w1 = (pa[0] - pc[0]) * (p[1] - pc[1]) - (pa[1] - pc[1]) * (p[0] - pc[0])
                w2 = (pb[0] - pa[0]) * (p[1] - pa[1]) - (pb[1] - pa[1]) * (p[0] - pa[0])
                bary = np.array([w0, w1, w2]) / area
                if np.any(bary < 0):
                    continue
                d = 1.0 / np.sum(bary / z[[a, b, c]])
                if d < depth[y, x]:
                    depth[y, x], face_id[y, x] = d, f
    return face_id, depth


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("cull", [False, True])
def test_rasterize_matches_naive_loop(seed, dtype, cull):
    rng = np.random.default_rng(seed)
    cam = look_at((0, 0, 3.0), (0, 0, 0), fov_deg=45, width=24, height=18)
    centers = rng.uniform(-0.9, 0.9, size=(8, 1, 3))
    V = (centers + rng.normal(scale=0.4, size=(8, 3, 3))).reshape(-1, 3).astype(dtype)
    F = np.arange(len(V)).reshape(-1, 3)
    frags = rasterize(V, F, cam, cull_backfaces=cull)
    ref_id, ref_depth = naive_rasterize(V, F, cam, cull_backfaces=cull)
    assert frags.face_id.shape == (18, 24) and frags.face_id.dtype == np.int32
    assert frags.bary.dtype == np.float32 and frags.depth.dtype == np.float32
    differ = frags.face_id != ref_id
    # pixel centres exactly on an edge, or z-ties, are the only admissible differences
    assert differ.mean() <= 0.01, f"{differ.sum()} pixels differ"
    both = (frags.face_id >= 0) & (ref_id >= 0)
    assert_close(frags.depth[both], ref_depth[both], rtol=1e-5, what="depth")
    assert np.all(np.isinf(frags.depth[frags.face_id < 0]))
    b = frags.bary[frags.mask]
    assert_close(b.sum(axis=1), np.ones(len(b)), atol=1e-5, what="bary sum")
    assert b.min() >= -1e-6


def test_shared_edges_and_vertices_are_covered_exactly_once():
    # a grid whose vertices sit exactly on pixel centres: edges (horizontal, vertical, diagonal)
    # run through pixel centres, the worst case for a tie rule
    cam = simple_camera(f=1.0, width=12, height=12)
    K = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])
    cam = Camera(K, np.eye(3), np.zeros(3), 12, 12)
    n = 8
    xs = np.arange(n + 1) + 2.5
    gx, gy = np.meshgrid(xs, xs)
    V = np.stack([gx.ravel(), gy.ravel(), np.ones(gx.size)], axis=1)
    idx = np.arange(V.shape[0]).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    F = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    coverage = np.zeros((12, 12), int)
    for f in F:
        coverage += rasterize(V, f[None], cam).mask
    interior = np.zeros((12, 12), bool)
    interior[3:2 + n, 3:2 + n] = True  # pixel centres strictly inside the grid square
    assert np.all(coverage <= 1), "a pixel was covered twice"
    assert np.all(coverage[interior] == 1), "hole on a shared edge or vertex"
    assert np.array_equal(rasterize(V, F, cam).mask, coverage == 1)


def test_closed_sphere_renders_as_a_full_disc():
    radius, dist, f = 0.5, 3.0, 200.0
    V, F = icosphere(4, radius)
    rng = np.random.default_rng(3)
    for _ in range(3):
        # random orientation of the mesh so triangle edges fall at arbitrary angles
        q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        q *= np.sign(np.linalg.det(q))
        Vr = V @ q.T
        cam = look_at((0, 0, dist), (0, 0, 0), focal_px=f, width=128, height=128)
        frags = rasterize(Vr, F, cam)
        r_px = f * radius / np.sqrt(dist**2 - radius**2)  # tangent cone of a sphere
        u, v = np.meshgrid(np.arange(128) + 0.5, np.arange(128) + 0.5)
        r = np.hypot(u - 64, v - 64)
        assert frags.mask[r < 0.97 * r_px].all(), "background leaks through a closed mesh"
        assert not frags.mask[r > r_px + 0.75].any()
        assert abs(frags.mask.sum() / (np.pi * r_px**2) - 1) < 0.03
        culled = rasterize(Vr, F, cam, cull_backfaces=True)
        assert np.array_equal(culled.mask, frags.mask), "a back face was visible"
        # front faces only: normals at covered pixels face the camera
        n = pixel_normals(frags, Vr)
        assert np.all(n[frags.mask][:, 2] > -0.05)


def test_barycentrics_reproduce_pixel_centres():
    V, F = icosphere(3, 0.4)
    cam = look_at((0.4, 0.3, 1.6), (0, 0, 0), fov_deg=40, width=64, height=48)
    frags = rasterize(V, F, cam)
    pos = pixel_positions(frags, V)
    m = frags.mask
    pix, depth = cam.project(pos[m])
    u, v = np.meshgrid(np.arange(64) + 0.5, np.arange(48) + 0.5)
    assert_close(pix, np.stack([u[m], v[m]], 1), atol=2e-3, what="re-projected centres")
    assert_close(depth, frags.depth[m], rtol=1e-5, what="depth")
    assert np.all(np.isnan(pos[~m]))
    # per-vertex and per-corner attributes interpolate identically
    attr = np.random.default_rng(0).normal(size=(len(V), 2))
    assert_close(interpolate(frags, attr), interpolate(frags, attr[F]), atol=1e-6)


def test_near_plane_and_offscreen_triangles_are_dropped():
    cam = simple_camera(f=50.0, width=32, height=32)
    V = np.array([[-1, -1, 1.0], [1, -1, 1.0], [0, 1, -1.0], [-1, -1, 2], [1, -1, 2], [0, 1, 2]])
    frags = rasterize(V, [[0, 1, 2]], cam)
    assert not frags.mask.any()
    far = V.copy()
    far[3:, 0] += 100.0
    assert not rasterize(far, [[3, 4, 5]], cam).mask.any()
    assert rasterize(V, [[3, 4, 5]], cam).mask.any()


def test_large_triangle_bigger_than_the_image():
    cam = simple_camera(f=50.0, width=40, height=30)
    V = np.array([[-50, -50, 1.0], [50, -50, 1.0], [0, 80, 1.0]])
    frags = rasterize(V, [[0, 1, 2]], cam)
    assert frags.mask.all()
    assert_close(frags.depth, np.ones((30, 40)), rtol=1e-6)


def test_batching_does_not_change_the_result(monkeypatch):
    import sphear_core.render.raster as raster

    V, F = icosphere(2, 0.5)
    V = np.concatenate([V, [[-5, -5, -1.0], [5, -5, -1.0], [0, 5, -1.0]]])  # a huge backdrop
    F = np.concatenate([F, [[len(V) - 3, len(V) - 2, len(V) - 1]]])
    cam = look_at((0, 0, 2.0), (0, 0, 0), fov_deg=40, width=40, height=36)
    ref = rasterize(V, F, cam)
    monkeypatch.setattr(raster, "_CHUNK", 37)  # many batches, and strips for the big triangle
    small = rasterize(V, F, cam)
    assert np.array_equal(ref.face_id, small.face_id)
    assert np.array_equal(ref.depth, small.depth) and np.array_equal(ref.bary, small.bary)
    assert ref.mask.all() and (ref.face_id == len(F) - 1).sum() > 0


def test_empty_mesh_renders_background():
    cam = simple_camera()
    frags = rasterize(np.zeros((0, 3)), np.zeros((0, 3), np.int64), cam)
    assert not frags.mask.any() and np.isinf(frags.depth).all()
    img = shade(np.zeros((0, 3)), np.zeros((0, 3), np.int64), cam, background=(0, 0, 0))
    assert img.shape == (48, 64, 3) and not img.any()


def test_rasterize_errors():
    cam = simple_camera()
    V = np.zeros((3, 3))
    with pytest.raises(ShapeError):
        rasterize(np.zeros((3, 2)), [[0, 1, 2]], cam)
    with pytest.raises(InputError):
        rasterize(V, [[0, 1, 3]], cam)
    with pytest.raises(ShapeError):
        rasterize(V, [[0.0, 1.0, 2.0]], cam)
    with pytest.raises(InputError):
        rasterize(V, [[0, 1, 2]], "camera")
    frags = rasterize(V, [[0, 1, 2]], cam)
    with pytest.raises(ShapeError):
        interpolate(frags, np.zeros((4, 2)))


# ---------------------------------------------------------------------- shading
def test_shade_range_dtype_and_background():
    V, F = icosphere(3, 0.5)
    cam = look_at((0, 0, 2.0), (0, 0, 0), fov_deg=40, width=48, height=40)
    img = shade(V, F, cam, base_color=(0.7, 0.5, 0.4), background=(0.1, 0.2, 0.3))
    assert img.shape == (40, 48, 3) and img.dtype == np.float32
    assert img.min() >= 0 and img.max() <= 1
    mask = rasterize(V, F, cam).mask
    assert_close(img[~mask], np.broadcast_to([0.1, 0.2, 0.3], img[~mask].shape), atol=1e-7)
    assert np.abs(img[mask] - [0.1, 0.2, 0.3]).max() > 0.1
    # antialiased edges mix surface and background, interiors keep their colour
    aa = shade(V, F, cam, base_color=(0.7, 0.5, 0.4), background=(0.1, 0.2, 0.3), supersample=3)
    assert aa.shape == img.shape and aa.min() >= 0 and aa.max() <= 1
    assert np.abs(aa - img).max() > 0.05
    assert_close(aa[0, 0], [0.1, 0.2, 0.3], atol=1e-6)


def test_lambert_matches_analytic_value():
    # a square facing the camera, lit head-on: colour = albedo * (ambient + intensity)
    V = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0.0]])
    F = [[0, 1, 2], [0, 2, 3]]
    cam = look_at((0, 0, 3.0), (0, 0, 0), fov_deg=20, width=16, height=16)
    img = shade(V, F, cam, base_color=(0.5, 0.4, 0.2), light_dirs=[[0, 0, 1.0]], light_intensities=[0.6],
                ambient=0.2, specular=0.0)
    assert_close(img[8, 8], np.array([0.5, 0.4, 0.2]) * 0.8, atol=1e-6, what="Lambert")
    # a light from behind leaves only the ambient term
    img = shade(V, F, cam, base_color=(0.5, 0.4, 0.2), light_dirs=[[0, 0, -1.0]], ambient=0.2, specular=0.0)
    assert_close(img[8, 8], np.array([0.5, 0.4, 0.2]) * 0.2, atol=1e-6, what="ambient only")


def test_vertex_colours_and_textures():
    V, F = icosphere(2, 0.5)
    cam = look_at((0, 0, 2.0), (0, 0, 0), fov_deg=40, width=32, height=32)
    mask = rasterize(V, F, cam).mask
    red = np.tile([[1.0, 0.0, 0.0]], (len(V), 1))
    img = shade(V, F, cam, vertex_colors=red, specular=0.0)
    assert np.all(img[mask][:, 1:] == 0) and img[mask][:, 0].min() > 0.1
    # texture: left half blue, right half green; every vertex samples u = 0.75 (green)
    tex = np.zeros((4, 8, 3), np.uint8)
    tex[:, :4, 2] = 255
    tex[:, 4:, 1] = 255
    uv = np.array([[0.75, 0.5]])
    face_uv = np.zeros_like(F)
    img = shade(V, F, cam, uv=uv, face_uv=face_uv, texture=tex, specular=0.0)
    assert np.all(img[mask][:, [0, 2]] == 0) and img[mask][:, 1].min() > 0.1
    with pytest.raises(InputError):
        shade(V, F, cam, uv=uv, texture=tex)
    with pytest.raises(ShapeError):
        shade(V, F, cam, vertex_colors=red[:5])


# ---------------------------------------------------------------------- drawing
def test_draw_points_lines_and_sheet():
    img = np.zeros((20, 30, 3), np.uint8)
    out = draw_points(img, [[10.5, 10.5], [np.nan, 3.0]], color=(1.0, 0.5, 0.0), radius=2.0)
    assert img.max() == 0, "input must not be modified"
    drawn = np.all(out == [255, 128, 0], axis=-1)
    assert 9 <= drawn.sum() <= 16 and drawn[10, 10]
    line = draw_lines(np.zeros((20, 30, 3)), [[2.5, 5.5]], [[20.5, 5.5]], color=(0, 1, 0))
    rows = np.nonzero(line[..., 1].any(axis=1))[0]
    cols = np.nonzero(line[..., 1].any(axis=0))[0]
    assert rows.tolist() == [5] and cols.min() == 2 and cols.max() == 20
    sheet = contact_sheet([img, out, img], n_cols=2, pad=1)
    assert sheet.shape == (2 * 20 + 3, 2 * 30 + 3, 3) and sheet.dtype == np.uint8
    with pytest.raises(ShapeError):
        contact_sheet([img, np.zeros((5, 5, 3), np.uint8)])


def test_wireframe_overlay_draws_only_visible_edges():
    V, F = icosphere(1, 0.5)
    cam = look_at((0, 0, 2.0), (0, 0, 0), fov_deg=40, width=64, height=64)
    base = np.ones((64, 64, 3), np.float32)
    visible = render_wireframe_overlay(base, V, F, cam, color=(0, 0, 0))
    everything = render_wireframe_overlay(base, V, F, cam, color=(0, 0, 0), rel_tol=10.0)
    n_vis = int((visible[..., 0] == 0).sum())
    n_all = int((everything[..., 0] == 0).sum())
    assert 0 < n_vis < n_all
    mask = np.pad(rasterize(V, F, cam).mask, 1)
    near = mask[1:-1, 1:-1] | mask[:-2, 1:-1] | mask[2:, 1:-1] | mask[1:-1, :-2] | mask[1:-1, 2:]
    assert not np.any((visible[..., 0] == 0) & ~near), "edges drawn off the silhouette"


def test_draw_text_draws_each_glyph_where_asked_and_refuses_what_it_cannot_draw():
    from sphear_core.render import draw_text, text_width

    img = np.ones((20, 60, 3), np.uint8) * 255
    out = draw_text(img, "10.5 mm", 2, 3, scale=2)
    assert (img == 255).all()  # a copy: the input is left alone
    ink = np.argwhere((out < 128).all(axis=2))
    assert ink[:, 0].min() == 3 and ink[:, 0].max() == 3 + 5 * 2 - 1  # five font rows of two pixels
    assert ink[:, 1].min() == 2 and ink[:, 1].max() == 2 + text_width("10.5 mm", 2) - 1
    glyphs = [np.asarray(draw_text(np.ones((5, 3, 3)), d, 0, 0, scale=1))[..., 0] for d in "0123456789"]
    assert len({g.tobytes() for g in glyphs}) == 10  # every digit its own shape
    assert np.array_equal(draw_text(np.ones((5, 3, 3)), "8", 0, 0, scale=1)[..., 0],
                          1 - np.array([[1, 1, 1], [1, 0, 1], [1, 1, 1], [1, 0, 1], [1, 1, 1]]))
    edge = draw_text(img, "88", 55, 15, scale=2)  # clipped at the border, no error
    assert (edge[15:, 55:] < 128).any() and (edge[:15] == 255).all()
    with pytest.raises(ValueError, match="no glyph"):
        draw_text(img, "1e-5", 0, 0)

"""A scan's own colour (vertex colours or a texture) reaches the automatic landmarks' renders."""

from __future__ import annotations

import numpy as np
import pytest

from sphear_core.errors import InputError
from sphear_core.registration.pipeline import ScanColors, read_image, scan_colors

pytestmark = pytest.mark.torch


class _Stop(Exception):
    pass


def _capture_renders(monkeypatch):
    """Replace the multi-view detector: record what it is asked to render, then stop register()."""
    import sphear_core.landmarks.multiview as mv

    seen = {}

    def fake(V, F, cams=None, **kw):
        seen.update(V=np.asarray(V), F=np.asarray(F), **kw)
        raise _Stop

    monkeypatch.setattr(mv, "detect_landmarks_multiview", fake)
    return seen


def _head_and_speck(template):
    """The template skin with a small second component in front of it (register keeps the largest)."""
    import trimesh

    F0 = template.faces[template.skin_faces].astype(np.int64)
    used = np.unique(F0)
    remap = -np.ones(template.n_vertices, np.int64)
    remap[used] = np.arange(len(used))
    V0, F0 = template.vertices[used].astype(np.float64), remap[F0]
    s = trimesh.creation.icosphere(subdivisions=1, radius=0.005)
    V = np.vstack([np.asarray(s.vertices) + [0.0, 0.0, 0.3], V0])  # the speck comes first
    F = np.vstack([np.asarray(s.faces), F0 + len(s.vertices)])
    return V, F, len(s.vertices), len(s.faces)


def test_vertex_colours_reach_the_renders_cut_like_the_scan(template, monkeypatch):
    from sphear_core.registration.pipeline import register

    V, F, n_speck, _ = _head_and_speck(template)
    rng = np.random.default_rng(0)
    C = rng.integers(0, 256, (len(V), 3), dtype=np.uint8)
    seen = _capture_renders(monkeypatch)
    with pytest.raises(_Stop):
        register(V, F, template=template, colors=ScanColors(vertex_colors=C), steps=1)
    assert len(seen["V"]) == len(V) - n_speck  # the speck was dropped ...
    np.testing.assert_allclose(seen["vertex_colors"], C[n_speck:] / 255.0)  # ... and its colours with it
    assert seen["texture"] is None
    # without colours the renders get none (a uniform skin tone)
    with pytest.raises(_Stop):
        register(V, F, template=template, steps=1)
    assert seen["vertex_colors"] is None and seen["texture"] is None


def test_a_texture_reaches_the_renders_with_the_kept_faces_uvs(template, monkeypatch):
    from sphear_core.registration.pipeline import register

    V, F, _, n_speck_faces = _head_and_speck(template)
    uv = np.random.default_rng(1).random((3 * len(F), 2))
    face_uv = np.arange(3 * len(F)).reshape(-1, 3)
    tex = np.zeros((8, 16, 4), np.uint8)
    tex[..., 0] = 200
    seen = _capture_renders(monkeypatch)
    with pytest.raises(_Stop):
        register(V, F, template=template, colors=ScanColors(uv=uv, face_uv=face_uv, texture=tex), steps=1)
    np.testing.assert_array_equal(seen["face_uv"], face_uv[n_speck_faces:])
    assert seen["texture"].shape == (8, 16, 3) and np.allclose(seen["texture"][..., 0], 200 / 255.0)
    assert seen["vertex_colors"] is None


def test_bad_scan_colours_are_refused_by_name(template):
    from sphear_core.registration.pipeline import register

    V, F, _, _ = _head_and_speck(template)
    P = template.landmark_points(template.vertices, "478")
    good = np.full((len(V), 3), 0.5)
    nan = good.copy()
    nan[3, 1] = np.nan
    uv, fuv, tex = np.zeros((3, 2)), np.zeros((len(F), 3), int), np.zeros((4, 4, 3))
    cases = [
        (ScanColors(vertex_colors=good[:-1]), "vertex_colors"),
        (ScanColors(vertex_colors=nan), "NaN"),
        (ScanColors(vertex_colors=good * 255.0), r"in \[0, 1\]"),
        (ScanColors(vertex_colors=good[:, :2]), "3 \\(RGB\\) or 4"),
        (ScanColors(uv=uv, face_uv=fuv), "together"),
        (ScanColors(vertex_colors=good, uv=uv, face_uv=fuv, texture=tex), "not both"),
        (ScanColors(uv=uv, face_uv=fuv[:-1], texture=tex), "face_uv"),
        (ScanColors(uv=uv, face_uv=fuv + 3, texture=tex), "face_uv indices outside"),
    ]
    for colors, message in cases:
        with pytest.raises(InputError, match=message):
            register(V, F, template=template, colors=colors, landmarks=P, steps=1, name="head.ply")


def _textured_obj(tmp_path, V, F, texture_name="skin.png"):
    lines = ["mtllib head.mtl", "usemtl skin"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in V]
    lines += [f"vt {u:.4f} {v:.4f}" for u, v in np.random.default_rng(2).random((len(V), 2))]
    lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in F + 1]
    (tmp_path / "head.obj").write_text("\n".join(lines) + "\n")
    (tmp_path / "head.mtl").write_text(f"newmtl skin\nmap_Kd {texture_name}\n")
    return tmp_path / "head.obj"


def test_scan_colours_come_from_the_file(tmp_path):
    import trimesh

    from sphear_core.io.mesh import load_mesh, save_mesh
    from sphear_core.io.png import write_png

    s = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    V, F = np.asarray(s.vertices), np.asarray(s.faces)
    image = np.random.default_rng(3).integers(0, 256, (6, 10, 3), dtype=np.uint8)
    write_png(tmp_path / "skin.png", image)
    path = _textured_obj(tmp_path, V, F)
    c = scan_colors(load_mesh(path), path)
    assert c.kind == "texture" and "skin.png" in c.source
    np.testing.assert_array_equal(c.texture, image)
    assert c.uv.shape == (len(V), 2) and c.face_uv.shape == F.shape
    # a texture the file names but that is not there: left out, and why is said
    (tmp_path / "skin.png").unlink()
    c = scan_colors(load_mesh(path), path)
    assert c.kind == "none" and "skin.png" in c.source and "no such image" in c.source
    # vertex colours (PLY)
    col = np.random.default_rng(4).random((len(V), 3)).astype(np.float32)
    save_mesh(tmp_path / "head.ply", V, F, vertex_colors=col)
    c = scan_colors(load_mesh(tmp_path / "head.ply"), tmp_path / "head.ply")
    assert c.kind == "vertex colours"
    np.testing.assert_allclose(c.checked(len(V), len(F)).vertex_colors, col, atol=1 / 255)
    # neither
    save_mesh(tmp_path / "plain.ply", V, F)
    assert scan_colors(load_mesh(tmp_path / "plain.ply"), tmp_path / "plain.ply") is None


def test_register_file_shows_a_files_colours_only_when_asked(template, tmp_path, monkeypatch):
    from sphear_core.io.mesh import save_mesh
    from sphear_core.registration.pipeline import register_file

    V, F, n_speck, _ = _head_and_speck(template)
    col = np.random.default_rng(5).random((len(V), 3)).astype(np.float32)
    save_mesh(tmp_path / "head.ply", V, F, vertex_colors=col)
    seen = _capture_renders(monkeypatch)
    with pytest.raises(_Stop):
        register_file(tmp_path / "head.ply", tmp_path / "out", template=template, use_colors=True, steps=1)
    np.testing.assert_allclose(seen["vertex_colors"], col[n_speck:], atol=1 / 255)
    with pytest.raises(_Stop):
        register_file(tmp_path / "head.ply", tmp_path / "out", template=template, steps=1)
    assert seen["vertex_colors"] is None


def test_read_image_reads_other_formats_and_names_bad_files(tmp_path):
    oiio = pytest.importorskip("OpenImageIO")
    image = np.zeros((8, 12, 3), np.uint8)
    image[:4] = (250, 10, 10)  # red on top, black below
    out = oiio.ImageOutput.create(str(tmp_path / "skin.tif"))
    assert out.open(str(tmp_path / "skin.tif"), oiio.ImageSpec(12, 8, 3, oiio.UINT8))
    out.write_image(image)
    out.close()
    got = read_image(tmp_path / "skin.tif")
    np.testing.assert_array_equal(got, image)
    (tmp_path / "broken.jpg").write_bytes(b"not a jpeg")
    with pytest.raises(InputError, match="broken.jpg"):
        read_image(tmp_path / "broken.jpg")
    with pytest.raises(InputError, match="no such image"):
        read_image(tmp_path / "missing.png")


def test_register_cli_shows_colours_only_when_asked(tmp_path, monkeypatch):
    import sphear_core.registration.pipeline as pipeline
    from sphear_core.cli import main

    calls = []

    def fake(scan, out, **kw):
        calls.append(kw["use_colors"])
        raise _Stop

    monkeypatch.setattr(pipeline, "register_file", fake)
    (tmp_path / "s.ply").write_bytes(b"")
    for extra, expected in (([], False), (["--colors"], True)):
        with pytest.raises(_Stop):
            main(["register", "--scan", str(tmp_path / "s.ply"), "--out", str(tmp_path / "o"), *extra])
        assert calls[-1] is expected

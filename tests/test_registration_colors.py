"""A scan's own colour (vertex colours or a texture) reaches the automatic landmarks' renders."""

from __future__ import annotations

import numpy as np
import pytest

from sphear_core.errors import InputError
from sphear_core.registration.pipeline import ScanColors, scan_colors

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


def test_a_large_texture_is_filtered_down_for_the_renders(monkeypatch):
    import sphear_core.registration.pipeline as pipeline

    monkeypatch.setattr(pipeline, "TEXTURE_MAX_SIDE", 8)
    tex = np.random.default_rng(9).integers(0, 256, (13, 20, 4), dtype=np.uint8)  # RGBA, 20 wide
    uv, fuv = np.zeros((3, 2)), np.zeros((2, 3), int)
    c = ScanColors(uv=uv, face_uv=fuv, texture=tex, source="texture t.png").checked(3, 2)
    # factor 3 (20 -> 7 columns, 13 -> 5 rows), each pixel the mean of its 3 x 3 block, alpha dropped
    assert c.texture.shape == (5, 7, 3)
    assert c.source == "texture t.png (20x13 filtered to 7x5 for the renders)"
    np.testing.assert_allclose(c.texture[0, 0], tex[:3, :3, :3].reshape(-1, 3).mean(0) / 255, atol=1e-6)
    # the last block holds row 12 and columns 18-19, the missing row and column repeated
    corner = tex[[12, 12, 12]][:, [18, 19, 19], :3].reshape(-1, 3).mean(0) / 255
    np.testing.assert_allclose(c.texture[-1, -1], corner, atol=1e-6)
    small = ScanColors(uv=uv, face_uv=fuv, texture=tex[:8, :8]).checked(3, 2)
    assert small.texture.shape == (8, 8, 3) and small.source == "given"  # not larger: kept as it is
    # float textures are checked before filtering, which could average a fault away
    bad = tex[..., :3] / 255.0
    bad[0, 0, 0] = 2.0
    with pytest.raises(InputError, match=r"texture must be in \[0, 1\]"):
        ScanColors(uv=uv, face_uv=fuv, texture=bad).checked(3, 2)
    bad[0, 0, 0] = np.nan
    with pytest.raises(InputError, match="texture contain NaN"):
        ScanColors(uv=uv, face_uv=fuv, texture=bad).checked(3, 2)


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


def _glb_to_gltf(glb_path, image_uri: str | None = None) -> dict:
    """A .gltf document holding a GLB's json, with the binary chunk as a data URI and, when
    given, the first image replaced by ``image_uri``."""
    import base64

    from sphear_core.io.gltf import GltfReader

    reader = GltfReader(glb_path)
    doc, raw = reader.doc, reader.buffer(0)
    doc["buffers"] = [{"byteLength": len(raw), "uri": "data:application/octet-stream;base64," + base64.b64encode(raw).decode()}]
    if image_uri is not None:
        doc["images"][0] = {"uri": image_uri}
    return doc


def test_a_glbs_embedded_texture_reaches_the_renders(template, tmp_path, monkeypatch, caplog):
    import base64
    import json

    import trimesh

    from sphear_core.io.gltf import save_glb
    from sphear_core.io.mesh import load_mesh
    from sphear_core.io.png import encode_png
    from sphear_core.registration.pipeline import register_file

    s = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    V, F = np.asarray(s.vertices), np.asarray(s.faces)
    uv = np.random.default_rng(6).random((len(V), 2))
    image = np.random.default_rng(7).integers(0, 256, (6, 10, 3), dtype=np.uint8)
    save_glb(tmp_path / "head.glb", V, F, uv=uv, base_color_png=encode_png(image))
    m = load_mesh(tmp_path / "head.glb")
    assert m.texture_path is None and m.texture_bytes[:4] == b"\x89PNG"
    c = scan_colors(m, tmp_path / "head.glb")
    assert c.kind == "texture" and c.source == "texture embedded in head.glb"
    np.testing.assert_array_equal(c.texture, image)
    # the uv come back at the vertices (the glb splits no seams here), origin bottom-left
    np.testing.assert_allclose(c.uv[c.face_uv], uv[F], atol=1e-6)

    # register_file passes it on to the renders
    V2, F2, n_speck, _ = _head_and_speck(template)
    uv2 = np.random.default_rng(8).random((len(V2), 2))
    save_glb(tmp_path / "speck.glb", V2, F2, uv=uv2, base_color_png=encode_png(image))
    seen = _capture_renders(monkeypatch)
    with pytest.raises(_Stop):
        register_file(tmp_path / "speck.glb", tmp_path / "out", template=template, use_colors=True, steps=1)
    np.testing.assert_array_equal((seen["texture"] * 255).round(), image)

    # a .gltf with the image in a data URI: the JPEG is read through OpenImageIO
    oiio = pytest.importorskip("OpenImageIO")
    flat = np.full((8, 8, 3), (200, 40, 30), np.uint8)
    out = oiio.ImageOutput.create(str(tmp_path / "flat.jpg"))
    assert out.open(str(tmp_path / "flat.jpg"), oiio.ImageSpec(8, 8, 3, oiio.UINT8))
    out.write_image(flat)
    out.close()
    jpeg = (tmp_path / "flat.jpg").read_bytes()
    glb = tmp_path / "head.glb"
    doc = _glb_to_gltf(glb, "data:image/jpeg;base64," + base64.b64encode(jpeg).decode())
    (tmp_path / "head.gltf").write_text(json.dumps(doc))
    c = scan_colors(load_mesh(tmp_path / "head.gltf"), tmp_path / "head.gltf")
    assert c.kind == "texture" and c.texture.shape == (8, 8, 3)
    assert np.abs(c.texture.astype(int) - flat).max() <= 3  # JPEG's loss on a flat colour

    # embedded bytes that are no image: the geometry loads, the texture is left out and why is said
    doc = _glb_to_gltf(glb, "data:image/png;base64," + base64.b64encode(b"\x89PNG\r\n\x1a\n broken").decode())
    (tmp_path / "broken.gltf").write_text(json.dumps(doc))
    c = scan_colors(load_mesh(tmp_path / "broken.gltf"), tmp_path / "broken.gltf")
    assert c.kind == "none" and c.source.startswith("none: texture embedded in broken.gltf unreadable")
    # an image entry pointing at a buffer view that is not there: logged at load, mesh kept
    doc = _glb_to_gltf(glb)
    doc["images"][0] = {"bufferView": 99, "mimeType": "image/png"}
    (tmp_path / "noview.gltf").write_text(json.dumps(doc))
    with caplog.at_level("WARNING"):
        m = load_mesh(tmp_path / "noview.gltf")
    assert m.texture_bytes is None and len(m.faces) == len(F)
    assert "embedded texture" in caplog.text and "bufferViews[99]" in caplog.text
    assert scan_colors(m, tmp_path / "noview.gltf") is None


def test_a_scan_with_several_textures_is_shown_with_each(tmp_path, caplog):
    """A photogrammetry scan's faces sample several images: each face keeps its own (OBJ: the
    usemtl in force; glTF: its primitive's material), and the renders get one atlas in which every
    face reads the colour its own image has at its uv; an unreadable image's faces show the skin
    tone; one image shared by several materials is still one texture."""
    import base64
    import json

    import trimesh

    from sphear_core.io.gltf import save_glb
    from sphear_core.io.mesh import load_mesh
    from sphear_core.io.png import encode_png, write_png
    from sphear_core.landmarks.multiview import SKIN_RGB
    from sphear_core.render.shade import _sample_bilinear

    s = trimesh.creation.icosphere(subdivisions=1, radius=0.1)
    V, F = np.asarray(s.vertices), np.asarray(s.faces)
    path = _textured_obj(tmp_path, V, F)  # one material, skin.png
    text = path.read_text().splitlines()
    first_face = next(i for i, line in enumerate(text) if line.startswith("f "))
    text.insert(first_face + 10, "usemtl other")  # the last faces use a second material
    path.write_text("\n".join(text) + "\n")
    rng = np.random.default_rng(3)
    images = {"skin.png": rng.integers(0, 256, (6, 9, 3), dtype=np.uint8),
              "skin2.png": rng.integers(0, 256, (5, 4, 3), dtype=np.uint8)}
    for name, im in images.items():
        write_png(tmp_path / name, im)
    (tmp_path / "head.mtl").write_text("newmtl skin\nmap_Kd skin.png\nnewmtl other\nmap_Kd skin2.png\n")
    m = load_mesh(path)
    assert m.texture_path is None and [t.name for t in m.textures] == ["skin.png", "skin2.png"]
    assert m.face_texture.tolist() == [0] * 10 + [1] * (len(F) - 10)

    def colours(c):  # (F, 3): each face's colour at its uv centroid, in the renders' texture
        return _sample_bilinear(np.asarray(c.texture, np.float64), c.uv[c.face_uv].mean(1))

    def own(mesh, name):  # the same, read from the face's own image
        return _sample_bilinear(images[name] / 255.0, mesh.uv[mesh.face_uv].mean(1))

    c = scan_colors(m, path)
    assert c.kind == "texture" and "2 textures (skin.png, skin2.png) packed into one" in c.source
    got = colours(c)
    np.testing.assert_allclose(got[:10], own(m, "skin.png")[:10], atol=1e-5)
    np.testing.assert_allclose(got[10:], own(m, "skin2.png")[10:], atol=1e-5)
    (tmp_path / "skin2.png").unlink()
    with caplog.at_level("WARNING"):
        c = scan_colors(m, path)
    assert "skin2.png unreadable, its faces in skin tone" in c.source and "skin2.png" in caplog.text
    got = colours(c)
    np.testing.assert_allclose(got[:10], own(m, "skin.png")[:10], atol=1e-5)
    np.testing.assert_allclose(got[10:], np.tile(SKIN_RGB, (len(F) - 10, 1)), atol=1e-6)
    (tmp_path / "skin.png").unlink()
    assert scan_colors(m, path).source.startswith("none: its 2 textures are unreadable")
    (tmp_path / "head.mtl").write_text("newmtl skin\nmap_Kd skin.png\nnewmtl other\nmap_Kd skin.png\n")
    m = load_mesh(path)
    assert m.texture_path.name == "skin.png" and m.textures is None
    # glTF: two primitives, each with its own image
    red, blue = np.zeros((4, 4, 3), np.uint8), np.zeros((2, 2, 3), np.uint8)
    red[..., 0], blue[..., 2] = 200, 150
    save_glb(tmp_path / "one.glb", V, F, uv=np.random.default_rng(0).random((len(V), 2)),
             base_color_png=encode_png(red))
    doc = _glb_to_gltf(tmp_path / "one.glb")
    doc["images"].append({"uri": "data:image/png;base64," + base64.b64encode(encode_png(blue)).decode(),
                          "name": "second"})
    doc["textures"].append({"source": 1})
    doc["materials"].append({"pbrMetallicRoughness": {"baseColorTexture": {"index": 1}}})
    prim = dict(doc["meshes"][0]["primitives"][0], material=1)
    doc["meshes"][0]["primitives"].append(prim)
    (tmp_path / "two.gltf").write_text(json.dumps(doc))
    m = load_mesh(tmp_path / "two.gltf")
    assert m.texture_bytes is None and m.texture_path is None and len(m.textures) == 2
    assert len(m.faces) == 2 * len(F) and m.face_texture.tolist() == [0] * len(F) + [1] * len(F)
    got = colours(scan_colors(m, tmp_path / "two.gltf"))
    np.testing.assert_allclose(got[:len(F)], np.tile([200 / 255, 0, 0], (len(F), 1)), atol=1e-5)
    np.testing.assert_allclose(got[len(F):], np.tile([0, 0, 150 / 255], (len(F), 1)), atol=1e-5)


def test_texture_atlas_filters_large_images_into_their_cells():
    """Images larger than their cell are box-filtered into it; every face still reads its own
    image, the borders do not bleed, and uv outside [0, 1] (a repeating texture) come back in."""
    from sphear_core.registration.pipeline import texture_atlas
    from sphear_core.render.shade import _sample_bilinear

    colours = np.array([[0.9, 0.1, 0.1], [0.1, 0.8, 0.2], [0.2, 0.3, 0.9], [0.5, 0.5, 0.1]])
    sizes = [(300, 500), (40, 40), (1, 1), (90, 30)]
    images = [np.tile(np.asarray(c, np.float32), (h, w, 1)) for c, (h, w) in zip(colours, sizes, strict=True)]
    uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0], [2.2, -0.7], [2.9, -0.1]])
    face_uv = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 1], [1, 2, 3], [0, 1, 3], [2, 3, 0]])
    face_texture = np.array([0, 1, 0, 2, 3, -1])
    atlas, auv, afuv = texture_atlas(images, uv, face_uv, face_texture, (0.7, 0.6, 0.5), max_side=64)
    assert atlas.shape == (42, 63, 3) and afuv.shape == (6, 3)  # 5 cells (4 images, the fill) in 3 x 2 of 21 px
    want = np.vstack([colours[[0, 1, 0, 2, 3]], [0.7, 0.6, 0.5]])
    for k in range(3):  # each corner, and the centroid, reads its face's colour
        np.testing.assert_allclose(_sample_bilinear(atlas, auv[afuv[:, k]]), want, atol=1e-5)
    np.testing.assert_allclose(_sample_bilinear(atlas, auv[afuv].mean(1)), want, atol=1e-5)
    with pytest.raises(InputError, match="do not fit"):
        texture_atlas(images, uv, face_uv, face_texture, (0.7, 0.6, 0.5), max_side=6)

def test_gltf_texture_transform_and_a_second_uv_set_give_the_uv_the_texture_reads(tmp_path):
    """A texture placed by KHR_texture_transform, or on a second uv set: the uv it reads."""
    import base64
    import json

    import trimesh

    from sphear_core.io.gltf import save_glb
    from sphear_core.io.mesh import load_mesh
    from sphear_core.io.png import encode_png

    s = trimesh.creation.icosphere(subdivisions=1, radius=0.1)
    V, F = np.asarray(s.vertices), np.asarray(s.faces)
    save_glb(tmp_path / "one.glb", V, F, uv=np.random.default_rng(0).random((len(V), 2)),
             base_color_png=encode_png(np.zeros((4, 4, 3), np.uint8)))
    uv0 = load_mesh(tmp_path / "one.glb").uv
    gl0 = np.stack([uv0[:, 0], 1.0 - uv0[:, 1]], 1)  # glTF's uv (origin top-left)
    uv1 = np.random.default_rng(1).random((len(V), 2)).astype(np.float32)
    doc = _glb_to_gltf(tmp_path / "one.glb")
    doc["buffers"].append({"byteLength": uv1.nbytes,
                           "uri": "data:application/octet-stream;base64," + base64.b64encode(uv1.tobytes()).decode()})
    doc["bufferViews"].append({"buffer": 1, "byteLength": uv1.nbytes})
    doc["accessors"].append({"bufferView": len(doc["bufferViews"]) - 1, "componentType": 5126, "count": len(V),
                             "type": "VEC2"})
    doc["meshes"][0]["primitives"][0]["attributes"]["TEXCOORD_1"] = len(doc["accessors"]) - 1
    quarter = {"offset": [0, 1], "rotation": np.pi / 2, "scale": [0.5, 0.5]}  # the extension's own example
    for info, want in (({"index": 0, "texCoord": 1}, uv1),
                       ({"index": 0, "extensions": {"KHR_texture_transform": quarter}},
                        np.stack([0.5 * gl0[:, 1], 1.0 - 0.5 * gl0[:, 0]], 1)),
                       ({"index": 0, "extensions": {"KHR_texture_transform": {"texCoord": 1, "scale": [2, 3]}}},
                        uv1 * (2, 3))):
        doc["materials"][0]["pbrMetallicRoughness"]["baseColorTexture"] = info
        (tmp_path / "moved.gltf").write_text(json.dumps(doc))
        m = load_mesh(tmp_path / "moved.gltf")
        assert m.textures is None and m.texture_bytes is not None
        np.testing.assert_allclose(m.uv, np.stack([want[:, 0], 1.0 - want[:, 1]], 1), atol=1e-6)
        if info.get("extensions", {}).get("KHR_texture_transform") is quarter:
            # as the extension says, its example reads the image's lower-left quadrant (uv origin bottom-left here)
            assert (m.uv >= -1e-6).all() and (m.uv <= 0.5 + 1e-6).all() and np.ptp(m.uv, 0).min() > 0.4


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

"""Mesh I/O: round trips on tiny procedural meshes, cross-checks with trimesh, explicit errors."""

from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess

import numpy as np
import pytest

from sphear_core.errors import MeshError
from sphear_core.io.gltf import GltfBuilder, GltfReader, GltfSkin, save_glb, split_uv_seams
from sphear_core.io.mesh import LOADERS, SAVERS, atomic_write_bytes, load_mesh, save_mesh

# --------------------------------------------------------------------------------------------
# procedural fixtures


def icosphere(subdivisions: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere, outward-facing counter-clockwise triangles."""
    t = (1.0 + 5 ** 0.5) / 2.0
    v = [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
         [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]]
    f = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
         [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5],
         [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]]
    verts = [np.asarray(p, float) / np.linalg.norm(p) for p in v]
    faces = [tuple(x) for x in f]
    for _ in range(subdivisions):
        cache: dict[tuple[int, int], int] = {}

        def mid(a: int, b: int, cache=cache) -> int:
            key = (min(a, b), max(a, b))
            if key not in cache:
                m = verts[a] + verts[b]
                verts.append(m / np.linalg.norm(m))
                cache[key] = len(verts) - 1
            return cache[key]

        new = []
        for a, b, c in faces:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            new += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = new
    return np.asarray(verts, np.float32), np.asarray(faces, np.int32)


def uv_cylinder(n: int = 8, rows: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A UV-mapped open cylinder: a (rows+1) x n vertex grid whose UV chart has a seam at u = 0/1."""
    theta = np.arange(n) * 2 * np.pi / n
    verts = np.array([[np.sin(a), y / rows, np.cos(a)] for y in range(rows + 1) for a in theta], np.float32)
    uv = np.array([[i / n, y / rows] for y in range(rows + 1) for i in range(n + 1)], np.float32)
    faces, face_uv = [], []
    for y in range(rows):
        for i in range(n):
            a, b = y * n + i, y * n + (i + 1) % n
            c, d = a + n, b + n
            ta, tb = y * (n + 1) + i, y * (n + 1) + i + 1
            tc, td = ta + n + 1, tb + n + 1
            faces += [[a, b, d], [a, d, c]]
            face_uv += [[ta, tb, td], [ta, td, tc]]
    return verts, np.asarray(faces, np.int32), uv, np.asarray(face_uv, np.int32)


def uv_grid(n: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A flat n x n quad grid in the XY plane facing +Z, with per-vertex uv = (x, y)."""
    xs = np.linspace(0, 1, n + 1)
    verts = np.array([[x, y, 0.0] for y in xs for x in xs], np.float32)
    faces = []
    for j in range(n):
        for i in range(n):
            a = j * (n + 1) + i
            faces += [[a, a + 1, a + n + 2], [a, a + n + 2, a + n + 1]]
    return verts, np.asarray(faces, np.int32), verts[:, :2].copy()


def corners(mesh_vertices, faces):
    return np.asarray(mesh_vertices)[np.asarray(faces)]


# --------------------------------------------------------------------------------------------
# round trips


@pytest.mark.parametrize("ext", [".obj", ".ply", ".glb"])
def test_round_trip_keeps_vertices_and_faces_exactly(tmp_path, ext):
    v, f = icosphere(2)
    path = save_mesh(tmp_path / f"ico{ext}", v, f)
    mesh = load_mesh(path)
    assert mesh.vertices.dtype == np.float32 and mesh.faces.dtype == np.int32
    assert np.array_equal(mesh.vertices, v)
    assert np.array_equal(mesh.faces, f)
    assert mesh.uv is None and mesh.face_uv is None


def test_stl_round_trip_welds_corners_back_into_the_same_triangles(tmp_path):
    v, f = icosphere(1)
    mesh = load_mesh(save_mesh(tmp_path / "ico.stl", v, f))
    assert len(mesh.vertices) == len(v) and len(mesh.faces) == len(f)
    assert np.array_equal(corners(mesh.vertices, mesh.faces), corners(v, f))


@pytest.mark.parametrize("ext", [".obj", ".ply", ".glb"])
def test_round_trip_with_uv_seams(tmp_path, ext):
    v, f, uv, fuv = uv_cylinder()
    mesh = load_mesh(save_mesh(tmp_path / f"cyl{ext}", v, f, uv=uv, face_uv=fuv))
    assert np.array_equal(corners(mesh.vertices, mesh.faces), corners(v, f))
    np.testing.assert_allclose(corners(mesh.uv, mesh.face_uv), corners(uv, fuv), atol=1e-7)
    if ext == ".glb":  # seam vertices are split, the originals come first and unchanged
        assert len(mesh.vertices) == len(v) + 4 and np.array_equal(mesh.vertices[: len(v)], v)
    else:
        assert np.array_equal(mesh.vertices, v) and np.array_equal(mesh.faces, f)


@pytest.mark.parametrize("ext", [".obj", ".ply", ".glb"])
def test_round_trip_per_vertex_uv_and_colours(tmp_path, ext):
    v, f, uv = uv_grid()
    colors = np.random.default_rng(0).integers(0, 256, size=(len(v), 3)).astype(np.float32) / 255
    mesh = load_mesh(save_mesh(tmp_path / f"grid{ext}", v, f, uv=uv, vertex_colors=colors))
    assert np.array_equal(mesh.vertices, v) and np.array_equal(mesh.faces, f)
    np.testing.assert_allclose(mesh.uv[mesh.face_uv], uv[f], atol=1e-7)
    np.testing.assert_allclose(mesh.vertex_colors[:, :3], colors, atol=1e-6)


def test_glb_normals_point_outward_on_a_sphere(tmp_path):
    # analytic truth: by symmetry an icosahedron's vertex normal is its normalised position
    v, f = icosphere(0)
    mesh = load_mesh(save_glb(tmp_path / "ico.glb", v, f))
    np.testing.assert_allclose(mesh.normals, v, atol=1e-6)
    v, f = icosphere(2)
    mesh = load_mesh(save_glb(tmp_path / "ico2.glb", v, f))
    assert np.all(np.sum(mesh.normals * v, axis=1) > 0.999)


def test_split_uv_seams_keeps_originals_first():
    v, f, uv, fuv = uv_cylinder(n=4, rows=1)
    source, uv_index, new_faces = split_uv_seams(len(v), f, fuv)
    assert np.array_equal(source[: len(v)], np.arange(len(v)))
    assert len(source) == len(v) + 2  # the two seam vertices (top and bottom) get a copy
    assert np.array_equal(source[new_faces], f)
    assert np.array_equal(uv[uv_index[new_faces]], uv[fuv])


def test_writes_are_atomic(tmp_path):
    path = tmp_path / "mesh.ply"
    v, f = icosphere(0)
    save_mesh(path, v, f)
    before = path.read_bytes()

    def broken(fh):
        fh.write(b"partial")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        atomic_write_bytes(path, broken)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mesh.ply"]


@pytest.mark.skipif(os.name != "posix", reason="POSIX permissions")
def test_written_files_get_the_usual_permissions(tmp_path):
    """Not the private mode of the temporary file they are renamed from (0600 from mkstemp)."""
    mask = os.umask(0o027)
    try:
        path = save_mesh(tmp_path / "mesh.obj", *icosphere(0))
        assert path.stat().st_mode & 0o777 == 0o640
        (tmp_path / "plain").write_bytes(b"x")  # what open() gives, for comparison
        assert path.stat().st_mode & 0o777 == (tmp_path / "plain").stat().st_mode & 0o777
    finally:
        os.umask(mask)


def test_registries_cover_the_documented_formats():
    assert {".obj", ".ply", ".stl", ".glb", ".gltf"} <= set(LOADERS)
    assert {".obj", ".ply", ".stl", ".glb"} <= set(SAVERS)


# --------------------------------------------------------------------------------------------
# parsing details


def test_obj_polygons_negative_indices_corner_forms_and_mtl(tmp_path):
    (tmp_path / "skin.mtl").write_text("newmtl other\nKd 1 1 1\nnewmtl skin\nmap_Kd -s 1 1 1 -bm 0.5 tex/albedo map.png\n")
    (tmp_path / "quad.obj").write_text(
        "# a quad and a pentagon-ish polygon\n"
        "mtllib skin.mtl\n"
        "v 0 0 0 1 0 0\nv 1 0 0 0 1 0\nv 1 1 0 0 0 1\nv 0 1 0 1 1 1\nv 0.5 1.5 0 0.5 0.5 0.5\n"
        "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvt 0.5 1\n"
        "vn 0 0 1\n"
        "usemtl skin\n"
        "f 1/1/1 2/2/1 3/3/1 4/4/1\n"
        "f -2/-2/-1 -3/-3/-1 -1/-1/-1  # relative indices\n"
    )
    mesh = load_mesh(tmp_path / "quad.obj")
    assert mesh.faces.tolist() == [[0, 1, 2], [0, 2, 3], [3, 2, 4]]
    assert mesh.face_uv.tolist() == mesh.faces.tolist()
    np.testing.assert_allclose(mesh.normals, np.tile([0, 0, 1], (5, 1)))
    np.testing.assert_allclose(mesh.vertex_colors[1], [0, 1, 0])
    assert mesh.texture_path == tmp_path / "tex/albedo map.png"
    (tmp_path / "plain.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nf 1//1 2//1 3//1\n")
    plain = load_mesh(tmp_path / "plain.obj")
    assert plain.uv is None and plain.faces.tolist() == [[0, 1, 2]] and plain.vertex_colors is None


def test_obj_map_kd_offset_and_scale_move_the_uv(tmp_path):
    """map_Kd -s scales a material's texture coordinates and -o offsets them (u v; w is ignored);
    one image under two different -o / -s is left out with a note, as several images are."""
    obj = ("mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nvt 1 1\n"
           "usemtl a\nf 1/1 2/2 3/3\nusemtl {b}\nf 2/2 4/4 3/3\n")
    (tmp_path / "m.mtl").write_text("newmtl a\nmap_Kd -clamp on -s 0.5 0.25 1 -o 0.5 0 0 skin.png\n"
                                    "newmtl b\nmap_Kd -o 0.5 -s 0.5 0.25 skin.png\n"
                                    "newmtl c\nmap_Kd -o 0.25 0.5 skin.png\n")
    (tmp_path / "one.obj").write_text(obj.format(b="b"))
    mesh = load_mesh(tmp_path / "one.obj")  # a and b: the same image, the same options
    assert mesh.texture_path == tmp_path / "skin.png" and mesh.textures is None
    np.testing.assert_allclose(mesh.uv, [[0.5, 0.0], [1.0, 0.0], [0.5, 0.25], [1.0, 0.25]])
    (tmp_path / "two.obj").write_text(obj.format(b="c"))
    two = load_mesh(tmp_path / "two.obj")  # a and c: the image under two options, per face
    assert two.texture_path is None and two.textures == (tmp_path / "skin.png",)
    assert two.face_texture.tolist() == [0, 0]
    np.testing.assert_allclose(two.uv[two.face_uv], [[[0.5, 0.0], [1.0, 0.0], [0.5, 0.25]],
                                                     [[1.25, 0.5], [1.25, 1.5], [0.25, 1.5]]])


def test_obj_materials_per_face_are_the_same_from_both_parsers(tmp_path):
    """The usemtl in force at each face, from the whole-file parser and the line parser alike."""
    from sphear_core.io.mesh import _parse_obj_bulk, _parse_obj_lines

    data = (b"mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\nusemtl a\nf 2 4 3\nf 1 2 4\n"
            b"  usemtl  b \nf 1 3 4\nusemtl a\nf 1 2 3\n")
    path = tmp_path / "m.obj"
    bulk, lines = _parse_obj_bulk(path, data), _parse_obj_lines(path, data)
    assert bulk is not None  # the fast path took it
    for t in (bulk, lines):
        assert [t.materials[i] for i in t.face_material] == [None, "a", "a", "b", "a"]
    quads = _parse_obj_lines(path, data.replace(b"f 1 2 3\nusemtl a", b"f 1 2 4 3\nusemtl a"))
    assert [quads.materials[i] for i in quads.face_material] == [None, None, "a", "a", "b", "a"]  # a fanned quad


@pytest.mark.parametrize("fmt", ["ascii", "binary_big_endian", "binary_little_endian"])
def test_ply_formats_with_mixed_polygons_colours_and_uv(tmp_path, fmt):
    verts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0, 0]], np.float32)
    colors = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [10, 20, 30], [0, 0, 0]], np.uint8)
    polys = [[0, 1, 2, 3], [1, 4, 2]]
    header = (f"ply\nformat {fmt} 1.0\ncomment TextureFile albedo.png\nelement vertex 5\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nproperty float s\nproperty float t\n"
              "element edge 1\nproperty int vertex1\nproperty int vertex2\n"
              "element face 2\nproperty list uchar int vertex_indices\nend_header\n")
    if fmt == "ascii":
        body = "".join(" ".join(map(str, [*p, *c, p[0], p[1]])) + "\n" for p, c in zip(verts, colors, strict=True))
        body += "0 1\n" + "".join(f"{len(p)} " + " ".join(map(str, p)) + "\n" for p in polys)
        data = (header + body).encode()
    else:
        e = ">" if "big" in fmt else "<"
        body = b"".join(struct.pack(f"{e}3f3B2f", *p, *c, p[0], p[1]) for p, c in zip(verts, colors, strict=True))
        body += struct.pack(f"{e}2i", 0, 1)
        body += b"".join(struct.pack(f"{e}B{len(p)}i", len(p), *p) for p in polys)
        data = header.encode() + body
    (tmp_path / "m.ply").write_bytes(data)
    mesh = load_mesh(tmp_path / "m.ply")
    assert np.array_equal(mesh.vertices, verts)
    assert mesh.faces.tolist() == [[0, 1, 2], [0, 2, 3], [1, 4, 2]]
    np.testing.assert_allclose(mesh.vertex_colors, colors / 255.0, atol=1e-7)
    np.testing.assert_allclose(mesh.uv[mesh.face_uv], verts[mesh.faces][..., :2])
    assert mesh.texture_path == tmp_path / "albedo.png"


def test_gltf_with_data_uri_and_node_transforms(tmp_path):
    b = GltfBuilder()
    tri = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    pos = b.add_accessor(tri, target=34962, bounds=True)
    strip = b.add_accessor(np.array([0, 1, 2], np.uint16), target=34963)
    mesh = b.add_mesh([{"attributes": {"POSITION": pos}, "indices": strip, "mode": 5}])
    child = b.add_node(mesh=mesh, translation=[0, 0, 1])
    # parent: rotate 90 degrees about +Y ((x, z) -> (z, -x)) and scale by 2
    parent = b.add_node(children=[child], rotation=[0, np.sqrt(0.5), 0, np.sqrt(0.5)], scale=[2, 2, 2])
    b.add_node(mesh=mesh)  # not in the scene: must be ignored
    b.add_scene([parent])
    glb = b.to_glb()
    # turn the GLB into a .gltf with an embedded data URI buffer
    (jlen,) = struct.unpack_from("<I", glb, 12)
    doc = json.loads(glb[20:20 + jlen])
    binary = glb[20 + jlen + 8:]
    import base64

    doc["buffers"] = [{"byteLength": len(binary), "uri": "data:application/octet-stream;base64,"
                       + base64.b64encode(binary).decode()}]
    (tmp_path / "t.gltf").write_text(json.dumps(doc))
    m = load_mesh(tmp_path / "t.gltf")
    expected = 2 * (tri + [0, 0, 1])
    expected = np.stack([expected[:, 2], expected[:, 1], -expected[:, 0]], axis=1)
    np.testing.assert_allclose(m.vertices, expected, atol=1e-6)
    assert m.faces.tolist() == [[0, 1, 2]]


# --------------------------------------------------------------------------------------------
# errors name the file


def test_truncated_binary_ply_raises_mesh_error(tmp_path):
    v, f = icosphere(1)
    path = save_mesh(tmp_path / "whole.ply", v, f)
    cut = tmp_path / "cut.ply"
    cut.write_bytes(path.read_bytes()[:-7])
    with pytest.raises(MeshError, match=r"cut\.ply.*truncated"):
        load_mesh(cut)
    ascii_cut = tmp_path / "cut_ascii.ply"
    ascii_cut.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                         "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
                         "0 0 0\n1 0 0\n0 1\n")
    with pytest.raises(MeshError, match=r"cut_ascii\.ply.*truncated"):
        load_mesh(ascii_cut)


def test_obj_without_faces_raises_mesh_error(tmp_path):
    (tmp_path / "points.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(MeshError, match=r"points\.obj.*no faces"):
        load_mesh(tmp_path / "points.obj")


def test_nan_vertex_raises_mesh_error(tmp_path):
    (tmp_path / "nan.obj").write_text("v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(MeshError, match=r"nan\.obj.*vertex 1 is NaN"):
        load_mesh(tmp_path / "nan.obj")
    with pytest.raises(MeshError, match=r"out\.ply.*NaN"):
        save_mesh(tmp_path / "out.ply", [[0, 0, 0], [np.inf, 0, 0], [0, 1, 0]], [[0, 1, 2]])
    assert not (tmp_path / "out.ply").exists()


def test_other_bad_files_raise_mesh_error(tmp_path):
    (tmp_path / "range.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n")
    with pytest.raises(MeshError, match=r"range\.obj.*out of range"):
        load_mesh(tmp_path / "range.obj")
    (tmp_path / "zero.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n")
    with pytest.raises(MeshError, match=r"zero\.obj.*start at 1"):
        load_mesh(tmp_path / "zero.obj")
    with pytest.raises(MeshError, match=r"mesh\.xyz.*unknown mesh extension"):
        load_mesh(tmp_path / "mesh.xyz")
    v, f = icosphere(0)
    glb = save_mesh(tmp_path / "ok.glb", v, f).read_bytes()
    (tmp_path / "cut.glb").write_bytes(glb[:-10])
    with pytest.raises(MeshError, match=r"cut\.glb.*truncated"):
        load_mesh(tmp_path / "cut.glb")
    stl = save_mesh(tmp_path / "ok.stl", v, f).read_bytes()
    (tmp_path / "cut.stl").write_bytes(stl[:-10])
    with pytest.raises(MeshError, match=r"cut\.stl.*truncated"):
        load_mesh(tmp_path / "cut.stl")
    with pytest.raises(MeshError, match=r"bad\.obj.*out of range"):
        save_mesh(tmp_path / "bad.obj", v, f + 1)
    with pytest.raises(MeshError, match=r"empty\.glb.*no faces"):
        save_mesh(tmp_path / "empty.glb", v, np.zeros((0, 3), int))


# --------------------------------------------------------------------------------------------
# glTF skin and morph targets


def toy_skinned_cylinder():
    v, f, uv, fuv = uv_cylinder(n=8, rows=4)
    joints = np.array([[0, 0, 0], [0, 0.5, 0], [0, 1.0, 0], [0.3, 1.0, 0]], np.float32)
    parents = np.array([-1, 0, 1, 1])
    d = np.linalg.norm(v[:, None, :] - joints[None], axis=2)
    w = np.exp(-8 * d)
    w /= w.sum(axis=1, keepdims=True)
    return v, f, uv, fuv, GltfSkin(joints, parents, w, ("neck", "head", "jaw", "eye_l"))


def test_glb_skin_matches_sphear_lbs(tmp_path):
    """Pose the exported skin the way a glTF viewer does and compare with sphear's lbs."""
    from sphear_core.geometry import axis_angle_to_matrix, lbs

    v, f, uv, fuv, skin = toy_skinned_cylinder()
    path = save_glb(tmp_path / "skinned.glb", v, f, uv=uv, face_uv=fuv, skin=skin)
    r = GltfReader(path)
    prim = r.doc["meshes"][0]["primitives"][0]
    pos = r.accessor(prim["attributes"]["POSITION"]).astype(np.float64)
    jts = r.accessor(prim["attributes"]["JOINTS_0"]).astype(int)
    wts = r.accessor(prim["attributes"]["WEIGHTS_0"]).astype(np.float64)
    assert np.abs(wts.sum(axis=1) - 1).max() < 1e-6
    gl_skin = r.doc["skins"][0]
    ibm = np.swapaxes(r.accessor(gl_skin["inverseBindMatrices"]).reshape(-1, 4, 4), 1, 2)
    assert [r.doc["nodes"][n]["name"] for n in gl_skin["joints"]] == list(skin.joint_names)

    rot = np.random.default_rng(1).normal(scale=0.4, size=(4, 3))
    rmats = axis_angle_to_matrix(rot)
    parent_node = {c: i for i, n in enumerate(r.doc["nodes"]) for c in n.get("children", [])}
    world = {}
    for j, node_index in enumerate(gl_skin["joints"]):  # joints are listed parents first
        local = np.eye(4)
        local[:3, :3] = rmats[j]
        local[:3, 3] = r.doc["nodes"][node_index]["translation"]
        p = parent_node.get(node_index)
        world[node_index] = local if p is None else world[p] @ local
    skin_mats = np.stack([world[n] @ ibm[k] for k, n in enumerate(gl_skin["joints"])])
    blend = np.einsum("vk,vkmn->vmn", wts, skin_mats[jts])
    gl_posed = np.einsum("vmn,vn->vm", blend[:, :3, :3], pos) + blend[:, :3, 3]

    dense = np.zeros((len(pos), 4))
    np.put_along_axis(dense, jts, wts, axis=1)
    source, _, _ = split_uv_seams(len(v), f, fuv)
    ours = lbs(v[source][None], skin.joints[None], skin.parents, rot[None], dense).vertices[0]
    np.testing.assert_allclose(gl_posed, ours, atol=1e-5)


def test_glb_morph_targets_and_texture(tmp_path):
    from sphear_core.io.png import encode_png

    v, f, uv, fuv, _ = toy_skinned_cylinder()
    deltas = np.random.default_rng(2).normal(scale=0.01, size=(2, len(v), 3)).astype(np.float32)
    png = encode_png(np.full((4, 4, 3), 200, np.uint8))
    path = save_glb(tmp_path / "morph.glb", v, f, uv=uv, face_uv=fuv, morph_targets=deltas,
                    morph_target_names=["jawOpen", "smile"], base_color_png=png)
    r = GltfReader(path)
    m = r.doc["meshes"][0]
    assert m["extras"]["targetNames"] == ["jawOpen", "smile"] and m["weights"] == [0.0, 0.0]
    source, _, _ = split_uv_seams(len(v), f, fuv)
    for k, target in enumerate(m["primitives"][0]["targets"]):
        assert np.array_equal(r.accessor(target["POSITION"]), deltas[k][source])
    image = r.doc["images"][0]
    assert r.view_bytes(image["bufferView"]) == png
    with pytest.raises(MeshError, match="morph_targets"):
        save_glb(tmp_path / "bad.glb", v, f, morph_targets=deltas[:, :-1])
    bad_skin = GltfSkin(np.zeros((2, 3)), [-1, 0], np.full((len(v), 2), 0.6))
    with pytest.raises(MeshError, match=r"bad\.glb.*sum to 1"):
        save_glb(tmp_path / "bad.glb", v, f, skin=bad_skin)


# --------------------------------------------------------------------------------------------
# third-party readers and the Khronos validator


def test_trimesh_loads_what_we_write(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    v, f = icosphere(1)
    for ext in (".obj", ".ply", ".stl", ".glb"):
        path = save_mesh(tmp_path / f"ico{ext}", v, f)
        loaded = trimesh.load(path, force="mesh", process=False)
        assert len(loaded.faces) == len(f), ext
        np.testing.assert_allclose(np.asarray(loaded.vertices)[loaded.faces], v[f], atol=1e-6, err_msg=ext)
    gv, gf, guv = uv_grid()
    loaded = trimesh.load(save_mesh(tmp_path / "grid.glb", gv, gf, uv=guv), force="mesh", process=False)
    np.testing.assert_allclose(loaded.visual.uv, guv, atol=1e-6)  # trimesh also uses a bottom-left origin


def test_we_load_what_trimesh_writes(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    v, f = icosphere(1)
    tm = trimesh.Trimesh(v, f, process=False)
    for ext in ("obj", "ply", "stl", "glb"):
        path = tmp_path / f"tm.{ext}"
        tm.export(path)
        mesh = load_mesh(path)
        assert len(mesh.faces) == len(f), ext
        np.testing.assert_allclose(mesh.vertices[mesh.faces], v[f], atol=1e-6, err_msg=ext)


def test_pygltflib_reads_skinned_glb(tmp_path):
    pygltflib = pytest.importorskip("pygltflib")
    v, f, uv, fuv, skin = toy_skinned_cylinder()
    path = save_glb(tmp_path / "s.glb", v, f, uv=uv, face_uv=fuv, skin=skin, morph_targets=np.zeros((1, len(v), 3)))
    g = pygltflib.GLTF2().load(str(path))
    assert len(g.skins) == 1 and len(g.skins[0].joints) == 4 and g.meshes[0].primitives[0].targets


_VALIDATE_JS = r"""
const validator = require('gltf-validator');
const fs = require('fs');
(async () => {
  let errors = 0;
  for (const f of process.argv.slice(1)) {
    const r = await validator.validateBytes(new Uint8Array(fs.readFileSync(f)));
    for (const m of r.issues.messages) if (m.severity === 0) console.log(f, m.code, m.pointer || '', m.message);
    errors += r.issues.numErrors;
  }
  process.exit(errors ? 1 : 0);
})();
"""


def _validator_env() -> dict | None:
    """Environment in which node can require('gltf-validator'), or None (set SPHEAR_GLTF_VALIDATOR_DIR)."""
    node = shutil.which("node")
    if node is None:
        return None
    env = dict(os.environ)
    extra = os.environ.get("SPHEAR_GLTF_VALIDATOR_DIR")  # a node_modules folder holding gltf-validator
    if extra:
        env["NODE_PATH"] = os.pathsep.join(p for p in (extra, env.get("NODE_PATH")) if p)
    probe = subprocess.run([node, "-e", "require('gltf-validator')"], env=env, capture_output=True, timeout=60)
    return env if probe.returncode == 0 else None


def test_khronos_gltf_validator_reports_no_errors(tmp_path):
    env = _validator_env()
    if env is None:
        pytest.skip("node with the gltf-validator package is not available (set SPHEAR_GLTF_VALIDATOR_DIR)")
    from sphear_core.io.png import encode_png

    v, f = icosphere(2)
    cv, cf, cuv, cfuv, skin = toy_skinned_cylinder()
    forest = GltfSkin(skin.joints, np.array([-1, 0, -1, 2]), skin.weights)
    files = [
        save_glb(tmp_path / "plain.glb", v, f),
        save_glb(tmp_path / "colours.glb", v, f, vertex_colors=np.random.default_rng(3).random((len(v), 4))),
        save_glb(tmp_path / "full.glb", cv, cf, uv=cuv, face_uv=cfuv, skin=skin,
                 morph_targets=np.random.default_rng(4).normal(scale=0.01, size=(3, len(cv), 3)),
                 base_color_png=encode_png(np.zeros((8, 8, 3), np.uint8))),
        save_glb(tmp_path / "forest.glb", cv, cf, skin=forest),
    ]
    run = subprocess.run(["node", "-e", _VALIDATE_JS, *map(str, files)], env=env, capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 0, run.stdout + run.stderr


def test_gltf_sparse_accessor_external_buffer_and_mirrored_node(tmp_path):
    b = GltfBuilder()
    tri = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    pos = b.add_accessor(tri, target=34962, bounds=True)
    # sparse override: vertex 1 moves to (2, 0, 0)
    idx_view = b.add_buffer_view(np.array([1], np.uint32).tobytes())
    val_view = b.add_buffer_view(np.array([[2, 0, 0]], np.float32).tobytes())
    b.doc["accessors"][pos]["sparse"] = {"count": 1, "indices": {"bufferView": idx_view, "componentType": 5125},
                                         "values": {"bufferView": val_view}}
    mesh = b.add_mesh([{"attributes": {"POSITION": pos}}])  # no indices: drawArrays order
    b.add_scene([b.add_node(mesh=mesh, scale=[-1, 1, 1])])  # a mirror flips the winding
    glb = b.to_glb()
    (jlen,) = struct.unpack_from("<I", glb, 12)
    doc = json.loads(glb[20:20 + jlen])
    (tmp_path / "data.bin").write_bytes(glb[20 + jlen + 8:])
    doc["buffers"] = [{"byteLength": len(glb) - 28 - jlen, "uri": "data.bin"}]
    (tmp_path / "ext.gltf").write_text(json.dumps(doc))
    m = load_mesh(tmp_path / "ext.gltf")
    np.testing.assert_allclose(m.vertices, [[0, 0, 0], [-2, 0, 0], [0, 1, 0]])
    assert m.faces.tolist() == [[0, 2, 1]]
    (tmp_path / "data.bin").write_bytes(glb[20 + jlen + 8:][:10])
    with pytest.raises(MeshError, match=r"ext\.gltf.*truncated"):
        load_mesh(tmp_path / "ext.gltf")


# --------------------------------------------------------------------------------------------
# the OBJ reader's bulk path (whole-file NumPy) against its line-by-line path


def _obj_cases(rng):
    v, f = icosphere(1)
    n = len(v)
    uv = rng.random((n, 2))
    nrm = v / np.linalg.norm(v, axis=1, keepdims=True)
    col = rng.random((n, 3))

    def lines(prefix, rows):
        return [prefix + " " + " ".join(f"{x:.6g}" for x in r) for r in rows]

    def faces(fmt):
        return ["f " + " ".join(fmt.format(i=i + 1) for i in tri) for tri in f]

    bulk = {  # read by the bulk path
        "plain": lines("v", v) + faces("{i}"),
        "uv": lines("v", v) + lines("vt", uv) + faces("{i}/{i}"),
        "uv_normals": lines("v", v) + lines("vt", uv) + lines("vn", nrm) + faces("{i}/{i}/{i}"),
        "normals_only": lines("v", v) + lines("vn", nrm) + faces("{i}//{i}"),
        "colours": lines("v", np.hstack([v, col])) + faces("{i}"),
        "w": lines("v", np.hstack([v, np.ones((n, 1))])) + faces("{i}"),
        "vt3_comments_crlf_indent": ["# a scan", "o head", "g skin", "s 1"] + ["  " + x for x in lines("v", v)]
        + lines("vt", np.hstack([uv, np.zeros((n, 1))])) + [x + "  # c" for x in faces("{i}/{i}")],
        "one_material": ["mtllib m.mtl", "usemtl skin"] + lines("v", v) + lines("vt", uv) + faces("{i}/{i}"),
        "two_materials": ["mtllib m.mtl", "usemtl skin"] + lines("v", v) + lines("vt", uv) + faces("{i}/{i}")[:5]
        + ["usemtl other"] + faces("{i}/{i}")[5:],
    }
    lines_only = {  # the bulk path declines: the line parser reads them
        "relative": lines("v", v) + ["f " + " ".join(str(i - n) for i in tri) for tri in f],
        "quads": lines("v", v) + ["f 1 2 3 4"] + faces("{i}"),
        "mixed_width": lines("v", v[:5]) + lines("v", np.hstack([v[5:], np.ones((n - 5, 1))])) + faces("{i}"),
        "mixed_corners": lines("v", v) + lines("vt", uv) + faces("{i}/{i}")[:-1] + ["f 1 2 3"],
        "continuation": lines("v", v)[:-1] + ["v 1 \\", " 2 3"] + faces("{i}"),
    }
    return bulk, lines_only


def test_obj_bulk_path_reads_what_the_line_parser_reads(tmp_path):
    from sphear_core.io import mesh as m

    bulk, lines_only = _obj_cases(np.random.default_rng(0))
    (tmp_path / "m.mtl").write_text("newmtl skin\nmap_Kd skin.png\nnewmtl other\nmap_Kd other.png\n")
    for name, body in {**bulk, **lines_only}.items():
        sep = "\r\n" if "crlf" in name else "\n"
        path = tmp_path / f"{name}.obj"
        path.write_text(sep.join(body) + sep, newline="")
        data = path.read_bytes()
        fast = m._parse_obj_bulk(path, data)
        assert (fast is not None) == (name in bulk), name
        ref = m._obj_mesh(path, m._parse_obj_lines(path, data))
        got = load_mesh(path)
        for field in ("vertices", "faces", "uv", "face_uv", "normals", "vertex_colors"):
            a, b = getattr(got, field), getattr(ref, field)
            assert (a is None) == (b is None), (name, field)
            if a is not None:
                np.testing.assert_array_equal(a, b, err_msg=f"{name}: {field}")
        assert got.texture_path == ref.texture_path and got.textures == ref.textures, name
        assert (got.face_texture is None) == (ref.face_texture is None), name
        if got.face_texture is not None:
            np.testing.assert_array_equal(got.face_texture, ref.face_texture, err_msg=name)
    assert load_mesh(tmp_path / "one_material.obj").texture_path.name == "skin.png"
    two = load_mesh(tmp_path / "two_materials.obj")
    assert [t.name for t in two.textures] == ["other.png", "skin.png"] and two.face_texture[:5].tolist() == [1] * 5


def test_obj_bulk_path_leaves_bad_files_to_the_line_parser(tmp_path):
    """Its errors name the line: the bulk path must not read a file the line parser refuses."""
    v, f = icosphere(0)
    good = [f"v {x} {y} {z}" for x, y, z in v] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f]
    cases = {
        "bad number": (good[:2] + ["v 1 2 x"] + good[3:], "line 3: cannot parse"),
        "zero index": (good + ["f 0 1 2"], "OBJ indices start at 1"),
        "bad index": (good + ["f 1 2 a"], "bad index 'a'"),
        "out of range": (good + [f"f 1 2 {len(v) + 5}"], "out of range"),
        "two-corner face": (good + ["f 1 2"], "a face needs at least 3 vertices"),
    }
    for body, message in cases.values():
        path = tmp_path / "bad.obj"
        path.write_text("\n".join(body) + "\n")
        with pytest.raises(MeshError, match=message):
            load_mesh(path)

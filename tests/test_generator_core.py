"""The synthetic-data generator's NumPy parts (no bpy): config, sampling, labels, EXR, layout, COCO."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from generators import config as C
from generators import exr, outputs
from generators import labels as L
from generators import sampling as S
from sphear_core.render import look_at

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def cfg():
    return C.load_config()


@pytest.fixture(scope="module")
def source(template):
    """The template alone (what the generator uses while no geometry model is installed)."""
    from blender_addon.model_adapter import HeadSource

    return HeadSource(template, None)


@pytest.fixture(scope="module")
def g_source():
    """The installed geometry model G through the add-on's adapter (skipped when not installed)."""
    from blender_addon.model_adapter import get_source

    src = get_source("")
    if not src.has_geometry:
        pytest.skip("geometry model not installed (sphear_core/assets/geometry/geometry.npz)")
    return src


@pytest.fixture(params=["template", "G"])
def any_source(request):
    return request.getfixturevalue("source" if request.param == "template" else "g_source")


HDRIS = [f"/hdri/{n}.exr" for n in ("a", "b", "c")]


# ---------------------------------------------------------------------------- config
def test_default_config_validates_and_has_every_section(cfg):
    assert set(C.SCHEMA) <= set(cfg)
    assert cfg["render"]["engine"] in ("cycles", "eevee")
    assert C.config_hash(cfg) == C.config_hash(C.load_config())


def test_user_config_merges_and_unknown_keys_are_errors(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('[camera]\nyaw_deg = [-10, 10]\n[render]\nresolution = 64\n')
    cfg = C.load_config(p)
    assert cfg["camera"]["yaw_deg"] == [-10, 10] and cfg["render"]["resolution"] == 64
    assert cfg["camera"]["pitch_deg"] == C.load_config()["camera"]["pitch_deg"]
    p.write_text('[camera]\nyaw_dge = [-10, 10]\n')
    with pytest.raises(C.ConfigError, match="camera.yaw_dge"):
        C.load_config(p)
    p.write_text('[camera]\nyaw_deg = { dist = "normal", mean = 0 }\n')
    with pytest.raises(C.ConfigError, match="missing"):
        C.load_config(p)
    p.write_text('[render]\nengine = "octane"\n')
    with pytest.raises(C.ConfigError, match="render.engine"):
        C.load_config(p)
    p.write_text('[nonsense]\nx = 1\n')
    with pytest.raises(C.ConfigError, match="unknown section"):
        C.load_config(p)
    p.write_text('version = 2\n')
    with pytest.raises(C.ConfigError, match="version"):
        C.load_config(p)


@pytest.mark.parametrize("spec, check", [
    (3.0, lambda x: x == 3.0),
    ([1.0, 2.0], lambda x: 1.0 <= x <= 2.0),
    ({"dist": "truncnormal", "mean": 0, "std": 1, "low": -0.5, "high": 0.5}, lambda x: -0.5 <= x <= 0.5),
    ({"dist": "loguniform", "low": 0.1, "high": 10}, lambda x: 0.1 <= x <= 10),
    ({"dist": "choice", "values": ["a", "b"], "p": [0.0, 1.0]}, lambda x: x == "b"),
    ({"dist": "bernoulli", "p": 1.0}, lambda x: x is True),
])
def test_distributions_draw_inside_their_support(spec, check):
    C.check_dist(spec)
    rng = np.random.default_rng(0)
    assert all(check(C.draw(spec, rng)) for _ in range(50))


# ---------------------------------------------------------------------------- sampling
def test_sample_i_depends_only_on_seed_and_index(cfg, source):
    a = S.draw_sample(cfg, 7, 37, source, HDRIS)
    for i in range(5):  # drawing other samples in between changes nothing
        S.draw_sample(cfg, 7, i, source, HDRIS)
    b = S.draw_sample(cfg, 7, 37, source, HDRIS)
    assert json.dumps(a.to_json(), sort_keys=True) == json.dumps(b.to_json(), sort_keys=True)
    c = S.draw_sample(cfg, 8, 37, source, HDRIS)
    d = S.draw_sample(cfg, 7, 38, source, HDRIS)
    assert a.to_json() != c.to_json() and a.to_json() != d.to_json()


def test_sections_draw_from_independent_streams(cfg, source):
    other = json.loads(json.dumps(cfg))
    other["camera"]["yaw_deg"] = [80.0, 90.0]
    a = S.draw_sample(cfg, 0, 3, source, HDRIS)
    b = S.draw_sample(other, 0, 3, source, HDRIS)
    assert a.camera != b.camera and 80 <= b.camera.yaw_deg <= 90
    assert a.pose == b.pose and a.skin_tone == b.skin_tone and a.hdri == b.hdri and a.render_seed == b.render_seed


def test_without_the_geometry_model_the_draw_records_template_only(cfg, source):
    draws = [S.draw_sample(cfg, 0, i, source, HDRIS) for i in range(30)]
    assert all(d.shape.size == 0 and d.expression.size == 0 and d.expression_mode == "neutral" for d in draws)
    assert any("not installed" in d.notes.get("expression", "") for d in draws)
    # blinks and open mouths occur with the configured rates
    assert any(d.pose.jaw_open > 0 for d in draws) and any(d.pose.jaw_open == 0 for d in draws)


def test_with_g_samples_vary_identity_expression_and_pose(cfg, g_source, template):
    from sphear_core.geometry import controls

    draws = [S.draw_sample(cfg, 3, i, g_source, HDRIS) for i in range(40)]
    shapes = np.stack([d.shape for d in draws])
    assert shapes.shape == (40, g_source.shape_dim) and np.all(np.abs(shapes).sum(1) > 0)
    assert len({d.shape.tobytes() for d in draws}) == 40  # every identity differs
    assert {d.expression_mode for d in draws} == {"neutral", "prior", "presets"}
    assert {d.identity_mode for d in draws} == {"prior", "attributes"}
    for d in draws:
        if d.expression_mode == "neutral":
            assert not np.any(d.expression)
        else:
            assert np.any(d.expression)
        assert not any(n.startswith("eyeLook") for n in d.presets)  # excluded by default.toml
        if d.identity_mode == "attributes":  # the prior conditioned on the targets hits them
            pred = controls.predict_attributes(g_source.geometry.model, d.shape[None])
            for k, v in d.attributes.items():
                assert abs(float(pred[k][0]) - v) < (0.05 if k == "age" else 1e-3), (k, v, pred[k])
    assert any(d.pose.jaw_open > 0 for d in draws) and any(d.pose.lid_upper >= 0.6 for d in draws)
    assert np.ptp([d.pose.gaze_yaw for d in draws]) > 0.2 and np.ptp([d.pose.head_yaw for d in draws]) > 0.2
    # identities and expressions reach the mesh: rest heads differ by centimetres, not micrometres
    a, b = (g_source.rest(d.shape, d.expression).vertices for d in draws[:2])
    assert np.abs(a - b).max() > 0.005
    # the same draw again is the same head
    again = S.draw_sample(cfg, 3, 7, g_source, HDRIS)
    np.testing.assert_array_equal(again.shape, draws[7].shape)
    np.testing.assert_array_equal(again.expression, draws[7].expression)


def test_preset_articulation_is_composed_as_g_does(template, g_source):
    """pose_head(rest, controls, preset_pose) is G's own forward with ExpressionControl.apply's pose."""
    from blender_addon.posing import PoseControls, pose_rotations
    from sphear_core.geometry import controls
    from sphear_core.geometry.model import HeadParams

    model = g_source.geometry.model
    mix = {"jawOpen": 0.7, "mouthSmileLeft": 0.5, "eyeBlinkRight": 0.6}
    shape = np.random.default_rng(0).standard_normal(g_source.shape_dim).astype(np.float32)
    code = g_source.expression_from_presets(mix)
    ppose = g_source.preset_pose(mix)
    assert np.abs(ppose[list(template.joint_names).index("jaw")]).max() > 0.1  # jawOpen turns the jaw
    ctl = PoseControls(head_yaw=0.3, neck_pitch=-0.1, jaw_open=0.2, gaze_yaw=0.2, lid_upper=0.3)
    rest = g_source.rest(shape, code)
    posed = L.pose_head(template, rest.vertices, rest.joints, ctl, ppose)
    base = HeadParams(shape[None], None, pose_rotations(ctl, template.joint_names)[None], None)
    out = model.forward(controls.mix_expressions(model, mix).apply(base))
    np.testing.assert_allclose(posed.vertices, out.vertices[0], atol=2e-5)
    np.testing.assert_allclose(template.landmark_points(posed.vertices, "478"), out.landmarks478[0], atol=2e-5)
    np.testing.assert_allclose(posed.joints, out.joints[0], atol=2e-5)


def test_generators_use_no_global_random_state():
    import re

    pat = re.compile(r"np\.random\.(seed|rand|randn|randint|random|normal|uniform|choice|shuffle|permutation)\(|"
                     r"(?<!\w)random\.(seed|random|randint|uniform|choice|shuffle)\(|time\.time\(\)\s*\)")
    offenders = []
    for f in list((REPO / "generators").rglob("*.py")) + [REPO / "blender_addon/bridge/scene.py",
                                                          REPO / "blender_addon/bridge/render_outputs.py"]:
        for i, line in enumerate(f.read_text().splitlines(), 1):
            if pat.search(line):
                offenders.append(f"{f.relative_to(REPO)}:{i}")
    assert not offenders, offenders


# ---------------------------------------------------------------------------- labels
def _posed(template, seed=0, index=0, cfg=None, source=None):
    d = S.draw_sample(cfg, seed, index, source, HDRIS)
    rest = source.rest(d.shape, d.expression)
    posed = L.pose_head(template, rest.vertices, rest.joints, d.pose, d.preset_pose)
    centre, h = L.face_frame(template, posed, rest.vertices)
    cam, info = L.make_camera(d.camera, centre, h, 96, 96)
    return d, posed, cam, info


def test_camera_frames_the_face_as_drawn(template, cfg, source):
    for i in range(10):
        d, posed, cam, info = _posed(template, 0, i, cfg, source)
        px, z = cam.project(template.landmark_points(posed.vertices, "478"))
        assert np.all(z > 0.1)
        centre = 0.5 * (px.min(0) + px.max(0))
        np.testing.assert_allclose(centre, 48 + 96 * np.asarray(d.camera.jitter), atol=6.0)
        assert np.isclose(info["focal_px"], d.camera.focal_mm / 36.0 * 96)


def test_camera_yaw_and_head_pose_agree(template):
    """A frontal camera over a rest head gives a zero head pose; orbiting the camera by +30 deg
    toward the subject's left is the head turned 30 deg toward its right relative to the camera."""
    from blender_addon.posing import PoseControls

    posed = L.pose_head(template, template.vertices, template.joint_positions, PoseControls())
    centre, h = L.face_frame(template, posed, template.vertices)
    for yaw in (0.0, 30.0):
        draw = S.CameraDraw(yaw, 0.0, 0.0, 50.0, 36.0, 0.5, None, (0.0, 0.0))
        cam, _ = L.make_camera(draw, centre, h, 64, 64)
        hp = L.head_pose(template, posed, cam)
        assert abs(hp["yaw_deg"] + yaw) < 1e-6 and abs(hp["pitch_deg"]) < 1e-6 and abs(hp["roll_deg"]) < 1e-6
    g = L.gaze(template, posed, cam)
    for side in ("left", "right"):
        # rest gaze is the head's +Z: toward the camera, i.e. camera -z turned by the orbit
        dirc = np.asarray(g[side]["direction_camera"])
        assert abs(np.linalg.norm(dirc) - 1) < 1e-9 and dirc[2] < -0.8


def test_euler_decomposition_round_trips():
    from sphear_core.geometry.rotations import euler_to_matrix

    rng = np.random.default_rng(1)
    for _ in range(20):
        yaw, pitch, roll = rng.uniform(-60, 60, 3)
        A = euler_to_matrix(np.radians([yaw, -pitch, -roll]), "YXZ")
        np.testing.assert_allclose(L.euler_yxz(A), (yaw, pitch, roll), atol=1e-9)


def test_point_visibility_is_an_exact_ray_cast():
    """Two parallel squares: points on the far one are hidden exactly where the near one covers them."""
    sq = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float)
    V = np.concatenate([sq * 0.5 + [0, 0, 1.0], sq * 2.0])  # near square (half size) at z = 1, far at z = 0
    F = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    cam = look_at((0, 0, 5.0), (0, 0, 0), focal_px=100, width=100, height=100)
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-1.5, 1.5, (400, 2)), np.zeros(400)]
    vis = L.point_visibility(V, F, cam, pts)
    # ray from (0,0,5) to (x,y,0) crosses z = 1 at 0.8 (x, y): hidden iff |0.8 x|, |0.8 y| < 0.5
    hidden = np.all(np.abs(0.8 * pts[:, :2]) < 0.5, axis=1)
    assert hidden.any() and (~hidden).any()
    np.testing.assert_array_equal(vis, ~hidden)
    # points on the near square itself are visible
    near = np.c_[rng.uniform(-0.4, 0.4, (50, 2)), np.ones(50)]
    assert L.point_visibility(V, F, cam, near).all()


def test_label_maps_are_consistent(template, cfg, any_source):
    source = any_source
    maker = L.LabelMaker(template)
    d, posed, cam, _ = _posed(template, 0, 4, cfg, source)
    lab = maker(posed, cam)
    H = W = 96
    assert lab.segmentation.shape == (H, W) and lab.segmentation.dtype == np.uint8
    assert set(np.unique(lab.segmentation)) <= {i for i, _ in L.CLASSES}
    np.testing.assert_array_equal(lab.covered, lab.segmentation > 0)
    assert np.all(lab.depth[~lab.covered] == 0) and np.all(lab.depth[lab.covered] > 0.1)
    n = np.linalg.norm(lab.normals[lab.covered], axis=-1)
    np.testing.assert_allclose(n, 1.0, atol=1e-4)
    # normals of the visible surface mostly face the camera (camera frame: toward the camera is -z)
    assert np.mean(lab.normals[lab.covered][:, 2] < 0) > 0.9
    # template coordinates (the rest template, whatever the identity) stay inside the template's bounding box
    c = lab.coords[lab.covered]
    lo, hi = template.vertices.min(0), template.vertices.max(0)
    assert np.all(c >= lo - 1e-5) and np.all(c <= hi + 1e-5)
    # visible landmarks sit on the depth map, hidden ones behind it (checked at 256 px; pixel centres
    # next to silhouettes and lip / lid contact lines see another surface, so not all of them)
    rest = source.rest(d.shape, d.expression)
    cam256, _ = L.make_camera(d.camera, *L.face_frame(template, posed, rest.vertices), 256, 256)
    lab = maker(posed, cam256)
    lm = lab.landmarks["478"]
    ok = lm["in_image"]
    ij = np.floor(lm["image_px"][ok]).astype(int)
    z = lm["camera_m"][ok, 2]
    vis = lm["visible"][ok]
    zz = lab.depth[ij[:, 1], ij[:, 0]]
    zz = np.where(zz > 0, zz, np.inf)
    assert np.mean(np.abs(zz[vis] - z[vis]) < 0.002) > 0.9
    assert (~vis).sum() > 5 and np.mean(zz[~vis] < z[~vis] - 0.001) > 0.7


def _ray_cast_reference(V, F, origin, points, eps):
    """Naive Moller-Trumbore: for each point, is any triangle hit more than eps before it?"""
    out = []
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    e1, e2 = b - a, c - a
    for p in points:
        d = p - origin
        L_ = np.linalg.norm(d)
        d = d / L_
        h = np.cross(d, e2)
        det = np.einsum("ij,ij->i", e1, h)
        ok = np.abs(det) > 1e-15
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        s_ = origin - a
        u = inv * np.einsum("ij,ij->i", s_, h)
        q = np.cross(s_, e1)
        v = inv * (q @ d)
        t = inv * np.einsum("ij,ij->i", e2, q)
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0) & (t < L_ - eps)
        out.append(not hit.any())
    return np.array(out)


def test_landmark_visibility_matches_a_naive_ray_cast(template, cfg, source):
    maker = L.LabelMaker(template)
    rng = np.random.default_rng(0)
    n_hidden = 0
    for index in (4, 11):
        d, posed, cam, _ = _posed(template, 0, index, cfg, source)
        pts = template.landmark_points(posed.vertices, "478")
        vis = L.point_visibility(posed.vertices, maker.occluders, cam, pts)
        pick = rng.choice(len(pts), 60, replace=False)
        # the ray-cast eps is along the ray; the fast test's is in depth: equal up to cos(angle) < 1.01
        ref = _ray_cast_reference(posed.vertices, maker.occluders, cam.center, pts[pick], L.VISIBILITY_EPS_M)
        assert np.mean(ref == vis[pick]) >= 0.98, np.nonzero(ref != vis[pick])
        n_hidden += int((~vis).sum())
    assert n_hidden > 0  # the poses above do hide some landmarks


def _uniform_3x3(seg: np.ndarray, ij: np.ndarray) -> np.ndarray:
    """(L,) bool: the 3x3 pixels around each (x, y) pixel all have one class."""
    H, W = seg.shape
    c = seg[ij[:, 1].clip(0, H - 1), ij[:, 0].clip(0, W - 1)]
    same = np.ones(len(ij), bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            same &= seg[(ij[:, 1] + dy).clip(0, H - 1), (ij[:, 0] + dx).clip(0, W - 1)] == c
    return same


def test_landmarks_fall_on_their_own_class(template, cfg, any_source):
    """Away from class boundaries (uniform 3x3 neighbourhood), the mask under a visible landmark is the
    class of the template part the landmark lies on; lip landmarks are on the mouth, iris centres on the iris."""
    maker = L.LabelMaker(template)
    own = np.array([L.CLASS_ID[L.PART_CLASS[p]]
                    for p in np.asarray(template.part_names)[template.face_part[template.landmarks478[0]]]])
    lips = np.isin(np.arange(478), template.landmark_groups["lips"])
    mouth = [L.CLASS_ID[n] for n in ("lips", "teeth", "tongue", "mouth_interior")]
    n_lips, n_all = 0, 0
    for index in (36, 37, 38):
        d = S.draw_sample(cfg, 5, index, any_source, HDRIS)
        rest = any_source.rest(d.shape, d.expression)
        posed = L.pose_head(template, rest.vertices, rest.joints, d.pose, d.preset_pose)
        cam, _ = L.make_camera(d.camera, *L.face_frame(template, posed, rest.vertices), 384, 384)
        lab = maker(posed, cam)
        lm = lab.landmarks["478"]
        ij = np.floor(lm["image_px"]).astype(int)
        ok = lm["visible"] & lm["in_image"] & _uniform_3x3(lab.segmentation, ij)
        cls = lab.segmentation[ij[:, 1].clip(0, 383), ij[:, 0].clip(0, 383)]
        # brows relabel skin; eyelashes are in the mask but do not hide landmarks (see labels.NON_OCCLUDING)
        expect = np.where(((own == L.CLASS_ID["skin"]) & (cls == L.CLASS_ID["eyebrows"])) | (cls == L.CLASS_ID["eyelashes"]),
                          cls, own)
        np.testing.assert_array_equal(cls[ok], expect[ok])
        assert np.isin(cls[ok & lips & (own == L.CLASS_ID["lips"])], mouth).all()
        for centre in (468, 473):
            if lm["visible"][centre]:
                assert cls[centre] == L.CLASS_ID["iris"]
        n_lips += int((ok & lips).sum())
        n_all += int(ok.sum())
    assert n_lips > 10 and n_all > 500


def test_every_template_part_has_a_class(template):
    assert set(template.part_names) <= set(L.PART_CLASS)
    names = [n for _, n in L.CLASSES]
    for c in ("background", "skin", "lips", "sclera", "iris", "teeth", "tongue", "hair", "eyebrows", "eyelashes",
              "ears", "neck"):
        assert c in names
    assert len(L.CLASS_COLORS) == len(L.CLASSES)


# ---------------------------------------------------------------------------- EXR
@pytest.mark.parametrize("compression", [exr.NO_COMPRESSION, exr.ZIPS_COMPRESSION, exr.ZIP_COMPRESSION])
def test_exr_round_trip_with_openexr(tmp_path, compression):
    OpenEXR = pytest.importorskip("OpenEXR")
    rng = np.random.default_rng(0)
    H, W = 37, 21
    ch = {"Z": rng.standard_normal((H, W)).astype(np.float32), "A": np.zeros((H, W), np.float32)}
    ch["A"][5:9, 3:7] = 1.0
    ch["Z"][0, 0] = np.inf
    p = exr.write_exr(tmp_path / "x.exr", ch, compression=compression, attributes={"sphear_units": "metres"})
    with OpenEXR.File(str(p)) as f:
        got = f.channels()
        assert f.header()["sphear_units"] == "metres"
        for k in ch:
            assert got[k].pixels.dtype == np.float32
            np.testing.assert_array_equal(got[k].pixels, ch[k])
    back = exr.read_exr(p)
    for k in ch:
        np.testing.assert_array_equal(back[k], ch[k])
    assert not list(tmp_path.glob(".*tmp*"))


def test_exr_rejects_bad_input(tmp_path):
    with pytest.raises(exr.ExrError):
        exr.encode_exr({})
    with pytest.raises(exr.ExrError):
        exr.encode_exr({"R": np.zeros((3, 3)), "G": np.zeros((3, 4))})
    (tmp_path / "bad.exr").write_bytes(b"not an exr")
    with pytest.raises(exr.ExrError, match="not an OpenEXR"):
        exr.read_exr(tmp_path / "bad.exr")


# ---------------------------------------------------------------------------- render read-back
def _tga(px: np.ndarray, top_left: bool) -> bytes:
    """A TGA as Blender's TARGA_RAW writes it (BGR(A), by default bottom row first)."""
    import struct

    h, w, c = px.shape
    body = px[..., [2, 1, 0, 3][:c]]
    if not top_left:
        body = body[::-1]
    head = struct.pack("<BBB5sHHHHBB", 0, 0, 2, b"\0" * 5, 0, 0, w, h, 8 * c, (0x20 if top_left else 0) | (8 if c == 4 else 0))
    return head + body.tobytes() + b"TRUEVISION-XFILE.\0"


@pytest.mark.parametrize("channels", [3, 4])
@pytest.mark.parametrize("top_left", [False, True])
def test_tga_read_back(channels, top_left):
    from blender_addon.bridge.render_outputs import decode_tga
    from sphear_core.errors import InputError

    px = np.random.default_rng(0).integers(0, 256, (5, 7, channels), dtype=np.uint8)
    np.testing.assert_array_equal(decode_tga(_tga(px, top_left)), px)
    with pytest.raises(InputError):
        decode_tga(_tga(px, top_left)[:40])


def test_plain_background_is_composited_in_display_space():
    from generators.blender_scene import composite_background

    rgba = np.zeros((2, 3, 4), np.uint8)
    rgba[0, 0] = (200, 100, 50, 255)  # opaque: the render
    rgba[0, 1] = (200, 100, 50, 0)  # background: exactly the drawn sRGB colour
    rgba[0, 2] = (255, 255, 255, 128)  # an antialiased edge: straight-alpha "over"
    out = composite_background(rgba, (0.0, 0.5, 1.0))
    assert out.shape == (2, 3, 3) and out.dtype == np.uint8
    assert out[0, 0].tolist() == [200, 100, 50] and out[0, 1].tolist() == [0, 128, 255]
    a = 128 / 255
    np.testing.assert_allclose(out[0, 2], np.rint(255 * a + np.array([0, 127.5, 255]) * (1 - a)), atol=0.5)


def test_render_order_groups_by_hdri_and_keeps_every_index():
    from generators.make_dataset import render_order

    idx = list(range(40))
    order = render_order(idx, 3, 8)
    assert sorted(order) == idx
    h = [S.hdri_choice(3, i, 8) for i in order]
    assert h == sorted(h)  # one world change per HDRI
    # the choice is the lighting stream's first draw, as draw_sample makes it
    for i in (0, 5, 37):
        d = S.draw_sample(C.load_config(), 3, i, _template_source(), [f"/h/{k}.exr" for k in range(8)])
        assert d.hdri == f"/h/{S.hdri_choice(3, i, 8)}.exr"


def _template_source():
    from blender_addon.model_adapter import HeadSource
    from sphear_core.template.template import default_template

    return HeadSource(default_template(), None)


# ---------------------------------------------------------------------------- layout, resume, COCO
def _fake_sample(out: Path, i: int, W: int = 32):
    paths = outputs.sample_paths(out, i)
    paths["labels"].parent.mkdir(parents=True, exist_ok=True)
    for k, p in paths.items():
        if k != "labels":
            outputs.atomic_write_bytes(p, b"x")
    px = np.tile([[4.5, 6.5]], (478, 1))
    px[0] = [-3, 5]
    lm = {"image_px": px.tolist(), "visible": [True] * 477 + [False], "in_image": [False] + [True] * 477}
    lm68 = {"image_px": px[:68].tolist(), "visible": [True] * 68, "in_image": [True] * 68}
    outputs.atomic_write_json(paths["labels"], {
        "files": {k: outputs.relative(out, p) for k, p in paths.items() if k != "labels"},
        "image": {"width": W, "height": W}, "landmarks": {"478": lm, "68": lm68}, "face_pixels": 10})


def test_resume_sees_only_complete_samples(tmp_path):
    _fake_sample(tmp_path, 3)
    _fake_sample(tmp_path, 1004)
    assert outputs.is_complete(tmp_path, 3) and outputs.is_complete(tmp_path, 1004)
    assert outputs.sample_paths(tmp_path, 1004)["rgb"].parent.name == "001"
    assert not outputs.is_complete(tmp_path, 4)
    outputs.sample_paths(tmp_path, 3)["depth"].unlink()  # a missing file makes it incomplete
    assert not outputs.is_complete(tmp_path, 3)
    # a truncated JSON is incomplete too
    outputs.sample_paths(tmp_path, 1004)["labels"].write_text('{"files": {')
    assert not outputs.is_complete(tmp_path, 1004)
    tmp = outputs.tmp_name(outputs.sample_paths(tmp_path, 3)["rgb"])
    tmp.write_bytes(b"partial")
    assert outputs.clean_temps(tmp_path, 3) == 1 and not tmp.exists()


def test_manifest_pins_the_dataset(tmp_path):
    m = {"dataset_key": "a", "seed": 0}
    outputs.ensure_manifest(tmp_path, m)
    assert outputs.ensure_manifest(tmp_path, dict(m)) == m
    with pytest.raises(outputs.DatasetError, match="another dataset"):
        outputs.ensure_manifest(tmp_path, {"dataset_key": "b", "seed": 1})


def test_coco_export(tmp_path):
    for i in (0, 2):
        _fake_sample(tmp_path, i)
    coco = outputs.coco_keypoints(tmp_path)
    assert [im["id"] for im in coco["images"]] == [0, 2]
    assert {c["name"]: len(c["keypoints"]) for c in coco["categories"]} == {"face68": 68, "face478": 478}
    a478 = next(a for a in coco["annotations"] if a["category_id"] == 2)
    kp = np.asarray(a478["keypoints"]).reshape(-1, 3)
    assert kp[0].tolist() == [0, 0, 0]  # outside the image
    assert kp[1].tolist() == [4.5, 6.5, 2] and kp[-1][2] == 1  # visible, self-occluded
    assert a478["num_keypoints"] == 477
    p = outputs.write_coco(tmp_path)
    assert json.loads(p.read_text())["annotations"]


def test_shards_partition_the_index_space():
    from generators.make_dataset import indices_for

    parts = [indices_for(10, 25, (k, 4)) for k in range(4)]
    flat = sorted(i for p in parts for i in p)
    assert flat == list(range(10, 35))
    assert all(i % 4 == k for k, p in enumerate(parts) for i in p)


def test_help_documents_every_option():
    out = subprocess.run([sys.executable, str(REPO / "generators" / "make_dataset.py"), "--help"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    for opt in ("--count", "--out", "--seed", "--start", "--shard", "--resolution", "--engine", "--samples",
                "--config", "--format", "--device", "--threads", "--denoise", "--hdri-dir", "--export-only"):
        assert opt in out.stdout, opt
    assert "bpy" not in out.stderr
    out = subprocess.run([sys.executable, str(REPO / "generators" / "launch_ray.py"), "--help"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "--workers" in out.stdout and "--address" in out.stdout

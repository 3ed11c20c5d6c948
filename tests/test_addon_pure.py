"""The add-on's NumPy helpers (no bpy): posing, bone layout, material/UV layout, model adapter."""

from __future__ import annotations

import numpy as np
import pytest

from blender_addon import material_layout as layout
from blender_addon import model_adapter, posing, skeleton
from sphear_core.errors import InputError, ModelFileError, ShapeError, TemplateMismatchError
from sphear_core.geometry.lbs import lbs
from sphear_core.geometry.rotations import axis_angle_to_matrix


def _pose(template, **controls):
    rot = posing.pose_rotations(posing.PoseControls(**controls), template.joint_names)
    return lbs(template.vertices[None], template.joint_positions[None], template.joint_parents, rot[None],
               template.weights).vertices[0]


def test_pose_rotations_zero_is_rest(template):
    rot = posing.pose_rotations(posing.PoseControls(), template.joint_names)
    assert rot.shape == (15, 3) and rot.dtype == np.float32 and not rot.any()


def test_pose_signs_follow_the_docstring(template):
    lower_teeth = template.part_vertices("teeth_lower")
    assert (_pose(template, jaw_open=1.0)[lower_teeth, 1] - template.vertices[lower_teeth, 1]).mean() < -0.005
    nose = template.vertices[:, 2].argmax()
    up = _pose(template, head_pitch=0.3)[nose] - template.vertices[nose]
    left = _pose(template, head_yaw=0.3)[nose] - template.vertices[nose]
    assert up[1] > 0.005 and left[0] > 0.005
    iris = template.part_vertices("iris_left")
    gaze = _pose(template, gaze_yaw=0.3, gaze_pitch=0.2)[iris].mean(0) - template.vertices[iris].mean(0)
    assert gaze[0] > 0.001 and gaze[1] > 0.001
    eye = template.joint_positions[list(template.joint_names).index("eye_left")]
    r = axis_angle_to_matrix(posing.pose_rotations(posing.PoseControls(gaze_yaw=0.4), template.joint_names))
    d = r[list(template.joint_names).index("eye_left")] @ np.array([0, 0, 1.0])
    assert np.isclose(np.arctan2(d[0], d[2]), 0.4, atol=1e-6) and np.isfinite(eye).all()


def test_lids_close_and_follow_gaze(template):
    names = list(template.joint_names)
    rot = posing.pose_rotations(posing.PoseControls(lid_upper=1.0), names)
    assert np.isclose(rot[names.index("lid_upper_left"), 0], posing.LID_UPPER_MAX)
    rot = posing.pose_rotations(posing.PoseControls(gaze_pitch=0.2), names)
    assert rot[names.index("lid_upper_right"), 0] < 0  # looking up lifts the upper lid


def test_pose_controls_reject_nan(template):
    with pytest.raises(InputError, match="jaw_open"):
        posing.pose_rotations(posing.PoseControls(jaw_open=float("nan")), template.joint_names)


def test_bone_tails_are_sensible(template):
    names = list(template.joint_names)
    tails = skeleton.bone_tails(names, template.joint_positions, template.joint_parents)
    length = np.linalg.norm(tails - template.joint_positions, axis=1)
    assert (length > skeleton.MIN_LENGTH).all()
    assert np.allclose(tails[names.index("neck_base")], template.joint_positions[names.index("neck")])
    for eye in ("eye_left", "eye_right"):  # gaze bones point forward (+Z)
        d = tails[names.index(eye)] - template.joint_positions[names.index(eye)]
        assert d[2] > 0 and np.allclose(d[:2], 0)
    refs = skeleton.roll_references(template.joint_positions, tails)
    assert np.allclose(refs[names.index("neck")], [0, 0, 1]) and np.allclose(refs[names.index("jaw")], [0, 1, 0])


def test_every_part_has_a_slot_and_render_uvs_fit_the_unit_square(template):
    slots = layout.face_slots(template.part_names, template.face_part)
    assert slots.shape == (len(template.faces),) and set(np.unique(slots)) == set(range(len(layout.SLOTS)))
    tiles = layout.slot_tiles(template.uv, template.face_uv, slots)
    assert tiles[0] == layout.SlotTiles(0, 2)  # skin: UDIM 1001-1002 -> a 2:1 atlas
    assert all(t.count == 1 for t in tiles[1:])
    uv = layout.render_uv(template.uv, template.face_uv, slots)
    assert uv.shape == (3 * len(template.faces), 2)
    assert uv.min() >= -1e-6 and uv.max() <= 1 + 1e-6
    # per face the remap is an affine map of u: shapes of charts are kept (area ratio = 1 / tile count)
    src = layout.udim_uv(template.uv, template.face_uv).reshape(-1, 3, 2)
    dst = uv.reshape(-1, 3, 2)

    def area(t):
        e1, e2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
        return 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])

    count = np.array([t.count for t in tiles])[slots]
    assert np.allclose(area(dst) * count, area(src), atol=1e-7)


def test_face_slots_refuses_unknown_parts():
    with pytest.raises(InputError, match="no material slot"):
        layout.face_slots(("face", "horn"), np.array([0, 1]))


def test_source_without_geometry_is_the_template(template):
    src = model_adapter.HeadSource(template)
    assert not src.has_geometry and src.shape_dim == 0 and src.preset_names == ()
    rest = src.rest()
    assert rest.vertices is template.vertices and np.array_equal(rest.joints, template.joint_positions)
    assert src.sample(np.random.default_rng(0)).shape.size == 0
    with pytest.raises(ShapeError):
        src.rest(np.zeros(3))


def test_geometry_is_installed_only_with_its_code_and_default_model_file():
    import importlib.util

    code = importlib.util.find_spec(model_adapter.GEOMETRY_MODULE) is not None
    file = model_adapter.default_geometry_file()
    assert model_adapter.geometry_installed() == (file is not None)
    assert file is None or (code and file.is_file())
    assert model_adapter.get_source("").has_geometry == model_adapter.geometry_installed()
    assert model_adapter.component_installed("HAIR") == model_adapter.hair_installed()
    assert "not installed" in model_adapter.not_installed_message("HAIR")
    with pytest.raises(InputError):
        model_adapter.component_installed("FUR")


def test_model_file_for_another_template_is_refused(tmp_path, template):
    from sphear_core.io.modelfile import save_model_file

    other = save_model_file(tmp_path / "other.npz", {"w": np.zeros(3, np.float32)}, component="geometry",
                            template_hash="0" * 64)
    with pytest.raises(TemplateMismatchError, match="other.npz"):
        model_adapter.get_source(str(other))
    ours = save_model_file(tmp_path / "ours.npz", {"w": np.zeros(3, np.float32)}, component="geometry",
                           template_hash=template.hash)
    if not model_adapter.module_installed(model_adapter.GEOMETRY_MODULE):
        with pytest.raises(ModelFileError, match="not installed"):
            model_adapter.get_source(str(ours))
    else:  # G's loader refuses a file without its arrays
        with pytest.raises(ModelFileError):
            model_adapter.get_source(str(ours))
    with pytest.raises(ModelFileError, match="does not exist"):
        model_adapter.get_source(str(tmp_path / "missing.npz"))


class _StubGeometryModule:
    """Stands in for ``sphear_core.geometry.model`` in adapter tests (issue 4's API names)."""

    class HeadParams:
        def __init__(self, shape, expression, pose, translation):
            self.shape, self.expression, self.pose, self.translation = shape, expression, pose, translation

    @staticmethod
    def sample_head(rng, spec):
        return _StubGeometryModule.HeadParams(rng.normal(size=(1, 4)), rng.normal(size=(1, 3)), None, None)


class StubModel:
    """A linear 'geometry model' on the template: enough to exercise the add-on's G wiring."""

    shape_dim, expression_dim = 4, 3

    def __init__(self, template):
        rng = np.random.default_rng(7)
        self.template = template
        self.n_joints = template.n_joints
        self.header = {"attributes": {"features": ["age"]}}
        self.shape_basis = rng.normal(scale=1e-3, size=(4, template.n_vertices, 3)).astype(np.float32)
        self.expr_basis = rng.normal(scale=1e-3, size=(3, template.n_vertices, 3)).astype(np.float32)
        self.presets = {"jawOpen": np.array([1, 0, 0], np.float32), "eyeBlinkLeft": np.array([0, 1, 0], np.float32)}
        self.preset_poses = {"jawOpen": np.zeros((template.n_joints, 3), np.float32),
                             "eyeBlinkLeft": np.zeros((template.n_joints, 3), np.float32)}
        self.preset_poses["jawOpen"][template.joint_names.index("jaw"), 0] = 0.2

    def rest(self, p):
        s, e = np.asarray(p.shape)[0], np.asarray(p.expression)[0]
        v = self.template.vertices + np.einsum("k,kvd->vd", s, self.shape_basis) \
            + np.einsum("k,kvd->vd", e, self.expr_basis)
        j = self.template.joint_positions + np.float32(1e-3) * s[0]
        return v[None], j[None]

    def forward(self, p):
        """Rest shape posed with a crude rigid jaw (enough to see that the preset's pose is used)."""
        v, j = self.rest(p)
        v = v.copy()
        jaw = self.template.joint_names.index("jaw")
        v[0] += np.float32(0.01) * np.asarray(p.pose)[0, jaw, 0] * self.template.weights[:, jaw, None]
        return type("Out", (), {"vertices": v, "joints": j, "rest_joints": j})


class _StubControls:
    """Stands in for ``sphear_core.geometry.controls`` (same function names and semantics, linear)."""

    ATTRIBUTES = ("age",)

    class Control:
        def __init__(self, code, pose):
            self.code, self.pose = code, pose

    @staticmethod
    def expression_presets(model):
        return tuple(model.presets)

    @staticmethod
    def expression_preset(model, name):
        return _StubControls.mix_expressions(model, {name: 1.0})

    @staticmethod
    def mix_expressions(model, weights):
        code = sum(np.float32(w) * model.presets[n] for n, w in weights.items())
        pose = sum(np.float32(w) * model.preset_poses[n] for n, w in weights.items())
        return _StubControls.Control(np.asarray(code, np.float32), np.asarray(pose, np.float32))

    @staticmethod
    def attribute_direction(model, name):
        return np.array([0, 0, 0, 1], np.float32)


def stub_source(template) -> model_adapter.HeadSource:
    return model_adapter.HeadSource(template, model_adapter._Geometry(StubModel(template), _StubGeometryModule,
                                                                      _StubControls))


def test_adapter_drives_a_geometry_model(template):
    src = stub_source(template)
    assert src.shape_dim == 4 and src.preset_names == ("jawOpen", "eyeBlinkLeft") and src.attribute_names == ("age",)
    s = src.shape_with_attributes(np.zeros(4), {"age": 2.0})
    assert np.allclose(s, [0, 0, 0, 2])
    e = src.expression_from_presets({"jawOpen": 0.5, "unknown": 1.0})
    assert np.allclose(e, [0.5, 0, 0])
    rest = src.rest(s, e)
    model = src.geometry.model
    assert np.allclose(rest.vertices, template.vertices + 2 * model.shape_basis[3] + 0.5 * model.expr_basis[0], atol=1e-7)
    pose = src.preset_pose({"jawOpen": 0.5})
    assert pose[template.joint_names.index("jaw"), 0] == pytest.approx(0.1)
    posed = src.rest(s, e, pose)  # the preset's jaw rotation reaches the mesh, the joints stay at rest
    assert np.abs(posed.vertices - rest.vertices).max() > 1e-4 and np.allclose(posed.joints, rest.joints)
    off = src.preset_offsets(s, ["jawOpen", "eyeBlinkLeft"])
    assert off.shape == (2, template.n_vertices, 3) and np.allclose(off[1], model.expr_basis[1], atol=1e-7)
    assert np.abs(off[0] - model.expr_basis[0]).max() > 1e-4  # jawOpen's offsets include its jaw rotation
    codes = src.sample(np.random.default_rng(0))
    assert codes.shape.shape == (4,) and codes.expression.shape == (3,)
    with pytest.raises(InputError):
        src.rest(np.array([np.nan, 0, 0, 0]), e)
    with pytest.raises(InputError):
        src.expression_from_presets({"jawOpen": float("inf")})

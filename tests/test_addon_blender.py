"""The SPHEAR extension on the bpy module: build, install and enable the zip, then drive it headless.

Every test starts from ``read_factory_settings(use_empty=True)`` and re-enables the
installed extension (factory settings disable add-ons). The extension is installed into a
temporary user-resources folder (BLENDER_USER_RESOURCES), never the real user's.
Set SPHEAR_ADDON_MANIFEST to package another manifest than the repository's.
"""

from __future__ import annotations

import importlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

import numpy as np
import pytest

# Import the repository's core before the extension puts its vendored copy on sys.path, so the
# other tests in this process keep using the checkout (the isolated subprocess test below
# checks the vendored copy).
import sphear_core  # noqa: F401

# Extension installation writes under Blender's user resources; keep them in a temp folder.
# (bpy reads this when it is first imported, which is after collection.)
os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="sphear-blender-user-"))

bpy = pytest.importorskip("bpy")

pytestmark = pytest.mark.blender

REPO = Path(__file__).resolve().parents[1]
EXT = "bl_ext.user_default.sphear"
MAX_LBS_ERROR = 1e-4  # metres


# ---------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="session")
def addon_zip(tmp_path_factory) -> Path:
    from blender_addon.build import MANIFEST, build

    manifest = Path(os.environ.get("SPHEAR_ADDON_MANIFEST", MANIFEST))
    return build(tmp_path_factory.mktemp("ext"), manifest=manifest)


@pytest.fixture(scope="session")
def installed(addon_zip) -> str:
    user = Path(bpy.utils.user_resource("EXTENSIONS")).resolve()
    real_home = Path(os.path.expanduser("~")).resolve()
    assert str(user).startswith(tempfile.gettempdir()) or not str(user).startswith(str(real_home)), user
    bpy.ops.wm.read_factory_settings(use_empty=True)
    result = bpy.ops.extensions.package_install_files(filepath=str(addon_zip), repo="user_default",
                                                      enable_on_install=True)
    assert result == {"FINISHED"}
    return EXT


@pytest.fixture
def scene(installed):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.preferences.addon_enable(module=installed)
    yield bpy.context.scene


def ext(name: str = ""):
    return importlib.import_module(f"{EXT}.{name}" if name else EXT)


def new_head(seed: int = 0):
    assert bpy.ops.sphear.new_head(seed=seed) == {"FINISHED"}
    head = bpy.context.active_object
    assert head.sphear.is_head
    return head


def evaluated(head) -> np.ndarray:
    dg = bpy.context.evaluated_depsgraph_get()
    dg.update()
    return ext("bridge.arrays").get_evaluated_vertices(head, dg)


def head_rest(head):
    """The rest shape the model gives for the head's codes (the template while G is not installed)."""
    ctl = ext("controller")
    source = ctl.source_for(head)
    return source.rest(*ctl.effective_codes(head, source))


def lbs_reference(template, rotations, rest) -> np.ndarray:
    from sphear_core.geometry.lbs import lbs

    return lbs(rest.vertices[None], rest.joints[None], template.joint_parents,
               np.asarray(rotations, np.float32)[None], template.weights).vertices[0]


# ---------------------------------------------------------------------------------- packaging
def test_zip_holds_the_extension_and_the_vendored_core(addon_zip):
    names = set(zipfile.ZipFile(addon_zip).namelist())
    for must in ("blender_manifest.toml", "__init__.py", "properties.py", "operators.py", "panels.py",
                 "bridge/arrays.py", "bridge/rig.py", "model_adapter.py", "_vendor/sphear_core/__init__.py",
                 "_vendor/sphear_core/geometry/lbs.py", "_vendor/sphear_core/assets/template/template.npz"):
        assert must in names, must
    assert "build.py" not in names and not any("__pycache__" in n or n.endswith(".pyc") for n in names)


def test_installed_extension_is_enabled_and_registered(scene, installed):
    assert installed in bpy.context.preferences.addons
    mod = ext()
    assert Path(mod.__file__).resolve().is_relative_to(Path(bpy.utils.user_resource("EXTENSIONS")).resolve())
    classes = mod._classes()
    assert len(classes) == len(set(classes))
    for cls in classes:
        assert cls.__name__.startswith(("SPHEAR_OT_", "SPHEAR_PT_", "SPHEAR_PG_", "SPHEAR_UL_")), cls
        assert cls.is_registered, cls
        if cls.__name__.startswith("SPHEAR_OT_"):
            assert cls.bl_idname.startswith("sphear."), cls.bl_idname
        if cls.__name__.startswith("SPHEAR_PT_"):
            assert cls.bl_space_type == "VIEW_3D" and cls.bl_category == "SPHEAR"
    bpy.ops.preferences.addon_disable(module=installed)
    assert not any(cls.is_registered for cls in classes) and not hasattr(bpy.types.Object, "sphear")


_ISOLATED = r"""
import json, os, sys
repo = sys.argv[2]
sys.meta_path = [f for f in sys.meta_path if "editable" not in repr(f).lower()]
sys.path = [p for p in sys.path if p not in ("", repo) and "__editable__" not in p]
import importlib.util
if importlib.util.find_spec("sphear_core") is not None:
    sys.exit("sphear_core is still importable without the extension")
import bpy
bpy.ops.extensions.package_install_files(filepath=sys.argv[1], repo="user_default", enable_on_install=True)
bpy.ops.sphear.new_head(seed=0)
import sphear_core
print(json.dumps({"core": sphear_core.__file__, "vertices": len(bpy.context.active_object.data.vertices)}))
"""


def test_vendored_core_works_without_the_pip_package(addon_zip, tmp_path):
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "user"))
    out = subprocess.run([sys.executable, "-c", _ISOLATED, str(addon_zip), str(REPO)], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-4000:]
    info = json.loads(out.stdout.strip().splitlines()[-1])
    assert Path(info["core"]).resolve().is_relative_to((tmp_path / "user").resolve())
    assert "_vendor" in info["core"] and info["vertices"] == 19500


# ---------------------------------------------------------------------------------- the head
def test_new_head_builds_mesh_rig_and_materials(scene, template):
    head = new_head(seed=5)
    arrays, rig, materials = ext("bridge.arrays"), ext("bridge.rig"), ext("bridge.materials")
    layout = ext("material_layout")
    assert sorted(o.type for o in bpy.data.objects) == ["ARMATURE", "MESH"]
    arm = head.sphear.armature
    assert head.parent == arm and head.sphear.seed == 5 and head.sphear.template_hash == template.hash
    me = head.data
    assert (len(me.vertices), len(me.polygons)) == (template.n_vertices, len(template.faces))
    rest = head_rest(head)
    assert np.allclose(arrays.get_vertices(me), rest.vertices, atol=1e-7)
    assert np.array_equal(arrays.get_int_attribute(me, "sphear_part"), template.face_part)
    # one material slot per part group, faces assigned by part
    assert [m.name.split("_")[-1] for m in me.materials] == list(layout.SLOT_NAMES)
    slots = arrays.get_face_materials(me)
    for k, (_, parts) in enumerate(layout.SLOTS):
        assert set(np.unique(template.face_part[slots == k])) == {template.part_id(p) for p in parts}
    assert set(me.uv_layers.keys()) == {"UVMap", "UDIM"} and me.uv_layers.active.name == "UVMap"
    udim = np.empty(len(me.loops) * 2, np.float32)
    me.uv_layers["UDIM"].data.foreach_get("uv", udim)
    assert np.allclose(udim.reshape(-1, 2), template.uv[template.face_uv].reshape(-1, 2))
    # rig: 15 bones at the joints, weights from the template, a linear armature deform
    bones = arm.data.bones
    assert sorted(b.name for b in bones) == sorted(template.joint_names)
    assert np.allclose(rig.rest_heads(arm, template.joint_names), rest.joints, atol=1e-6)
    parents = [bones[n].parent.name if bones[n].parent else None for n in template.joint_names]
    assert parents == [template.joint_names[p] if p >= 0 else None for p in template.joint_parents]
    assert all(b.use_deform and not b.use_connect for b in bones)
    assert np.allclose(rig.get_vertex_weights(head, template.joint_names), template.weights, atol=1e-6)
    mod = head.modifiers["SPHEAR armature"]
    assert mod.type == "ARMATURE" and mod.object == arm and not mod.use_deform_preserve_volume
    # materials: Principled everywhere; the skin reads three packed images
    for m in me.materials:
        assert any(n.type == "BSDF_PRINCIPLED" for n in m.node_tree.nodes)
    skin = me.materials[0]
    imgs = [materials.skin_image(skin, w) for w in ("albedo", "roughness", "normal")]
    assert all(i.packed_file is not None and tuple(i.size) == (512, 256) for i in imgs)
    assert imgs[0].colorspace_settings.name == "sRGB" and imgs[2].colorspace_settings.name == "Non-Color"
    albedo = ext("bridge.images").get_pixels(imgs[0])
    assert np.allclose(albedo[..., :3], head.sphear.skin_tone, atol=1 / 255)
    cornea = materials.slot_materials(head)["cornea"]
    bsdf = next(n for n in cornea.node_tree.nodes if n.type == "BSDF_PRINCIPLED")
    assert bsdf.inputs["Transmission Weight"].default_value == 1.0 and np.isclose(bsdf.inputs["IOR"].default_value, 1.376)


def test_posed_bones_deform_exactly_like_lbs(scene, template):
    head = new_head()
    rig = ext("bridge.rig")
    rot = np.random.default_rng(0).normal(scale=0.25, size=(template.n_joints, 3)).astype(np.float32)
    rig.set_pose_rotations(head.sphear.armature, template.joint_names, rot)
    rest = head_rest(head)
    got, want = evaluated(head), lbs_reference(template, rot, rest)
    assert np.abs(want - rest.vertices).max() > 0.02  # the pose really moves the head
    err = np.abs(got - want).max()
    assert err < MAX_LBS_ERROR, f"max |Blender - LBS| = {err:.3g} m at vertex {np.abs(got - want).max(1).argmax()}"


def test_pose_sliders_match_lbs_of_the_pose_controls(scene, template):
    head = new_head()
    posing = ext("posing")
    values = dict(neck_pitch=0.1, neck_yaw=-0.2, head_roll=0.15, jaw_open=0.7, jaw_side=0.3, gaze_yaw=0.2,
                  gaze_pitch=-0.1, lid_upper=0.4, lid_lower=0.3, tongue_curl=0.5, tongue_side=-0.4)
    for k, v in values.items():
        setattr(head.sphear, k, v)
    assert head.sphear.last_error == ""
    rot = posing.pose_rotations(posing.PoseControls(**{k: getattr(head.sphear, k) for k in values}),
                                template.joint_names)
    rest = head_rest(head)
    assert np.abs(evaluated(head) - lbs_reference(template, rot, rest)).max() < MAX_LBS_ERROR
    assert bpy.ops.sphear.pose_reset() == {"FINISHED"}
    assert head.sphear.jaw_open == 0.0 and np.abs(evaluated(head) - rest.vertices).max() < 1e-6


def test_gaze_follows_a_target_empty(scene, template):
    head = new_head()
    assert bpy.ops.sphear.gaze_target_add() == {"FINISHED"}
    target = head.sphear.gaze_target
    assert target is not None and target.type == "EMPTY" and head.sphear.gaze_follow
    arm = head.sphear.armature
    target.location = (0.4, -0.5, target.location.z + 0.1)  # the head's left, forward (-Y), up
    bpy.context.view_layer.update()
    for eye in ("eye_left", "eye_right"):
        pb = arm.pose.bones[eye]
        gaze = np.array(pb.matrix.col[1][:3])
        to_target = np.array(target.location) - np.array(pb.head)
        assert np.dot(gaze, to_target / np.linalg.norm(to_target)) > 0.9999
    head.sphear.gaze_follow = False
    bpy.context.view_layer.update()
    assert np.allclose(np.array(arm.pose.bones["eye_left"].matrix.col[1][:3]), [0, -1, 0], atol=1e-6)


def test_every_other_operator_runs_headless(scene, tmp_path, template):
    from sphear_core.io.modelfile import save_model_file

    head = new_head()
    adapter = ext("model_adapter")
    g = ext("controller").has_geometry(head)
    for comp in ("SHAPE", "EXPRESSION", "APPEARANCE", "HAIR", "ALL"):
        ran = bpy.ops.sphear.randomize(component=comp)
        assert ran == ({"FINISHED"} if g and comp in ("SHAPE", "EXPRESSION", "ALL") else {"CANCELLED"})
    assert bpy.ops.sphear.expression_neutral() == {"FINISHED"}
    assert bpy.ops.sphear.pose_reset() == {"FINISHED"}
    rest = head_rest(head)
    if not g:
        with pytest.raises(RuntimeError, match="geometry model not installed"):
            bpy.ops.sphear.bake_expressions()
    if not adapter.hair_installed():
        with pytest.raises(RuntimeError, match="hair model not installed"):
            bpy.ops.sphear.export_alembic(filepath=str(tmp_path / "hair.abc"))
    other = save_model_file(tmp_path / "other.npz", {"w": np.zeros(2, np.float32)}, component="geometry",
                            template_hash="f" * 64)
    with pytest.raises(RuntimeError, match="template"):
        bpy.ops.sphear.load_model(filepath=str(other))
    assert head.sphear.model_path == ""
    n = len(bpy.data.objects)
    with pytest.raises(RuntimeError, match="template"):
        bpy.ops.sphear.new_head(seed=1, model_path=str(other))
    assert len(bpy.data.objects) == n
    assert np.abs(evaluated(head) - rest.vertices).max() < 1e-6


def test_panels_draw_the_sections(scene):
    """Panels only draw; check poll and the not-installed states through their helpers."""
    panels, adapter = ext("panels"), ext("model_adapter")
    assert not panels.SPHEAR_PT_pose.poll(bpy.context)
    new_head()
    for cls in (panels.SPHEAR_PT_identity, panels.SPHEAR_PT_pose, panels.SPHEAR_PT_export):
        assert cls.poll(bpy.context)
    assert panels.SPHEAR_PT_expression_latent.poll(bpy.context) == adapter.geometry_installed()
    assert ext("controller").has_geometry(bpy.context.active_object) == adapter.geometry_installed()


def test_save_reopen_and_edit_again(scene, tmp_path, template):
    head = new_head(seed=11)
    head.sphear.jaw_open = 0.6
    head.sphear.skin_tone = (0.4, 0.3, 0.25)
    before = evaluated(head)
    path = tmp_path / "head.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.preferences.addon_enable(module=EXT)
    bpy.ops.wm.open_mainfile(filepath=str(path))
    head = bpy.data.objects["SPHEAR_Head"]
    assert head.sphear.is_head and head.sphear.seed == 11 and np.isclose(head.sphear.jaw_open, 0.6)
    assert head.sphear.armature == bpy.data.objects["SPHEAR_Head_rig"]
    skin = ext("bridge.materials").skin_image(head.data.materials[0], "albedo")
    assert skin.packed_file is not None
    assert np.allclose(ext("bridge.images").get_pixels(skin)[0, 0, :3], (0.4, 0.3, 0.25), atol=1 / 255)
    assert np.abs(evaluated(head) - before).max() < 1e-7
    head.sphear.jaw_open = 0.2  # editable again
    posing = ext("posing")
    rot = posing.pose_rotations(posing.PoseControls(jaw_open=head.sphear.jaw_open), template.joint_names)
    assert np.abs(evaluated(head) - lbs_reference(template, rot, head_rest(head))).max() < MAX_LBS_ERROR


def test_undo_after_operators(scene):
    bpy.ops.ed.undo_push(message="empty")
    bpy.ops.sphear.new_head("EXEC_DEFAULT", True, seed=2)  # as the UI calls it: with an undo push
    head = bpy.context.active_object
    head.sphear.jaw_open = 0.5
    bpy.ops.ed.undo_push(message="jaw")
    bpy.ops.sphear.pose_reset("EXEC_DEFAULT", True)
    assert bpy.data.objects["SPHEAR_Head"].sphear.jaw_open == 0.0
    bpy.ops.ed.undo()
    head = bpy.data.objects["SPHEAR_Head"]
    assert np.isclose(head.sphear.jaw_open, 0.5)
    jaw = ext("bridge.rig").get_pose_quaternions(head.sphear.armature, ["jaw"])[0]
    assert abs(jaw[0]) < 0.999  # the pose came back with the value
    bpy.ops.ed.undo()
    bpy.ops.ed.undo()
    assert len(bpy.data.objects) == 0
    bpy.ops.ed.redo()
    assert "SPHEAR_Head" in bpy.data.objects


def test_bad_values_are_clamped_or_reset_and_never_reach_the_mesh(scene, template):
    from sphear_core.errors import InputError

    head = new_head()
    pg = head.sphear
    pg.jaw_open = 5.0
    assert pg.jaw_open == 1.0  # Blender clamps to the hard range
    pg.jaw_open = 0.3
    pg.neck_yaw = float("nan")
    assert pg.neck_yaw == 0.0 and "neck_yaw" in pg.last_error
    pg.skin_tone = (float("nan"), 0.5, 0.5)
    assert tuple(pg.skin_tone) == pytest.approx((0.8, 0.6, 0.5)) and "skin_tone" in pg.last_error
    v = evaluated(head)
    assert np.isfinite(v).all()
    posing = ext("posing")
    rot = posing.pose_rotations(posing.PoseControls(jaw_open=0.3), template.joint_names)
    assert np.abs(v - lbs_reference(template, rot, head_rest(head))).max() < MAX_LBS_ERROR
    bad = template.vertices.copy()
    bad[10, 1] = np.nan
    with pytest.raises(InputError):
        ext("bridge.head").set_rest_vertices(head, bad)
    with pytest.raises(InputError):
        ext("bridge.rig").set_pose_rotations(pg.armature, template.joint_names, np.full((15, 3), np.inf))
    assert np.abs(evaluated(head) - v).max() == 0.0
    pg.seed = -4
    assert pg.seed == 0
    with pytest.raises(TypeError):
        bpy.ops.sphear.new_head(seed="x")


def test_shape_key_baking_mechanism(scene, template):
    head = new_head()
    ctl, keys = ext("controller"), ext("bridge.shapekeys")
    offsets = np.random.default_rng(3).normal(scale=2e-3, size=(2, template.n_vertices, 3)).astype(np.float32)
    assert ctl.bake_shape_keys(head, ["synth_a", "synth_b"], offsets) == ["synth_a", "synth_b"]
    assert keys.key_names(head) == ["synth_a", "synth_b"]
    assert np.allclose(keys.key_offsets(head, ["synth_a", "synth_b"]), offsets, atol=1e-7)
    rest = head_rest(head).vertices
    head.data.shape_keys.key_blocks["synth_b"].value = 1.0
    assert np.abs(evaluated(head) - (rest + offsets[1])).max() < 1e-6
    moved = rest + np.float32(0.001)
    ext("bridge.head").set_rest_vertices(head, moved)  # a new identity keeps each key's offset
    assert np.allclose(keys.key_offsets(head, ["synth_a", "synth_b"]), offsets, atol=1e-6)
    assert np.abs(evaluated(head) - (moved + offsets[1])).max() < 1e-6
    with pytest.raises(ValueError):
        ctl.bake_shape_keys(head, ["x"], offsets)


def test_embedded_geometry_model_drives_the_head(scene, template):
    """With the committed G: 64 + 64 latent sliders, attribute sliders and ARKit presets change the mesh."""
    adapter = ext("model_adapter")
    if not adapter.geometry_installed():
        pytest.skip("no embedded geometry model")
    head = new_head(seed=2)
    pg = head.sphear
    assert (len(pg.shape), len(pg.expression)) == (64, 64)
    assert "jawOpen" in pg.presets and "age" in pg.attributes and len(pg.presets) >= 52
    before = evaluated(head)
    assert np.abs(before - template.vertices).max() > 1e-3  # a sampled identity, not the template
    chin = template.landmark_points(template.vertices, "68")[8]
    near_chin = np.argsort(np.linalg.norm(template.vertices[: template.n_skin_vertices] - chin, axis=1))[:20]
    pg.presets["jawOpen"].weight = 1.0
    opened = evaluated(head)
    assert (before[near_chin, 1] - opened[near_chin, 1]).mean() > 0.005  # the chin drops by > 5 mm
    pg.presets["jawOpen"].weight = 0.0
    assert np.abs(evaluated(head) - before).max() < 1e-5
    pg.attributes["age"].value = -0.5  # younger: the head shrinks
    young = evaluated(head)
    span = lambda v: np.ptp(v[: template.n_skin_vertices], axis=0)  # noqa: E731
    assert span(young)[1] < span(before)[1] - 0.005


def test_geometry_model_wiring_with_a_stub_model(scene, template, monkeypatch):
    """What the add-on does once G lands, driven by a linear stand-in with G's API names."""
    from test_addon_pure import stub_source

    adapter = ext("model_adapter")
    src = stub_source(template)
    src_ext = adapter.HeadSource(template, adapter._Geometry(src.geometry.model, src.geometry.module,
                                                              src.geometry.controls))
    monkeypatch.setattr(adapter, "get_source", lambda path="": src_ext)
    real = adapter.module_installed
    monkeypatch.setattr(adapter, "module_installed", lambda name: name == adapter.GEOMETRY_MODULE or real(name))
    head = new_head(seed=4)
    pg = head.sphear
    assert (len(pg.shape), len(pg.expression), len(pg.presets), len(pg.attributes)) == (4, 3, 2, 1)
    codes = src_ext.sample(np.random.default_rng(4))
    assert np.allclose(ext("bridge.codes").read_values(pg.shape), codes.shape)
    rest = src_ext.rest(codes.shape, codes.expression)
    assert np.abs(evaluated(head) - rest.vertices).max() < 1e-6
    assert np.allclose(ext("bridge.rig").rest_heads(pg.armature, template.joint_names), rest.joints, atol=1e-6)
    pg.shape[0].value = codes.shape[0] + 1.0  # a slider: the rest mesh and the joints follow
    pg.presets["jawOpen"].weight = 0.5
    shape = codes.shape.copy()
    shape[0] += 1.0
    want = src_ext.rest(shape, codes.expression + 0.5 * src_ext.geometry.presets["jawOpen"][0],
                        src_ext.preset_pose({"jawOpen": 0.5}))
    assert np.abs(evaluated(head) - want.vertices).max() < 1e-5
    assert np.allclose(ext("bridge.rig").rest_heads(pg.armature, template.joint_names), want.joints, atol=1e-6)
    assert bpy.ops.sphear.randomize(component="SHAPE") == {"FINISHED"}
    assert bpy.ops.sphear.bake_expressions() == {"FINISHED"}
    assert ext("bridge.shapekeys").key_names(head) == ["jawOpen", "eyeBlinkLeft"]
    assert bpy.ops.sphear.expression_neutral() == {"FINISHED"}
    assert not ext("bridge.codes").read_values(pg.expression).any() and pg.presets["jawOpen"].weight == 0


# ---------------------------------------------------------------------------------- exports
def _bake_two(head, template):
    offsets = np.random.default_rng(9).normal(scale=2e-3, size=(2, template.n_vertices, 3)).astype(np.float32)
    ext("controller").bake_shape_keys(head, ["synth_a", "synth_b"], offsets)
    return offsets


def test_usd_export_has_skeleton_weights_blendshapes_and_textures(scene, tmp_path, template):
    from pxr import Usd, UsdGeom, UsdShade, UsdSkel

    head = new_head()
    offsets = _bake_two(head, template)
    path = tmp_path / "head.usdc"
    assert bpy.ops.sphear.export_usd(filepath=str(path)) == {"FINISHED"}
    stage = Usd.Stage.Open(str(path))
    prims = list(stage.Traverse())
    roots = [p for p in prims if p.IsA(UsdSkel.Root)]
    skels = [UsdSkel.Skeleton(p) for p in prims if p.IsA(UsdSkel.Skeleton)]
    meshes = [p for p in prims if p.IsA(UsdGeom.Mesh)]
    assert len(roots) == 1 and len(skels) == 1 and len(meshes) == 1
    joints = [str(j).split("/")[-1] for j in skels[0].GetJointsAttr().Get()]
    assert sorted(joints) == sorted(template.joint_names)
    mesh = meshes[0]
    assert mesh.GetPath().HasPrefix(roots[0].GetPath())
    assert len(UsdGeom.Mesh(mesh).GetPointsAttr().Get()) == template.n_vertices
    bind = UsdSkel.BindingAPI(mesh)
    idx, wts = bind.GetJointIndicesPrimvar(), bind.GetJointWeightsPrimvar()
    k = idx.GetElementSize()
    ji = np.asarray(idx.Get()).reshape(-1, k)
    jw = np.asarray(wts.Get(), np.float32).reshape(-1, k)
    dense = np.zeros((template.n_vertices, len(joints)), np.float32)
    np.add.at(dense, (np.repeat(np.arange(template.n_vertices), k), ji.ravel()), jw.ravel())
    order = [joints.index(n) for n in template.joint_names]
    assert np.allclose(dense[:, order], template.weights, atol=1e-5)
    assert list(bind.GetBlendShapesAttr().Get()) == ["synth_a", "synth_b"]
    shape = UsdSkel.BlendShape(stage.GetPrimAtPath(bind.GetBlendShapeTargetsRel().GetTargets()[1]))
    got = np.zeros((template.n_vertices, 3), np.float32)
    got[np.asarray(shape.GetPointIndicesAttr().Get() or range(template.n_vertices))] = shape.GetOffsetsAttr().Get()
    to_blender = ext("bridge.arrays").to_blender_axes
    assert np.allclose(got, to_blender(offsets[1]), atol=1e-6)  # Blender's Z-up stage
    assert UsdGeom.GetStageUpAxis(stage) == "Z"
    shaders = [UsdShade.Shader(p) for p in prims if p.IsA(UsdShade.Shader)]
    ids = [s.GetIdAttr().Get() for s in shaders]
    assert ids.count("UsdPreviewSurface") == 8
    textures = [s for s in shaders if s.GetIdAttr().Get() == "UsdUVTexture"]
    assert len(textures) == 3
    for t in textures:
        asset = t.GetInput("file").Get()
        assert (path.parent / asset.path).is_file(), asset
    assert not [p for p in prims if p.IsA(UsdGeom.BasisCurves)]  # no hair model yet
    from pxr import UsdValidation

    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    errors = UsdValidation.ValidationContext(validators).Validate(stage)
    assert not errors, [(e.GetName(), e.GetMessage()) for e in errors][:10]


_VALIDATE_JS = r"""
const validator = require('gltf-validator');
const fs = require('fs');
(async () => {
  const r = await validator.validateBytes(new Uint8Array(fs.readFileSync(process.argv[1])));
  console.log(JSON.stringify({errors: r.issues.numErrors, warnings: r.issues.numWarnings,
    messages: r.issues.messages.filter(m => m.severity === 0).slice(0, 20)}));
})();
"""


def _gltf_validator_env() -> dict | None:
    node = shutil.which("node")
    if node is None:
        return None
    env = dict(os.environ)
    extra = os.environ.get("SPHEAR_GLTF_VALIDATOR_DIR")
    if extra:
        env["NODE_PATH"] = os.pathsep.join(p for p in (extra, env.get("NODE_PATH")) if p)
    probe = subprocess.run([node, "-e", "require('gltf-validator')"], env=env, capture_output=True, timeout=60)
    return env if probe.returncode == 0 else None


def test_glb_export_validates_with_skin_morphs_and_pbr_textures(scene, tmp_path, template):
    import pygltflib
    import trimesh

    head = new_head()
    _bake_two(head, template)
    head.sphear.jaw_open = 0.4  # a posed head still exports its rest bind pose
    path = tmp_path / "head.glb"
    assert bpy.ops.sphear.export_gltf(filepath=str(path)) == {"FINISHED"}
    env = _gltf_validator_env()
    if env is None:
        pytest.skip("node with the gltf-validator package is not available (set SPHEAR_GLTF_VALIDATOR_DIR)")
    run = subprocess.run(["node", "-e", _VALIDATE_JS, str(path)], env=env, capture_output=True, text=True,
                         timeout=120)
    report = json.loads(run.stdout)
    assert report["errors"] == 0, report["messages"]
    g = pygltflib.GLTF2().load(str(path))
    assert len(g.skins) == 1 and len(g.skins[0].joints) == template.n_joints
    assert sorted(g.nodes[j].name for j in g.skins[0].joints) == sorted(template.joint_names)
    (mesh,) = g.meshes
    assert len(mesh.primitives) == 8 and mesh.extras["targetNames"] == ["synth_a", "synth_b"]
    for prim in mesh.primitives:
        assert prim.attributes.JOINTS_0 is not None and prim.attributes.WEIGHTS_0 is not None
        assert prim.attributes.TEXCOORD_0 is not None and len(prim.targets) == 2
    mats = {m.name.split("_")[-1]: m for m in g.materials}
    skin = mats["skin"]
    assert skin.pbrMetallicRoughness.baseColorTexture is not None and skin.normalTexture is not None
    assert skin.pbrMetallicRoughness.metallicRoughnessTexture is not None
    assert mats["cornea"].extensions["KHR_materials_transmission"]["transmissionFactor"] == 1
    assert len(g.images) == 3 and all(i.mimeType == "image/png" for i in g.images)
    scene_tm = trimesh.load(str(path))
    assert sum(len(m.faces) for m in scene_tm.geometry.values()) == len(template.faces)

"""Training data for G: correspondence maps, non-skin parts, expression transfer, the dataset folder."""

from __future__ import annotations

import numpy as np
import pytest

from sphear_core.errors import InputError, ModelFileError, ShapeError, TemplateMismatchError
from sphear_core.geometry.data import (
    EXPRESSION_SAMPLED,
    ExpressionTransfer,
    GenerationConfig,
    IdentityBuilder,
    MapTransfer,
    SourceMap,
    deformable_vertices,
    generate_dataset,
    local_jacobians,
    sample_expression_weights,
)
from sphear_core.geometry.dataset import open_dataset


@pytest.fixture(scope="module")
def builder(template):
    return IdentityBuilder(template)


@pytest.fixture(scope="module")
def ict_map(template):
    return SourceMap.from_template_ict(template)


def test_source_map_checks_and_round_trips(tmp_path, template, ict_map):
    with pytest.raises(ShapeError):
        SourceMap(np.zeros(3, int), np.zeros((2, 3)), "x")
    with pytest.raises(InputError):
        SourceMap(np.zeros(2, int), np.full((2, 3), np.nan), "x")
    p = ict_map.save(tmp_path / "m.npz", template.hash)
    back = SourceMap.load(p, template.hash)
    assert np.array_equal(back.triangle, ict_map.triangle) and back.source_name == "ict_facekit_light"
    assert np.allclose(back.bary, ict_map.bary, atol=1e-7)
    with pytest.raises(TemplateMismatchError):
        SourceMap.load(p, "0" * 64)


def test_map_transfer_reproduces_affine_motion_everywhere(template, ict, ict_map):
    """An affine motion of the source lands exactly on the mapped skin and, by the affine fill, on the rest."""
    tr = MapTransfer(template, ict_map, ict.triangles, len(ict.vertices))
    assert len(tr.free) > 0  # the neck cap has no ICT correspondence
    A = np.array([[1.1, 0.05, 0.0], [0.0, 0.9, 0.02], [0.01, 0.0, 1.05]])
    t = np.array([0.01, -0.02, 0.005])
    src_delta = ict.vertices @ (A - np.eye(3)).T + t
    d = tr.displacement(src_delta)
    skin = template.vertices[: template.n_skin_vertices].astype(np.float64)
    want = skin @ (A - np.eye(3)).T + t
    assert np.abs(d[tr.mapped] - want[tr.mapped]).max() < 1e-6
    assert np.abs(d[tr.free] - want[tr.free]).max() < 1e-6
    with pytest.raises(ShapeError):
        tr.displacement(np.zeros((5, 3)))


def test_zero_displacement_is_the_template(template, builder):
    out = builder.build(np.zeros((2, template.n_skin_vertices, 3)))
    assert np.abs(out["vertices"] - template.vertices).max() < 1e-9
    assert np.abs(out["joints"] - template.joint_positions).max() < 1e-9
    assert (out["intersections"]["skin_in_eyeball"] == 0).all()
    assert (out["intersections"]["teeth_through_skin"] == 0).all()


def test_a_similarity_moves_every_part_with_it(template, builder):
    """Scale the whole head by 1.08 about a point: eyes scale and move, mouth parts follow, joints too."""
    c = np.array([0.0, 0.01, 0.02])
    s = 1.08
    skin = template.vertices[: template.n_skin_vertices].astype(np.float64)
    out = builder.build(((skin - c) * (s - 1.0))[None])
    want = (template.vertices - c) * s + c
    pl = out["placement"]
    assert np.allclose(pl.mouth_scale, s, atol=1e-9) and np.allclose(pl.eye_scale, s, atol=1e-6)
    assert np.abs(out["joints"][0] - ((template.joint_positions - c) * s + c)).max() < 1e-6
    lash = template.part_vertices("eyelashes_left", "eyelashes_right")
    rigid_and_skin = np.setdiff1d(np.arange(template.n_vertices), lash)
    assert np.abs(out["vertices"][0, rigid_and_skin] - want[rigid_and_skin]).max() < 1e-6
    # lashes follow the lid margin's offsets (here the local displacement, to first order)
    assert np.abs(out["vertices"][0, lash] - want[lash]).max() < 2e-3


def test_eyeballs_shrink_instead_of_cutting_the_lids(template, builder):
    """Pull the lid margins toward the eye centre: the eyeball scale is capped by the clearance."""
    pl = builder.placement
    d = np.zeros((1, template.n_skin_vertices, 3))
    loop = template.arrays["eye_opening_left"].astype(int)
    d[0, loop] = (pl.eye_c0[0] - template.vertices[loop]) * 0.25
    out = builder.build(d)
    assert out["intersections"]["skin_in_eyeball"][0] == 0
    assert out["placement"].eye_scale[0, 0] < 0.95


def test_local_jacobians_of_a_scaling(template):
    skin = template.vertices[: template.n_skin_vertices].astype(np.float64)
    J = local_jacobians(skin, (skin * 1.2)[None], template.faces[template.skin_faces])[0]
    assert np.median(np.abs(J - 1.2 * np.eye(3)).max(axis=(1, 2))) < 1e-6


def test_expression_weights_are_sparse_and_deterministic():
    a = sample_expression_weights(np.random.default_rng(3))
    b = sample_expression_weights(np.random.default_rng(3))
    assert np.array_equal(a, b) and a.shape == (len(EXPRESSION_SAMPLED),)
    many = np.stack([sample_expression_weights(np.random.default_rng(i)) for i in range(200)])
    assert many.min() >= 0 and many.max() <= 1
    assert np.median((many > 0).sum(1)) <= 6 and (many.sum(1) == 0).any()


@pytest.fixture(scope="module")
def transfer(template, ict, ict_map, builder):
    return ExpressionTransfer(template, ict, ict_map, builder=builder)


def test_disarticulated_expressions_rebuild_the_posed_mesh(template, transfer, builder):
    from sphear_core.geometry.lbs import lbs

    names = transfer.names
    W = np.zeros((3, len(names)))
    W[0, names.index("jawOpen")] = 0.8
    W[1, names.index("eyeBlink_L")] = 1.0
    W[2, names.index("eyeLookOut_L")] = 1.0
    W[2, names.index("eyeLookIn_R")] = 1.0
    neutral = builder.rest_deformable
    off, pose = transfer.transfer(neutral, template.joint_positions, W)
    jn = list(template.joint_names)
    assert pose[0, jn.index("jaw"), 0] > 0.1  # jaw opens about +x
    assert np.abs(pose[1]).max() < 1e-5  # a blink moves no joint
    # looking to the subject's left turns both gaze directions toward +x
    from sphear_core.geometry.rotations import axis_angle_to_matrix

    for eye in ("eye_left", "eye_right"):
        gaze = axis_angle_to_matrix(pose[2, jn.index(eye)]) @ [0, 0, 1.0]
        assert gaze[0] > 0.4
    full = np.broadcast_to(template.vertices.astype(np.float64), (3,) + template.vertices.shape).copy()
    dv = deformable_vertices(template)
    full[:, dv] = neutral + off
    posed, _, _ = lbs(full, np.broadcast_to(template.joint_positions, (3, 15, 3)).astype(np.float64),
                      template.joint_parents, pose, template.weights.astype(np.float64))
    want = neutral + np.einsum("bk,kvd->bvd", W, transfer.delta)
    ns = template.n_skin_vertices
    assert np.abs(posed[:, dv[:ns]] - want[:, :ns]).max() < 1e-6
    assert np.abs(off[1]).max() > 3e-3  # the blink is in the offsets


@pytest.fixture(scope="module")
def components(template, ict, ict_map, builder, transfer):
    from sphear_core.geometry.data import IctIdentities

    return {"builder": builder, "expr": transfer, "sources": {"ict": IctIdentities(template, ict, ict_map, 20)},
            "ict_map": ict_map.source_name, "mh_map": None}


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory, template, components):
    out = tmp_path_factory.mktemp("ds")
    cfg = GenerationConfig(n_ict=4, n_makehuman=0, n_mixed=0, expressions_per_identity=2, test_fraction=0.5, seed=3,
                           chunk=2)
    generate_dataset(out, template, config=cfg, components=components)
    return out, cfg


def test_generated_dataset_layout_and_determinism(tmp_path, template, components, tiny_dataset):
    root, cfg = tiny_dataset
    ds = open_dataset(root, template.hash)
    Vd = len(deformable_vertices(template))
    assert ds.neutral.shape == (4, Vd, 3) and ds.expr_offsets.shape == (8, Vd, 3)
    assert ds.expr_offsets.dtype == np.float16 and ds.expr_identity.tolist() == [0, 0, 1, 1, 2, 2, 3, 3]
    assert np.isnan(ds.attributes[:, 0]).all() and (ds.source == 0).all()
    assert set(ds.identities(True)) | set(ds.identities(False)) == set(range(4))
    assert np.isfinite(ds.joints).all() and (np.asarray(ds.intersections) == 0).all()
    with pytest.raises(TemplateMismatchError):
        open_dataset(root, "f" * 64)
    # sample i depends only on (seed, i): a run with one identity less gives the same first three
    other = tmp_path / "ds3"
    generate_dataset(other, template, config=GenerationConfig(
        n_ict=3, n_makehuman=0, n_mixed=0, expressions_per_identity=2, test_fraction=0.5, seed=3, chunk=2),
        components=components)
    ds3 = open_dataset(other, template.hash)
    assert np.array_equal(np.asarray(ds3.neutral), np.asarray(ds.neutral)[:3])
    assert np.array_equal(np.asarray(ds3.expr_offsets), np.asarray(ds.expr_offsets)[:6])


def test_dataset_generation_resumes(tmp_path, template, components, tiny_dataset):
    import json

    root, cfg = tiny_dataset
    ref = open_dataset(root, template.hash)
    part = tmp_path / "part"
    generate_dataset(part, template, config=cfg, components=components)
    # pretend the run died after identity 1: drop the completion and the later identities
    h = json.loads((part / "dataset.json").read_text())
    h["complete"] = False
    (part / "dataset.json").write_text(json.dumps(h))
    done = np.load(part / "done.npy", mmap_mode="r+")
    done[2:] = 0
    done.flush()
    del done
    with pytest.raises(ModelFileError):
        open_dataset(part, template.hash)
    generate_dataset(part, template, config=cfg, components=components)
    again = open_dataset(part, template.hash)
    assert np.array_equal(np.asarray(again.neutral), np.asarray(ref.neutral))


def test_import_a_folder_of_meshes(tmp_path, template):
    from sphear_core.geometry.dataset import import_mesh_folder
    from sphear_core.io.mesh import save_mesh

    rng = np.random.default_rng(0)
    for i in range(3):
        d = tmp_path / "src" / f"person{i}"
        d.mkdir(parents=True)
        v = template.vertices + 0.002 * rng.standard_normal(template.vertices.shape).astype(np.float32)
        save_mesh(d / "neutral.ply", v, template.faces)
        save_mesh(d / "smile.ply", v + 0.001, template.faces)
        (d / "attributes.json").write_text('{"age": 30, "gender": 1}')
    out = import_mesh_folder(tmp_path / "src", tmp_path / "ds", template)
    ds = open_dataset(out, template.hash)
    assert ds.n_identities == 3 and len(ds.expr_offsets) == 3
    assert np.allclose(np.asarray(ds.expr_offsets, np.float32), 0.001, atol=2e-5)
    assert ds.attributes[0, 0] == 30 and np.isnan(ds.joints).all()
    bad = tmp_path / "bad" / "p"
    bad.mkdir(parents=True)
    save_mesh(bad / "neutral.ply", template.vertices[:100], np.array([[0, 1, 2]]))
    with pytest.raises(ShapeError):
        import_mesh_folder(tmp_path / "bad", tmp_path / "ds_bad", template)


def test_joint_regressor_learns_the_geometric_joints(template, builder, tiny_dataset):
    from sphear_core.geometry.regressor import JointRegressor

    ds = open_dataset(tiny_dataset[0], template.hash)
    neutral = builder.rest_deformable[None] + np.asarray(ds.neutral, np.float64)
    reg = JointRegressor.fit(neutral, np.asarray(ds.joints, np.float64), template, builder.placement)
    assert np.allclose(reg.weight.sum(1), 1.0, atol=1e-5)
    err = np.linalg.norm(reg(neutral) - ds.joints, axis=2)
    assert err.max() < 1.5e-3
    # the rest pose template maps to its own joints
    assert np.abs(reg(builder.rest_deformable[None]) - template.joint_positions).max() < 1.5e-3

"""The geometry model G: training on a tiny synthetic dataset, NumPy/torch forward, checks, controls, CLIs."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from sphear_core.errors import InputError, ModelFileError, ShapeError, TemplateMismatchError
from sphear_core.geometry.model import HeadModel, HeadParams, skin_vertices

torch = pytest.importorskip("torch")


def _have_ict() -> bool:
    from conftest import shared_data_dir

    return (shared_data_dir() / "ict_facekit" / "ict_facekit_light.npz").is_file()


def _synthetic_dataset(root, template, n_id: int = 24, n_expr: int = 4, seed: int = 0):
    """Identities from a few smooth global fields (some tied to attribute labels), expressions from mouth/eye bumps."""
    from sphear_core.geometry.data import ATTRIBUTE_NAMES, deformable_vertices
    from sphear_core.geometry.dataset import DatasetWriter

    rng = np.random.default_rng(seed)
    dv = deformable_vertices(template)
    X = template.vertices[dv].astype(np.float64)
    c = X.mean(0)
    fields = [(X - c) * 0.08, np.c_[0.1 * (X[:, 1] - c[1]) ** 2 * 10, np.zeros(len(X)), np.zeros(len(X))],
              np.c_[np.zeros(len(X)), 0.05 * (X[:, 0] - c[0]), np.zeros(len(X))],
              np.c_[np.zeros(len(X)), np.zeros(len(X)), 0.06 * np.tanh(10 * (X[:, 1] - c[1]))]]
    mouth = np.array([0.0, -0.04, 0.1])
    eye = template.joint_positions[list(template.joint_names).index("eye_left")]
    bump = lambda p, r: np.exp(-((X - p) ** 2).sum(1) / r ** 2)[:, None]  # noqa: E731
    expr_fields = [bump(mouth, 0.02) * [0, -0.01, 0.002], bump(eye, 0.012) * [0, -0.004, 0.0],
                   bump(mouth + [0.02, 0, 0], 0.015) * [0.004, 0.003, 0]]
    w = DatasetWriter.create_or_resume(root, template_hash=template.hash, n_identities=n_id, n_expressions=n_id * n_expr,
                                       n_vertices=len(dv), n_joints=template.n_joints, attribute_names=ATTRIBUTE_NAMES,
                                       expression_names=("a", "b", "c"), joint_names=template.joint_names)
    w.write_split((np.arange(n_id) % 6 == 5).astype(np.uint8))
    for i in range(n_id):
        age, gender = rng.uniform(1, 90), rng.random()
        eth = rng.dirichlet([1, 1, 1])
        a = np.array([np.interp(age, [1, 11, 25, 90], [0, 1 / 3, 2 / 3, 1]) - 0.5, gender - 0.5,
                      *rng.standard_normal(2) * 0.3])
        off = sum(ai * f for ai, f in zip(a, fields, strict=True))
        attrs = np.array([age, gender, rng.random(), rng.random(), eth[0], eth[1], eth[2], 1.0])
        W = rng.random((n_expr, 3)) * (rng.random((n_expr, 3)) < 0.6)
        eo = np.einsum("ek,kvd->evd", W, np.stack(expr_fields)) * (1 + 0.2 * a[0])
        w.write_identity(i, offsets=off, joints=np.full((template.n_joints, 3), np.nan), attributes=attrs, source=1,
                         expr_offsets=eo, expr_pose=np.zeros((n_expr, template.n_joints, 3)), expr_weights=W)
    w.finish()
    return root


@pytest.fixture(scope="module")
def trained(tmp_path_factory, template):
    from sphear_core.geometry.cli import train_geometry_main

    root = tmp_path_factory.mktemp("geom")
    data = _synthetic_dataset(root / "data", template)
    args = ["--data", str(data), "--out", str(root / "model"), "--shape-dim", "6", "--expression-dim", "4",
            "--shape-basis", "10", "--expression-basis", "8", "--hidden", "32", "--steps-shape", "200",
            "--steps-expression", "200", "--batch", "32", "--pca-dims", "4"]
    assert train_geometry_main(args) == 0
    return root / "model" / "geometry.npz"


@pytest.fixture(scope="module")
def model(trained, template):
    return HeadModel(trained, template=template)


def _params(model, B=3, seed=0, pose=0.15):
    rng = np.random.default_rng(seed)
    return HeadParams(rng.standard_normal((B, model.shape_dim)).astype(np.float32),
                      rng.standard_normal((B, model.expression_dim)).astype(np.float32),
                      (rng.standard_normal((B, model.n_joints, 3)) * pose).astype(np.float32),
                      (rng.standard_normal((B, 3)) * 0.01).astype(np.float32))


def test_training_wrote_all_artefacts(trained):
    import json

    out = trained.parent
    for name in ("geometry.npz", "pca_4.npz", "pca_basis.npz", "ckpt_shape.npz", "ckpt_expression.npz", "train_log.json"):
        assert (out / name).is_file(), name
    log = json.loads((out / "train_log.json").read_text())["summary"]
    assert log["joint_regressor_test_mm"]["mean"] < 1.0


def test_forward_shapes_and_the_rest_pose(model, template):
    out = model.forward(HeadParams.zeros(model, 2))
    assert out.vertices.shape == (2, template.n_vertices, 3) and out.vertices.dtype == np.float32
    assert out.joints.shape == (2, 15, 3) and out.landmarks478.shape == (2, 478, 3) and out.landmarks68.shape == (2, 68, 3)
    assert np.array_equal(out.vertices, out.rest_vertices)
    assert np.abs(out.vertices[0] - template.vertices).max() < 0.05  # the mean head is near the template


def test_zero_expression_code_is_exactly_neutral(model):
    p = _params(model)
    e = model.decode_expression(np.zeros_like(p.expression), p.shape)
    assert np.abs(e).max() < 1e-7
    assert np.abs(model.decode_expression(p.expression, p.shape)).max() > 1e-4


def test_numpy_and_torch_agree(model):
    from sphear_core.geometry.model_torch import TorchHeadModel

    tm = TorchHeadModel(numpy_model=model)
    p = _params(model)
    ref = model.forward(p)
    shape = torch.tensor(p.shape, requires_grad=True)
    pt = HeadParams(shape, torch.tensor(p.expression), torch.tensor(p.pose), torch.tensor(p.translation))
    out = tm(pt)
    for k in ("vertices", "joints", "landmarks478", "landmarks68", "rest_vertices", "rest_joints"):
        diff = np.abs(getattr(ref, k) - getattr(out, k).detach().numpy())
        assert diff.max() < 2e-6, (k, float(diff.max()), np.unravel_index(diff.argmax(), diff.shape))
    out.landmarks68.square().sum().backward()
    assert torch.isfinite(shape.grad).all() and shape.grad.abs().sum() > 0
    # float64 inputs run in float64 (dtype from the inputs)
    out64 = tm(HeadParams(torch.tensor(p.shape, dtype=torch.float64)))
    assert out64.vertices.dtype == torch.float64


def test_a_batch_equals_its_rows(model):
    p = _params(model, B=3)
    full = model.forward(p).vertices
    for i in range(3):
        one = model.forward(HeadParams(p.shape[i:i + 1], p.expression[i:i + 1], p.pose[i:i + 1], p.translation[i:i + 1]))
        assert np.abs(one.vertices[0] - full[i]).max() < 1e-6


def test_fast_skinning_matches_reference_lbs(template):
    from sphear_core.geometry.lbs import lbs

    rng = np.random.default_rng(2)
    V = template.vertices[None].astype(np.float64) + 0.001 * rng.standard_normal((2,) + template.vertices.shape)
    J = np.broadcast_to(template.joint_positions, (2, 15, 3)).astype(np.float64)
    pose = rng.standard_normal((2, 15, 3)) * 0.3
    t = rng.standard_normal((2, 3)) * 0.1
    a, aj = skin_vertices(V, J, template.joint_parents, pose, template.weights.astype(np.float64), t)
    b, bj, _ = lbs(V, J, template.joint_parents, pose, template.weights.astype(np.float64), t)
    assert np.abs(a - b).max() < 1e-12 and np.abs(aj - bj).max() < 1e-12


def test_bad_inputs_get_specific_errors(model, caplog):
    p = _params(model, B=1)
    with pytest.raises(ShapeError, match=r"\(B, 6\)"):
        model.forward(HeadParams(np.zeros((1, 7), np.float32)))
    with pytest.raises(ShapeError):
        model.forward(HeadParams(np.zeros(6, np.float32)))
    with pytest.raises(ShapeError):
        model.forward(HeadParams(p.shape, np.zeros((2, model.expression_dim), np.float32)))
    with pytest.raises(ShapeError):
        model.forward(HeadParams(p.shape, pose=np.zeros((1, 14, 3))))
    bad = p.shape.copy()
    bad[0, 2] = np.nan
    with pytest.raises(InputError, match="NaN"):
        model.forward(HeadParams(bad))
    with pytest.raises(InputError):
        model.forward(HeadParams(p.shape, translation=np.full((1, 3), np.inf)))
    with pytest.raises(InputError):
        model.forward("not params")
    # beyond 5 sigma: clamped with a warning (default), or an error when asked
    far = p.shape.copy()
    far[0, 0] = 9.0
    clamped = far.copy()
    clamped[0, 0] = 5.0
    with caplog.at_level(logging.WARNING, logger="sphear_core.geometry.model"):
        a = model.forward(HeadParams(far)).vertices
    assert "clamped" in caplog.text
    assert np.array_equal(a, model.forward(HeadParams(clamped)).vertices)
    # expression codes: warned beyond 5 sigma, clamped only beyond CLAMP_SIGMA (full-weight presets live out there)
    from sphear_core.geometry.model import CLAMP_SIGMA

    e = np.zeros((1, model.expression_dim), np.float32)
    e[0, 0] = 9.0
    e_far = e.copy()
    e_far[0, 0] = 30.0
    e_lim = e.copy()
    e_lim[0, 0] = CLAMP_SIGMA["expression"]
    assert not np.array_equal(model.decode_expression(e, p.shape), model.decode_expression(e * 5 / 9, p.shape))
    assert np.array_equal(model.decode_expression(e_far, p.shape), model.decode_expression(e_lim, p.shape))
    strict = HeadModel(model.path, template=model.template, out_of_range="raise")
    with pytest.raises(InputError, match="sigma"):
        strict.decode_expression(e, p.shape)
    with pytest.raises(InputError, match="sigma"):
        strict.forward(HeadParams(far))
    with pytest.raises(InputError):
        HeadModel(model.path, template=model.template, out_of_range="wrap")


def test_torch_model_checks_inputs_too(model):
    from sphear_core.geometry.model_torch import TorchHeadModel

    tm = TorchHeadModel(numpy_model=model)
    with pytest.raises(ShapeError):
        tm(HeadParams(torch.zeros(1, 5)))
    with pytest.raises(InputError):
        tm(HeadParams(torch.full((1, 6), float("nan"))))


def test_model_file_from_another_template_is_refused(tmp_path, trained, template):
    from sphear_core.io.modelfile import load_model_file, save_model_file

    mf = load_model_file(trained)
    h = dict(mf.header)
    other = save_model_file(tmp_path / "other.npz", dict(mf.arrays), component="geometry", dims=h["dims"],
                            template_hash="ab" * 32,
                            extra={k: v for k, v in h.items() if k not in ("format", "format_version", "component",
                                                                            "dims", "template_hash", "attribution",
                                                                            "arrays")})
    with pytest.raises(TemplateMismatchError):
        HeadModel(other, template=template)
    broken = tmp_path / "broken.npz"
    broken.write_bytes(trained.read_bytes()[:5000])
    with pytest.raises(ModelFileError):
        HeadModel(broken, template=template)


def test_float16_bases_keep_the_decode_error_small(model):
    errs = model.header["float16_error_mm"]
    assert set(errs) == {"shape", "expression"} and max(errs.values()) < 0.05
    assert model.arrays["shape/basis"].dtype == np.float16


def test_encoder_decoder_round_trip_on_training_data(model, trained):
    from sphear_core.geometry.dataset import open_dataset

    ds = open_dataset(trained.parent.parent / "data", model.template.hash)
    ids = ds.identities(False)[:6]
    gt = np.asarray(ds.neutral[ids], np.float32)
    code = model.encode_shape(gt + model.rest_deformable)
    rec = model.decode_shape(code)
    err = np.linalg.norm(rec - gt, axis=2).mean()
    assert err < 0.5 * np.linalg.norm(gt, axis=2).mean()
    # expressions too (every synthetic expression has non-negative weights, so their mean is far
    # from zero: an anchored decoder trained on mean-centred data would decode to the wrong place)
    rows = np.nonzero(np.isin(np.asarray(ds.expr_identity), ids))[0]
    gte = np.asarray(ds.expr_offsets[rows], np.float32)
    shape = model.encode_shape(np.asarray(ds.neutral[np.asarray(ds.expr_identity)[rows]], np.float32)
                               + model.rest_deformable)
    rec_e = model.decode_expression(model.encode_expression(gte, shape), shape)
    assert np.linalg.norm(rec_e - gte, axis=2).mean() < 0.5 * np.linalg.norm(gte, axis=2).mean()


def test_training_resumes_exactly(tmp_path):
    from sphear_core.geometry.vae import VAEConfig, train_vae

    rng = np.random.default_rng(0)
    C = rng.standard_normal((40, 5)) * [3, 2, 1, 0.5, 0.1] * 1e-3
    std = C.std(0)
    cfg = VAEConfig(in_dim=5, latent=2, hidden=16)
    kw = dict(steps=60, batch=8, seed=1, checkpoint_every=20)
    a = train_vae(C, cfg, std, checkpoint=tmp_path / "a.npz", **kw)
    b1 = train_vae(C, cfg, std, checkpoint=tmp_path / "b.npz", stop_at=30, **kw)
    del b1
    b = train_vae(C, cfg, std, checkpoint=tmp_path / "b.npz", **kw)
    for (na, pa), (_, pb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert torch.equal(pa, pb), na
    # a finished run resumes to itself
    c = train_vae(C, cfg, std, checkpoint=tmp_path / "a.npz", **kw)
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), c.state_dict().values(), strict=True))


def test_sampling_is_deterministic_and_meets_attribute_targets(model):
    from sphear_core.geometry.controls import predict_attributes, sample_head, set_attributes

    spec = {"version": 1, "n": 4, "attributes": {"age": 40, "gender": [0.0, 1.0]}, "pose": "random",
            "expression": "random"}
    a = sample_head(np.random.default_rng(7), spec, model=model)
    b = sample_head(np.random.default_rng(7), spec, model=model)
    assert np.array_equal(a.shape, b.shape) and np.array_equal(a.pose, b.pose)
    assert not np.array_equal(a.shape[0], a.shape[1])
    pred = predict_attributes(model, a.shape)
    assert np.allclose(pred["age"], 40.0, atol=0.5)
    s2 = set_attributes(model, a.shape, {"african": 1.0})
    assert np.allclose(predict_attributes(model, s2)["african"], 1.0, atol=1e-3)
    with pytest.raises(InputError):
        sample_head(np.random.default_rng(0), {"version": 2}, model=model)
    with pytest.raises(InputError):
        sample_head(np.random.default_rng(0), {"colour": "red"}, model=model)
    with pytest.raises(InputError):
        sample_head(np.random.default_rng(0), {"attributes": {"age": 200}}, model=model)


@pytest.mark.skipif(not _have_ict(), reason="ICT-FaceKit data not available")
def test_expression_presets_mix(model):
    from sphear_core.geometry.controls import PRESET_NAMES, expression_presets, mix_expressions

    assert expression_presets(model) == PRESET_NAMES and len(PRESET_NAMES) == 53
    jaw = mix_expressions(model, {"jawOpen": 1.0})
    assert jaw.pose[list(model.joint_names).index("jaw"), 0] > 0.1
    both = mix_expressions(model, {"jawOpen": 0.5, "eyeBlinkLeft": 1.0})
    assert np.isfinite(both.code).all() and both.code.shape == (model.expression_dim,)
    assert np.abs(mix_expressions(model, {}).code).max() == 0
    with pytest.raises(InputError, match="tongue"):
        mix_expressions(model, {"tongueOut": 1.0})
    p = jaw.apply(HeadParams.zeros(model, 2))
    assert p.expression.shape == (2, model.expression_dim)


def test_sample_cli_writes_meshes_and_a_sheet(tmp_path, trained):
    from sphear_core.cli import main
    from sphear_core.io.mesh import load_mesh
    from sphear_core.io.png import read_png

    out = tmp_path / "heads"
    assert main(["sample", "--n", "2", "--seed", "0", "--out", str(out), "--model", str(trained), "--sheet-size", "64",
                 "--expression", "neutral"]) == 0
    for name in ("head_000.obj", "head_001.ply", "head_001.glb", "contact_sheet.png", "params.json"):
        assert (out / name).is_file(), name
    m = load_mesh(out / "head_000.obj")
    assert len(m.vertices) == 19500
    assert read_png(out / "contact_sheet.png").std() > 5


def test_default_model_if_committed(template):
    from sphear_core.geometry.model import default_model_path

    if not default_model_path().is_file():
        pytest.skip("no embedded geometry model")
    m = HeadModel()
    assert m.shape_dim == 64 and m.expression_dim == 64
    out = m.forward(HeadParams.zeros(m))
    assert np.isfinite(out.vertices).all()
    assert default_model_path().stat().st_size <= 40 * 2 ** 20


def test_numpy_model_runs_without_torch_or_scipy(trained):
    """Blender's Python has NumPy only: loading, decoding, posing and the controls must not need more."""
    import subprocess
    import sys

    code = f"""
import sys
for m in ('torch', 'scipy', 'bpy'):
    sys.modules[m] = None
import numpy as np
from sphear_core.geometry.model import HeadModel, HeadParams
from sphear_core.geometry.controls import sample_head, predict_attributes
m = HeadModel({str(trained)!r})
p = sample_head(np.random.default_rng(0), {{"n": 2, "expression": "random", "pose": "random"}}, model=m)
out = m.forward(p)
predict_attributes(m, p.shape)
print(out.vertices.shape[1])
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "19500"


def test_predicted_attributes_stay_in_range_for_extreme_codes(model):
    from sphear_core.geometry.controls import predict_attributes

    codes = np.random.default_rng(3).standard_normal((64, model.shape_dim)).astype(np.float32) * 4.0
    pred = predict_attributes(model, codes)
    assert np.all((pred["age"] >= 1) & (pred["age"] <= 90))
    for k in ("gender", "muscle", "weight", "african", "asian", "caucasian"):
        assert np.all((pred[k] >= 0) & (pred[k] <= 1)), k
    assert np.allclose(pred["african"] + pred["asian"] + pred["caucasian"], 1.0, atol=1e-6)

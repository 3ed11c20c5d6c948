"""The learned correction of automatic landmarks (sphear_core.landmarks.correction)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from sphear_core.errors import InputError, ModelFileError, TemplateMismatchError
from sphear_core.landmarks import correction as lc


def _rotation(rng):
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    return q * np.sign(np.linalg.det(q))


def _toy(rng, n, K=40, rank=4, exaggerate=1.6, noise=2e-4):
    """True deviations from a low-rank shape space; detections exaggerate them and add noise, and
    come in a random similarity (which deviations() must take out)."""
    T = rng.normal(0, 0.03, (K, 3))
    basis = rng.normal(0, 1e-3, (rank, K, 3))
    Y = np.einsum("nr,rkd->nkd", rng.standard_normal((n, rank)), basis)
    X = exaggerate * Y + rng.normal(0, noise, Y.shape)
    return T, X, Y


def test_the_regression_learns_a_detectors_systematic_error_and_cross_validation_sees_it():
    rng = np.random.default_rng(0)
    T, X, Y = _toy(rng, 60)
    points = np.arange(len(T))
    cv = lc.cross_validate(X, Y, points, T, [1e-6, 1e-1])
    assert cv[1e-6] < 0.3 * cv["as detected"]  # learned: the exaggeration and the noise off the shape space
    assert cv[1e-1] > cv[1e-6]  # a ridge far too large predicts the mean
    m = lc.fit_correction(X[:50], Y[:50], points, T, ridge=1e-6)
    held = [np.linalg.norm(m.predict(X[i]) - Y[i], axis=1).mean() for i in range(50, 60)]
    raw = [np.linalg.norm(X[i] - Y[i], axis=1).mean() for i in range(50, 60)]
    assert np.mean(held) < 0.3 * np.mean(raw)


def test_held_out_errors_give_each_point_its_spread_and_the_icp_weight_follows_it(template, tmp_path):
    """At 10 of 40 toy points the true shape varies in a way the detector does not see: their held-out error
    after the correction (the model's spread) is the largest, so point_weights trusts them least, within its
    clip, 1 at the median point, and the lowest for a landmark the model does not correct. The spread survives
    the model file; a file without one loads without it, and one whose spread does not fit the points is refused."""
    from sphear_core.io.modelfile import save_model_file

    rng = np.random.default_rng(3)
    T, X, Y = _toy(rng, 80)
    Y[:, :10] += rng.normal(0, 2e-3, Y[:, :10].shape)  # what the detections cannot tell
    points = np.arange(len(T))
    err = lc.held_out_errors(X, Y, points, T, 1e-6)
    assert err.shape == (80, 40) and np.isfinite(err).all()
    cv = lc.cross_validate(X, Y, points, T, [1e-6])
    assert np.isclose(cv[1e-6], err.mean(1).mean())  # cross_validate averages the same errors
    spread = lc.spread_of(err)
    assert spread[:10].min() > 3 * spread[10:].max(), spread
    m = replace(lc.fit_correction(X, Y, points + 100, T, ridge=1e-6), spread=spread)  # landmarks 100-139
    w = m.point_weights()
    assert w.shape == (478,) and np.isclose(np.median(w[100:140]), 1.0, atol=0.3)
    assert (w[100:110] == lc.POINT_WEIGHT_RANGE[0]).all() and w[110:140].min() > 0.4 > w[100:110].max()
    assert (w[:100] == lc.POINT_WEIGHT_RANGE[0]).all() and (w[140:] == lc.POINT_WEIGHT_RANGE[0]).all()
    assert w.max() <= lc.POINT_WEIGHT_RANGE[1]
    again = lc.load_correction(template, lc.save_correction(tmp_path / "s.npz", template, m))
    assert np.allclose(again.spread, spread) and np.allclose(again.point_weights(), w)
    arrays = {"points": m.points, "T": m.T, "x_mean": m.x_mean, "y_mean": m.y_mean, "A": m.A, "B": m.B}
    old = lc.load_correction(template, save_model_file(tmp_path / "old.npz", arrays, component=lc.COMPONENT,
                                                       template_hash=template.hash))
    assert old.spread is None and old.point_weights() is None
    for bad in (spread[:-1], np.where(points == 3, 0.0, spread)):
        f = save_model_file(tmp_path / "bad.npz", {**arrays, "spread": bad}, component=lc.COMPONENT,
                            template_hash=template.hash)
        with pytest.raises(ModelFileError, match="do not fit together"):
            lc.load_correction(template, f)


def test_the_facemesh_mirror_map_pairs_the_two_sides_of_the_face(shared_data):
    """facemesh_mirror pairs each FaceMesh point with its partner across the face, and the midline's
    points with themselves."""
    from sphear_core.template.sources import load_mediapipe_canonical

    j = lc.facemesh_mirror(shared_data)
    C, _ = load_mediapipe_canonical(shared_data)
    assert j.shape == (478,) and np.array_equal(j[j], np.arange(478))
    assert np.allclose(C[j] * [-1, 1, 1], C, atol=1e-9)
    mid = np.abs(C[:, 0]) < 1e-6
    assert np.array_equal(j[mid], np.where(mid)[0]) and (j[~mid] != np.where(~mid)[0]).all()
    assert np.allclose(lc.mirror_landmarks(lc.mirror_landmarks(C, j), j), C)


def test_mirrored_scans_teach_the_regression_the_other_side():
    """On a toy face (478 points, symmetric, with its own pairing) whose shape space holds each
    shape's mirror image, training on the scans and their mirror images halves what the few scans
    alone leave of the held-out error."""
    rng = np.random.default_rng(4)
    half = rng.normal(0, 0.03, (235, 3))
    half[:, 0] = np.abs(half[:, 0]) + 0.005
    mid = rng.normal(0, 0.03, (8, 3))
    mid[:, 0] = 0.0
    C = np.concatenate([half, half * [-1, 1, 1], mid])
    j = np.concatenate([np.arange(235, 470), np.arange(235), np.arange(470, 478)])
    T = C.copy()
    points = np.arange(468)
    shapes = rng.normal(0, 1e-3, (3, 478, 3))
    basis = np.concatenate([shapes, lc.mirror_landmarks(shapes, j)])  # a mirror-closed shape space
    Y = np.einsum("nr,rkd->nkd", rng.standard_normal((26, 6)), basis)
    X = 1.6 * Y + rng.normal(0, 1e-4, Y.shape)  # the detector exaggerates, with a little noise
    P, G = T + X, T + Y
    pairs = [lc.deviations(p, g, T[points], points) for p, g in zip(P, G, strict=True)]
    Xd, Yd = np.stack([a for a, _ in pairs]), np.stack([b for _, b in pairs])
    mpairs = [lc.deviations(p, g, T[points], points) for p, g in zip(lc.mirror_landmarks(P, j),
                                                                    lc.mirror_landmarks(G, j), strict=True)]
    Xm, Ym = np.stack([a for a, _ in mpairs]), np.stack([b for _, b in mpairs])
    train, test = np.arange(4), np.arange(6, 26)  # four scans: fewer than the space's six dimensions
    alone = lc.fit_correction(Xd[train], Yd[train], points, T[points], ridge=1e-8)
    both = lc.fit_correction(np.concatenate([Xd[train], Xm[train]]), np.concatenate([Yd[train], Ym[train]]),
                             points, T[points], ridge=1e-8)

    def err(m):
        return np.mean([np.linalg.norm(m.predict(Xd[i]) - Yd[i], axis=1).mean() for i in test])

    assert err(both) < 0.5 * err(alone), (err(both), err(alone))
    cv = lc.cross_validate(Xd, Yd, points, T[points], [1e-8], mirrored=(Xm, Ym))
    assert cv[1e-8] < 0.3 * cv["as detected"]
    with pytest.raises(InputError, match="478, 3"):
        lc.fit_training_scans(None, P[:, :468], G[:, :468])


def test_a_model_gives_back_the_training_scans_it_was_fitted_on(template, tmp_path):
    """training_scans recovers the detected and true deviations from A and B, and the landmarks that
    were missing, also after the float32 round trip of the model file; of a mirrored model,
    original_scans gives the scans without their mirror images, and the command line refits from them."""
    rng = np.random.default_rng(5)
    T, X, Y = _toy(rng, 30, K=478)
    points = np.arange(468)
    T, X, Y = T[points], X[:, points], Y[:, points]
    X[3, 7] = Y[3, 7] = np.nan  # a landmark not found on two scans
    X[11, 200] = Y[11, 200] = np.nan
    m = lc.fit_correction(X, Y, points, T, ridge=1e-4)
    saved = lc.load_correction(template, lc.save_correction(tmp_path / "m.npz", template, m))
    for model in (m, saved):
        P, G = lc.training_scans(model)
        assert P.shape == G.shape == (30, 478, 3) and np.isnan(P[:, 468:]).all()
        assert np.array_equal(np.isnan(P[:, points]), np.isnan(X)) and np.array_equal(np.isnan(G[:, points]), np.isnan(Y))
        assert np.nanmax(np.abs(P[:, points] - T - X)) < 1e-8 and np.nanmax(np.abs(G[:, points] - T - Y)) < 1e-7
    from sphear_core.cli import main

    assert all(np.array_equal(a, b, equal_nan=True) for a, b in zip(lc.original_scans(m), lc.training_scans(m),
                                                                      strict=True))
    flipped = X * [-1.0, 1.0, 1.0]  # stand-ins for the mirror images, after the scans as fit_training_scans puts them
    both = lc.fit_correction(np.concatenate([X, flipped]), np.concatenate([Y, Y * [-1.0, 1.0, 1.0]]), points, T,
                             ridge=1e-4, info={"mirrored": True, "scans": 30})
    P, G = lc.original_scans(both)
    assert P.shape == (30, 478, 3) and np.nanmax(np.abs(P[:, points] - T - X)) < 1e-8
    with pytest.raises(InputError, match="holds 29 scans and their mirror images, but it has 60 rows"):
        lc.original_scans(replace(both, info={**both.info, "scans": 29}))
    mirrored = lc.save_correction(tmp_path / "mirrored.npz", template, both)
    assert main(["landmark-correction", "--from-model", str(mirrored), "--no-mirror", "--out", str(tmp_path / "r.npz")]) == 0
    refit = lc.load_correction(template, tmp_path / "r.npz")
    assert refit.info["scans"] == 30 and not refit.info["mirrored"] and refit.info["refitted_from"] == "mirrored.npz"
    assert refit.spread is not None and refit.spread.shape == refit.points.shape
    for both in ([], ["--work", str(tmp_path / "w"), "--from-model", str(mirrored)]):  # one source, not none or two
        with pytest.raises(SystemExit) as e:
            main(["landmark-correction", *both, "--out", str(tmp_path / "x.npz")])
        assert e.value.code == 2
    assert not (tmp_path / "x.npz").exists() and not (tmp_path / "w").exists()


def test_deviations_take_out_the_scans_pose_and_scale():
    rng = np.random.default_rng(1)
    T, X, Y = _toy(rng, 1, K=478)
    R, s, t = _rotation(rng), 7.0, rng.normal(0, 1, 3)
    P = s * (T + X[0]) @ R.T + t  # the scan in mm, turned and moved
    G = s * (T + Y[0]) @ R.T + t
    points = np.arange(478)
    x, y = lc.deviations(P, G, T, points)
    x0, y0 = lc.deviations(T + X[0], T + Y[0], T, points)  # the same head in the template's frame
    assert np.abs(x - x0).max() < 1e-12 and np.abs(y - y0).max() < 1e-12
    assert np.abs(x0 - X[0]).max() < 2e-3  # up to what the similarity takes out of the deviation itself
    P[5] = np.nan
    x, y = lc.deviations(P, G, T, points)
    assert np.isnan(x[5]).all() and np.isnan(y[5]).all() and np.isfinite(x[6]).all()


def _sphere():
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=4, radius=0.1)
    return np.asarray(m.vertices), np.asarray(m.faces)


def test_apply_moves_landmarks_in_the_scans_frame_snaps_them_and_keeps_far_moves_as_detected():
    rng = np.random.default_rng(2)
    V, F = _sphere()
    points = np.arange(100)
    d = rng.normal(size=(100, 3))
    T = 0.1 * d / np.linalg.norm(d, axis=1, keepdims=True)  # the template's points, on the sphere
    tangent = np.cross(T, [0.0, 0.0, 1.0])
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    shift = np.zeros((100, 3))
    shift[:10] = 0.004 * tangent[:10]  # the model moves 10 points 4 mm along the surface, and one 20 mm
    shift[10] = 0.02 * tangent[10]
    model = lc.LandmarkCorrection(points, T, np.zeros(300), shift.ravel(), np.zeros((2, 300)), np.zeros((2, 300)), {})
    R, s, t = _rotation(rng), 1.3, np.array([0.2, -0.1, 0.05])
    P = np.full((478, 3), np.nan)
    P[:100] = s * T @ R.T + t  # the scan's landmarks: the template's points, turned and scaled
    Vs = s * V @ R.T + t
    out, info = model.apply(P, Vs, F)
    assert info["applied"] and info["kept_as_detected"] == 1
    assert np.isnan(out[100:]).all()  # missing landmarks stay missing
    assert np.allclose(out[10], P[10])  # the 20 mm move is not trusted
    r = np.linalg.norm(out[:100] - t, axis=1)
    assert np.allclose(r, s * 0.1, atol=s * 2e-4)  # on the scan's surface
    moved = np.linalg.norm(out[:10] - P[:10], axis=1)
    assert np.allclose(moved, s * 0.004, rtol=0.05)  # 4 mm in the template's scale
    assert np.allclose(out[11:100], P[11:100], atol=s * 2e-4)
    few = P.copy()
    few[:20] = np.nan
    same, info = model.apply(few, Vs, F)
    assert not info["applied"] and "80 of the model's 100" in info["why"]
    assert np.array_equal(same, few, equal_nan=True)
    with pytest.raises(InputError, match="478, 3"):
        model.apply(P[:468], Vs, F)


def test_the_committed_model_loads_without_pickle_and_refuses_a_bad_or_foreign_file(template, tmp_path):
    m = lc.load_correction(template)
    assert m is not None and len(m.points) > 400 and m.A.shape == (m.info["n_train"], 3 * len(m.points))
    assert m.info["first_index"] == lc.TRAIN_FIRST_INDEX and m.info["ridge"] in lc.RIDGES
    cv = m.info["cross_validation_mm"]
    assert cv[str(m.info["ridge"])] < cv["as detected"]
    # each point's held-out error (stop 36): 1-4.5 mm, their RMS above the mean error cross-validation reports
    assert m.spread.shape == m.points.shape and 0.8e-3 < m.spread.min() and m.spread.max() < 6e-3
    assert np.sqrt(np.mean(m.spread ** 2)) * 1e3 > cv[str(m.info["ridge"])]
    w = m.point_weights()
    assert np.isclose(np.median(w[m.points]), 1.0, atol=1e-3) and w.min() == lc.POINT_WEIGHT_RANGE[0] and w.max() > 2
    p = lc.save_correction(tmp_path / "c.npz", template, m)
    again = lc.load_correction(template, p)
    assert np.allclose(again.predict(np.zeros_like(m.T)), m.predict(np.zeros_like(m.T)), atol=1e-9)

    class Other:
        hash = "0" * 64

    with pytest.raises(TemplateMismatchError):
        lc.load_correction(Other(), p)
    assert lc.load_correction(Other()) is None  # the committed file is for the default template: not used
    from sphear_core.io.modelfile import save_model_file

    bad = save_model_file(tmp_path / "bad.npz", {"points": m.points, "T": m.T, "x_mean": m.x_mean, "y_mean": m.y_mean,
                                                  "A": m.A[:, :-3], "B": m.B}, component=lc.COMPONENT,
                          template_hash=template.hash)
    with pytest.raises(ModelFileError, match="do not fit together"):
        lc.load_correction(template, bad)
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ModelFileError):
        lc.load_correction(template, tmp_path / "junk.npz")


def _benchmark():
    """benchmarks/registration.py as a module (its seeds, targets and ground truth)."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("bench", Path(__file__).parents[1] / "benchmarks" / "registration.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    return bench


def test_training_heads_are_never_benchmark_targets():
    bench = _benchmark()
    benchmark = {bench._seed(i, v, e) for v in bench.VARIANTS for e in (False, True) for i in range(lc.TRAIN_FIRST_INDEX)}
    training = {lc.training_seed(v, e, i) for v in lc.TRAIN_VARIANTS for e in (False, True) for i in range(50)}
    assert len(training) == 300 and not training & benchmark
    assert lc.training_seed("noise", True, 3) == bench._seed(lc.TRAIN_FIRST_INDEX + 3, "noise", True)


@pytest.mark.mediapipe
def test_the_committed_correction_lowers_the_landmark_error_of_held_out_heads(template, ict):
    """Two benchmark targets (never training heads): the corrected landmarks are closer to the
    ground truth of the template's FaceMesh points than the detected ones."""
    from sphear_core.landmarks.template_facemesh import template_facemesh_landmarks
    from sphear_core.registration.pipeline import scan_landmarks_auto

    bench = _benchmark()

    lm = template_facemesh_landmarks(template).reliable(template)
    model = lc.load_correction(template)
    raw, fixed = [], []
    for idx, variant, expression in ((0, "clean", False), (1, "noise", True)):
        tgt = bench._target(template, ict, idx, variant, expression, "t")
        P, info = scan_landmarks_auto(tgt.vertices, tgt.faces, seed=bench._seed(idx, variant, expression),
                                      correction=None)
        assert info["correction"] == {"applied": False, "why": "not asked for"}
        Pc, rep = model.apply(P, tgt.vertices, tgt.faces)
        assert rep["applied"] and rep["points"] > 400
        G = bench.gt_landmarks(template, tgt, lm.face, lm.bary)
        ok = lm.valid[:468] & np.isfinite(P[:468]).all(1)
        raw.append(np.linalg.norm(P[:468] - G[:468], axis=1)[ok].mean())
        fixed.append(np.linalg.norm(Pc[:468] - G[:468], axis=1)[ok].mean())
    assert np.mean(fixed) < 0.95 * np.mean(raw), (raw, fixed)


def test_register_corrects_auto_landmarks_by_default_and_says_so(template, monkeypatch):
    """FaceMesh replaced by fixed points (the template's FaceMesh points, 2 mm of noise): register()
    corrects them with the committed model and records it; landmark_correction=False and the
    defined template side leave them as detected, and say why."""
    import sphear_core.registration.pipeline as pl
    from sphear_core.landmarks.template_facemesh import reliable_points, template_facemesh_landmarks
    from sphear_core.registration.prior import template_surface

    T = reliable_points(template)
    noisy = T + np.random.default_rng(0).normal(0.0, 2e-3, T.shape)
    monkeypatch.setattr(pl, "_scan_landmarks", lambda V, F, *options: (noisy.copy(), {}))
    V, F, _, _ = template_surface(template)
    kw = dict(template=template, steps=2, prior=None, project="none", refine_iterations=0)
    m = pl.register(V, F, **kw).metrics["landmarks"]["correction"]
    assert m["applied"] and m["points"] > 400 and 0 < m["shift_mm_mean"] < 8
    m = pl.register(V, F, landmark_correction=False, **kw).metrics["landmarks"]["correction"]
    assert m == {"applied": False, "why": "not asked for"}
    m = pl.register(V, F, template_landmarks="defined", **kw).metrics["landmarks"]["correction"]
    assert not m["applied"] and m["why"] == "the template side is the defined points"
    # the ICP weighs each corrected landmark's pair by the model's held-out error there (stop 36), unless told not to
    seen = {}
    monkeypatch.setattr(pl, "refine_nricp", lambda tpl, ids, R, *a, **k: seen.update(k) or R)
    fm = template_facemesh_landmarks(template).reliable(template)
    model = lc.load_correction(template)
    kw.update(refine_iterations=1)
    for reliability, expect in ((True, pl.POINT_WEIGHTS_SOURCE), (False, None)):
        r = pl.register(V, F, refine_landmark_reliability=reliability, **kw)
        assert r.metrics["refine_landmarks"]["point_weights"] == expect
        pw = model.point_weights() if reliability else None
        assert np.allclose(seen["landmarks"][3], pl.refine_landmark_pairs(template, r.scan_landmarks, fm,
                                                                          point_weights=pw)[3])
    plain = pl.refine_landmark_pairs(template, r.scan_landmarks, fm)[3]
    weighed = pl.refine_landmark_pairs(template, r.scan_landmarks, fm, point_weights=model.point_weights())[3]
    assert not np.allclose(plain, weighed)
    assert pl.icp_point_weights(model, {"correction": {"applied": False}}) is None
    assert pl.icp_point_weights(None, {"correction": {"applied": True}}) is None
    from sphear_core.cli import build_parser

    assert not build_parser().parse_args(["register", "--scan", "s", "--out", "o"]).no_landmark_correction


def test_benchmark_refuses_a_cache_whose_icp_had_other_landmark_groups(tmp_path):
    """The benchmark's --refine-landmark-groups / --refine-landmark-robust reach the ICP's landmark
    pairs (robust scales given in mm, kept in m), are recorded with each SR + ICP refine result, as is
    whether the corrected landmarks' pairs were weighed by the model's held-out error
    (--no-refine-landmark-reliability), and a cached target made with other ones is refused instead of
    mixed into the table."""
    import argparse
    import json

    bench = _benchmark()
    args = argparse.Namespace(drop_landmarks=[], methods=["sr", "sr_refine"], collect_only=True,
                              refine_landmark_groups=None, refine_landmark_robust=None, refine_prior="deformation",
                              landmarks="auto", no_landmark_correction=False, no_refine_landmark_reliability=False)
    made = bench._icp_groups(args)
    assert made == {"groups": dict(bench.REFINE_LANDMARK_GROUPS), "robust_m": dict(bench.REFINE_LANDMARK_ROBUST),
                    "point_weights": bench.POINT_WEIGHTS_SOURCE}
    cached = {"landmarks": {}, "methods": {"sr_refine": {"refine_landmarks": {"pairs": 69, "weight": 10.0, **made}}}}
    (tmp_path / "clean_neutral_00.json").write_text(json.dumps(cached))
    assert bench.run_target(None, None, 0, "clean", False, args, tmp_path) == cached  # the same groups: kept
    args.refine_landmark_groups = [("lips", 1.0), ("nose", 0.5)]
    args.refine_landmark_robust = [("nose", 2.0)]
    assert bench._icp_groups(args) == {"groups": {"lips": 1.0, "nose": 0.5}, "robust_m": {"nose": 2e-3},
                                       "point_weights": bench.POINT_WEIGHTS_SOURCE}
    with pytest.raises(SystemExit, match="ICP landmark groups"):
        bench.run_target(None, None, 0, "clean", False, args, tmp_path)
    args.refine_landmark_groups, args.refine_landmark_robust = None, []  # the default groups, none down-weighted
    assert bench.REFINE_LANDMARK_ROBUST and bench._icp_groups(args)["robust_m"] == {}
    with pytest.raises(SystemExit, match="ICP landmark groups"):
        bench.run_target(None, None, 0, "clean", False, args, tmp_path)
    args.methods = ["sr", "nricp"]  # a table without SR + ICP refine mixes nothing
    assert bench.run_target(None, None, 0, "clean", False, args, tmp_path) == cached
    # made before stop 36, without point weights: refused at today's default, kept when asked for without them
    args.methods, args.refine_landmark_robust = ["sr", "sr_refine"], None
    old = {"landmarks": {}, "methods": {"sr_refine": {"refine_landmarks": {
        "pairs": 69, "weight": 10.0, "groups": made["groups"], "robust_m": made["robust_m"]}}}}
    (tmp_path / "clean_neutral_00.json").write_text(json.dumps(old))
    with pytest.raises(SystemExit, match="point weights None, not .* held-out error.*--no-refine-landmark-reliability"):
        bench.run_target(None, None, 0, "clean", False, args, tmp_path)
    args.no_refine_landmark_reliability = True
    assert bench._icp_groups(args)["point_weights"] is None
    assert bench.run_target(None, None, 0, "clean", False, args, tmp_path) == old
    args.no_refine_landmark_reliability, args.no_landmark_correction = False, True  # nothing corrected, no weights
    assert bench._icp_groups(args)["point_weights"] is None


def test_benchmark_records_per_target_whether_the_icp_pairs_were_weighed(template):
    """What the command line asks for (point_weights) is the same on every target; whether a target's pairs were
    weighed is recorded beside it (point_weights_used): not where the correction did not apply to its landmarks
    (fewer than 90 % found), nor with --no-refine-landmark-reliability; the weights are the model's."""
    import argparse

    bench = _benchmark()
    args = argparse.Namespace(refine_landmark_groups=None, refine_landmark_robust=None, landmarks="auto",
                              no_landmark_correction=False, no_refine_landmark_reliability=False)
    applied, skipped = {"correction": {"applied": True}}, {"correction": {"applied": False, "why": "too few"}}
    rec = bench._icp_record(template, args, applied)
    assert rec["point_weights"] == bench.POINT_WEIGHTS_SOURCE and rec["point_weights_used"] is True
    assert np.array_equal(bench._point_weights(template, args, applied), bench._correction(template).point_weights())
    rec = bench._icp_record(template, args, skipped)
    assert rec["point_weights"] == bench.POINT_WEIGHTS_SOURCE and rec["point_weights_used"] is False
    assert bench._point_weights(template, args, skipped) is None
    args.no_refine_landmark_reliability = True
    rec = bench._icp_record(template, args, applied)
    assert rec["point_weights"] is None and rec["point_weights_used"] is False


def test_benchmark_records_the_icp_prior_and_refuses_a_cache_made_with_another(tmp_path, monkeypatch):
    """The ICP's smoothness prior (--refine-prior) reaches the ICP and is recorded with each SR + ICP
    refine result; a cached one made with another prior is refused instead of mixed into the table,
    and one from before the prior was recorded counts as the deformation prior (stops 24-30's default)."""
    import argparse
    import json
    from types import SimpleNamespace

    from sphear_core.registration import pipeline

    bench = _benchmark()
    seen = {}
    monkeypatch.setattr(bench, "refine_sr", lambda template, R, tgt, **kw: seen.update(kw) or R)
    monkeypatch.setattr(pipeline, "project_registration", lambda T, R, V, F: (R, SimpleNamespace(to_dict=dict)))
    monkeypatch.setattr(bench, "evaluate", lambda *a: {})
    sr = {"landmark_mean": 1.0, "landmark_median": 1.0, "landmark_per_point_mm": [], "seconds": 1.0}
    tgt = SimpleNamespace(vertices=None, faces=None)
    R = np.arange(12.0).reshape(4, 3)
    m = bench._derived("sr_refine", None, R, tgt, sr, None, 10.0, None, "rigid", save=tmp_path / "r.npy")
    assert seen["prior"] == "rigid" and m["refine_prior"] == "rigid"
    assert np.array_equal(np.load(tmp_path / "r.npy"), R)  # its vertices saved, as every method's are

    args = argparse.Namespace(drop_landmarks=[], methods=["sr", "sr_refine"], collect_only=True,
                              refine_landmark_groups=None, refine_landmark_robust=None, refine_prior="rigid",
                              landmarks="auto", no_landmark_correction=False, no_refine_landmark_reliability=False)
    made = {"pairs": 69, "weight": 10.0, **bench._icp_groups(args)}
    cached = {"landmarks": {}, "methods": {"sr_refine": {"refine_landmarks": made, "refine_prior": "rigid"}}}
    (tmp_path / "clean_neutral_00.json").write_text(json.dumps(cached))
    assert bench.run_target(None, None, 0, "clean", False, args, tmp_path) == cached
    args.refine_prior = "deformation"
    with pytest.raises(SystemExit, match="made with the ICP prior rigid, not deformation; pass --refine-prior rigid"):
        bench.run_target(None, None, 0, "clean", False, args, tmp_path)
    del cached["methods"]["sr_refine"]["refine_prior"]  # recorded before stop 31
    (tmp_path / "clean_neutral_00.json").write_text(json.dumps(cached))
    assert bench.run_target(None, None, 0, "clean", False, args, tmp_path) == cached
    args.refine_prior = "rigid"
    with pytest.raises(SystemExit, match="made with the ICP prior deformation, not rigid"):
        bench.run_target(None, None, 0, "clean", False, args, tmp_path)


def test_benchmark_oracle_icp_starts_from_the_truth_and_is_asked_for_by_name(tmp_path):
    """gt_refine, register()'s ICP started from the ground truth (how far its own minimum lies from the
    truth, whatever the start), starts from each template vertex's ground truth where there is one and from the
    SR result elsewhere; it is not among the default methods, and its cached landmark groups are
    checked as SR + ICP refine's are."""
    import argparse
    import json
    from types import SimpleNamespace

    bench = _benchmark()
    rng = np.random.default_rng(0)
    R_sr = rng.normal(size=(12, 3))
    gt = rng.normal(size=(10, 3))
    valid = np.ones(10, bool)
    valid[[2, 5]] = False
    gt[5] = np.nan
    tgt = SimpleNamespace(gt_vertices=gt, gt_valid=valid)
    before = R_sr.copy()
    start = bench.icp_start("gt_refine", R_sr, tgt)
    assert np.array_equal(start[valid.nonzero()[0]], gt[valid])
    assert np.array_equal(start[[2, 5, 10, 11]], R_sr[[2, 5, 10, 11]])  # no ground truth: the SR result
    assert np.array_equal(bench.icp_start("sr_refine", R_sr, tgt), R_sr)
    assert np.array_equal(R_sr, before)  # the SR result itself is left as it was
    assert "gt_refine" in bench.DERIVED and "gt_refine" in bench.ICP_METHODS
    assert "gt_refine" not in bench.DEFAULT_METHODS and "sr_refine" in bench.DEFAULT_METHODS

    args = argparse.Namespace(drop_landmarks=[], methods=["sr", "gt_refine"], collect_only=True,
                              refine_landmark_groups=[("lips", 1.0)], refine_landmark_robust=None,
                              refine_prior="deformation", landmarks="auto", no_landmark_correction=False,
                              no_refine_landmark_reliability=False)
    cached = {"landmarks": {}, "methods": {"gt_refine": {"refine_landmarks": {
        "pairs": 40, "weight": 10.0, "groups": {"lips": 1.0, "nose": 1.0}, "robust_m": {}}}}}
    (tmp_path / "clean_neutral_00.json").write_text(json.dumps(cached))
    with pytest.raises(SystemExit, match="ICP from the truth was made with the ICP landmark groups"):
        bench.run_target(None, None, 0, "clean", False, args, tmp_path)


def test_benchmark_table_reports_the_steps_its_targets_were_registered_with():
    """The table and JSON give the SR steps each cached target recorded, not the command line's (a
    --collect-only run without --steps used to print its default)."""
    bench = _benchmark()
    done = [{"methods": {"sr": {"steps": 2000}}}, {"methods": {"sr": {"steps": 2000}, "nricp": {}}}]
    assert bench.steps_run(done) == "2000"
    assert bench.steps_run(done + [{"methods": {"sr": {"steps": 10000}}}]) == "2000, 10000"
    assert bench.steps_run(done + [{"methods": {"sr": {}}}]) == "2000 (1 of 3 targets do not say)"
    assert bench.steps_run([{"methods": {"sr": {}}}, {"methods": {"nricp": {}}}]) == "not recorded"


def test_benchmark_counts_the_folds_a_registration_leaves_without_ground_truth(template):
    """The benchmark's folded_skin_faces: none on the template itself, scaled, moved and turned half round
    as a scan may have it (the count is taken in the frame of a similarity onto the template); a vertex
    carried over its neighbour folds some of its own faces and no others; evaluate() records the count
    with every method's metrics."""
    from types import SimpleNamespace

    from scipy.spatial.transform import Rotation

    bench = _benchmark()
    n = template.n_skin_vertices
    rest = template.vertices[:n].astype(np.float64)
    turn = Rotation.from_euler("xyz", [20, 150, 10], degrees=True).as_matrix()
    posed = 0.9 * rest @ turn.T + np.array([0.1, -0.2, 0.3])
    assert not bench.folded_skin_faces(template, posed).any()
    F = template.faces[template.skin_faces]
    nose = int(np.argmin(np.linalg.norm(rest - template.landmark_points(template.vertices, "478")[1], axis=1)))
    ring = F[(F == nose).any(1)]
    other = int(ring[ring != nose][0])
    bad = posed.copy()
    bad[nose] = 2 * posed[other] - posed[nose]  # the nose-tip vertex carried over a neighbour
    folded = bench.folded_skin_faces(template, bad)
    assert 1 <= folded.sum() <= len(ring), folded.sum()
    assert np.isin(np.nonzero(folded)[0], np.nonzero((F == nose).any(1))[0]).all()  # only faces at that vertex
    scan = SimpleNamespace(vertices=posed, faces=F, gt_vertices=posed, gt_valid=np.ones(n, bool), other_gt={})
    m = bench.evaluate(template, bad, scan, None, None)
    assert m["folded_faces"] == m["folded_faces_face"] == folded.sum()  # the nose is in the scored face region
    assert bench.evaluate(template, posed, scan, None, None)["folded_faces"] == 0


def test_benchmark_derives_the_icp_from_a_cached_sr_result_when_it_completes_another_method(template, tmp_path,
                                                                                            monkeypatch):
    """A cached target whose SR result is kept but whose NR-ICP and SR + ICP refine are both missing (e.g.
    removed to rerun them) gets NR-ICP computed and SR + ICP refine derived from the saved SR vertices; until
    stop 32 the derived method was left out and the target written as finished without it."""
    import argparse
    import json
    from types import SimpleNamespace

    bench = _benchmark()
    n = template.n_skin_vertices
    P = np.zeros((478, 3))
    monkeypatch.setattr(bench, "_target", lambda *a: SimpleNamespace(vertices=np.zeros((3, 3)), faces=np.zeros((1, 3), int), info={}))
    monkeypatch.setattr(bench, "_scan_landmarks", lambda *a: (P, {}, np.zeros(478, int), np.zeros((478, 3))))
    monkeypatch.setattr(bench, "gt_landmarks", lambda *a: P)
    monkeypatch.setattr(bench, "_icp_landmarks", lambda *a: None)
    monkeypatch.setattr(bench.baselines, "nricp", lambda kind, V, *a: V + 1.0)
    monkeypatch.setattr(bench, "evaluate", lambda template, R, *a: {"corr_face_mean": float(R.mean()), "s2t_mean": 0.0})
    derived = {}

    def fake_derived(method, template, R, tgt, sr, *a, **kw):
        derived[method] = R.copy()
        return {"corr_face_mean": 0.5}

    monkeypatch.setattr(bench, "_derived", fake_derived)
    R_sr = np.random.default_rng(0).normal(size=(n, 3))
    np.save(tmp_path / "clean_neutral_00_sr.npy", R_sr.astype(np.float32))
    cached = {"name": "clean_neutral_00", "landmarks": {"correction": {"applied": True, "why": "applied"}},
              "methods": {"sr": {"corr_face_mean": 2.0}}}
    (tmp_path / "clean_neutral_00.json").write_text(json.dumps(cached))
    args = argparse.Namespace(drop_landmarks=[], methods=["sr", "nricp", "sr_refine"], collect_only=False,
                              refine_landmark_groups=None, refine_landmark_robust=None, refine_prior="rigid",
                              landmarks="auto", no_landmark_correction=False, template_landmarks="facemesh",
                              refine_landmark_weight=10.0, no_refine_landmark_reliability=False)
    r = bench.run_target(template, None, 0, "clean", False, args, tmp_path)
    assert set(r["methods"]) == {"sr", "nricp", "sr_refine"}, r["methods"].keys()
    assert np.allclose(derived["sr_refine"], R_sr.astype(np.float32))  # from the saved SR vertices
    assert r["methods"]["sr"] == {"corr_face_mean": 2.0}  # the cached SR result kept, not rerun
    assert json.loads((tmp_path / "clean_neutral_00.json").read_text())["methods"].keys() == r["methods"].keys()


def test_benchmark_scores_makehuman_against_each_methods_own_map(template, shared_data, tmp_path):
    """own_map_scores: each method's result on hm08's base mesh is its own map, carried onto a MakeHuman target
    by the target's modifiers. A method that places the template on both as the committed map does scores 0, and
    so does one that consistently places it elsewhere, which the committed map's ground truth counts as error; a
    target result moved off its own map by 2 mm scores 2 mm; an inconsistent one scores what it slid. ICT targets
    and methods without saved vertices are left out. The base target is hm08's own head, cut and closed, with
    the committed map as its ground truth on the scan."""
    from sphear_core.geometry.cli import DEFAULT_MH_MAP
    from sphear_core.geometry.data import SourceMap
    from sphear_core.geometry.makehuman import MakeHumanBlender
    from sphear_core.ops.proximity import ExactSurfaceProjector
    from sphear_core.registration.source_maps import map_points
    from sphear_core.registration.synthetic import mh_head
    from sphear_core.template.sources import load_makehuman

    bench = _benchmark()
    mh = load_makehuman(shared_data)
    blender = MakeHumanBlender(mh)
    m = SourceMap.load(DEFAULT_MH_MAP, template.hash)
    bench._MH[template.hash] = (mh, blender, m, None)  # the older NR-ICP map is not needed here
    n = template.n_skin_vertices
    rolled = SourceMap(m.triangle, m.bary[:, [1, 2, 0]], "rolled")  # another place on each of the map's triangles
    V0 = mh.vertices.astype(np.float64)
    name = "mh_clean_expr_03"
    V = mh_head(blender, np.random.default_rng(bench._seed(3, "mh_clean", True)), True)[0].astype(np.float64)

    def on(mp, X):
        return map_points(mp.triangle, mp.bary, X, mh.triangles)[:n]

    def put(method, base, target):
        np.save(tmp_path / f"{bench.MH_BASE}_neutral_00_{method}.npy", np.nan_to_num(base).astype(np.float32))
        np.save(tmp_path / f"{name}_{method}.npy", np.nan_to_num(target).astype(np.float32))

    put("sr", on(m, V0), on(m, V))
    put("nricp", on(rolled, V0), on(rolled, V))
    put("dt", on(m, V0), on(m, V) + np.array([0.0, 2e-3, 0.0]))
    put("procrustes", on(m, V0), on(rolled, V))
    results = [{"name": name, "variant": "mh_clean", "expression": True},
               {"name": "clean_neutral_00", "variant": "clean", "expression": False}]
    scores, per_vertex = bench.own_map_scores(template, results, tmp_path,
                                              ["sr", "nricp", "dt", "procrustes", "sr_refine"])
    assert set(scores) == {"mh_clean"} and set(scores["mh_clean"]) == {"sr", "nricp", "dt", "procrustes"}
    assert set(per_vertex) == {"sr", "nricp", "dt", "procrustes"}
    assert np.allclose(per_vertex["dt"][m.mapped[:n]], 2.0, atol=0.01) and np.isnan(per_vertex["dt"][~m.mapped[:n]]).all()
    s = {k: v[name] for k, v in scores["mh_clean"].items()}
    assert s["sr"] < 0.01 and s["nricp"] < 0.01, s
    assert abs(s["dt"] - 2.0) < 0.01, s
    face = m.mapped[:n] & np.isin(template.vertex_part[:n], [template.part_id(p) for p in bench.FACE_PARTS])
    slid = np.linalg.norm(on(rolled, V) - on(m, V), axis=1)[face].mean() * 1e3
    assert slid > 0.3 and abs(s["procrustes"] - slid) < 0.01, (s, slid)

    base = bench.mh_base_target(template)
    assert base.name == f"{bench.MH_BASE}_neutral_00" and np.array_equal(base.gt_valid, m.mapped)
    d = ExactSurfaceProjector(base.vertices, base.faces).project(base.gt_vertices[base.gt_valid])[3]
    assert np.median(d) < 2e-4, np.median(d)
    assert bench._target(template, None, 0, bench.MH_BASE, False, base.name).vertices.shape == base.vertices.shape


def test_benchmark_heatmap_colour_bar_carries_its_scale():
    """The heat-map's colour bar is labelled: 0 at its left end, half the red end mid-way, the red end at its right."""
    from sphear_core.render import draw_text

    bench = _benchmark()
    row = bench.label_bar(np.full((20, 600, 3), 255, np.uint8), 4.0)
    ink = (row < 128).all(axis=2).any(axis=0)
    assert ink[:20].any() and ink[290:310].any() and ink[-80:].any() and not ink[100:250].any()
    mid = np.flatnonzero(ink[250:350]) + 250
    two = draw_text(np.full((20, 600, 3), 255, np.uint8), "2", int(mid.min()), 2, scale=3)
    assert np.array_equal(row[:, 250:350], two[:, 250:350])  # "2" (mm) mid-way for a red end of 4 mm

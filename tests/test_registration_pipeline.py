"""End-to-end registration: scan checks, baselines, landmark refinement, resumable folders."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sphear_core.errors import InputError, MeshError, ShapeError
from sphear_core.registration.pipeline import prepare_scan

pytestmark = pytest.mark.torch


def _ico(n=3, r=0.1):
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=n, radius=r)
    return np.asarray(m.vertices), np.asarray(m.faces)


def test_scan_units_are_detected_and_reported():
    V, F = _ico(r=0.1)
    for factor, unit in ((1000.0, "mm"), (100.0, "cm"), (10.0, "dm"), (1.0, "m")):
        V2, F2, rep = prepare_scan(V * factor, F)
        assert rep.unit_guess == unit and np.allclose(V2, V, atol=1e-9)
        assert (unit == "m") == (not rep.notes)
    with pytest.raises(MeshError, match="does not look like a head"):
        prepare_scan(V * 1e6, F)
    # inches are never guessed (a head's size in inches reads as cm); given, they are taken
    _, _, guessed = prepare_scan(V / 0.0254, F)
    assert guessed.unit_guess == "cm"
    V3, _, rep = prepare_scan(V / 0.0254, F, units="in")
    assert rep.unit_guess == "in" and np.allclose(V3, V, atol=1e-9) and "units given as in" in rep.notes[0]
    V4, _, rep = prepare_scan(V * 1e6, F, units="mm")  # given units are not questioned
    assert np.allclose(V4, V * 1e3) and rep.unit_scale == 0.001
    with pytest.raises(InputError, match="units must be"):
        prepare_scan(V, F, units="ft")


def test_a_face_of_an_implausible_size_is_reported_as_a_unit_error(template, caplog):
    """The landmark similarity gives the face's size against the template's: a scan in inches read
    as centimetres has a face 0.39 times the template's, and register says so before training."""
    import logging

    from sphear_core.registration.pipeline import register

    V = template.vertices[: template.n_skin_vertices].astype(np.float64)
    F = template.faces[template.skin_faces]
    P = template.landmark_points(template.vertices, "478").astype(np.float64)

    class Stop(Exception):
        pass

    def stop_at_training(stage):
        if stage == "training":
            raise Stop

    for units, flagged in (("auto", True), ("in", False)):
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="sphear_core.registration.pipeline"), pytest.raises(Stop):
            register(V / 0.0254, F, template=template, landmarks=P / 0.0254, steps=1, units=units,
                     stage_callback=stop_at_training)
        said = [r.getMessage() for r in caplog.records if "times the template's" in r.getMessage()]
        assert bool(said) == flagged, said
        if flagged:
            assert "the face is 0.39 times the template's" in said[0] and "read as cm" in said[0]
    with pytest.raises(InputError, match="units must be"):
        register(V, F, template=template, landmarks=P, steps=1, units="furlong")


def test_bad_scans_get_named_errors():
    V, F = _ico()
    with pytest.raises(MeshError, match="no faces"):
        prepare_scan(V, np.zeros((0, 3), int), name="empty.ply")
    Vn = V.copy()
    Vn[5] = np.nan
    with pytest.raises(MeshError, match="bad.obj: 1 vertices used by faces are NaN"):
        prepare_scan(Vn, F, name="bad.obj")
    with pytest.raises(MeshError, match="outside"):
        prepare_scan(V, F + len(V))


def test_several_components_keep_the_largest_and_say_so():
    V, F = _ico(r=0.1)
    v2, f2 = _ico(n=1, r=0.01)
    Vall = np.vstack([V, v2 + 0.3])
    Fall = np.vstack([F, f2 + len(V)])
    V3, F3, rep = prepare_scan(Vall, Fall)
    assert rep.components == 2 and len(V3) == len(V) and len(F3) == len(F)
    assert "kept the largest" in rep.notes[0]


def test_seam_copies_are_welded_before_the_components_are_counted():
    """A glTF (or any exporter splitting vertices along UV seams) writes each UV island with its
    own copies of the seam vertices: those islands are one surface, not components to drop."""
    V, F = _ico(r=0.1)
    left = V[:, 0] < 0
    island = left[F].all(1)  # faces wholly on the left: their vertices are copied
    copy = np.full(len(V), -1)
    ids = np.unique(F[island])
    copy[ids] = len(V) + np.arange(len(ids))
    V2 = np.vstack([V, V[ids]])
    F2 = F.copy()
    F2[island] = copy[F[island]]
    F2 = np.vstack([F2, [[0, 0, 1]]])  # and one degenerate face
    from sphear_core.registration.pipeline import _prepare_scan

    V3, F3, rep, used, kept = _prepare_scan(V2, F2, "split.glb")
    assert rep.components == 1 and len(V3) == len(V) and len(F3) == len(F)
    assert kept.tolist() == [True] * len(F) + [False]
    assert rep.boundary_edges == 0
    np.testing.assert_array_equal(V2[used], V3)  # used: an original vertex at each kept position
    assert any("merged" in n for n in rep.notes) and any("1 degenerate faces" in n for n in rep.notes)
    # without the copies nothing is merged or said
    _, _, rep = prepare_scan(V, F)
    assert not rep.notes


def test_non_manifold_is_recorded_not_fatal():
    V, F = _ico()
    V2 = np.vstack([V, [[0.0, 0.0, 0.2]]])
    F2 = np.vstack([F, [[F[0, 0], F[0, 1], len(V)]]])  # a third face on one edge
    _, _, rep = prepare_scan(V2, F2)
    assert rep.nonmanifold_edges >= 1 and any("non-manifold" in n for n in rep.notes)


def test_too_few_landmarks_is_refused(template):
    V = template.vertices[: template.n_skin_vertices].astype(np.float64)
    F = template.faces[template.skin_faces]
    P = template.landmark_points(template.vertices, "478").astype(np.float64)
    P[50:] = np.nan
    from sphear_core.registration.pipeline import register

    with pytest.raises(InputError, match="only 50 usable skin landmarks"):
        register(V, F, template=template, landmarks=P, steps=1)


def test_procrustes_recovers_a_similarity():
    from sphear_core.geometry import axis_angle_to_matrix
    from sphear_core.registration.baselines import landmark_procrustes

    rng = np.random.default_rng(0)
    A = rng.normal(size=(30, 3))
    R = axis_angle_to_matrix(np.array([0.2, -0.5, 0.3]))
    B = 1.7 * A @ R.T + [0.1, 0.2, -0.3]
    sim = landmark_procrustes(A, B)
    assert np.allclose(sim.apply(A), B, atol=1e-9) and np.allclose(sim.invert(B), A, atol=1e-9)
    B[:27] = np.nan  # 3 usable pairs left
    with pytest.raises(InputError, match="at least 4"):
        landmark_procrustes(A, B)


def test_nricp_improves_on_procrustes_for_an_ellipsoid():
    import trimesh

    from sphear_core.registration import baselines

    V, F = _ico(3, 0.1)
    scale = np.array([1.2, 0.9, 1.05])
    tgt = trimesh.creation.icosphere(subdivisions=4, radius=0.1)
    Vt, Ft = np.asarray(tgt.vertices) * scale, np.asarray(tgt.faces)
    lm = np.arange(0, len(V), 23)
    face = np.array([np.nonzero((F == v).any(1))[0][0] for v in lm])
    bary = (F[face] == lm[:, None]).astype(float)
    truth = V * scale
    P = truth[lm]
    e_p = np.linalg.norm(baselines.procrustes_only(V, F, face, bary, P) - truth, axis=1).mean()
    e_n = np.linalg.norm(baselines.nricp("amberg", V, F, Vt, Ft, face, bary, P) - truth, axis=1).mean()
    assert e_n < 0.5 * e_p, (e_n, e_p)


def test_refinement_puts_landmarks_on_the_surface_and_reduces_reprojection():
    import torch

    from sphear_core.landmarks.refine import refine_on_surface
    from sphear_core.registration import fit_single
    from sphear_core.render import look_at

    torch.set_num_threads(2)
    V, F = _ico(3, 0.1)
    emb = fit_single(V, F, steps=150, seed=0)
    rng = np.random.default_rng(1)
    front = np.nonzero(V[:, 2] > 0.06)[0]  # seen by all five cameras
    truth = V[rng.choice(front, 30, replace=False)]
    cams = [look_at(0.5 * np.array([np.sin(a), 0.1, np.cos(a)]), np.zeros(3), fov_deg=30, width=256, height=256)
            for a in np.radians([-40, -15, 0, 15, 40])]
    obs = np.stack([c.project(truth)[0] for c in cams]) + rng.normal(0, 0.3, (5, 30, 2))
    # a point on the sphere is seen by a camera when it faces it
    vis = np.stack([((c.center - truth) * truth).sum(1) > 0 for c in cams])
    start = truth + rng.normal(0, 0.004, truth.shape)  # a triangulation that sank / floated by ~4 mm
    rr = refine_on_surface(emb, start, obs, cams, vis, iterations=150, lr=0.01)
    assert rr.valid.all()
    r_start = np.abs(np.linalg.norm(start, axis=1) - 0.1).mean()
    r_ref = np.abs(np.linalg.norm(rr.points, axis=1) - 0.1).mean()
    assert r_ref < 0.5 * r_start
    assert np.median(rr.reproj_error_px) < np.median(rr.initial_reproj_error_px)
    assert np.linalg.norm(rr.points - truth, axis=1).mean() < np.linalg.norm(start - truth, axis=1).mean()
    # with the scan itself: the result lies exactly on it and no point's reprojection got worse
    # than at its closest-point start
    from sphear_core.ops.proximity import snap_to_surface

    rs = refine_on_surface(emb, start, obs, cams, vis, iterations=150, lr=0.01, surface=(V, F))
    assert np.allclose(snap_to_surface(rs.points, V, F)[3], 0.0, atol=1e-9)
    snapped = snap_to_surface(start, V, F)[0]
    e_snap = np.array([np.sqrt(np.mean([np.sum((c.project(snapped[i:i + 1])[0][0] - obs[k, i]) ** 2)
                                        for k, c in enumerate(cams) if vis[k, i]])) for i in range(30)])
    assert np.all(rs.reproj_error_px <= e_snap + 1e-6)
    assert np.linalg.norm(rs.points - truth, axis=1).mean() < np.linalg.norm(snapped - truth, axis=1).mean()


@pytest.mark.slow
def test_register_folder_is_resumable(tmp_path, template):
    from sphear_core.io.mesh import save_mesh
    from sphear_core.registration.pipeline import register_folder

    V = template.vertices[: template.n_skin_vertices].astype(np.float64)
    F = template.faces[template.skin_faces]
    P = template.landmark_points(template.vertices, "478").astype(np.float64)
    scans = tmp_path / "scans"
    scans.mkdir()
    for i, s in enumerate((1.0, 1.05)):
        save_mesh(scans / f"head{i}.ply", V * s, F)
    np.save(tmp_path / "lm.npy", P)
    out = tmp_path / "out"
    kw = dict(template=template, landmarks=str(tmp_path / "lm.npy"), steps=15, prior=None)
    rows = register_folder(scans, out, **kw)
    assert [r["status"] for r in rows] == ["ok", "ok"]
    for i in range(2):
        d = out / f"head{i}"
        for f in ("registered.obj", "registered.ply", "embedding.npz", "landmarks.npy", "overlay.png", "metrics.json"):
            assert (d / f).is_file(), f
        m = json.loads((d / "metrics.json").read_text())
        assert m["steps"] == 15 and m["template_hash"] == template.hash
        # projected onto the scan by default; the embedding's own fit is reported beside it
        assert m["projection"]["snapped"] + m["projection"]["extended"] > 0
        assert m["template_to_scan_mm"]["mean"] <= m["embedding_template_to_scan_mm"]["mean"] + 1e-6
        # the written mesh holds the outer skin and more: no scan point is farther from it
        assert m["scan_to_written_mesh_mm"]["mean"] <= m["scan_to_template_mm"]["mean"] + 1e-6
    (out / "head1" / "metrics.json").unlink()  # as if killed before finishing head1
    rows = register_folder(scans, out, **kw)
    assert rows[0]["status"].startswith("skipped") and rows[1]["status"] == "ok"


def test_committed_template_prior_registers_the_template_onto_itself(template):
    from sphear_core.registration.prior import PRIOR_FILE, load_prior, template_surface

    if not PRIOR_FILE.is_file():
        pytest.skip("no committed registration prior")
    prior = load_prior(template=template)
    V, _, _, ids = template_surface(template)
    R = prior.register(V[: len(ids)].astype(np.float32))
    e = np.linalg.norm(R - V[: len(ids)], axis=1)
    assert np.isfinite(R).all() and e.mean() < 1e-3 and np.median(e) < 5e-4


@pytest.mark.mediapipe
def test_committed_facemesh_template_landmarks_are_reproducible_and_on_the_skin(template, tmp_path):
    """The template side of automatic registration: FaceMesh on the template's renders, snapped.

    Recomputed from scratch it matches the committed file (to 10 micrometres: FaceMesh's TFLite
    kernels round differently on different CPUs; 2 um apart on an AVX-512 Xeon, stop 16); every
    point lies on the outer skin;
    the detector's known offsets from the defined points show (brows several mm) while the
    well-defined eye corners stay close. A file for another template is refused.
    """
    pytest.importorskip("mediapipe")
    from dataclasses import replace

    from sphear_core.errors import TemplateMismatchError
    from sphear_core.landmarks.template_facemesh import (
        ASSET,
        compute_template_facemesh_landmarks,
        save_template_facemesh_landmarks,
        template_facemesh_landmarks,
    )
    from sphear_core.template.parts import OUTER_SKIN_PARTS

    committed = template_facemesh_landmarks(template)
    fresh = compute_template_facemesh_landmarks(template)
    assert ASSET.is_file() and committed.valid.sum() >= 460
    assert np.array_equal(committed.valid, fresh.valid)
    moved = np.linalg.norm(committed.points(template.vertices, template.faces)
                           - fresh.points(template.vertices, template.faces), axis=1)[committed.valid]
    assert moved.max() < 1e-5, f"recomputed template landmarks moved up to {moved.max() * 1e3:.4f} mm"
    assert np.isin(committed.face[committed.valid], template.part_faces(*OUTER_SKIN_PARTS)).all()
    assert (committed.bary[committed.valid] >= -1e-9).all() and np.allclose(committed.bary.sum(1), 1.0)
    P = committed.points(template.vertices, template.faces)
    D = template.landmark_points(template.vertices.astype(np.float64), "478")
    d = np.linalg.norm(P - D, axis=1) * 1e3
    groups = template.landmark_groups
    assert np.nanmean(d[groups["left_eyebrow"]]) > 3.0
    assert np.nanmedian(d[[33, 133, 362, 263]]) < 3.0  # eye corners
    rel = committed.reliable(template)
    dropped = committed.valid & ~rel.valid
    # 19 with the symmetric detector lights (41 with the renderer's one-sided key light)
    assert 10 <= dropped[:468].sum() <= 40 and (d[dropped] > 10.0).all() and (d[rel.valid] <= 10.0).all()
    assert not dropped[groups["lips"]].any() and not dropped[groups["left_eye"]].any()
    other = replace(template, hash="0" * 64)
    path = save_template_facemesh_landmarks(tmp_path / "lm.npz", template, committed)
    with pytest.raises(TemplateMismatchError, match="made for template"):
        template_facemesh_landmarks(other, path)
    from sphear_core.errors import ModelFileError

    with pytest.raises(ModelFileError, match="does not exist"):
        template_facemesh_landmarks(template, tmp_path / "missing.npz")


def test_snap_to_surface_lands_on_the_mesh_and_keeps_missing_rows():
    from sphear_core.ops.proximity import snap_to_surface

    V, F = _ico(n=3, r=0.1)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(20, 3))
    P = d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(0.07, 0.13, (20, 1))
    P[4] = np.nan
    S, f, b, dist = snap_to_surface(P, V, F)
    ok = np.arange(20) != 4
    assert np.isnan(S[4]).all() and f[4] == -1 and np.isnan(dist[4])
    r = np.linalg.norm(S[ok], axis=1)
    assert np.all(np.abs(r - 0.1) < 2e-3)  # on the icosphere (chords sit slightly inside r)
    assert np.allclose(np.einsum("lk,lkd->ld", b[ok], V[F[f[ok]]]), S[ok], atol=1e-12)
    assert np.allclose(dist[ok], np.linalg.norm(S[ok] - P[ok], axis=1), atol=1e-12)


def test_bad_landmark_options_are_refused(template):
    from sphear_core.registration.pipeline import register

    V, F = _ico()
    with pytest.raises(InputError, match="template_landmarks"):
        register(V, F, template=template, landmarks=np.zeros((478, 3)), template_landmarks="mine", steps=1)
    from sphear_core.registration.pipeline import _refine_mode

    assert _refine_mode(True) == "embedding" and _refine_mode(False) == "none" and _refine_mode("snap") == "snap"
    with pytest.raises(InputError, match="refine"):
        _refine_mode("closest")


def test_projection_snaps_onto_the_scan_but_not_into_its_holes():
    from sphear_core.registration.projection import project_onto_scan

    R0, F = _ico(n=3, r=0.1)
    u = R0 / np.linalg.norm(R0, axis=1, keepdims=True)
    R = u * (0.1 + 8e-4 * np.sin(7 * u[:, 0]) * np.cos(5 * u[:, 1]))[:, None]  # up to 0.8 mm off
    S, G = _ico(n=6, r=0.1)
    holes = np.arange(0, len(R), 61)  # small holes (1.5 mm) right under a few vertices
    G = G[np.linalg.norm(S[G].mean(1)[:, None] - 0.1 * u[holes][None], axis=2).min(1) > 1.5e-3]
    P, rep = project_onto_scan(R, F, S, G)
    rad = np.linalg.norm(P, axis=1)
    away = np.ones(len(R), bool)
    away[holes] = False
    assert np.abs(rad[away] - 0.1).max() < 2e-5  # on the scan (its chords sit < 0.02 mm inside)
    assert np.abs(np.linalg.norm(R, axis=1)[away] - 0.1).max() > 5e-4  # and were not before
    # over a hole: not pulled sideways onto its rim (that is 1.5 mm away), only extended smoothly
    tangential = np.linalg.norm((P - R) - ((P - R) * u).sum(1, keepdims=True) * u, axis=1)
    assert tangential[holes].max() < 2e-4
    assert rep.snapped == away.sum() and rep.extended == len(holes)
    P2, rep2 = project_onto_scan(R, F, S, G[:, ::-1])  # a scan with inward normals: found and used
    assert rep2.snapped == rep.snapped and np.abs(P2 - P).max() < 5e-5  # closest-point round-off
    far = R * 1.05  # 5 mm off everywhere: beyond max_distance, nothing snaps or moves
    P3, rep3 = project_onto_scan(far, F, S, G)
    assert rep3.snapped == 0 and np.allclose(P3, far)
    with pytest.raises(InputError, match="NaN"):
        project_onto_scan(np.where(np.arange(len(R))[:, None] == 3, np.nan, R), F, S, G)
    with pytest.raises(InputError, match="passes"):
        project_onto_scan(R, F, S, G, passes=0)


def test_register_refuses_an_unknown_projection(template):
    from sphear_core.registration.pipeline import register

    V, F = _ico()
    with pytest.raises(InputError, match="project"):
        register(V, F, template=template, landmarks=np.zeros((478, 3)), project="nearest", steps=1)


def test_nricp_refinement_unfolds_a_registration_and_keeps_off_hole_rims(template):
    """A registration folded over the nose slides back onto a scan of the template (moved by a
    similarity) and its folds go; the vertices over a hole in the scan are not dragged to its rim."""
    from sphear_core.registration.baselines import Similarity
    from sphear_core.registration.pipeline import refine_nricp
    from sphear_core.registration.prior import outer_skin
    from sphear_core.registration.source_maps import folded_faces

    ns = template.n_skin_vertices
    rest = template.vertices[:ns].astype(np.float64)
    F = template.faces[template.skin_faces]
    ids, _ = outer_skin(template)
    ang = np.radians(20.0)
    rot = np.array([[np.cos(ang), 0, np.sin(ang)], [0, 1, 0], [-np.sin(ang), 0, np.cos(ang)]])
    sim = Similarity(1 / 1.1, rot.T, np.zeros(3))  # scan -> template frame
    scan = sim.invert(rest)  # the template itself, rotated 20 degrees and 10 % larger
    tip = rest[np.argmax(np.where(np.abs(rest[:, 0]) < 0.01, rest[:, 2], -np.inf))]
    near = np.linalg.norm(rest - tip, axis=1)
    # push the vertices within 15 mm of the nose tip outward (in x, y) by up to 25 mm: the inner
    # ones overtake the outer ones and the faces between turn over
    radial = (rest - tip) * np.array([1.0, 1.0, 0.0])
    radial /= np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-9)
    fold = rest + 0.025 * np.clip(1 - near / 0.015, 0, 1)[:, None] * radial
    assert folded_faces(fold, rest, F, np.eye(4)).sum() > 20
    hole = np.linalg.norm(rest - rest[ids[len(ids) // 2]], axis=1) < 0.008  # a hole on the scalp
    G = F[~hole[F].any(1)]
    out = refine_nricp(template, ids, sim.invert(fold), scan, G, sim, iterations=8)
    back = sim.apply(out)
    assert folded_faces(back, rest, F, np.eye(4)).sum() <= 2
    err = np.linalg.norm(back - rest, axis=1)
    assert err[near < 0.015].mean() < 0.25 * np.linalg.norm(fold - rest, axis=1)[near < 0.015].mean()
    assert err[hole].max() < 1e-3  # over the hole: held by the smoothness, not pulled to the rim
    with pytest.raises(InputError, match="refine_iterations"):
        refine_nricp(template, ids, scan, scan, G, sim, iterations=-1)
    for bad in ((30.0,), (30.0, 0.0), (30.0, np.nan), 5.0):
        with pytest.raises(InputError, match="stiffness must be two positive numbers"):
            refine_nricp(template, ids, scan, scan, G, sim, stiffness=bad)


def test_nricp_refinement_covers_a_dent_the_closest_points_alone_span(template):
    """A scan of the template with a 4 mm dent at the jaw line: template-to-scan closest points
    alone leave the skin spanning the dent; the coverage term pulls it in."""
    import trimesh

    from sphear_core.ops.proximity import ExactSurfaceProjector
    from sphear_core.ops.topology import vertex_normals
    from sphear_core.registration.baselines import Similarity
    from sphear_core.registration.pipeline import refine_nricp
    from sphear_core.registration.prior import outer_skin

    ns = template.n_skin_vertices
    rest = template.vertices[:ns].astype(np.float64)
    F = template.faces[template.skin_faces]
    ids, outer_F = outer_skin(template)
    S, G = trimesh.remesh.subdivide(rest, F)  # a denser tessellation, as a scanner's
    jaw = template.landmark_points(template.vertices.astype(np.float64), "478")[172]
    bump = np.exp(-(np.linalg.norm(S - jaw, axis=1) / 0.004) ** 2)
    scan = S - 0.004 * bump[:, None] * vertex_normals(S, G)
    sim = Similarity(1.0, np.eye(3), np.zeros(3))
    gap = {}
    for cover in (False, True):
        for stiffness in ((30.0, 1.0), None):  # the schedule before stop 19, and the default
            kw = {} if stiffness is None else {"stiffness": stiffness}
            # the Laplacian prior, which these figures were measured with (the coverage term is the same under either)
            out = refine_nricp(template, ids, rest, scan, G, sim, cover=cover, prior="laplacian", **kw)
            gap[cover, stiffness] = ExactSurfaceProjector(out, outer_F).project(scan[bump > 0.3])[3].mean()
    soft = (30.0, 1.0)
    assert gap[True, soft] < 0.7 * gap[False, soft], gap  # 1.9 -> 1.1 mm
    assert gap[True, soft] < 1.5e-3, gap
    # the default's stiffer end (30 -> 20) follows the dent less, and the term still helps: 2.3 -> 1.9 mm
    assert gap[True, None] < 0.85 * gap[False, None] and gap[True, None] < 2e-3, gap
    # the term's scan points are a random subset: 16 of them over the whole head miss the dent
    out = refine_nricp(template, ids, rest, scan, G, sim, cover=True, cover_points=16, prior="laplacian")
    assert ExactSurfaceProjector(out, outer_F).project(scan[bump > 0.3])[3].mean() > 0.9 * gap[False, None], gap
    with pytest.raises(InputError, match="cover_points must be at least 1"):
        refine_nricp(template, ids, rest, scan, G, sim, cover=True, cover_points=0)


def test_point_to_plane_round_matches_a_direct_solve_of_the_coupled_system():
    """One point-to-plane ICP round (conjugate gradients, preconditioned per coordinate) solves the
    coupled 3n system that a sparse LU solves, with and without the coverage rows."""
    from scipy.sparse import csr_matrix, diags, identity, kron
    from scipy.sparse.linalg import spsolve

    from sphear_core.geometry.data import skin_adjacency
    from sphear_core.registration.nricp import _plane_step

    V, F = _ico(3)
    n = len(V)
    A = skin_adjacency(F, n)
    L = (diags(np.asarray(A.sum(1)).ravel()) - A).tocsr()
    LtL = (L.T @ L).tocsr()
    rng = np.random.default_rng(0)
    x = V + 0.003 * rng.normal(size=V.shape)
    v = np.sort(rng.choice(n, n * 2 // 3, replace=False))
    c = x[v] + 0.001 * rng.normal(size=(len(v), 3))
    nrm = rng.normal(size=(len(v), 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    C = csr_matrix((np.full(30, 1 / 3), (np.repeat(np.arange(10), 3), F[:10].ravel())), shape=(10, n))
    points = V[F[:10]].mean(1) + 0.002
    for cover in (False, True):
        b = 0.1
        blocks = nrm[:, :, None] * nrm[:, None, :] + b * np.eye(3)
        at = 3 * v[:, None] + np.arange(3)
        W = csr_matrix((blocks.ravel(), (np.repeat(at, 3, 1).ravel(), np.tile(at, (1, 3)).ravel())), shape=(3 * n,) * 2)
        P = kron(LtL, identity(3), format="csr")
        M = W + 1e-3 * identity(3 * n) + 20.0 * P
        data = np.zeros((n, 3))
        data[v] = np.einsum("kij,kj->ki", blocks, c)
        rhs = data.ravel() + 1e-3 * x.ravel() + 20.0 * (P @ V.ravel())
        if cover:
            C3 = kron(C, identity(3), format="csr")
            M, rhs = M + C3.T @ C3, rhs + C3.T @ points.ravel()
        direct = spsolve(M.tocsc(), rhs).reshape(n, 3)
        got = _plane_step(x, LtL @ V, LtL, 20.0, v, c, nrm, b, *((C, points) if cover else (None, None)))
        assert np.abs(got - direct).max() < 1e-9, np.abs(got - direct).max()
        assert np.abs(direct - x).max() > 1e-4  # the round moves the skin


def test_nricp_refinement_slides_a_registration_back_along_the_surface(template):
    """A registration slid sideways over the nose, each vertex still on the scan (a subdivided
    template): pulled to the closest points, the vertices stay nearly where they are and only the
    prior drags them back; pulled to the tangent planes (the default) they slide back to the template.
    Under the rigid prior they slide back more slowly, a slide over the nose being partly a turn, which
    it does not charge (4 rounds: 0.42 mm left against the deformation prior's 0.04; register()'s 30
    rounds: 0.004 mm, scratch)."""
    import trimesh

    from sphear_core.ops.proximity import ExactSurfaceProjector
    from sphear_core.registration.baselines import Similarity
    from sphear_core.registration.nricp import nricp_deform
    from sphear_core.registration.pipeline import refine_nricp
    from sphear_core.registration.prior import outer_skin

    ns = template.n_skin_vertices
    rest = template.vertices[:ns].astype(np.float64)
    ids, _ = outer_skin(template)
    S, G = trimesh.remesh.subdivide(rest, template.faces[template.skin_faces])
    nose = template.landmark_points(template.vertices.astype(np.float64), "478")[1]
    near = np.exp(-(np.linalg.norm(rest - nose, axis=1) / 0.03) ** 2)
    onto = ExactSurfaceProjector(S, G)
    slid = onto.project(rest + 0.004 * near[:, None] * np.array([1.0, 0.0, 0.0]))[0]
    moved = near > 0.3
    start = np.linalg.norm(slid - rest, axis=1)[moved].mean()
    sim = Similarity(1.0, np.eye(3), np.zeros(3))
    err, gap = {}, {}
    for prior in ("deformation", "rigid"):
        for weight in (None, 0.1):
            out = refine_nricp(template, ids, slid, S, G, sim, iterations=4, point_weight=weight, prior=prior)
            err[prior, weight] = np.linalg.norm(out - rest, axis=1)[moved].mean()
            gap[prior, weight] = onto.project(out[ids])[3].mean()
    assert start > 1.5e-3 and err["deformation", None] < 0.5 * start, (start, err)  # 1.8 mm -> 0.67 mm
    assert err["deformation", 0.1] < 0.1 * err["deformation", None], err  # -> 0.04 mm
    assert err["rigid", 0.1] < 0.6 * err["rigid", None] and err["rigid", 0.1] < 0.3 * start, err  # 0.83, 0.42 mm
    for prior in ("deformation", "rigid"):  # and still on the scan
        assert gap[prior, 0.1] < 1.5 * gap[prior, None] + 1e-6 and gap[prior, 0.1] < 2e-5, gap
    for bad in (-0.1, np.nan, "0.1x", True):
        with pytest.raises(InputError, match="point_weight must be None or a number"):
            nricp_deform(template, onto, rest, ids, iterations=1, point_weight=bad)


def test_nricp_landmark_term_places_the_lips_where_the_closest_points_cannot(template):
    """The scan is the template itself with its lips moved about 3 mm down along the surface (a
    subdivided template, so every vertex is still on it): the closest points hold the skin where it
    is, and only the landmark term (the lips' landmarks pulled to where they are on the moved copy)
    moves the lips after them; the rest of the face stays. Bad landmarks are refused by name."""
    import trimesh

    from sphear_core.ops.proximity import ExactSurfaceProjector
    from sphear_core.registration.baselines import Similarity
    from sphear_core.registration.pipeline import (
        N_FACE_MESH_POINTS,
        REFINE_LANDMARK_GROUPS,
        REFINE_LANDMARK_ROBUST,
        refine_landmark_pairs,
        refine_nricp,
    )
    from sphear_core.registration.prior import outer_skin

    ns = template.n_skin_vertices
    rest = template.vertices[:ns].astype(np.float64)
    ids, _ = outer_skin(template)
    S, G = trimesh.remesh.subdivide(rest, template.faces[template.skin_faces])
    lips = template.vertex_part[:ns] == template.part_id("lips")
    mouth = rest[lips].mean(0)
    near = np.exp(-(np.linalg.norm(rest - mouth, axis=1) / 0.02) ** 2)
    moved = ExactSurfaceProjector(S, G).project(rest + 0.005 * near[:, None] * np.array([0.0, -1.0, 0.0]))[0]
    full = template.vertices.astype(np.float64).copy()
    full[:ns] = moved
    marks = refine_landmark_pairs(template, template.landmark_points(full, "478"))
    groups = template.landmark_groups
    assert len(marks) == 5 and len(marks[0]) == N_FACE_MESH_POINTS  # register()'s groups: the whole face mesh
    lip_pairs = np.zeros(N_FACE_MESH_POINTS, bool)  # the pairs are the landmarks in order, every one found here
    lip_pairs[groups["lips"]] = True
    oval = marks[3] == REFINE_LANDMARK_GROUPS["face_oval"]
    assert oval.sum() == len(groups["face_oval"]) and (marks[3] == 1.0).sum() == N_FACE_MESH_POINTS - oval.sum()
    # by default the lips pull at full weight, the others less the farther they stay off (REFINE_LANDMARK_ROBUST)
    assert np.isinf(marks[4][lip_pairs]).all() and np.isfinite(marks[4][~lip_pairs]).all()
    assert np.isclose(marks[4][oval], REFINE_LANDMARK_ROBUST["face_oval"]).all()
    # "others": every face-mesh point no other group given holds; robust scales per group
    pairs = refine_landmark_pairs(template, template.landmark_points(full, "478"), groups={"lips": 1.0, "others": 0.5},
                                  robust={"others": 2e-3})
    assert len(pairs[0]) == N_FACE_MESH_POINTS and (pairs[3] == 0.5).sum() == N_FACE_MESH_POINTS - len(groups["lips"])
    assert np.isinf(pairs[4][pairs[3] == 1.0]).all() and (pairs[4][pairs[3] == 0.5] == 2e-3).all()
    sim = Similarity(1.0, np.eye(3), np.zeros(3))
    start = np.linalg.norm(rest - moved, axis=1)[lips].mean()
    err = {}
    for w in (0.0, 3.0, 30.0):  # none, weaker and stronger than register()'s 10; 4 of its 30 rounds
        out = refine_nricp(template, ids, rest, S, G, sim, iterations=4, landmarks=marks, landmark_weight=w)
        err[w] = np.linalg.norm(out - moved, axis=1)
    lip = {w: e[lips].mean() for w, e in err.items()}
    assert start > 2e-3 and lip[0.0] > 0.95 * start, (start, lip)  # 3.0 mm: the closest points hold the lips
    assert lip[30.0] < lip[3.0] < 0.8 * start and lip[30.0] < 0.6 * start, (start, lip)  # 2.3 and 1.6 mm
    far = near < 1e-3
    assert err[30.0][far].mean() < 2e-4  # the rest of the head is not dragged along
    for bad, what in (((marks[0], marks[1]), "landmarks must be"), ((marks[0] + 10**7, *marks[1:]), "face must be"),
                      ((marks[0], marks[1][:3], marks[2]), "landmark bary"),
                      ((*marks[:3], marks[3][:2]), "weights must be"), ((*marks[:3], -marks[3]), "weights must be")):
        with pytest.raises(InputError, match=what):
            refine_nricp(template, ids, rest, S, G, sim, iterations=1, landmarks=bad)
    for w in (-1.0, np.nan, "3", True):
        with pytest.raises(InputError, match="landmark_weight must be a number"):
            refine_nricp(template, ids, rest, S, G, sim, iterations=1, landmarks=marks, landmark_weight=w)
    with pytest.raises(InputError, match="landmarks"):
        refine_landmark_pairs(template, np.zeros((468, 3)))
    with pytest.raises(InputError, match="landmark group 'lips'"):
        refine_landmark_pairs(template, template.landmark_points(full, "478"), groups={"lips": -1.0})
    with pytest.raises(InputError, match="unknown landmark group 'chin'"):
        refine_landmark_pairs(template, template.landmark_points(full, "478"), groups={"chin": 1.0})
    for sc in (0.0, -1e-3, np.nan):
        with pytest.raises(InputError, match="robust scale of landmark group 'nose'"):
            refine_landmark_pairs(template, template.landmark_points(full, "478"), robust={"nose": sc})
    # per-landmark weights (the landmark correction's, icp_point_weights) scale each pair's group weight
    pw = np.linspace(0.25, 4.0, 478)
    weighed = refine_landmark_pairs(template, template.landmark_points(full, "478"), point_weights=pw)
    assert np.allclose(weighed[3], marks[3] * pw[:N_FACE_MESH_POINTS]) and np.array_equal(weighed[4], marks[4])
    for bad, what in ((pw[:468], ShapeError), (-pw, InputError), (np.where(pw > 1, np.nan, pw), InputError)):
        with pytest.raises(what, match="point_weights"):
            refine_landmark_pairs(template, template.landmark_points(full, "478"), point_weights=bad)
    with pytest.raises(InputError, match="scales must be"):
        refine_nricp(template, ids, rest, S, G, sim, iterations=1, landmarks=(*marks[:4], np.zeros(len(marks[0]))))
    # each pair's own weight scales its rows as the term's weight does
    from sphear_core.registration.nricp import _landmark_rows

    vid, bary, pts = template.faces[marks[0]], marks[1], marks[2]
    one, own = _landmark_rows((vid, bary, pts), 10.0, ns), _landmark_rows((vid, bary, pts), 10.0 * marks[3], ns)
    assert np.allclose(own[0][~oval].toarray(), one[0][~oval].toarray()) and np.allclose(own[1][~oval], one[1][~oval])
    assert np.allclose(own[0][oval].toarray(), np.sqrt(marks[3][oval])[:, None] * one[0][oval].toarray())
    with pytest.raises(InputError, match="one per landmark"):
        _landmark_rows((vid, bary, pts), np.ones(3), ns)
    # a landmark the scan lacks (NaN) is left out, not pulled anywhere
    P = template.landmark_points(full, "478")
    P[template.landmark_groups["lips"][:5]] = np.nan
    assert len(refine_landmark_pairs(template, P)[0]) == len(marks[0]) - 5


def test_nricp_robust_landmarks_let_one_that_is_far_off_go(template):
    """With a robust scale (register(refine_landmark_robust=); by default on all but the lips) a landmark the scan and
    the prior keep far from its point is down-weighted round by round, by the Cauchy weight
    1 / (1 + (r / s)^2): on the template's own surface, one
    nose landmark put 8 mm to the side drags the skin there after it at full weight, and hardly
    with a 1 mm scale, while the others, where they belong, keep the skin in place either way."""
    import trimesh

    from sphear_core.registration.baselines import Similarity
    from sphear_core.registration.nricp import _landmark_rows, _robust_rows
    from sphear_core.registration.pipeline import refine_landmark_pairs, refine_nricp
    from sphear_core.registration.prior import outer_skin

    ns = template.n_skin_vertices
    rest = template.vertices[:ns].astype(np.float64)
    ids, _ = outer_skin(template)
    S, G = trimesh.remesh.subdivide(rest, template.faces[template.skin_faces])
    P = template.landmark_points(template.vertices, "478").astype(np.float64)
    nose = template.landmark_groups["nose"]
    off = nose[0]
    P[off] += np.array([0.008, 0.0, 0.0])
    sim = Similarity(1.0, np.eye(3), np.zeros(3))
    face, bary = template.landmarks478
    at = template.faces[face[off]][np.argmax(bary[off])]  # the skin vertex nearest the displaced point
    moved = {}
    for robust in (None, {"nose": 1e-3}):
        marks = refine_landmark_pairs(template, P, groups={"nose": 1.0}, robust=robust)
        out = refine_nricp(template, ids, rest, S, G, sim, iterations=4, landmarks=marks, landmark_weight=30.0)
        moved[robust is None] = np.linalg.norm(out - rest, axis=1)
    assert moved[True][at] > 1e-3 and moved[False][at] < 0.25 * moved[True][at], (moved[True][at], moved[False][at])
    far = np.linalg.norm(rest - rest[at], axis=1) > 0.03
    assert moved[False][far].mean() < 1e-4 and moved[True][far].mean() < 1e-4
    # the rows: each landmark's weight times its Cauchy weight at its distance
    vid, pts = template.faces[face[nose]], P[nose]
    unit = _landmark_rows((vid, bary[nose], pts), 1.0, ns)
    rows, targets = _robust_rows(rest, _landmark_rows((vid, bary[nose], pts), 30.0, ns),
                                 np.full(len(nose), np.sqrt(30.0)), np.full(len(nose), 1e-3))
    r = np.linalg.norm(unit[0] @ rest - unit[1], axis=1)
    assert r[0] > 7e-3 and np.allclose(targets, np.sqrt(30.0 / (1 + (r / 1e-3) ** 2))[:, None] * pts)
    assert np.allclose(rows.toarray(), np.sqrt(30.0 / (1 + (r / 1e-3) ** 2))[:, None] * unit[0].toarray())


def test_deformation_prior_leaves_similarities_alike_and_charges_a_bend():
    """The deformation-gradient prior's form (z - z0)^T Q (z - z0): nothing for a moved copy, only
    the identity pull for a turned and scaled one, and much more for a bend of the same size."""
    from scipy.spatial.transform import Rotation

    from sphear_core.registration.nricp import _fourth_vertices, deformation_prior

    V, F = _ico(3)

    def energy(X, w):
        Q, z0 = deformation_prior(V, F, identity_weight=w)
        d = np.concatenate([X, _fourth_vertices(X, F)]) - z0
        return float(np.einsum("ik,ik->", d, Q @ d))

    rot = Rotation.from_euler("xyz", [20, -35, 10], degrees=True).as_matrix()
    turned = 1.2 * V @ rot.T + np.array([0.01, -0.02, 0.03])
    bent = V + 0.2 * V[:, [0]] ** 2 / 0.1 * np.array([0.0, 1.0, 0.0])  # up to 2 cm, as the turn moves it
    assert energy(V + 0.05, 0.1) < 1e-20
    assert energy(turned, 0.0) < 1e-18 and energy(bent, 0.0) > 1e-8
    assert energy(bent, 0.0) > 1e6 * energy(turned, 0.0)
    assert energy(turned, 0.1) > 1e-8  # the identity pull alone charges it
    with pytest.raises(InputError, match="non-zero area"):
        deformation_prior(V, np.vstack([F, [[0, 0, 1]]]))


def test_rigid_prior_leaves_a_turned_surface_where_it_is_and_charges_a_stretch():
    """Started on a turned copy of a bumpy ellipsoid (the mesh it deforms, as its own template), each
    vertex on its own turned place, the ICP under the deformation prior is dragged along the surface by
    the identity pull (44 mm in 10 rounds); under the rigid prior (each gradient pulled to its nearest
    rotation) nothing moves. A stretched copy is charged by both."""
    import types

    from scipy.spatial.transform import Rotation

    from sphear_core.ops.proximity import ExactSurfaceProjector
    from sphear_core.registration.nricp import nricp_deform

    V, F = _ico(3)
    V = V * [1.0, 1.3, 0.8]
    V = V + 0.02 * np.exp(-((V[:, 0] - 0.07) ** 2 + V[:, 1] ** 2) / 0.002)[:, None] * [1.0, 0.0, 0.0]  # a nose
    T = types.SimpleNamespace(vertices=V, faces=F, skin_faces=np.arange(len(F)), n_skin_vertices=len(V))
    turned = V @ Rotation.from_euler("xyz", [10, 30, -15], degrees=True).as_matrix().T
    moved = {}
    for name, X in (("turned", turned), ("stretched", V * [1.15, 1.0, 1.0])):
        for prior in ("deformation", "rigid"):
            out = nricp_deform(T, ExactSurfaceProjector(X, F), X, np.arange(len(V)), iterations=10, prior=prior,
                               point_weight=0.1, stiffness=(30.0, 20.0))
            moved[name, prior] = np.linalg.norm(out - X, axis=1).mean()
    assert moved["turned", "rigid"] < 1e-7 and moved["turned", "deformation"] > 5e-3, moved
    assert moved["stretched", "rigid"] > 1e-4 and moved["stretched", "deformation"] > 1e-4, moved
    with pytest.raises(InputError, match="identity_weight must be a number"):
        nricp_deform(T, ExactSurfaceProjector(V, F), V, np.arange(len(V)), iterations=1, prior="rigid",
                     identity_weight=-0.1)


def test_deformation_priors_keep_a_true_correspondence_that_the_laplacian_prior_drifts_from(template, ict):
    """Started from the ground truth on a re-tessellated ICT head (a seed no benchmark target has),
    the ICP, free to slide along the scan, drifts from it to where its prior is least: under the
    template's Laplacian coordinates further than under deformation gradients pulled to the identity,
    and under those further than under deformation gradients pulled to their nearest rotations (the
    default). Over the first few rounds the priors drift alike; the difference is where they settle."""
    from sphear_core.ops.proximity import ExactSurfaceProjector
    from sphear_core.registration.baselines import landmark_procrustes
    from sphear_core.registration.nricp import nricp_deform
    from sphear_core.registration.pipeline import REFINE_PRIOR, refine_nricp
    from sphear_core.registration.prior import outer_skin
    from sphear_core.registration.synthetic import make_target

    ns = template.n_skin_vertices
    rest = template.vertices[:ns].astype(np.float64)
    ids, _ = outer_skin(template)
    tgt = make_target(ict, template, np.random.default_rng(7), name="drift")
    truth = tgt.gt_vertices[:ns].astype(np.float64)
    ok = np.isfinite(truth).all(1)
    start = np.where(ok[:, None], truth, landmark_procrustes(rest[ok], truth[ok]).apply(rest))
    face = ok & np.isin(template.vertex_part[:ns], [template.part_id(p) for p in ("face", "lips")])
    sim = landmark_procrustes(start[ids], rest[ids])
    drift = {}
    for prior in ("laplacian", "deformation", "rigid"):
        out = refine_nricp(template, ids, start, tgt.vertices, tgt.faces, sim, prior=prior)  # register()'s 30 rounds
        drift[prior] = np.linalg.norm(out - truth, axis=1)[face].mean()
    assert REFINE_PRIOR == "rigid"
    assert drift["deformation"] < 0.8 * drift["laplacian"], drift  # 1.16 against 1.46 mm
    assert drift["rigid"] < 0.9 * drift["deformation"], drift  # 0.90 mm
    with pytest.raises(InputError, match="refine_prior must be one of"):
        refine_nricp(template, ids, start, tgt.vertices, tgt.faces, sim, iterations=1, prior="cotangent")
    onto = ExactSurfaceProjector(sim.apply(tgt.vertices), tgt.faces)
    for bad in (-1.0, np.nan, True, "0.1"):
        with pytest.raises(InputError, match="identity_weight must be a number"):
            nricp_deform(template, onto, rest, ids, iterations=1, prior="deformation", identity_weight=bad)


def test_register_refuses_bad_refine_iterations_before_training(template):
    from sphear_core.registration.pipeline import register

    V, F = _ico()
    for bad in (-1, 2.5, True):
        with pytest.raises(InputError, match="refine_iterations"):
            register(V, F, template=template, landmarks=np.zeros((478, 3)), refine_iterations=bad, steps=1)
    for bad in (-1.0, np.nan, "3"):
        with pytest.raises(InputError, match="refine_landmark_weight"):
            register(V, F, template=template, landmarks=np.zeros((478, 3)), refine_landmark_weight=bad, steps=1)
    for bad, what in (({"refine_landmark_groups": {"chin": 1.0}}, "unknown landmark group 'chin'"),
                      ({"refine_landmark_groups": {"lips": -1.0}}, "weight of landmark group 'lips'"),
                      ({"refine_landmark_robust": {"nose": 0.0}}, "robust scale of landmark group 'nose'")):
        with pytest.raises(InputError, match=what):
            register(V, F, template=template, landmarks=np.zeros((478, 3)), steps=1, **bad)


def test_register_trains_with_its_documented_defaults_and_takes_overrides(template):
    """register() departs from the paper's training where not told otherwise (w_def, error-driven
    sampling, lr warm-up capped at a quarter of the run); each is recorded and can be overridden."""
    from sphear_core.registration.pipeline import ADAPTIVE_SAMPLING, LR_WARMUP_MAX, W_DEF, register

    V = template.vertices[: template.n_skin_vertices].astype(np.float64)
    F = template.faces[template.skin_faces]
    P = template.landmark_points(template.vertices, "478").astype(np.float64)
    kw = dict(template=template, landmarks=P, prior=None, project="none", refine_iterations=0)
    stages = []
    reg = register(V, F, steps=12, stage_callback=stages.append, **kw)
    cfg = reg.embedding.info["config"]
    assert (cfg["w_def"], cfg["adaptive_sampling"], cfg["lr_warmup"]) == (W_DEF, ADAPTIVE_SAMPLING, 3)
    # each stage is told as it starts, and timed (given landmarks, no ICP, no projection)
    assert stages == ["checking the scan", "training", "metrics"]
    assert list(reg.metrics["stage_seconds"]) == stages and reg.metrics["stage_seconds"]["training"] > 0
    assert 0 < ADAPTIVE_SAMPLING < 1 and LR_WARMUP_MAX == 500
    cfg = register(V, F, steps=12, w_def=0.0, adaptive_sampling=0.0, lr_warmup=0, **kw).embedding.info["config"]
    assert (cfg["w_def"], cfg["adaptive_sampling"], cfg["lr_warmup"]) == (0.0, 0.0, 0)
    # the ICP's landmark term: none without the ICP (above), on by default with it, and recorded
    from sphear_core.registration.pipeline import (
        REFINE_LANDMARK_GROUPS,
        REFINE_LANDMARK_ROBUST,
        REFINE_LANDMARK_WEIGHT,
    )

    assert reg.metrics["refine_landmarks"] is None
    kw.update(refine_iterations=1)
    rec = register(V, F, steps=12, **kw).metrics["refine_landmarks"]
    groups = template.landmark_groups
    assert rec == {"groups": REFINE_LANDMARK_GROUPS, "robust_m": REFINE_LANDMARK_ROBUST,
                   "weight": REFINE_LANDMARK_WEIGHT, "pairs": rec["pairs"], "point_weights": None}  # given: not reweighed
    assert set(REFINE_LANDMARK_ROBUST) == {"face_oval", "others"} and "lips" not in REFINE_LANDMARK_ROBUST
    assert len({*groups["lips"], *groups["face_oval"]}) < rec["pairs"] <= 468  # the whole face mesh, where found


def test_register_cli_paper_mode_and_training_overrides(tmp_path, template):
    """``sphear register --paper`` trains and registers as the paper does; --adaptive and
    --lr-warmup reach the training; both are recorded with the results."""
    from sphear_core.cli import main
    from sphear_core.io.mesh import save_mesh
    from sphear_core.registration.embedding import PairEmbedding

    V = template.vertices[: template.n_skin_vertices].astype(np.float64)
    save_mesh(tmp_path / "head.ply", V, template.faces[template.skin_faces])
    np.save(tmp_path / "lm.npy", template.landmark_points(template.vertices, "478").astype(np.float64))
    base = ["register", "--scan", str(tmp_path / "head.ply"), "--landmarks", str(tmp_path / "lm.npy"), "--steps", "8"]
    assert main(base + ["--out", str(tmp_path / "paper"), "--paper", "--adaptive", "0.5"]) == 0
    m = json.loads((tmp_path / "paper" / "metrics.json").read_text())
    assert not m["warm_start"] and m["refine_iterations"] == 0 and m["projection"] is None
    cfg = PairEmbedding.load(tmp_path / "paper" / "embedding.npz").info["config"]
    assert (cfg["w_def"], cfg["adaptive_sampling"], cfg["lr_warmup"]) == (0.0, 0.0, 0)
    assert main(base + ["--out", str(tmp_path / "opts"), "--adaptive", "0.5", "--lr-warmup", "3",
                        "--refine-iterations", "0"]) == 0
    cfg = PairEmbedding.load(tmp_path / "opts" / "embedding.npz").info["config"]
    assert (cfg["adaptive_sampling"], cfg["lr_warmup"]) == (0.5, 3) and cfg["w_def"] > 0
    m = json.loads((tmp_path / "opts" / "metrics.json").read_text())
    assert m["warm_start"] and list(m["stage_seconds"]) == ["checking the scan", "training",
                                                            "projection onto the scan", "metrics"]
    # the ICP's landmark groups and robust scales (mm on the command line), as register() records them
    assert main(base + ["--out", str(tmp_path / "groups"), "--refine-iterations", "1",
                        "--refine-landmark-groups", "nose:2", "lips:0.5", "--refine-landmark-robust", "nose:2"]) == 0
    m = json.loads((tmp_path / "groups" / "metrics.json").read_text())
    groups = template.landmark_groups
    assert m["refine_landmarks"] == {"groups": {"nose": 2.0, "lips": 0.5}, "robust_m": {"nose": 0.002}, "weight": 10.0,
                                     "pairs": len(groups["nose"]) + len(groups["lips"]), "point_weights": None}


def test_register_cli_defaults_are_register_defaults():
    """The CLI leaves the training options to register() and takes its refinement rounds from it."""
    from sphear_core.cli import build_parser
    from sphear_core.registration.pipeline import REFINE_ITERATIONS

    a = build_parser().parse_args(["register", "--scan", "s.ply", "--out", "o"])
    assert a.refine_iterations == REFINE_ITERATIONS and a.adaptive is None and a.lr_warmup is None
    assert a.steps == 10000 and a.project == "scan" and a.units == "auto" and a.orientation == "auto"
    assert a.refine_landmark_groups is None and a.refine_landmark_robust is None  # register()'s own
    a = build_parser().parse_args(["register", "--scan", "s.ply", "--out", "o", "--refine-landmark-robust"])
    assert a.refine_landmark_robust == []  # given with none: none down-weighted
    for bad in ("lips", "lips:x", ":1"):
        with pytest.raises(SystemExit):
            build_parser().parse_args(["register", "--scan", "s.ply", "--out", "o", "--refine-landmark-groups", bad])


def test_axis_orientations_are_the_24_rotations_in_search_order():
    from sphear_core.landmarks.multiview import axis_orientations, orientation_name

    Rs = axis_orientations()
    assert len(Rs) == 24 and len({tuple(np.round(R, 6).ravel()) for R in Rs}) == 24
    for R in Rs:
        assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(Rs[0], np.eye(3)) and orientation_name(Rs[0]) == "up +Y, face toward +Z"
    assert all(np.allclose(R[1], [0, 0, 1]) for R in Rs[1:5])  # Z-up scans are tried first
    assert orientation_name(Rs[1]).startswith("up +Z")


def test_face_fit_measures_how_face_like_landmarks_are(template):
    from sphear_core.landmarks.template_facemesh import reliable_points
    from sphear_core.registration.pipeline import face_fit_mm

    T = reliable_points(template)
    a = np.radians(30.0)
    rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    moved = 1.3 * T @ rot.T + [0.1, -0.2, 0.3]  # a similarity: fits exactly
    assert face_fit_mm(moved, T) < 1e-6
    rng = np.random.default_rng(0)
    noisy = moved + rng.normal(0, 2e-3, moved.shape)  # 2 mm per axis at 1.3x: ~2.7 mm RMS in template scale
    assert 2.0 < face_fit_mm(noisy, T) < 3.5
    shuffled = moved.copy()
    shuffled[:468] = moved[rng.permutation(468)]
    assert face_fit_mm(shuffled, T) > 20.0
    few = np.full_like(moved, np.nan)
    few[:50] = moved[:50]
    assert face_fit_mm(few, T) == np.inf  # fewer than MIN_LANDMARKS points


@pytest.mark.mediapipe
def test_auto_landmarks_find_a_scan_that_comes_upside_down(template):
    """FaceMesh "finds" an upright face in an upside-down head (its eyes on the mouth): the
    landmarks are checked against the template's and the scan's axes searched; the landmarks come
    back as on the upright scan, in the scan's own axes."""
    pytest.importorskip("mediapipe")
    from sphear_core.landmarks.template_facemesh import reliable_points
    from sphear_core.registration.pipeline import FACE_FIT_MAX_MM, face_fit_mm, scan_landmarks_auto
    from sphear_core.registration.prior import template_surface

    V, F, _, _ = template_surface(template)
    T = reliable_points(template)
    P0, info0 = scan_landmarks_auto(V, F, template_points=T)
    assert info0["orientation"].startswith("as given") and info0["face_fit_mm"] < FACE_FIT_MAX_MM
    R = np.stack([[-1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0]])  # x_sphear = R @ x_scan: up -Y, face toward +Z
    Vs = V @ R  # the scan in its own axes
    P_given, info_given = scan_landmarks_auto(Vs, F, template_points=T, orientation="given")
    assert info_given["views_detected"] >= 4  # FaceMesh sees a "face" ...
    assert not face_fit_mm(P_given, T) <= FACE_FIT_MAX_MM  # ... that is none
    P1, info1 = scan_landmarks_auto(Vs, F, template_points=T)
    assert info1["orientation"].startswith("rotated: the scan has up -Y, face toward +Z"), info1["orientation"]
    ok = np.isfinite(P0).all(1)
    assert np.array_equal(ok, np.isfinite(P1).all(1))
    assert np.abs(P1[ok] @ R.T - P0[ok]).max() < 5e-4
    with pytest.raises(InputError, match="orientation"):
        scan_landmarks_auto(V, F, orientation="z-up")


@pytest.mark.mediapipe
def test_auto_landmarks_render_a_tilted_face_upright(template, monkeypatch):
    """A head tilted between the axes (pitched 35 degrees, rolled 20) is detected as given, its
    tilt read from the similarity onto the template's points, and rendered again upright: the
    landmarks come back close to the upright scan's, much closer than the tilted views' ones."""
    pytest.importorskip("mediapipe")
    import sphear_core.registration.pipeline as pl
    from sphear_core.geometry.rotations import euler_to_matrix
    from sphear_core.landmarks.template_facemesh import reliable_points
    from sphear_core.registration.prior import template_surface

    V, F, _, _ = template_surface(template)
    T = reliable_points(template)
    P0, info0 = pl.scan_landmarks_auto(V, F, template_points=T)
    assert info0["face_tilt_deg"] < pl.UPRIGHT_MIN_DEG and "upright" not in info0["orientation"]
    R = euler_to_matrix(np.radians([-35.0, 20.0, 0.0]), "XZY")  # x_scan = Rx(-35) @ Rz(20) @ x_upright
    first = []
    real = pl._scan_landmarks

    def keep_first(*args, **kw):
        first.append(real(*args, **kw))
        return first[-1]

    monkeypatch.setattr(pl, "_scan_landmarks", keep_first)
    P1, info1 = pl.scan_landmarks_auto(V @ R.T, F, template_points=T)
    assert "views rendered upright" in info1["orientation"], info1["orientation"]
    assert abs(info1["face_tilt_deg"] - np.degrees(np.arccos((np.trace(R) - 1) / 2))) < 5.0

    def off_mm(P):  # mean distance to the upright scan's landmarks, in the upright axes
        d = np.linalg.norm(P @ R - P0, axis=1)[:468]
        return float(np.nanmean(d) * 1e3)

    tilted = off_mm(first[0][0])
    assert off_mm(P1) < 1.5 and off_mm(P1) < 0.5 * tilted, (off_mm(P1), tilted)


@pytest.mark.parametrize("noise_mm, kept", [(2.0, True), (40.0, False)])
def test_the_upright_rerender_is_kept_when_it_is_still_a_face(template, noise_mm, kept, monkeypatch):
    """The re-render of a tilted face is kept when its landmarks are a face, even when they fit
    the template's points worse than the tilted views' ones (that RMS does not rank two readings
    of the same face), and refused when they are not a face. FaceMesh is replaced by fixed points:
    the tilted views see the template's points turned 39 degrees, the upright views see them
    with ``noise_mm`` of noise."""
    import sphear_core.registration.pipeline as pl
    from sphear_core.geometry.rotations import euler_to_matrix
    from sphear_core.landmarks.template_facemesh import reliable_points

    T = reliable_points(template)
    R = euler_to_matrix(np.radians([-30.0, 25.0, 0.0]), "XZY")  # x_scan = R @ x_upright
    noisy = T + np.random.default_rng(0).normal(0.0, noise_mm * 1e-3, T.shape)
    calls = []

    def fake(V, F, *options):
        calls.append(V)
        return (T @ R.T if len(calls) == 1 else noisy), {}

    monkeypatch.setattr(pl, "_scan_landmarks", fake)
    P, info = pl.scan_landmarks_auto(template.vertices, template.faces, template_points=T, correction=None)
    assert len(calls) == 2 and abs(info["face_tilt_deg"] - 39.0) < 3.0, info
    fit_u = pl.face_fit_mm(noisy, T)
    assert pl.face_fit_mm(T @ R.T, T) < 0.01 < fit_u  # the re-render always fits worse here
    if kept:
        assert fit_u < pl.FACE_FIT_MAX_MM
        assert "views rendered upright" in info["orientation"], info["orientation"]
        np.testing.assert_allclose(P @ R, noisy, atol=1e-9)  # back in the scan's axes
    else:
        assert fit_u > pl.FACE_FIT_MAX_MM
        assert "do not find a face" in info["orientation"], info["orientation"]
        np.testing.assert_allclose(P, T @ R.T, atol=1e-12)


@pytest.mark.mediapipe
def test_a_scan_without_a_face_is_refused_after_the_orientation_search(template):
    pytest.importorskip("mediapipe")
    from sphear_core.registration.pipeline import register

    V, F = _ico(n=4, r=0.1)
    with pytest.raises(InputError, match=r"only 0 usable skin landmarks.*no other axis-aligned orientation fits better"):
        register(V, F, template=template, steps=1)

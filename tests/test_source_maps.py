"""The template -> source maps of G's training data: fold detection and pruning, the MakeHuman scan, the committed maps."""

from __future__ import annotations

import numpy as np
import pytest

from sphear_core.registration.source_maps import folded_faces, map_points, prune_folds


@pytest.fixture(scope="module")
def mh(shared_data):
    from sphear_core.template.sources import load_makehuman

    return load_makehuman(shared_data)


def grid(n: int = 8):
    """A flat (n x n) vertex grid in the z = 0 plane, normals +z, and its triangles."""
    x, y = np.meshgrid(np.linspace(0, 0.07, n), np.linspace(0, 0.07, n))
    V = np.c_[x.ravel(), y.ravel(), np.zeros(n * n)]
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    F = np.r_[np.c_[a, b, d], np.c_[a, d, c]]
    return V, F


def identity_map(V, F):
    """Each vertex mapped onto a triangle of the same grid that has it as a corner (bary one-hot)."""
    tri = np.empty(len(V), np.int64)
    bary = np.zeros((len(V), 3))
    for f, face in enumerate(F):
        for k, v in enumerate(face):
            tri[v], bary[v] = f, np.eye(3)[k]
    return tri, bary


def test_a_fold_is_found_and_unmapped_with_a_ring_around_it():
    V, F = grid()
    tri, bary = identity_map(V, F)
    align = np.eye(4)
    assert not folded_faces(map_points(tri, bary, V, F), V, F, align).any()
    # carry vertex 27 (an interior one) two cells over: the faces around it turn over
    v = 27
    target = np.nonzero((F == v + 2).any(1))[0][0]
    tri[v], bary[v] = target, np.eye(3)[list(F[target]).index(v + 2)]
    bad = folded_faces(map_points(tri, bary, V, F), V, F, align)
    assert bad.any() and np.isin(v, F[bad])
    n_bad, n_pruned = prune_folds(tri, bary, V, F, V, F, align, rings=1)
    assert n_bad == bad.sum()
    ring = np.unique(F[np.isin(F, F[bad]).any(1)])
    assert set(np.nonzero(tri < 0)[0]) == set(ring) and n_pruned == len(ring)
    assert not folded_faces(map_points(tri, bary, V, F), V, F, align).any()


def test_a_collapsed_face_counts_and_a_similarity_does_not():
    V, F = grid()
    tri, bary = identity_map(V, F)
    align = np.eye(4)
    align[:3, :3] = 2.0 * np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]])  # source = template rotated, scaled x2
    align[:3, 3] = (0.1, 0.2, 0.3)
    P = (V - align[:3, 3]) @ np.linalg.inv(align[:3, :3]).T  # the template's grid in source coordinates
    assert not folded_faces(P, V, F, align).any()
    P2 = P.copy()
    f = F[10]
    P2[f[2]] = 0.999 * P2[f[0]] + 0.001 * P2[f[1]]  # face 10 nearly a segment
    assert folded_faces(P2, V, F, align)[10]
    P3 = P.copy()
    P3[5] = np.nan  # unmapped: never reported
    assert not folded_faces(P3, V, F, align).any()


def test_makehuman_scan_is_cut_at_the_template_neck_and_closed(template, mh):
    from sphear_core.geometry.makehuman import makehuman_alignment
    from sphear_core.ops.topology import boundary_loops
    from sphear_core.registration.source_maps import mh_scan

    V0, F0 = mh_scan(mh)
    V, F = mh_scan(mh, template)
    assert len(V) < len(V0) and not boundary_loops(F)
    align = makehuman_alignment(template, mh)
    cap = template.vertices[template.part_vertices("neck_cap")].astype(np.float64)
    c = cap.mean(0)
    n = np.linalg.svd(cap - c)[2][2]
    n = n if n @ (template.vertices.mean(0) - c) > 0 else -n
    X = V @ align[:3, :3].T + align[:3, 3]
    X0 = V0 @ align[:3, :3].T + align[:3, 3]
    # every kept vertex lies above the cap's plane (the fans that close the cut too: loop centroids)
    assert ((X - c) @ n > 0).all() and ((X0 - c) @ n < 0).any()


def test_committed_makehuman_map_is_the_spherical_registration_and_has_no_folds(template, mh):
    from sphear_core.geometry.cli import DEFAULT_MH_MAP
    from sphear_core.geometry.data import SourceMap

    m = SourceMap.load(DEFAULT_MH_MAP, template.hash)
    assert m.source_name == "makehuman_hm08"
    ns = template.n_skin_vertices
    assert (m.triangle[:ns] >= 0).mean() > 0.7
    P = map_points(m.triangle[:ns], m.bary[:ns], np.asarray(mh.vertices, np.float64), mh.triangles)
    rest = template.vertices[:ns].astype(np.float64)
    assert not folded_faces(P, rest, template.faces[template.skin_faces], m.alignment).any()


def test_makehuman_benchmark_target_has_its_ground_truth_on_the_scan(template, mh):
    """make_mh_target: a random hm08 mix, cut, closed and re-tessellated, its ground truth the map
    evaluated on the mix (on the scan's surface), a second map's ground truth alongside."""
    from sphear_core.geometry.cli import DEFAULT_MH_MAP
    from sphear_core.geometry.data import SourceMap
    from sphear_core.ops.proximity import ExactSurfaceProjector
    from sphear_core.registration.synthetic import make_mh_target

    m = SourceMap.load(DEFAULT_MH_MAP, template.hash)
    other = SourceMap(np.where(np.arange(len(m.triangle)) % 2 == 0, m.triangle, -1), m.bary, "half")
    t = make_mh_target(mh, template, m, np.random.default_rng(3), name="mh", other_maps={"half": other})
    again = make_mh_target(mh, template, m, np.random.default_rng(3), name="mh")
    assert np.array_equal(t.vertices, again.vertices) and t.info["macro"] == again.info["macro"]
    assert np.array_equal(t.gt_valid, m.mapped) and np.isnan(t.gt_vertices[~m.mapped]).all()
    gt = t.gt_vertices[t.gt_valid]
    d = ExactSurfaceProjector(t.vertices, t.faces).project(gt)[3]
    assert np.median(d) < 2e-4 and np.percentile(d, 95) < 1e-3, (np.median(d), np.percentile(d, 95))
    # not hm08's default head: the mix moved the face
    base = map_points(m.triangle, m.bary, np.asarray(mh.vertices, np.float64), mh.triangles)[t.gt_valid]
    assert np.linalg.norm(gt - base, axis=1).mean() > 2e-3
    # the head in hm08's topology comes from the same first draws (the benchmark's own-map scores rely on it)
    from sphear_core.geometry.makehuman import MakeHumanBlender
    from sphear_core.registration.synthetic import mh_head

    V = mh_head(MakeHumanBlender(mh), np.random.default_rng(3))[0].astype(np.float64)
    assert np.allclose(map_points(m.triangle, m.bary, V, mh.triangles)[t.gt_valid], gt)
    half_gt, half_valid = t.other_gt["half"]
    assert np.array_equal(half_valid, other.mapped) and np.allclose(half_gt[half_valid], t.gt_vertices[half_valid])
    noisy = make_mh_target(mh, template, m, np.random.default_rng(3), name="mh", variant="noise")
    assert 1e-4 < np.abs(noisy.vertices - t.vertices).std() < 3e-4
    holes = make_mh_target(mh, template, m, np.random.default_rng(3), name="mh", variant="holes")
    # three holes: under the chin and at both ears, where the ground truth of those parts lies
    from sphear_core.ops.topology import boundary_loops

    assert boundary_loops(t.faces) == []  # the clean target is closed
    loops = boundary_loops(holes.faces)
    assert len(loops) == 3, len(loops)
    rim = holes.vertices[np.concatenate(loops)]
    assert 0.5 * len(t.faces) < len(holes.faces) < 0.98 * len(t.faces)
    vp = template.vertex_part[: len(t.gt_vertices)]
    for part in ("ear_left", "ear_right"):
        ear = np.nanmean(t.gt_vertices[(vp == template.part_id(part)) & t.gt_valid], axis=0)
        assert np.linalg.norm(rim - ear, axis=1).min() < 0.02, part
        assert ExactSurfaceProjector(holes.vertices, holes.faces).project(ear[None])[3][0] > 5e-3, part
    with pytest.raises(ValueError, match="bumps"):
        make_mh_target(mh, template, m, np.random.default_rng(3), name="mh", variant="bumps")
    # with an expression: the same identity (drawn first), its mouth moved by the expression units
    # and the back of the head not; the ground truth stays on the scan
    expr = make_mh_target(mh, template, m, np.random.default_rng(3), name="mh", expression=True)
    assert expr.info["macro"] == t.info["macro"] and len(expr.info["expression"]) == 3
    V = mh_head(MakeHumanBlender(mh), np.random.default_rng(3), expression=True)[0].astype(np.float64)
    assert np.allclose(map_points(m.triangle, m.bary, V, mh.triangles)[expr.gt_valid], expr.gt_vertices[expr.gt_valid])
    assert t.info["expression"] == {}
    moved = np.linalg.norm(expr.gt_vertices - t.gt_vertices, axis=1)
    lips = np.intersect1d(template.part_vertices("lips"), np.nonzero(t.gt_valid)[0])
    scalp = np.intersect1d(template.part_vertices("scalp"), np.nonzero(t.gt_valid)[0])
    assert moved[lips].max() > 1e-3 and np.median(moved[scalp]) < 1e-4, (moved[lips].max(), np.median(moved[scalp]))
    d = ExactSurfaceProjector(expr.vertices, expr.faces).project(expr.gt_vertices[expr.gt_valid])[3]
    assert np.median(d) < 2e-4


def test_makehuman_expression_units_blend_by_ethnic_mix(mh):
    from sphear_core.errors import InputError
    from sphear_core.geometry.makehuman import MacroParams, MakeHumanBlender

    b = MakeHumanBlender(mh)
    units = b.expression_units
    assert "mouth-open" in units and "eye-left-closure" in units and len(units) >= 30
    w = b.expression_weights(MacroParams(african=0.25, asian=0.0, caucasian=0.75), {"mouth-open": 0.8})
    assert w == pytest.approx({"expression/units/african/mouth-open": 0.2, "expression/units/caucasian/mouth-open": 0.6})
    with pytest.raises(InputError, match="no expression unit 'smile'"):
        b.expression_weights(MacroParams(), {"smile": 1.0})


def test_data_cli_uses_the_committed_map_and_keeps_its_copy_on_resume(tmp_path, shared_data, caplog):
    from sphear_core.geometry.cli import DEFAULT_MH_MAP, make_data_main

    out = tmp_path / "data"
    args = ["--out", str(out), "--shared", str(shared_data), "--n-ict", "1", "--n-makehuman", "2", "--n-mixed", "0",
            "--expressions", "1"]
    assert make_data_main(args) == 0
    saved = out / "makehuman_map.npz"
    assert saved.read_bytes() == DEFAULT_MH_MAP.read_bytes()
    with caplog.at_level("WARNING"):
        assert make_data_main(args + ["--mh-map", "nricp"]) == 0  # resumed: the dataset's own map stays
    assert saved.read_bytes() == DEFAULT_MH_MAP.read_bytes()
    assert "is ignored" in caplog.text

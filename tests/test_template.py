"""Invariants of the embedded template head (issue: foundation and rigged template)."""

from __future__ import annotations

import numpy as np
import pytest

from sphear_core.geometry import lbs
from sphear_core.ops import face_normals, manifold_report
from sphear_core.template.parts import PART_NAMES, SKIN_PARTS


def test_skin_is_closed_manifold_genus0_of_the_right_size(template):
    skin = template.faces[template.skin_faces]
    rep = manifold_report(skin)
    assert 10_000 <= rep.n_vertices <= 14_000
    assert rep.euler == 2 and rep.components == 1
    assert rep.boundary_edges == 0 and rep.nonmanifold_edges == 0 and rep.inconsistent_edges == 0
    V = template.vertices.astype(np.float64)
    a, b, c = V[skin[:, 0]], V[skin[:, 1]], V[skin[:, 2]]
    volume = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6
    assert volume > 0.003  # outward orientation, head-sized (m^3)


def test_neck_cap_is_a_separate_face_set_and_skin_without_it_is_a_disk(template):
    cap = template.part_faces("neck_cap")
    assert len(cap) > 0
    open_skin = template.faces[np.setdiff1d(template.skin_faces, cap)]
    rep = manifold_report(open_skin)
    assert rep.euler == 1 and rep.boundary_edges > 0


def test_face_is_denser_than_scalp_and_neck(template):
    V = template.vertices.astype(np.float64)

    def edge(part):
        F = template.faces[template.part_faces(part)]
        e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
        return np.linalg.norm(V[e[:, 0]] - V[e[:, 1]], axis=1).mean()

    assert edge("lips") < 0.8 * edge("scalp")
    assert edge("face") < 0.7 * edge("neck")
    assert edge("face") < 0.7 * edge("scalp")


def test_every_vertex_and_face_has_a_part_label(template):
    assert template.part_names == PART_NAMES
    assert template.vertex_part.min() >= 0 and template.vertex_part.max() < len(PART_NAMES)
    assert template.face_part.min() >= 0 and template.face_part.max() < len(PART_NAMES)
    for name in PART_NAMES:
        assert len(template.part_faces(name)) > 0, name
        assert len(template.part_vertices(name)) > 0, name
    # a vertex's label is the label of one of its faces
    F, fp, vp = template.faces, template.face_part, template.vertex_part
    ok = np.zeros(template.n_vertices, bool)
    for k in range(3):
        np.logical_or.at(ok, F[:, k], fp == vp[F[:, k]])
    assert ok.all()


def test_eyeballs_fit_the_sockets(template):
    V = template.vertices.astype(np.float64)
    r = template.meta["eye_radius_m"]
    skin_v = np.unique(template.faces[template.skin_faces])
    for side in ("left", "right"):
        eye = template.part_faces(f"sclera_{side}", f"iris_{side}")
        rep = manifold_report(template.faces[eye])
        assert rep.closed_manifold and rep.euler == 2
        c = template.joint_positions[template.joint_names.index(f"eye_{side}")]
        d = np.linalg.norm(V[np.unique(template.faces[template.part_faces(f"sclera_{side}")])] - c, axis=1)
        assert np.allclose(d, r, atol=1e-4)
        # no skin vertex inside the eyeball, but the socket hugs it (within 4 mm)
        ds = np.linalg.norm(V[skin_v] - c, axis=1)
        assert ds.min() > r
        sock = np.unique(template.faces[template.part_faces(f"eye_socket_{side}")])
        assert np.linalg.norm(V[sock] - c, axis=1).min() < r + 4e-3
        # the cornea sits in front of the iris
        corn = V[template.part_vertices(f"cornea_{side}")]
        iris = V[template.part_vertices(f"iris_{side}")]
        assert corn[:, 2].max() > iris[:, 2].max() + 2e-3
    cl = template.joint_positions[template.joint_names.index("eye_left")]
    cr = template.joint_positions[template.joint_names.index("eye_right")]
    assert cl[0] > 0.02 and np.allclose(cl * [-1, 1, 1], cr, atol=1e-6)


def test_mouth_parts_sit_inside_the_mouth(template):
    V = template.vertices.astype(np.float64)
    ms = V[template.part_vertices("mouth_socket")]
    lo, hi = ms.min(0), ms.max(0)
    for part in ("teeth_upper", "teeth_lower", "gums_upper", "gums_lower", "tongue"):
        P = V[template.part_vertices(part)]
        assert (P >= lo - 2e-3).all() and (P <= hi + 2e-3).all(), part
    up = V[template.part_vertices("teeth_upper")][:, 1].mean()
    low = V[template.part_vertices("teeth_lower")][:, 1].mean()
    assert up > low
    lips = V[template.part_vertices("lips")]
    assert V[template.part_vertices("teeth_upper")][:, 2].max() < lips[:, 2].max()


def test_uvs_face_chart_contiguous_no_flips_no_overlaps(template):
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from sphear_core.template.uv import overlapping_faces, signed_uv_areas

    uv = template.uv.astype(np.float64)
    area = signed_uv_areas(uv, template.face_uv)
    assert (area > 0).all(), f"{(area <= 0).sum()} flipped or degenerate UV triangles"
    chart = template.arrays["face_chart_faces"]
    fuv = template.face_uv[chart]
    e = np.concatenate([fuv[:, [0, 1]], fuv[:, [1, 2]]])
    n = len(uv)
    ncomp, lab = connected_components(coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)), directed=False)
    assert len(np.unique(lab[fuv[:, 0]])) == 1, "face chart must be one contiguous chart"
    assert len(chart) > 0.5 * len(template.part_faces("face", "lips", "ear_left", "ear_right"))
    assert np.all(np.floor(uv[fuv].mean(1)[:, 0]) == 0)
    # parts live in their own tiles
    tile = np.floor(uv[template.face_uv].mean(1)[:, 0])
    for part, want in (("sclera_left", 2), ("iris_right", 2), ("teeth_upper", 3), ("tongue", 3), ("eyelashes_left", 4),
                       ("mouth_socket", 1), ("neck_cap", 1)):
        assert np.all(tile[template.part_faces(part)] == want), part
    inside = (uv[template.face_uv] - np.floor(uv[template.face_uv].mean(1, keepdims=True)[..., :1]) * [1, 0])
    assert inside.min() >= 0 and inside.max() <= 1
    bad, frac = overlapping_faces(uv, template.face_uv, 512)
    assert frac == 0.0 and len(bad) == 0


def test_rig_has_15_named_joints_in_topological_order(template):
    names = template.joint_names
    assert len(names) == 15
    for must in ("neck_base", "neck", "head", "jaw", "tongue_0", "tongue_1", "tongue_2", "eye_left", "eye_right",
                 "lid_upper_left", "lid_lower_left", "lid_upper_right", "lid_lower_right", "teeth_upper", "teeth_lower"):
        assert must in names
    par = template.joint_parents
    assert par[0] == -1 and all(0 <= p < j for j, p in enumerate(par) if j)
    J = template.joint_positions
    # the neck chain rises from the base to the head, the jaw pivots in front of the head joint
    assert J[names.index("neck_base"), 1] < J[names.index("neck"), 1] < J[names.index("head"), 1]
    assert J[names.index("jaw"), 2] > J[names.index("head"), 2]


def test_skinning_weights_sum_to_one_rigid_parts_and_smooth(template):
    W = template.weights.astype(np.float64)
    assert W.shape == (template.n_vertices, 15)
    assert np.allclose(W.sum(1), 1.0, atol=1e-5) and W.min() >= 0
    names = template.joint_names
    for side in ("left", "right"):
        for part in (f"sclera_{side}", f"iris_{side}", f"cornea_{side}"):
            v = template.part_vertices(part)
            assert np.all(W[v, names.index(f"eye_{side}")] == 1.0)
    assert np.all(W[template.part_vertices("teeth_upper"), names.index("teeth_upper")] == 1.0)
    assert np.all(W[template.part_vertices("teeth_lower"), names.index("teeth_lower")] == 1.0)
    # smooth on the skin: weights change little across any edge (but where the upper and lower
    # lips meet at the mouth corners, which must part when the jaw opens)
    F = template.faces[template.skin_faces]
    V0 = template.vertices.astype(np.float64)
    corners = template.landmark_points(V0, "68")[[48, 54]]
    F = F[np.linalg.norm(V0[F].mean(1)[:, None] - corners[None], axis=2).min(1) > 8e-3]
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    jump = np.abs(W[e[:, 0]] - W[e[:, 1]]).max(0)
    # the lids are only a few edges tall, so their falloff is the steepest; hard (nearest-joint)
    # weights would jump by 1.0
    limits = {"neck_base": 0.3, "neck": 0.3, "jaw": 0.45}
    for j, name in enumerate(names):
        assert jump[j] < limits.get(name, 0.7), f"{name}: weight jumps by {jump[j]:.2f} across a skin edge"


def _pose(template, **rot):
    r = np.zeros((1, template.n_joints, 3))
    for k, v in rot.items():
        r[0, template.joint_names.index(k)] = v
    out = lbs(template.vertices[None].astype(np.float64), template.joint_positions[None].astype(np.float64),
              template.joint_parents, r, template.weights.astype(np.float64))
    return out.vertices[0]


def test_rest_pose_is_identity_and_eye_rotation_moves_only_that_eye(template):
    V0 = template.vertices.astype(np.float64)
    assert np.abs(_pose(template) - V0).max() < 1e-7
    V = _pose(template, eye_left=[0.0, 0.4, 0.0])
    moved = np.nonzero(np.linalg.norm(V - V0, axis=1) > 1e-9)[0]
    allowed = template.part_vertices("sclera_left", "iris_left", "cornea_left")
    assert len(moved) > 0 and set(moved) <= set(allowed)


@pytest.mark.parametrize("pose, stretch", [
    # a 25-degree jaw swings the chin about 4 cm back toward the throat: the skin under the chin
    # compresses smoothly (no pose correctives), but must not fold or tear
    ({"jaw": [np.radians(25), 0, 0]}, (0.08, 5.0)),
    ({"neck": [0, np.radians(20), 0], "head": [0, np.radians(25), 0]}, (0.4, 2.5)),
    ({"lid_upper_left": [np.radians(25), 0, 0], "lid_upper_right": [np.radians(25), 0, 0]}, (0.3, 3.0)),
])
def test_posing_does_not_tear_or_fold_the_skin(template, pose, stretch):
    V0 = template.vertices.astype(np.float64)
    V = _pose(template, **pose)
    F = template.faces[template.skin_faces]
    # pure LBS must stretch and crimp the outer lips when the jaw opens (a pose corrective's
    # job): leave out the 12 mm around each commissure
    corners = template.landmark_points(V0, "68")[[48, 54]]
    near = np.linalg.norm(V0[F].mean(1)[:, None] - corners[None], axis=2).min(1) < 12e-3
    F = F[~near]
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    ratio = np.linalg.norm(V[e[:, 0]] - V[e[:, 1]], axis=1) / np.linalg.norm(V0[e[:, 0]] - V0[e[:, 1]], axis=1)
    assert stretch[0] < ratio.min() and ratio.max() < stretch[1], (ratio.min(), ratio.max())
    n0, n1 = face_normals(V0, F), face_normals(V, F)
    # every face turns by less than 90 degrees (no fold-over), allowing for the 45-degree head turn
    assert (n0 * n1).sum(1).min() > 0.0


def test_landmarks68_match_ict_within_1mm(template, ict):
    from sphear_core.template.validate import check_landmarks68

    err = check_landmarks68(template, ict)
    assert err.max() <= 1.0, err.max()


def test_landmark_groups_and_positions_are_plausible(template):
    lm = template.landmark_points(template.vertices, "478")
    g = template.landmark_groups
    for k in ("lips", "left_eye", "right_eye", "left_eyebrow", "right_eyebrow", "face_oval", "left_iris", "right_iris"):
        assert len(g[k]) > 0
    # subject's left is +x; brows above eyes above lips; nose tip (1) most forward of the face
    assert lm[g["left_eye"], 0].mean() > 0 > lm[g["right_eye"], 0].mean()
    assert lm[g["left_eyebrow"], 1].mean() > lm[g["left_eye"], 1].mean() > lm[g["lips"], 1].mean()
    assert lm[1, 2] > lm[g["lips"], 2].max()
    # iris landmarks lie on the irises
    f, _ = template.landmarks478
    assert np.all(template.face_part[f[468:473]] == template.part_id("iris_right"))
    assert np.all(template.face_part[f[473:478]] == template.part_id("iris_left"))
    assert np.all(np.isin(template.face_part[f[:468]], [template.part_id(p) for p in SKIN_PARTS]))


@pytest.mark.slow
@pytest.mark.mediapipe
def test_landmarks478_agree_with_facemesh_on_template_renders(template):
    pytest.importorskip("mediapipe")
    from sphear_core.template.validate import check_landmarks478

    chk = check_landmarks478(template)
    assert chk.detected_views >= 12
    assert chk.median_mm <= 5.0, chk.median_mm


def test_scalp_chart_maps_texels_to_surface_with_frames(template):
    face, bary, valid = template.scalp_texels(64)
    assert valid.mean() > 0.98
    assert np.all(np.isin(face[valid], template.part_faces("scalp")))
    assert np.allclose(bary[valid].sum(-1), 1.0, atol=1e-6)
    fr = template.surface_frames(template.vertices, face[valid], bary[valid])
    assert np.allclose(np.einsum("nij,nkj->nik", fr, fr), np.eye(3), atol=1e-5)
    tri = template.vertices[template.faces[face[valid]]].astype(np.float64)
    p = np.einsum("nk,nkd->nd", bary[valid], tri)
    centre = template.vertices[template.part_vertices("scalp")].mean(0) - [0, 0.05, 0]
    assert ((p - centre) * fr[:, 2]).sum(1).min() > 0  # normals point out of the head
    # +v runs from the nape (back, -z) to the forehead (+z); +u from the head's left (+x) to its right
    face8, bary8, valid8 = template.scalp_texels(8)
    assert valid8.all()
    p8 = np.einsum("ijk,ijkd->ijd", bary8, template.vertices[template.faces[face8]].astype(np.float64))
    assert p8[-1, :, 2].mean() > p8[0, :, 2].mean() + 0.05
    assert p8[:, 0, 0].mean() > p8[:, -1, 0].mean() + 0.05


def test_eyebrow_region_lies_above_the_eyes(template):
    m = template.arrays["eyebrow_mask"]
    assert m.sum() > 50
    V = template.vertices
    lm = template.landmark_points(V, "68")
    assert V[m, 1].min() > lm[36:48, 1].mean()


@pytest.mark.slow
def test_template_build_is_deterministic_and_matches_committed_asset(tmp_path, shared_data, template):
    import hashlib

    from sphear_core.template.build import main
    from sphear_core.template.template import load_template

    assert main(["--shared", str(shared_data), "--out", str(tmp_path)]) == 0
    built = (tmp_path / "template.npz").read_bytes()
    committed = template.path.read_bytes()
    if hashlib.sha256(built).hexdigest() == hashlib.sha256(committed).hexdigest():
        return
    # Not the same bytes: on another CPU, BLAS and SIMD round differently (seen on an AVX-512
    # Xeon, stop 16: one skinning weight 5e-10 apart, and 11 landmarks that lie exactly on an edge
    # attached to the face on its other side, 0.2 um apart). The topology must still be identical,
    # and every number the same to within that rounding.
    new, old = load_template(tmp_path / "template.npz"), template
    assert new.hash == old.hash and sorted(new.arrays) == sorted(old.arrays)
    for k, a in new.arrays.items():
        b = old.arrays[k]
        if k in ("landmarks478_face", "landmarks478_bary"):
            continue  # compared as positions below
        assert a.shape == b.shape and a.dtype == b.dtype, k
        if a.dtype.kind == "f":
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-6, err_msg=k)
        else:
            assert np.array_equal(a, b), k
    V = old.vertices.astype(np.float64)
    moved = np.linalg.norm(new.landmark_points(V, "478") - old.landmark_points(V, "478"), axis=1)
    assert moved.max() < 1e-6, moved.max()

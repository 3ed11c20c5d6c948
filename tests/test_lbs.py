"""Rotations and linear blend skinning: analytic truths, a naive reference, NumPy/torch parity."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from sphear_core.errors import InputError, ShapeError
from sphear_core.geometry import (
    EULER_ORDERS,
    axis_angle_to_matrix,
    batch_rigid_transform,
    euler_to_matrix,
    lbs,
    matrix_to_axis_angle,
    matrix_to_rotation_6d,
    rotation_6d_to_matrix,
    skinning,
    vertices_to_landmarks,
)

try:
    import torch

    from sphear_core.geometry import lbs_torch as lt
except ImportError:  # the NumPy half of this file still runs
    torch = None
    lt = None



def needs_torch(test):
    return pytest.mark.torch(pytest.mark.skipif(torch is None, reason="needs torch")(test))


def assert_close(actual, expected, atol: float, rtol: float = 0.0, what: str = "") -> None:
    """Like np.testing.assert_allclose, but names the largest difference and where it is."""
    a = np.asarray(actual.detach().cpu() if hasattr(actual, "detach") else actual, dtype=np.float64)
    e = np.asarray(expected.detach().cpu() if hasattr(expected, "detach") else expected, dtype=np.float64)
    assert a.shape == e.shape, f"{what}: shape {a.shape} != {e.shape}"
    diff = np.abs(a - e)
    excess = diff - (atol + rtol * np.abs(e))
    if excess.size and excess.max() > 0:
        idx = np.unravel_index(int(np.argmax(excess)), diff.shape)
        raise AssertionError(f"{what}: max |diff| {diff.max():.3g} (worst at {idx}: {a[idx]} vs {e[idx]}), "
                             f"atol {atol:g} rtol {rtol:g}")


def random_rig(seed: int, batch: int = 2, num_vertices: int = 30, num_joints: int = 5, dtype=np.float64,
               angle_scale: float = 1.0):
    """A seeded random rig: topologically ordered forest, sparse weights summing to 1."""
    rng = np.random.default_rng(seed)
    parents = np.array([-1] + [int(rng.integers(-1, j)) if j > 1 else 0 for j in range(1, num_joints)])
    joints = rng.normal(size=(batch, num_joints, 3))
    vertices = rng.normal(size=(batch, num_vertices, 3))
    rotations = rng.normal(size=(batch, num_joints, 3)) * angle_scale
    weights = rng.random((num_vertices, num_joints)) * (rng.random((num_vertices, num_joints)) < 0.5)
    weights[np.arange(num_vertices), rng.integers(0, num_joints, num_vertices)] += 0.5
    weights /= weights.sum(axis=1, keepdims=True)
    translation = rng.normal(size=(batch, 3))
    cast = [a.astype(dtype) for a in (vertices, joints, rotations, weights, translation)]
    return cast[0], cast[1], parents, cast[2], cast[3], cast[4]


def naive_lbs(vertices, joints, parents, rotations, weights, translation):
    """smplx-style reference, one loop per batch, joint and vertex, all in float64."""
    vertices, joints, rotations, weights = (np.asarray(a, np.float64) for a in (vertices, joints, rotations, weights))
    b, v = vertices.shape[:2]
    j = joints.shape[1]
    out = np.zeros((b, v, 3))
    out_joints = np.zeros((b, j, 3))
    for bi in range(b):
        world = []
        for k in range(j):
            local = np.eye(4)
            local[:3, :3] = Rotation.from_rotvec(rotations[bi, k]).as_matrix()
            p = parents[k]
            local[:3, 3] = joints[bi, k] - (joints[bi, p] if p >= 0 else 0.0)
            world.append(local if p < 0 else world[p] @ local)
        skin = []
        for k in range(j):
            rest = np.eye(4)
            rest[:3, 3] = -joints[bi, k]
            skin.append(world[k] @ rest)  # rest -> posed, smplx's "A"
            out_joints[bi, k] = world[k][:3, 3] + translation[bi]
        for vi in range(v):
            blend = sum(weights[vi, k] * skin[k] for k in range(j))
            out[bi, vi] = (blend @ np.append(vertices[bi, vi], 1.0))[:3] + translation[bi]
    return out, out_joints


# --------------------------------------------------------------------------------------------
# rotations


def test_axis_angle_matches_scipy_over_angles_from_zero_to_pi():
    rng = np.random.default_rng(0)
    axes = rng.normal(size=(64, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([[0.0, 1e-12, 1e-8, 1e-5, 1e-3, 0.1], np.linspace(0.2, np.pi, 58)])
    aa = axes * angles[:, None]
    assert_close(axis_angle_to_matrix(aa), Rotation.from_rotvec(aa).as_matrix(), 1e-14, what="float64")
    aa32 = aa.astype(np.float32)
    assert_close(axis_angle_to_matrix(aa32), Rotation.from_rotvec(aa32.astype(np.float64)).as_matrix(), 3e-7,
                 what="float32")
    assert axis_angle_to_matrix(aa.astype(np.float32)).dtype == np.float32


def test_zero_axis_angle_is_exactly_identity():
    for dtype in (np.float32, np.float64):
        r = axis_angle_to_matrix(np.zeros((4, 2, 3), dtype))
        assert r.shape == (4, 2, 3, 3) and r.dtype == dtype
        assert np.array_equal(r, np.broadcast_to(np.eye(3, dtype=dtype), r.shape))


def test_matrix_to_axis_angle_round_trips_near_zero_and_near_pi():
    rng = np.random.default_rng(1)
    axes = rng.normal(size=(60, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([[0.0, 1e-10, 1e-6, 1e-3], np.linspace(0.01, np.pi - 0.01, 46),
                             np.pi - np.array([1e-3, 1e-5, 1e-7, 1e-9, 0.0]), rng.uniform(0, np.pi, 5)])
    aa = axes * angles[:, None]
    back = matrix_to_axis_angle(Rotation.from_rotvec(aa).as_matrix())
    assert_close(axis_angle_to_matrix(back), Rotation.from_rotvec(aa).as_matrix(), 1e-12, what="same rotation")
    assert np.all(np.linalg.norm(back, axis=1) <= np.pi + 1e-12)
    not_pi = angles < np.pi - 1e-6  # at pi, +axis and -axis are the same rotation
    assert_close(back[not_pi], aa[not_pi], 1e-9, what="same vector")


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-10, 10, allow_nan=False), min_size=3, max_size=3))
def test_axis_angle_round_trip_property(values):
    aa = np.asarray(values)
    r = axis_angle_to_matrix(aa)
    assert_close(r @ r.T, np.eye(3), 1e-12, what="orthonormal")
    assert abs(np.linalg.det(r) - 1.0) < 1e-12
    assert_close(axis_angle_to_matrix(matrix_to_axis_angle(r)), r, 1e-9, what="round trip")


@pytest.mark.parametrize("order", EULER_ORDERS)
def test_euler_matches_scipy_in_every_order(order):
    rng = np.random.default_rng(2)
    angles = rng.uniform(-np.pi, np.pi, size=(20, 3))
    angles[0] = [0.3, np.pi / 2, -0.7]  # gimbal lock for Tait-Bryan orders
    angles[1] = [0.3, 0.0, -0.7]  # gimbal lock for proper Euler orders
    assert_close(euler_to_matrix(angles, order), Rotation.from_euler(order, angles).as_matrix(), 1e-14, what=order)


def test_euler_xyz_is_rx_ry_rz():
    a = np.array([0.1, 0.2, 0.3])
    rx, ry, rz = (axis_angle_to_matrix(np.eye(3)[k] * a[k]) for k in range(3))
    assert_close(euler_to_matrix(a, "XYZ"), rx @ ry @ rz, 1e-15)
    assert_close(euler_to_matrix(a, "xyz"), rz @ ry @ rx, 1e-15)
    with pytest.raises(InputError, match="order"):
        euler_to_matrix(a, "XXY")


def test_rotation_6d_round_trip_and_gram_schmidt():
    rng = np.random.default_rng(3)
    r = Rotation.random(10, random_state=4).as_matrix()
    assert_close(rotation_6d_to_matrix(matrix_to_rotation_6d(r)), r, 1e-14)
    d6 = rng.normal(size=(10, 6))
    m = rotation_6d_to_matrix(d6)
    assert_close(m @ np.swapaxes(m, 1, 2), np.broadcast_to(np.eye(3), m.shape), 1e-14, what="orthonormal")
    assert_close(np.linalg.det(m), np.ones(10), 1e-14, what="det")
    assert_close(m[:, 0], d6[:, :3] / np.linalg.norm(d6[:, :3], axis=1, keepdims=True), 1e-15, what="row 0")
    with pytest.raises(InputError, match="parallel"):
        rotation_6d_to_matrix(np.array([1.0, 0, 0, 2.0, 0, 0]))
    with pytest.raises(ShapeError, match=r"\(\.\.\., 6\)"):
        rotation_6d_to_matrix(np.zeros((3, 5)))


# --------------------------------------------------------------------------------------------
# skinning: analytic truths


def test_rest_pose_is_the_identity_bit_for_bit():
    for dtype in (np.float32, np.float64):
        v, j, par, _, w, _ = random_rig(5, dtype=dtype)
        w = (w * 1.00005).astype(dtype)  # weights off by 5e-5 must still not move anything
        out = lbs(v, j, par, np.zeros_like(j), w)
        assert out.vertices.dtype == dtype
        assert np.array_equal(out.vertices, v)
        assert np.array_equal(out.joints, j)
        assert np.array_equal(out.transforms, np.broadcast_to(np.eye(4, dtype=dtype), out.transforms.shape))
        mats = np.broadcast_to(np.eye(3, dtype=dtype), j.shape + (3,))
        assert np.array_equal(lbs(v, j, par, mats, w).vertices, v)


def test_single_joint_rotating_90_degrees_about_y():
    # Ry(90) takes +X to -Z; the joint sits at (0, 1, 0), so (1, 1, 0) goes to (0, 1, -1).
    verts = np.array([[[1.0, 1.0, 0.0], [0.0, 1.0, 0.0], [0.0, 3.0, 2.0]]], np.float32)
    joints = np.array([[[0.0, 1.0, 0.0]]], np.float32)
    rot = np.array([[[0.0, np.pi / 2, 0.0]]], np.float32)
    out = lbs(verts, joints, [-1], rot, np.ones((3, 1), np.float32))
    assert_close(out.vertices, [[[0.0, 1.0, -1.0], [0.0, 1.0, 0.0], [2.0, 3.0, 0.0]]], 1e-6)
    assert_close(out.joints, joints, 1e-7)
    moved = lbs(verts, joints, [-1], rot, np.ones((3, 1)), translation=[[0.5, 0.0, 0.0]])
    assert_close(moved.vertices, out.vertices + [0.5, 0.0, 0.0], 1e-6)
    assert_close(moved.transforms[0, 0, :3, 3], out.transforms[0, 0, :3, 3] + [0.5, 0, 0], 1e-6)


def test_two_joint_chain_composes_parent_and_child():
    # Root at the origin, child at (0, 1, 0), both rotate 90 degrees about +Z ((x, y) -> (-y, x)).
    joints = np.array([[[0.0, 0.0, 0.0], [0.0, 1.0, 0.0]]])
    verts = np.array([[[1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.5, 0.5, 0.0]]])
    weights = np.array([[1.0, 0.0], [0.0, 1.0], [0.5, 0.5]])
    rot = np.array([[[0.0, 0.0, np.pi / 2], [0.0, 0.0, np.pi / 2]]])
    out = lbs(verts, joints, [-1, 0], rot, weights)
    # child: (1,1,0) -> about (0,1,0) -> (0,2,0) -> about origin -> (-2,0,0); root: (1,0,0) -> (0,1,0)
    # (0.5, 0.5, 0) half on each: root alone gives (-0.5, 0.5, 0), the chain (-1.5, 0.5, 0); blend (-1, 0.5, 0)
    assert_close(out.vertices, [[[0.0, 1.0, 0.0], [-2.0, 0.0, 0.0], [-1.0, 0.5, 0.0]]], 1e-12)
    assert_close(out.joints, [[[0.0, 0.0, 0.0], [-1.0, 0.0, 0.0]]], 1e-12)
    # the transforms are rigid and map rest joints to posed joints
    t = out.transforms[0]
    assert_close(t[:, :3, :3] @ np.swapaxes(t[:, :3, :3], 1, 2), np.broadcast_to(np.eye(3), (2, 3, 3)), 1e-12)
    assert_close((t[:, :3, :3] @ joints[0][..., None])[..., 0] + t[:, :3, 3], out.joints[0], 1e-12)


def test_rotating_an_eye_joint_moves_only_the_eyeball():
    # toy head rig: neck(0) -> head(1) -> {jaw(2), eye_l(3), eye_r(4)}
    rng = np.random.default_rng(6)
    parents = [-1, 0, 1, 1, 1]
    joints = np.array([[[0, 0, 0], [0, 0.1, 0], [0, 0.12, 0.03], [0.03, 0.16, 0.07], [-0.03, 0.16, 0.07]]],
                      np.float32)
    skin = rng.normal(scale=0.05, size=(40, 3)) + [0, 0.15, 0]
    eye_l = joints[0, 3] + rng.normal(scale=0.012, size=(12, 3))
    eye_r = joints[0, 4] + rng.normal(scale=0.012, size=(12, 3))
    verts = np.concatenate([skin, eye_l, eye_r])[None].astype(np.float32)
    w = np.zeros((64, 5), np.float32)
    w[:40, :3] = rng.dirichlet(np.ones(3), size=40)
    w[40:52, 3] = 1.0
    w[52:, 4] = 1.0
    rot = np.zeros((1, 5, 3), np.float32)
    rot[0, 3] = [0.2, -0.4, 0.0]  # look left and down
    out = lbs(verts, joints, parents, rot, w)
    moved = np.any(out.vertices[0] != verts[0], axis=1)
    assert moved[40:52].all() and not moved[:40].any() and not moved[52:].any()
    # an eyeball is rigid: distances to its joint are kept
    assert_close(np.linalg.norm(out.vertices[0, 40:52] - joints[0, 3], axis=1),
                 np.linalg.norm(verts[0, 40:52] - joints[0, 3], axis=1), 1e-6)


def test_vectorised_lbs_matches_naive_reference_loop():
    for seed in range(3):
        v, j, par, rot, w, t = random_rig(seed, batch=3, num_vertices=20, num_joints=6)
        out = lbs(v, j, par, rot, w, t)
        ref_v, ref_j = naive_lbs(v, j, par, rot, w, t)
        assert_close(out.vertices, ref_v, 1e-12, what=f"vertices seed {seed}")
        assert_close(out.joints, ref_j, 1e-12, what=f"joints seed {seed}")
        posed_j, tr = batch_rigid_transform(axis_angle_to_matrix(rot), j, par)
        assert_close(skinning(v, w, tr) + t[:, None], ref_v, 1e-12, what="pure functions")


def test_float32_stays_float32_and_near_zero_angles_are_stable():
    v, j, par, rot, w, t = random_rig(7, dtype=np.float32, angle_scale=1e-7)
    out = lbs(v, j, par, rot, w, t)
    assert out.vertices.dtype == np.float32 and out.transforms.dtype == np.float32
    ref_v, _ = naive_lbs(v, j, par, rot, w, t)
    assert_close(out.vertices, ref_v, 1e-5)
    v, j, par, rot, w, t = random_rig(8, angle_scale=1e-9)
    assert_close(lbs(v, j, par, rot, w, t).vertices, naive_lbs(v, j, par, rot, w, t)[0], 1e-13)


def test_vertices_to_landmarks():
    rng = np.random.default_rng(9)
    verts = rng.normal(size=(2, 6, 3))
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    bary = np.array([[1.0, 0, 0], [0, 0, 1.0], [0.2, 0.3, 0.5]])
    out = vertices_to_landmarks(verts, faces, [0, 1, 1], bary)
    assert out.shape == (2, 3, 3)
    assert_close(out[:, 0], verts[:, 0], 1e-15)
    assert_close(out[:, 1], verts[:, 5], 1e-15)
    assert_close(out[:, 2], 0.2 * verts[:, 3] + 0.3 * verts[:, 4] + 0.5 * verts[:, 5], 1e-15)
    with pytest.raises(InputError, match="face_idx"):
        vertices_to_landmarks(verts, faces, [0, 2, 1], bary)
    with pytest.raises(ShapeError, match="bary"):
        vertices_to_landmarks(verts, faces, [0, 1], bary)


# --------------------------------------------------------------------------------------------
# skinning: explicit errors


def test_bad_inputs_raise_typed_errors():
    v, j, par, rot, w, t = random_rig(10)
    with pytest.raises(InputError, match="sum to 1"):
        lbs(v, j, par, rot, w * 1.01)
    w_neg = w.copy()
    w_neg[0, :2] = [-0.1, w_neg[0, 0] + w_neg[0, 1] + 0.1]
    with pytest.raises(InputError, match="non-negative"):
        lbs(v, j, par, rot, w_neg)
    with pytest.raises(InputError, match="after its parent"):
        lbs(v, j, [-1, 2, 0, 1, 1], rot, w)
    with pytest.raises(InputError, match="after its parent"):
        lbs(v, j, [-1, 0, 1, 1, -2], rot, w)
    bad_v = v.copy()
    bad_v[1, 3, 2] = np.nan
    with pytest.raises(InputError, match=r"vertices contains NaN.*\(1, 3, 2\)"):
        lbs(bad_v, j, par, rot, w)
    bad_r = rot.copy()
    bad_r[0, 1, 0] = np.inf
    with pytest.raises(InputError, match="rotations contains NaN"):
        lbs(v, j, par, bad_r, w)
    with pytest.raises(ShapeError, match="weights"):
        lbs(v, j, par, rot, w[:, :4])
    with pytest.raises(ShapeError, match="rotations"):
        lbs(v, j, par, rot[..., :2], w)
    with pytest.raises(ShapeError, match="joints"):
        lbs(v, j[:1], par, rot, w)
    with pytest.raises(ShapeError, match="parents"):
        lbs(v, j, par[:4], rot, w)
    with pytest.raises(ShapeError, match="parents must be an integer"):
        lbs(v, j, par.astype(float), rot, w)
    with pytest.raises(ShapeError, match="translation"):
        lbs(v, j, par, rot, w, t[:, :2])
    # validate=False skips value checks (for fitting loops) but never shape checks
    lbs(v, j, par, rot, w * 1.01, validate=False)
    with pytest.raises(ShapeError):
        lbs(v, j, par, rot, w[:, :4], validate=False)


# --------------------------------------------------------------------------------------------
# torch


@needs_torch
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("use_matrices", [False, True])
def test_torch_matches_numpy(dtype, use_matrices):
    v, j, par, rot, w, t = random_rig(11, batch=3, num_vertices=25, num_joints=6, dtype=dtype)
    rot[0, 2] = 0.0  # include a zero rotation
    if use_matrices:
        rot = axis_angle_to_matrix(rot)
    ref = lbs(v, j, par, rot, w, t)
    out = lt.lbs(*(torch.from_numpy(a) for a in (v, j)), torch.tensor(par),
                 *(torch.from_numpy(a) for a in (rot, w, t)))
    tol = 2e-6 if dtype == np.float32 else 1e-12
    for name, a, b in zip(ref._fields, out, ref, strict=True):
        assert a.dtype == torch.from_numpy(np.zeros(1, dtype)).dtype, name
        assert_close(a, b, tol, what=name)


@needs_torch
def test_torch_rotations_match_numpy():
    rng = np.random.default_rng(12)
    aa = rng.normal(size=(50, 3))
    aa[:3] = [[0, 0, 0], [1e-9, 0, 0], [np.pi, 0, 0]]
    r = axis_angle_to_matrix(aa)
    assert_close(lt.axis_angle_to_matrix(torch.from_numpy(aa)), r, 1e-14, what="aa -> R")
    assert_close(lt.matrix_to_axis_angle(torch.from_numpy(r)), matrix_to_axis_angle(r), 1e-12, what="R -> aa")
    for order in ("XYZ", "zyx", "YXY"):
        e = rng.normal(size=(5, 3))
        assert_close(lt.euler_to_matrix(torch.from_numpy(e), order), euler_to_matrix(e, order), 1e-14, what=order)
    d6 = rng.normal(size=(5, 6))
    assert_close(lt.rotation_6d_to_matrix(torch.from_numpy(d6)), rotation_6d_to_matrix(d6), 1e-14, what="6d")
    assert_close(lt.matrix_to_rotation_6d(torch.from_numpy(r)), matrix_to_rotation_6d(r), 0.0, what="to 6d")
    r32 = lt.axis_angle_to_matrix(torch.zeros(2, 3))
    assert r32.dtype == torch.float32 and torch.equal(r32, torch.eye(3).expand(2, 3, 3))


@needs_torch
def test_torch_lbs_gradcheck_in_float64():
    v, j, par, rot, w, t = random_rig(13, batch=2, num_vertices=6, num_joints=4)
    rot[1, 0] = 0.0  # the gradient at zero angle must be finite and right too
    inputs = [torch.from_numpy(a).requires_grad_(True) for a in (v, j, rot, w, t)]

    def f(v_, j_, r_, w_, t_):
        # gradcheck nudges zero weights below zero, so value checks are off here
        out = lt.lbs(v_, j_, par, r_, w_, t_, validate=False)
        return out.vertices, out.joints

    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-7)


@needs_torch
def test_torch_rotation_gradients_at_zero_and_pi():
    aa = torch.tensor([[0.0, 0.0, 0.0], [1e-5, -2e-5, 3e-5], [0.3, 0.2, -0.1]], dtype=torch.float64,
                      requires_grad=True)
    assert torch.autograd.gradcheck(lt.axis_angle_to_matrix, (aa,), eps=1e-7, atol=1e-8)
    r = torch.from_numpy(Rotation.from_rotvec([[0.1, 0.2, 0.3], [1.0, -2.0, 0.5], [0.0, 3.0, 0.0]]).as_matrix())
    assert torch.autograd.gradcheck(lt.matrix_to_axis_angle, (r.requires_grad_(True),), eps=1e-7, atol=1e-6)
    eye = torch.eye(3, dtype=torch.float64).expand(2, 3, 3).clone().requires_grad_(True)
    lt.matrix_to_axis_angle(eye).sum().backward()
    assert torch.isfinite(eye.grad).all()


@needs_torch
def test_torch_errors_and_landmarks():
    v, j, par, rot, w, t = (torch.from_numpy(a) if isinstance(a, np.ndarray) and a.dtype != np.int64 else a
                            for a in random_rig(14))
    with pytest.raises(InputError, match="sum to 1"):
        lt.lbs(v, j, par, rot, w * 1.01)
    with pytest.raises(InputError, match="after its parent"):
        lt.lbs(v, j, [-1, 2, 0, 1, 1], rot, w)
    with pytest.raises(ShapeError, match="weights"):
        lt.lbs(v, j, par, rot, w[:, :4])
    bad = v.clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(InputError, match="vertices contains NaN"):
        lt.lbs(bad, j, par, rot, w)
    rest = lt.lbs(v, j, par, torch.zeros_like(rot), w)
    assert torch.equal(rest.vertices, v)
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    bary = np.array([[0.2, 0.3, 0.5], [1.0, 0.0, 0.0]])
    assert_close(lt.vertices_to_landmarks(v, faces, [1, 0], torch.from_numpy(bary)),
                 vertices_to_landmarks(v.numpy(), faces, [1, 0], bary), 1e-15)


def test_geometry_imports_without_torch_or_bpy():
    code = ("import sys; sys.modules['torch'] = None; sys.modules['bpy'] = None\n"
            "import sphear_core.geometry, sphear_core.io.mesh, sphear_core.io.gltf\n"
            "import numpy as np\n"
            "out = sphear_core.geometry.lbs(np.zeros((1, 3, 3)), np.zeros((1, 1, 3)), [-1], np.zeros((1, 1, 3)),"
            " np.ones((3, 1)))\n"
            "assert 'torch' not in [m for m in sys.modules if sys.modules[m] is not None]\n")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)

"""Linear blend skinning in NumPy: forward kinematics, skinning and surface landmarks.

Pure functions after smplx's ``lbs.py`` (``lbs``, ``batch_rigid_transform``,
``vertices2landmarks``), with explicit errors instead of asserts. The torch twin with the
same names and signatures is :mod:`sphear_core.geometry.lbs_torch`.

A rig is a forest of joints given by ``parents`` (J,), where ``parents[j] == -1`` marks a
root and otherwise ``parents[j] < j``, so a single pass in index order visits each parent
before its children. Each joint rotates its subtree about its own *rest* position by a
local rotation expressed in rest-pose axes; the rest pose (all rotations zero) is exactly
the identity map.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from sphear_core._checks import as_index_array, check_shape
from sphear_core.errors import InputError, ShapeError
from sphear_core.geometry.rotations import axis_angle_to_matrix

__all__ = [
    "LbsOutput",
    "lbs",
    "batch_rigid_transform",
    "skinning",
    "vertices_to_landmarks",
    "check_parents",
    "check_weights",
    "WEIGHT_SUM_TOL",
]

#: How far each vertex's skinning weights may sum away from 1.
WEIGHT_SUM_TOL = 1e-4


class LbsOutput(NamedTuple):
    """What :func:`lbs` returns (a tuple, so ``v, j, t = lbs(...)`` also works).

    vertices: (B, V, 3) posed vertices.
    joints: (B, J, 3) posed joint positions.
    transforms: (B, J, 4, 4) per-joint skinning transforms taking rest-pose points to posed
        points (identity at rest), including ``translation``.
    """

    vertices: np.ndarray
    joints: np.ndarray
    transforms: np.ndarray


def _dtype(main) -> type:
    """Results follow the main array: float64 stays float64, anything else is float32."""
    return np.float64 if np.asarray(main).dtype == np.float64 else np.float32


def _finite(arr: np.ndarray, name: str) -> None:
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))
        raise InputError(f"{name} contains NaN or inf (first at index {tuple(bad[0])}, {len(bad)} entries)")


def check_parents(parents, num_joints: int | None = None) -> np.ndarray:
    """Return ``parents`` as an int64 (J,) array after checking it is a topologically ordered forest.

    Raises ShapeError for a wrong shape or dtype and InputError unless every entry is -1 or a
    smaller joint index.
    """
    par = np.asarray(parents)
    if par.ndim != 1 or (num_joints is not None and par.shape[0] != num_joints):
        want = "(J,)" if num_joints is None else f"({num_joints},)"
        raise ShapeError(f"parents must have shape {want}, got {par.shape}")
    if par.size and not np.issubdtype(par.dtype, np.integer):
        raise ShapeError(f"parents must be an integer array, got dtype {par.dtype}")
    par = par.astype(np.int64, copy=False)
    bad = np.nonzero((par < -1) | (par >= np.arange(par.shape[0])))[0]
    if bad.size:
        j = int(bad[0])
        raise InputError(
            f"parents must list each joint after its parent (-1 for a root, else parents[j] < j); "
            f"joint {j} has parent {int(par[j])}"
        )
    return par


def _rotation_matrices(rotations, batch: int, num_joints: int, dtype) -> np.ndarray:
    rot = np.asarray(rotations)
    if rot.ndim == 3 and rot.shape == (batch, num_joints, 3):
        return axis_angle_to_matrix(rot.astype(dtype, copy=False)).astype(dtype, copy=False)
    if rot.ndim == 4 and rot.shape == (batch, num_joints, 3, 3):
        return rot.astype(dtype, copy=False)
    raise ShapeError(
        f"rotations must be axis-angle ({batch}, {num_joints}, 3) or matrices ({batch}, {num_joints}, 3, 3), "
        f"got {rot.shape}"
    )


def batch_rigid_transform(rot_mats, joints, parents, *, validate: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Forward kinematics down the chain.

    rot_mats: (B, J, 3, 3) local rotation of each joint about its rest position.
    joints: (B, J, 3) rest joint positions.
    parents: (J,) parent indices, -1 for a root, parents[j] < j.
    Returns posed_joints (B, J, 3) and transforms (B, J, 4, 4), the rest-to-posed skinning
    transform of each joint.

    The transform of joint j is ``G_parent @ [R_j | c_j - R_j c_j]`` with ``c_j`` its rest
    position, which equals smplx's ``A = G_world - G_world @ c_j`` but stays exactly the
    identity when R_j = I (no rounding from adding and subtracting joint offsets).
    """
    rot = np.asarray(rot_mats)
    jnt = np.asarray(joints)
    dtype = _dtype(jnt)
    rot = rot.astype(dtype, copy=False)
    jnt = jnt.astype(dtype, copy=False)
    check_shape(jnt, "joints", (None, None, 3))
    b, j = jnt.shape[:2]
    check_shape(rot, "rot_mats", (b, j, 3, 3))
    par = check_parents(parents, j)
    if validate:
        _finite(rot, "rot_mats")
        _finite(jnt, "joints")

    local = np.zeros((b, j, 4, 4), dtype=dtype)
    local[:, :, :3, :3] = rot
    local[:, :, :3, 3] = jnt - np.einsum("bjmn,bjn->bjm", rot, jnt)
    local[:, :, 3, 3] = 1.0

    chain = [None] * j
    for k in range(j):
        p = par[k]
        chain[k] = local[:, k] if p < 0 else chain[p] @ local[:, k]
    transforms = np.stack(chain, axis=1) if j else local
    posed = np.einsum("bjmn,bjn->bjm", transforms[:, :, :3, :3], jnt) + transforms[:, :, :3, 3]
    return posed.astype(dtype, copy=False), transforms


def skinning(vertices, weights, transforms, *, validate: bool = True) -> np.ndarray:
    """Blend per-joint transforms into each vertex.

    vertices: (B, V, 3) rest vertices.
    weights: (V, J) skinning weights, non-negative, each row summing to 1 (within WEIGHT_SUM_TOL).
    transforms: (B, J, 4, 4) rest-to-posed transforms from :func:`batch_rigid_transform`.
    Returns (B, V, 3).

    Blends ``T_j - I`` rather than ``T_j``, so joints at rest contribute exactly zero and the
    small slack allowed in the weight sums never moves a vertex that no joint moves.
    """
    verts = np.asarray(vertices)
    w = np.asarray(weights)
    tr = np.asarray(transforms)
    dtype = _dtype(verts)
    verts, w, tr = (a.astype(dtype, copy=False) for a in (verts, w, tr))
    check_shape(verts, "vertices", (None, None, 3))
    b, v = verts.shape[:2]
    check_shape(tr, "transforms", (b, None, 4, 4))
    check_shape(w, "weights", (v, tr.shape[1]))
    if validate:
        _finite(verts, "vertices")
        _finite(tr, "transforms")
        check_weights(w)
    delta = tr[:, :, :3, :].copy()
    delta[:, :, :, :3] -= np.eye(3, dtype=dtype)
    blended = np.einsum("vj,bjmn->bvmn", w, delta)
    moved = np.einsum("bvmn,bvn->bvm", blended[..., :3], verts) + blended[..., 3]
    return (verts + moved).astype(dtype, copy=False)


def check_weights(weights, tol: float = WEIGHT_SUM_TOL) -> None:
    """Raise InputError unless the (V, J) weights are finite, non-negative and rows sum to 1 +- tol."""
    w = np.asarray(weights)
    _finite(w, "weights")
    if w.size and w.min() < 0:
        vi, ji = np.argwhere(w < 0)[0]
        raise InputError(f"weights must be non-negative; weights[{vi}, {ji}] = {w[vi, ji]:.3g}")
    err = np.abs(w.sum(axis=-1, dtype=np.float64) - 1.0)
    if err.size and err.max() > tol:
        vi = int(np.argmax(err))
        raise InputError(
            f"weights must sum to 1 per vertex (tolerance {tol:g}); vertex {vi} sums to "
            f"{w[vi].sum(dtype=np.float64):.6g} ({int((err > tol).sum())} vertices off)"
        )


def lbs(vertices, joints, parents, rotations, weights, translation=None, *, validate: bool = True) -> LbsOutput:
    """Pose a rigged mesh with linear blend skinning.

    vertices: (B, V, 3) rest vertices (already shaped / with expression offsets).
    joints: (B, J, 3) rest joint positions.
    parents: (J,) int, -1 for a root, parents[j] < j.
    rotations: (B, J, 3) axis-angle or (B, J, 3, 3) matrices, each joint's local rotation
        about its rest position in rest-pose axes.
    weights: (V, J) skinning weights, rows summing to 1 within WEIGHT_SUM_TOL.
    translation: (B, 3) global translation added after posing, or None.
    validate: check values (NaN/inf, weight sums); shapes and ``parents`` are always checked.
    Returns LbsOutput(vertices (B, V, 3), joints (B, J, 3), transforms (B, J, 4, 4)).

    Results are float64 when ``vertices`` is float64 and float32 otherwise (the other
    arrays are cast to match). Zero rotations and no translation return the input
    vertices exactly.
    """
    verts = np.asarray(vertices)
    jnt = np.asarray(joints)
    w = np.asarray(weights)
    dtype = _dtype(verts)
    verts, jnt, w = (a.astype(dtype, copy=False) for a in (verts, jnt, w))
    check_shape(verts, "vertices", (None, None, 3))
    b, v = verts.shape[:2]
    check_shape(jnt, "joints", (b, None, 3))
    j = jnt.shape[1]
    check_shape(w, "weights", (v, j))
    if validate:
        _finite(verts, "vertices")
        _finite(jnt, "joints")
        _finite(np.asarray(rotations), "rotations")
        check_weights(w)
    rot = _rotation_matrices(rotations, b, j, dtype)
    posed_joints, transforms = batch_rigid_transform(rot, jnt, parents, validate=False)
    posed = skinning(verts, w, transforms, validate=False)
    if translation is not None:
        t = np.asarray(translation).astype(dtype, copy=False)
        check_shape(t, "translation", (b, 3))
        if validate:
            _finite(t, "translation")
        posed = posed + t[:, None, :]
        posed_joints = posed_joints + t[:, None, :]
        transforms = transforms.copy()
        transforms[:, :, :3, 3] += t[:, None, :]
    return LbsOutput(posed, posed_joints, transforms)


def vertices_to_landmarks(vertices, faces, face_idx, bary, *, validate: bool = True) -> np.ndarray:
    """Points on the surface given as triangle index plus barycentric coordinates.

    vertices: (B, V, 3). faces: (F, 3) int. face_idx: (L,) int into faces.
    bary: (L, 3) barycentric weights of each face's three corners.
    Returns (B, L, 3): ``sum_k bary[l, k] * vertices[:, faces[face_idx[l], k]]``.
    """
    verts = np.asarray(vertices)
    bc = np.asarray(bary)
    dtype = _dtype(verts)
    verts, bc = verts.astype(dtype, copy=False), bc.astype(dtype, copy=False)
    check_shape(verts, "vertices", (None, None, 3))
    fc = as_index_array(faces, "faces", (None, 3), verts.shape[1])
    fi = as_index_array(face_idx, "face_idx", (None,), fc.shape[0])
    check_shape(bc, "bary", (fi.shape[0], 3))
    if validate:
        _finite(verts, "vertices")
        _finite(bc, "bary")
    corners = verts[:, fc[fi]]  # (B, L, 3 corners, 3 coords)
    return np.einsum("blkc,lk->blc", corners, bc).astype(dtype, copy=False)


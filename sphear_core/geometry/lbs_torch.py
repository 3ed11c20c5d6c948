"""Torch twins of :mod:`sphear_core.geometry.rotations` and :mod:`sphear_core.geometry.lbs`.

Same names, signatures and conventions, on tensors: differentiable (including at zero
angles, where the formulas switch to Taylor series), and device/dtype come from the
inputs (``vertices``, or ``joints`` for batch_rigid_transform) and are never stored. Importing this module imports torch; nothing in
``sphear_core`` imports it eagerly.

``validate=True`` checks values (NaN/inf, weight sums) at the cost of a device sync per
check; fitting loops that call ``lbs`` every step can pass ``validate=False``. Shapes and
``parents`` are always checked (they cost nothing).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from sphear_core.errors import InputError, ShapeError
from sphear_core.geometry.lbs import WEIGHT_SUM_TOL, check_parents
from sphear_core.geometry.rotations import _SMALL_ANGLE2, EULER_ORDERS

__all__ = [
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "euler_to_matrix",
    "rotation_6d_to_matrix",
    "matrix_to_rotation_6d",
    "LbsOutput",
    "lbs",
    "batch_rigid_transform",
    "skinning",
    "vertices_to_landmarks",
    "check_weights",
]


class LbsOutput(NamedTuple):
    """What :func:`lbs` returns; see :class:`sphear_core.geometry.lbs.LbsOutput`.

    vertices: (B, V, 3). joints: (B, J, 3). transforms: (B, J, 4, 4).
    """

    vertices: torch.Tensor
    joints: torch.Tensor
    transforms: torch.Tensor


def _shape(t: torch.Tensor, name: str, want: tuple) -> None:
    got = tuple(t.shape)
    if len(got) != len(want) or any(w is not None and g != w for g, w in zip(got, want, strict=True)):
        pretty = "(" + ", ".join("*" if w is None else str(w) for w in want) + ")"
        raise ShapeError(f"{name} must have shape {pretty}, got {got}")


def _tail(t: torch.Tensor, name: str, last: tuple[int, ...]) -> None:
    if t.ndim < len(last) or tuple(t.shape[t.ndim - len(last):]) != last:
        want = "(..., " + ", ".join(str(n) for n in last) + ")"
        raise ShapeError(f"{name} must have shape {want}, got {tuple(t.shape)}")


def _float(x, name: str, like: torch.Tensor | None = None) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        x = torch.as_tensor(np.asarray(x), device=None if like is None else like.device)
    if not torch.is_floating_point(x):
        x = x.to(torch.get_default_dtype() if like is None else like.dtype)
    return x


def _finite(t: torch.Tensor, name: str) -> None:
    ok = torch.isfinite(t.detach())
    if not bool(ok.all()):
        bad = torch.nonzero(~ok)
        raise InputError(f"{name} contains NaN or inf (first at index {tuple(bad[0].tolist())}, {len(bad)} entries)")


# --------------------------------------------------------------------------------------------
# rotations


def _sinc(t2: torch.Tensor) -> torch.Tensor:
    small = t2 < _SMALL_ANGLE2
    t = torch.sqrt(torch.where(small, torch.ones_like(t2), t2))
    return torch.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, torch.sin(t) / t)


def _skew(v: torch.Tensor) -> torch.Tensor:
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([torch.stack([o, -z, y], -1), torch.stack([z, o, -x], -1), torch.stack([-y, x, o], -1)], -2)


def axis_angle_to_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula: (..., 3) -> (..., 3, 3); exact identity and smooth gradients at zero."""
    aa = _float(axis_angle, "axis_angle")
    _tail(aa, "axis_angle", (3,))
    t2 = (aa * aa).sum(-1)
    a = _sinc(t2)[..., None, None]
    half = _sinc(t2 / 4.0)[..., None, None]
    k = _skew(aa)
    eye = torch.eye(3, dtype=aa.dtype, device=aa.device)
    return eye + a * k + 0.5 * half * half * (k @ k)


def matrix_to_axis_angle(matrix: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 3) axis-angle with angle in [0, pi]; see the NumPy version."""
    r = _float(matrix, "matrix")
    _tail(r, "matrix", (3, 3))
    v = 0.5 * torch.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1)
    c = (0.5 * (r[..., 0, 0] + r[..., 1, 1] + r[..., 2, 2] - 1.0)).clamp(-1.0, 1.0)
    s2 = (v * v).sum(-1)
    tiny = s2 < 1e-12
    s_safe = torch.sqrt(torch.where(tiny, torch.ones_like(s2), s2))
    theta = torch.atan2(torch.where(tiny, torch.zeros_like(s_safe), s_safe), c)
    # theta / sin(theta) -> 1 + s^2 / 6 as s -> 0 (theta ~ s there), written without sqrt(0).
    ratio = torch.where(tiny, 1.0 + s2 / 6.0, torch.atan2(s_safe, c) / s_safe)
    near_zero = v * ratio[..., None]

    eye = torch.eye(3, dtype=r.dtype, device=r.device)
    sym = 0.5 * (r + r.transpose(-1, -2)) - c[..., None, None] * eye
    diag = torch.diagonal(sym, dim1=-2, dim2=-1)
    k = diag.argmax(-1)
    col = torch.gather(sym, -1, k[..., None, None].expand(sym.shape[:-1] + (1,)))[..., 0]
    n2 = (col * col).sum(-1, keepdim=True)
    axis = col / torch.sqrt(torch.where(n2 > 0, n2, torch.ones_like(n2)))
    sign = torch.where((axis * v).sum(-1, keepdim=True) < 0, -torch.ones_like(n2), torch.ones_like(n2))
    large = axis * sign * theta[..., None]
    return torch.where((c < 0.0)[..., None], large, near_zero)


def _basic(axis: str, angle: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(angle), torch.sin(angle)
    o, i = torch.zeros_like(angle), torch.ones_like(angle)
    if axis == "X":
        rows = [[i, o, o], [o, c, -s], [o, s, c]]
    elif axis == "Y":
        rows = [[c, o, s], [o, i, o], [-s, o, c]]
    else:
        rows = [[c, -s, o], [s, c, o], [o, o, i]]
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


def euler_to_matrix(angles: torch.Tensor, order: str = "XYZ") -> torch.Tensor:
    """(..., 3) Euler angles -> (..., 3, 3); upper case intrinsic, lower case extrinsic (as scipy)."""
    ang = _float(angles, "angles")
    _tail(ang, "angles", (3,))
    if order not in EULER_ORDERS:
        raise InputError(f"order must be one of {EULER_ORDERS}, got {order!r}")
    mats = [_basic(ax.upper(), ang[..., n]) for n, ax in enumerate(order)]
    return mats[0] @ mats[1] @ mats[2] if order.isupper() else mats[2] @ mats[1] @ mats[0]


def rotation_6d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt; rows 0 and 1 come from the two 3-vectors.

    Unlike the NumPy version this does not raise on parallel vectors (that would need a
    device sync); the norms are clamped at 1e-12 instead, as in pytorch3d.
    """
    d = _float(d6, "d6")
    _tail(d, "d6", (6,))
    a1, a2 = d[..., :3], d[..., 3:]
    b1 = torch.nn.functional.normalize(a1, dim=-1, eps=1e-12)
    b2 = torch.nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1, eps=1e-12)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-2)


def matrix_to_rotation_6d(matrix: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 6): the first two rows, flattened."""
    r = _float(matrix, "matrix")
    _tail(r, "matrix", (3, 3))
    return r[..., :2, :].reshape(r.shape[:-2] + (6,))


# --------------------------------------------------------------------------------------------
# skinning


def _parents(parents, num_joints: int) -> list[int]:
    if isinstance(parents, torch.Tensor):
        parents = parents.detach().cpu().numpy()
    return check_parents(parents, num_joints).tolist()


def check_weights(weights: torch.Tensor, tol: float = WEIGHT_SUM_TOL) -> None:
    """Raise InputError unless the (V, J) weights are finite, non-negative and rows sum to 1 +- tol."""
    weights = weights.detach()
    _finite(weights, "weights")
    if weights.numel() and bool((weights < 0).any()):
        vi, ji = torch.nonzero(weights < 0)[0].tolist()
        raise InputError(f"weights must be non-negative; weights[{vi}, {ji}] = {float(weights[vi, ji]):.3g}")
    err = (weights.sum(-1, dtype=torch.float64) - 1.0).abs()
    if err.numel() and float(err.max()) > tol:
        vi = int(err.argmax())
        raise InputError(
            f"weights must sum to 1 per vertex (tolerance {tol:g}); vertex {vi} sums to "
            f"{float(weights[vi].sum(dtype=torch.float64)):.6g} ({int((err > tol).sum())} vertices off)"
        )


def batch_rigid_transform(rot_mats: torch.Tensor, joints: torch.Tensor, parents, *,
                          validate: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """Forward kinematics; see :func:`sphear_core.geometry.lbs.batch_rigid_transform`.

    rot_mats: (B, J, 3, 3). joints: (B, J, 3). parents: (J,) (list, array or tensor).
    Returns posed_joints (B, J, 3) and transforms (B, J, 4, 4).
    """
    jnt = _float(joints, "joints")
    rot = _float(rot_mats, "rot_mats", jnt)
    dtype = jnt.dtype
    rot, jnt = rot.to(dtype), jnt.to(dtype)
    _shape(jnt, "joints", (None, None, 3))
    b, j = jnt.shape[:2]
    _shape(rot, "rot_mats", (b, j, 3, 3))
    par = _parents(parents, j)
    if validate:
        _finite(rot, "rot_mats")
        _finite(jnt, "joints")

    offset = jnt - (rot @ jnt[..., None])[..., 0]
    top = torch.cat([rot, offset[..., None]], dim=-1)  # (B, J, 3, 4)
    bottom = torch.zeros((b, j, 1, 4), dtype=dtype, device=jnt.device)
    bottom[..., 0, 3] = 1.0
    local = torch.cat([top, bottom], dim=-2)

    chain: list[torch.Tensor] = []
    for k in range(j):
        p = par[k]
        chain.append(local[:, k] if p < 0 else chain[p] @ local[:, k])
    transforms = torch.stack(chain, dim=1) if j else local
    posed = (transforms[:, :, :3, :3] @ jnt[..., None])[..., 0] + transforms[:, :, :3, 3]
    return posed, transforms


def skinning(vertices: torch.Tensor, weights: torch.Tensor, transforms: torch.Tensor, *,
             validate: bool = True) -> torch.Tensor:
    """Blend transforms into vertices; see :func:`sphear_core.geometry.lbs.skinning`.

    vertices: (B, V, 3). weights: (V, J). transforms: (B, J, 4, 4). Returns (B, V, 3).
    """
    verts = _float(vertices, "vertices")
    w = _float(weights, "weights", verts)
    tr = _float(transforms, "transforms", verts)
    dtype = verts.dtype
    verts, w, tr = verts.to(dtype), w.to(dtype), tr.to(dtype)
    _shape(verts, "vertices", (None, None, 3))
    b, v = verts.shape[:2]
    _shape(tr, "transforms", (b, None, 4, 4))
    _shape(w, "weights", (v, tr.shape[1]))
    if validate:
        _finite(verts, "vertices")
        _finite(tr, "transforms")
        check_weights(w)
    delta = tr[:, :, :3, :] - torch.eye(3, 4, dtype=dtype, device=tr.device)
    blended = torch.einsum("vj,bjmn->bvmn", w, delta)
    return verts + (blended[..., :3] @ verts[..., None])[..., 0] + blended[..., 3]


def lbs(vertices: torch.Tensor, joints: torch.Tensor, parents, rotations: torch.Tensor, weights: torch.Tensor,
        translation: torch.Tensor | None = None, *, validate: bool = True) -> LbsOutput:
    """Linear blend skinning; see :func:`sphear_core.geometry.lbs.lbs` for the contract.

    vertices: (B, V, 3). joints: (B, J, 3). parents: (J,). rotations: (B, J, 3) axis-angle
    or (B, J, 3, 3). weights: (V, J). translation: (B, 3) or None.
    Returns LbsOutput(vertices (B, V, 3), joints (B, J, 3), transforms (B, J, 4, 4)) in the
    dtype and on the device of ``vertices`` (other tensors are cast to its dtype).
    """
    verts = _float(vertices, "vertices")
    jnt = _float(joints, "joints", verts)
    rot = _float(rotations, "rotations", verts)
    w = _float(weights, "weights", verts)
    dtype = verts.dtype
    verts, jnt, rot, w = (t.to(dtype) for t in (verts, jnt, rot, w))
    _shape(verts, "vertices", (None, None, 3))
    b, v = verts.shape[:2]
    _shape(jnt, "joints", (b, None, 3))
    j = jnt.shape[1]
    _shape(w, "weights", (v, j))
    if tuple(rot.shape) not in ((b, j, 3), (b, j, 3, 3)):
        raise ShapeError(f"rotations must be axis-angle ({b}, {j}, 3) or matrices ({b}, {j}, 3, 3), "
                         f"got {tuple(rot.shape)}")
    if validate:
        _finite(verts, "vertices")
        _finite(jnt, "joints")
        _finite(rot, "rotations")
        check_weights(w)
    if rot.ndim == 3:
        rot = axis_angle_to_matrix(rot)
    posed_joints, transforms = batch_rigid_transform(rot, jnt, parents, validate=False)
    posed = skinning(verts, w, transforms, validate=False)
    if translation is not None:
        t = _float(translation, "translation", verts).to(dtype)
        _shape(t, "translation", (b, 3))
        if validate:
            _finite(t, "translation")
        posed = posed + t[:, None, :]
        posed_joints = posed_joints + t[:, None, :]
        shift = torch.zeros((b, 1, 4, 4), dtype=dtype, device=t.device)
        shift[:, 0, :3, 3] = t
        transforms = transforms + shift
    return LbsOutput(posed, posed_joints, transforms)


def vertices_to_landmarks(vertices: torch.Tensor, faces, face_idx, bary: torch.Tensor, *,
                          validate: bool = True) -> torch.Tensor:
    """(B, V, 3), faces (F, 3), face_idx (L,), bary (L, 3) -> (B, L, 3) surface points."""
    verts = _float(vertices, "vertices")
    bc = _float(bary, "bary", verts)
    dtype = verts.dtype
    verts, bc = verts.to(dtype), bc.to(dtype)
    _shape(verts, "vertices", (None, None, 3))
    fc = _index(faces, "faces", (None, 3), verts.shape[1], verts.device)
    fi = _index(face_idx, "face_idx", (None,), fc.shape[0], verts.device)
    _shape(bc, "bary", (fi.shape[0], 3))
    if validate:
        _finite(verts, "vertices")
        _finite(bc, "bary")
    corners = verts[:, fc[fi]]  # (B, L, 3 corners, 3 coords)
    return torch.einsum("blkc,lk->blc", corners, bc)


def _index(x, name: str, shape: tuple, upper: int, device) -> torch.Tensor:
    t = x if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x))
    if t.numel() and (t.is_floating_point() or t.is_complex() or t.dtype == torch.bool):
        raise ShapeError(f"{name} must be an integer array, got dtype {t.dtype}")
    t = t.to(device=device, dtype=torch.long)
    _shape(t, name, shape)
    if t.numel() and (int(t.min()) < 0 or int(t.max()) >= upper):
        raise InputError(f"{name} has indices outside [0, {upper}): min {int(t.min())}, max {int(t.max())}")
    return t

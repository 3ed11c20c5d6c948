"""Rotation conversions in NumPy: axis-angle, matrices, Euler angles and the 6D form.

All functions take batched arrays with any leading shape ``(...)``. They compute in
float64 (rotations are small arrays) and return float64 for float64 input, float32 otherwise. The torch versions, with the same
names and signatures, live in :mod:`sphear_core.geometry.lbs_torch`.

Conventions:

- Matrices act on column vectors: ``x' = R @ x``.
- Axis-angle is ``angle * unit_axis`` with the angle in radians, right-handed.
- The 6D form is the first two *rows* of the matrix (the pytorch3d convention of
  Zhou et al., "On the Continuity of Rotation Representations", CVPR 2019).
"""

from __future__ import annotations

import numpy as np

from sphear_core.errors import InputError, ShapeError

__all__ = [
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "euler_to_matrix",
    "rotation_6d_to_matrix",
    "matrix_to_rotation_6d",
    "EULER_ORDERS",
]

# Below this squared angle sin(t)/t uses its Taylor series; the error there is < t^6/5040.
_SMALL_ANGLE2 = 1e-6

#: Every Euler order euler_to_matrix accepts: upper case = intrinsic (rotating axes),
#: lower case = extrinsic (fixed axes), as in scipy.spatial.transform.Rotation.from_euler.
EULER_ORDERS = tuple(
    o for o in (a + b + c for a in "XYZ" for b in "XYZ" for c in "XYZ") if o[0] != o[1] and o[1] != o[2]
) + tuple(
    o for o in (a + b + c for a in "xyz" for b in "xyz" for c in "xyz") if o[0] != o[1] and o[1] != o[2]
)


def _float(x, name: str, last: tuple[int, ...]) -> tuple[np.ndarray, type]:
    """``x`` as float64 after a shape check, and the dtype to return."""
    arr = np.asarray(x)
    dtype = np.float64 if arr.dtype == np.float64 else np.float32
    if arr.ndim < len(last) or arr.shape[arr.ndim - len(last):] != last:
        want = "(..., " + ", ".join(str(n) for n in last) + ")"
        raise ShapeError(f"{name} must have shape {want}, got {arr.shape}")
    return arr.astype(np.float64, copy=False), dtype


def _sinc(t2: np.ndarray) -> np.ndarray:
    """sin(t)/t as a function of t^2, exact to float precision down to t = 0."""
    small = t2 < _SMALL_ANGLE2
    t = np.sqrt(np.where(small, 1.0, t2))
    return np.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, np.sin(t) / t)


def _skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices [v]x with [v]x @ w = v x w."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = np.zeros_like(x)
    return np.stack([np.stack([o, -z, y], -1), np.stack([z, o, -x], -1), np.stack([-y, x, o], -1)], -2)


def axis_angle_to_matrix(axis_angle) -> np.ndarray:
    """Rodrigues' formula: (..., 3) axis-angle -> (..., 3, 3) rotation matrices.

    Written as ``I + sinc(t) K + sinc(t/2)^2 / 2 K^2`` with ``K = [axis_angle]x``, which has
    no cancellation and no division by the angle, so it is accurate at and near zero
    (a zero vector gives exactly the identity).
    """
    aa, dtype = _float(axis_angle, "axis_angle", (3,))
    t2 = np.sum(aa * aa, axis=-1)
    a = _sinc(t2)[..., None, None]
    half = _sinc(t2 / 4.0)[..., None, None]
    k = _skew(aa)
    eye = np.eye(3, dtype=aa.dtype)
    return (eye + a * k + 0.5 * half * half * (k @ k)).astype(dtype, copy=False)


def matrix_to_axis_angle(matrix) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 3) axis-angle with angle in [0, pi].

    Uses the antisymmetric part for angles below 90 degrees and the symmetric part above,
    so both the near-zero and the near-pi cases are accurate. At exactly pi either of the
    two equivalent axes may come back.
    """
    r, dtype = _float(matrix, "matrix", (3, 3))
    v = 0.5 * np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1)
    c = np.clip(0.5 * (r[..., 0, 0] + r[..., 1, 1] + r[..., 2, 2] - 1.0), -1.0, 1.0)
    s = np.linalg.norm(v, axis=-1)
    theta = np.arctan2(s, c)

    # Near zero: axis_angle = v * theta / sin(theta), and theta / sin(theta) -> 1 + theta^2 / 6.
    small = s < 1e-6
    ratio = np.where(small, 1.0 + theta * theta / 6.0, theta / np.where(small, 1.0, s))
    near_zero = v * ratio[..., None]

    # Large angles: (R + R^T) / 2 - cos(theta) I = (1 - cos(theta)) a a^T; take its largest column.
    sym = 0.5 * (r + np.swapaxes(r, -1, -2)) - c[..., None, None] * np.eye(3, dtype=r.dtype)
    diag = np.stack([sym[..., 0, 0], sym[..., 1, 1], sym[..., 2, 2]], -1)
    k = np.argmax(diag, axis=-1)
    col = np.take_along_axis(sym, k[..., None, None], axis=-1)[..., 0]
    norm = np.linalg.norm(col, axis=-1, keepdims=True)
    axis = col / np.where(norm > 0, norm, 1.0)
    sign = np.where(np.sum(axis * v, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    large = axis * sign * theta[..., None]

    return np.where((c < 0.0)[..., None], large, near_zero).astype(dtype, copy=False)


def _basic(axis: str, angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    o, i = np.zeros_like(angle), np.ones_like(angle)
    if axis == "X":
        rows = [[i, o, o], [o, c, -s], [o, s, c]]
    elif axis == "Y":
        rows = [[c, o, s], [o, i, o], [-s, o, c]]
    else:
        rows = [[c, -s, o], [s, c, o], [o, o, i]]
    return np.stack([np.stack(r, -1) for r in rows], -2)


def euler_to_matrix(angles, order: str = "XYZ") -> np.ndarray:
    """(..., 3) Euler angles in radians -> (..., 3, 3) rotation matrices.

    ``order`` upper case is intrinsic: ``"XYZ"`` gives ``Rx(a0) @ Ry(a1) @ Rz(a2)``
    (rotate about X, then about the new Y, then the new Z). Lower case is extrinsic about
    fixed axes: ``"xyz"`` gives ``Rz(a2) @ Ry(a1) @ Rx(a0)``. Both match
    ``scipy.spatial.transform.Rotation.from_euler(order, angles)``. See EULER_ORDERS.
    """
    ang, dtype = _float(angles, "angles", (3,))
    if order not in EULER_ORDERS:
        raise InputError(f"order must be one of {EULER_ORDERS}, got {order!r}")
    mats = [_basic(ax.upper(), ang[..., n]) for n, ax in enumerate(order)]
    if order.isupper():
        out = mats[0] @ mats[1] @ mats[2]
    else:
        out = mats[2] @ mats[1] @ mats[0]
    return out.astype(dtype, copy=False)


def rotation_6d_to_matrix(d6) -> np.ndarray:
    """(..., 6) -> (..., 3, 3): Gram-Schmidt on the two 3-vectors, which become rows 0 and 1.

    Raises InputError where the two vectors are (nearly) parallel or zero, because there
    the rotation is undefined.
    """
    d, dtype = _float(d6, "d6", (6,))
    a1, a2 = d[..., :3], d[..., 3:]
    n1 = np.linalg.norm(a1, axis=-1, keepdims=True)
    b1 = a1 / np.where(n1 > 0, n1, 1.0)
    u2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    n2 = np.linalg.norm(u2, axis=-1, keepdims=True)
    eps = 1e-6 if dtype == np.float32 else 1e-12
    bad = (n1[..., 0] <= eps) | (n2[..., 0] <= eps * np.maximum(1.0, np.linalg.norm(a2, axis=-1))) | ~np.isfinite(
        n1[..., 0] + n2[..., 0]
    )
    if np.any(bad):
        idx = tuple(np.argwhere(bad)[0])
        raise InputError(f"d6 has zero, parallel or non-finite vectors at index {idx} ({int(bad.sum())} entries)")
    b2 = u2 / n2
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-2).astype(dtype, copy=False)


def matrix_to_rotation_6d(matrix) -> np.ndarray:
    """(..., 3, 3) -> (..., 6): the first two rows, flattened."""
    r, dtype = _float(matrix, "matrix", (3, 3))
    return r[..., :2, :].reshape(r.shape[:-2] + (6,)).copy()

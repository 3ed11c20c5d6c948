"""Small argument checks shared by the public API (explicit errors, never assert)."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from sphear_core.errors import InputError, ShapeError


def as_float_array(x, name: str, shape: Sequence[int | None], dtype=np.float32) -> np.ndarray:
    """Return ``x`` as a finite float array whose shape matches ``shape`` (None = any).

    Raises ShapeError on a shape mismatch and InputError on NaN/inf, naming ``name``.
    """
    arr = np.asarray(x, dtype=dtype)
    check_shape(arr, name, shape)
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))
        raise InputError(f"{name} contains NaN or inf (first at index {tuple(bad[0])}, {len(bad)} entries)")
    return arr


def check_shape(arr, name: str, shape: Sequence[int | None]) -> None:
    """Raise ShapeError unless ``arr.shape`` matches ``shape`` (None matches any size)."""
    got = tuple(np.shape(arr))
    want = tuple(shape)
    if len(got) != len(want) or any(w is not None and g != w for g, w in zip(got, want, strict=True)):
        pretty = "(" + ", ".join("*" if w is None else str(w) for w in want) + ")"
        raise ShapeError(f"{name} must have shape {pretty}, got {got}")


def as_index_array(x, name: str, shape: Sequence[int | None], upper: int | None = None) -> np.ndarray:
    """Return ``x`` as an int64 array of the given shape with entries in [0, upper)."""
    arr = np.asarray(x)
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        raise ShapeError(f"{name} must be an integer array, got dtype {arr.dtype}")
    arr = arr.astype(np.int64, copy=False)
    check_shape(arr, name, shape)
    if arr.size and (arr.min() < 0 or (upper is not None and arr.max() >= upper)):
        raise InputError(f"{name} has indices outside [0, {upper}): min {arr.min()}, max {arr.max()}")
    return arr

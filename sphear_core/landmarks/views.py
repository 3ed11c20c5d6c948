"""Deterministic camera rings around a head for multi-view landmark detection."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from sphear_core._checks import as_float_array
from sphear_core.errors import InputError
from sphear_core.render.camera import Camera, look_at

__all__ = ["head_views", "ring_sizes"]


def ring_sizes(n: int, pitch_values_deg: Sequence[float]) -> list[int]:
    """Split ``n`` views over the pitch rings as evenly as possible, extras to the flattest rings."""
    pitches = np.asarray(pitch_values_deg, np.float64)
    sizes = np.full(len(pitches), n // len(pitches))
    order = np.argsort(np.abs(pitches), kind="stable")
    sizes[order[: n % len(pitches)]] += 1
    return sizes.tolist()


def head_views(
    center,
    radius_m: float,
    n: int = 16,
    *,
    yaw_range_deg: tuple[float, float] = (-70.0, 70.0),
    pitch_values_deg: Sequence[float] = (-20.0, 0.0, 20.0),
    width: int = 512,
    height: int = 512,
    fov_deg: float = 30.0,
    fill: float = 0.9,
) -> list[Camera]:
    """Cameras on rings of yaw x pitch around a head whose face looks toward +Z.

    Yaw 0 is straight in front (camera on +Z), positive yaw moves the camera toward +X; positive
    pitch raises the camera above the head centre (looking down). Each ring's yaws are spread evenly
    over ``yaw_range_deg`` (inclusive), so rings with different counts interleave. The distance makes
    a sphere of ``radius_m`` span ``fill`` of the field of view.

    Args:
        center: (3,) world point the cameras look at (the head centre), metres.
        radius_m: radius of a sphere enclosing the part of the head that should fill the frame.
        n: number of views, split over the rings by :func:`ring_sizes`.
    Returns:
        ``n`` cameras, ordered ring by ring (in ``pitch_values_deg`` order), yaw ascending.
    """
    c = as_float_array(center, "center", (3,), np.float64)
    if not np.isfinite(radius_m) or radius_m <= 0:
        raise InputError(f"radius_m must be positive, got {radius_m}")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise InputError(f"n must be a positive int, got {n!r}")
    if not len(pitch_values_deg):
        raise InputError("pitch_values_deg must not be empty")
    if not 0.0 < fill <= 1.0:
        raise InputError(f"fill must be in (0, 1], got {fill}")
    if any(abs(p) >= 90.0 for p in pitch_values_deg):
        raise InputError(f"pitch values must be within (-90, 90) degrees, got {list(pitch_values_deg)}")
    y0, y1 = (float(v) for v in yaw_range_deg)
    half = np.radians(fov_deg) / 2.0 * fill
    distance = float(radius_m) / np.sin(half)
    cams = []
    for pitch, size in zip(pitch_values_deg, ring_sizes(int(n), pitch_values_deg), strict=True):
        yaws = np.linspace(y0, y1, size) if size > 1 else np.array([(y0 + y1) / 2.0])
        p = np.radians(float(pitch))
        for yaw in np.radians(yaws):
            d = np.array([np.cos(p) * np.sin(yaw), np.sin(p), np.cos(p) * np.cos(yaw)])
            cams.append(look_at(c + distance * d, c, (0.0, 1.0, 0.0), fov_deg=fov_deg, width=width, height=height))
    return cams

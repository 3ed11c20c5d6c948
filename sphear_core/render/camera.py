"""Pinhole camera in the OpenCV convention: projection, look-at construction, JSON round-trip.

Camera frame: +x right, +y down, +z along the viewing direction; ``X_cam = R @ X_world + t`` and
``pixel = (K @ X_cam)[:2] / z``. Pixel column ``i`` covers ``[i, i + 1)`` and has its centre at
``u = i + 0.5``, so the image centre of a ``W x H`` camera is ``(W / 2, H / 2)`` and a MediaPipe
normalised coordinate times the image size is directly a pixel coordinate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sphear_core._checks import as_float_array
from sphear_core.errors import InputError

__all__ = ["Camera", "look_at"]


@dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole camera with its image size.

    Attributes:
        K: (3, 3) float64 intrinsics, ``K[2] == (0, 0, 1)``.
        R: (3, 3) float64 world->camera rotation (orthonormal, det +1).
        t: (3,) float64 world->camera translation.
        width, height: image size in pixels.
    """

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int

    def __post_init__(self) -> None:
        K = as_float_array(self.K, "K", (3, 3), np.float64).copy()
        R = as_float_array(self.R, "R", (3, 3), np.float64).copy()
        t = as_float_array(self.t, "t", (3,), np.float64).copy()
        if not np.allclose(K[2], (0.0, 0.0, 1.0)) or K[0, 0] <= 0 or K[1, 1] <= 0 or K[1, 0] != 0:
            raise InputError(f"K must be upper triangular with positive focal lengths and K[2] = (0, 0, 1), got {K.tolist()}")
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise InputError("R must be a rotation matrix (orthonormal, det +1)")
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
                raise InputError(f"{name} must be a positive int, got {value!r}")
            object.__setattr__(self, name, int(value))
        for arr in (K, R, t):
            arr.setflags(write=False)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)

    # ------------------------------------------------------------------ geometry
    @property
    def P(self) -> np.ndarray:
        """(3, 4) float64 projection matrix ``K @ [R | t]``."""
        return self.K @ np.concatenate([self.R, self.t[:, None]], axis=1)

    @property
    def center(self) -> np.ndarray:
        """(3,) float64 camera centre in world coordinates, ``-R.T @ t``."""
        return -self.R.T @ self.t

    @property
    def forward(self) -> np.ndarray:
        """(3,) float64 unit viewing direction (camera +z) in world coordinates."""
        return self.R[2].copy()

    def to_camera(self, points) -> np.ndarray:
        """World points (..., 3) -> camera-frame points (..., 3), float64."""
        pts = as_float_array(points, "points", (None,) * (np.ndim(points) - 1) + (3,), np.float64)
        return pts @ self.R.T + self.t

    def project(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Project world points.

        Args:
            points: (N, 3) or (B, N, 3) world coordinates.
        Returns:
            pixels: (..., 2) float64 pixel coordinates (centre of pixel i at i + 0.5); not meaningful
                where ``depth <= 0`` (points behind the camera).
            depth: (...) float64 camera-frame z.
        """
        if np.ndim(points) not in (2, 3):
            raise InputError(f"points must have shape (N, 3) or (B, N, 3), got {np.shape(points)}")
        cam = self.to_camera(points)
        h = cam @ self.K.T
        z = cam[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            pixels = h[..., :2] / h[..., 2:3]
        return pixels, z

    def ray_directions(self) -> np.ndarray:
        """(H, W, 3) float64 unit world-space directions of the rays through the pixel centres."""
        u = np.arange(self.width, dtype=np.float64) + 0.5
        v = np.arange(self.height, dtype=np.float64) + 0.5
        uu, vv = np.meshgrid(u, v)
        pix = np.stack([uu, vv, np.ones_like(uu)], axis=-1)
        d_cam = pix @ np.linalg.inv(self.K).T
        d = d_cam @ self.R  # R.T @ d for each ray
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def scaled(self, factor: int) -> Camera:
        """The same camera at ``factor`` times the resolution (for supersampling).

        With the pixel-centre convention, pixel ``i`` of this camera covers exactly the pixels
        ``factor * i ... factor * i + factor - 1`` of the scaled one.
        """
        if isinstance(factor, bool) or not isinstance(factor, (int, np.integer)) or factor < 1:
            raise InputError(f"factor must be a positive int, got {factor!r}")
        S = np.diag([float(factor), float(factor), 1.0])
        return Camera(S @ self.K, self.R, self.t, self.width * int(factor), self.height * int(factor))

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict:
        """JSON-safe dict (plain lists and ints)."""
        return {
            "K": self.K.tolist(),
            "R": self.R.tolist(),
            "t": self.t.tolist(),
            "width": self.width,
            "height": self.height,
        }

    @classmethod
    def from_dict(cls, d: dict) -> Camera:
        """Inverse of :meth:`to_dict`."""
        if not isinstance(d, dict):
            raise InputError(f"camera dict expected, got {type(d).__name__}")
        missing = {"K", "R", "t", "width", "height"} - set(d)
        if missing:
            raise InputError(f"camera dict is missing keys {sorted(missing)}")
        return cls(np.asarray(d["K"]), np.asarray(d["R"]), np.asarray(d["t"]), int(d["width"]), int(d["height"]))

    def __repr__(self) -> str:
        c = np.round(self.center, 4).tolist()
        return f"Camera({self.width}x{self.height}, f={self.K[0, 0]:.1f}px, center={c})"


def look_at(
    eye,
    target,
    up=(0.0, 1.0, 0.0),
    *,
    focal_px: float | None = None,
    fov_deg: float | None = None,
    width: int = 512,
    height: int = 512,
) -> Camera:
    """A camera at ``eye`` looking at ``target`` with ``up`` pointing up in the image.

    Args:
        eye, target, up: (3,) world coordinates / direction.
        focal_px: focal length in pixels; or
        fov_deg: full field of view across the image's smaller side (default 30 degrees when
            neither is given). Pass at most one of the two.
        width, height: image size in pixels. The principal point is the image centre.
    Returns:
        Camera whose ``project(target)`` is ``(width / 2, height / 2)``.
    """
    eye = as_float_array(eye, "eye", (3,), np.float64)
    target = as_float_array(target, "target", (3,), np.float64)
    up = as_float_array(up, "up", (3,), np.float64)
    for name, value in (("width", width), ("height", height)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
            raise InputError(f"{name} must be a positive int, got {value!r}")
    if focal_px is not None and fov_deg is not None:
        raise InputError("pass focal_px or fov_deg, not both")
    if focal_px is None:
        fov = 30.0 if fov_deg is None else float(fov_deg)
        if not 0.0 < fov < 180.0:
            raise InputError(f"fov_deg must be in (0, 180), got {fov}")
        focal_px = 0.5 * min(width, height) / np.tan(np.radians(fov) / 2.0)
    focal_px = float(focal_px)
    if not np.isfinite(focal_px) or focal_px <= 0:
        raise InputError(f"focal_px must be positive, got {focal_px}")
    forward = target - eye
    norm = np.linalg.norm(forward)
    if norm < 1e-12:
        raise InputError("eye and target coincide")
    forward = forward / norm
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9 * max(np.linalg.norm(up), 1e-300):
        raise InputError(f"up {up.tolist()} is parallel to the viewing direction {forward.tolist()}")
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    K = np.array([[focal_px, 0.0, width / 2.0], [0.0, focal_px, height / 2.0], [0.0, 0.0, 1.0]])
    return Camera(K, R, -R @ eye, width, height)

"""478 FaceMesh landmarks on a 3D head: render views, detect in each, reject occluded views, triangulate.

The result keeps the per-view 2D detections, visibility and cameras so a later step (e.g. the
refinement on the surface through a scan's sphere embedding) can start from them.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from sphear_core._checks import as_float_array, as_index_array, check_shape
from sphear_core.errors import InputError, ShapeError
from sphear_core.landmarks.facemesh import N_FACEMESH_LANDMARKS, FaceMeshDetector, detect_facemesh
from sphear_core.landmarks.triangulate import Triangulation, triangulate
from sphear_core.landmarks.views import head_views
from sphear_core.render.camera import Camera
from sphear_core.render.raster import rasterize
from sphear_core.render.shade import contact_sheet, downsample, draw_points, shade_fragments

__all__ = [
    "SKIN_RGB",
    "MultiViewLandmarks",
    "render_views",
    "default_views",
    "landmark_lights",
    "occluded_views",
    "detect_landmarks_multiview",
    "landmark_contact_sheet",
    "axis_orientations",
    "orientation_name",
    "find_orientation",
]

log = logging.getLogger(__name__)

SKIN_RGB = (0.80, 0.62, 0.52)
_BACKGROUND = (0.42, 0.45, 0.5)
# camera frame (x right, y down, z forward): a key light above the camera and two equal side fills
_LIGHTS_CAM = np.array([[0.0, -0.55, -1.0], [-0.7, -0.1, -1.0], [0.7, -0.1, -1.0]])
_LIGHT_INTENSITIES = np.array([0.7, 0.15, 0.15])
LANDMARK_LIGHTS = "symmetric: key above the camera, two equal side fills"


def landmark_lights(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Lights of the detector's renders: ``(directions (3, 3) toward the lights, intensities (3,))``.

    Mirror-symmetric about the view's vertical plane. The renderer's default (an upper-left key, a
    weaker right fill) leaves one side of the face darker, and FaceMesh misplaces that side's face
    oval: on the template, 29 of the 41 points more than 10 mm from their definition were on the
    dim side. With these lights 19 points are that far off (mean offset 4.02 -> 3.31 mm), and the
    automatic landmarks of three benchmark targets (clean neutral, expression, noisy) are 2.72 /
    2.71 / 2.63 mm from ground truth instead of 2.82 / 3.01 / 3.20 mm, on more usable points.
    """
    d = _LIGHTS_CAM / np.linalg.norm(_LIGHTS_CAM, axis=1, keepdims=True)
    return d @ camera.R, _LIGHT_INTENSITIES.copy()


@dataclass(frozen=True, eq=False)
class MultiViewLandmarks:
    """Landmarks of one mesh from C rendered views.

    Attributes:
        points3d: (478, 3) float32 triangulated landmarks, NaN where not valid.
        valid: (478,) bool.
        points2d: (C, 478, 2) float64 FaceMesh detections per view (NaN rows where none).
        detected: (C,) bool, True where FaceMesh found a face in the view.
        visible: (C, 478) bool, detected and not self-occluded (the views given to the final solve).
        triangulation: the final :class:`Triangulation` (its ``inlier`` marks the views it kept).
        cameras: the C cameras.
        images: C rendered (H, W, 3) uint8 views.
    """

    points3d: np.ndarray
    valid: np.ndarray
    points2d: np.ndarray
    detected: np.ndarray
    visible: np.ndarray
    triangulation: Triangulation
    cameras: list[Camera]
    images: list[np.ndarray]


def _render(vertices, faces, cameras, *, vertex_colors, uv, face_uv, texture, base_color, background, supersample):
    """Shaded uint8 views and (H, W) float32 depth maps (nearest surface per output pixel)."""
    if isinstance(supersample, bool) or not isinstance(supersample, (int, np.integer)) or supersample < 1:
        raise InputError(f"supersample must be a positive int, got {supersample!r}")
    V = as_float_array(vertices, "vertices", (None, 3), np.float64)
    F = as_index_array(faces, "faces", (None, 3), upper=len(V))
    if isinstance(cameras, Camera) or not len(cameras) or not all(isinstance(c, Camera) for c in cameras):
        raise InputError("cameras must be a non-empty sequence of Camera")
    images, depths = [], []
    k = int(supersample)
    for cam in cameras:
        hi = cam.scaled(k) if k > 1 else cam
        frags = rasterize(V, F, hi)
        light_dirs, light_intensities = landmark_lights(hi)
        img = shade_fragments(
            frags, V, hi, vertex_colors=vertex_colors, uv=uv, face_uv=face_uv, texture=texture,
            base_color=base_color, background=background, light_dirs=light_dirs,
            light_intensities=light_intensities,
        )
        images.append((np.clip(downsample(img, k), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8))
        depth = frags.depth[0::k, 0::k].copy()
        for dy in range(k):
            for dx in range(k):
                np.minimum(depth, frags.depth[dy::k, dx::k], out=depth)
        depths.append(depth)
    return images, depths


def render_views(
    vertices,
    faces,
    cameras: Sequence[Camera],
    *,
    vertex_colors=None,
    uv=None,
    face_uv=None,
    texture=None,
    base_color=SKIN_RGB,
    background=_BACKGROUND,
    supersample: int = 2,
) -> list[np.ndarray]:
    """Shaded renders for the landmark detector, lit by :func:`landmark_lights`.

    Args:
        vertices: (V, 3) metres; faces: (F, 3) int.
        cameras: C cameras.
        vertex_colors / uv, face_uv, texture / base_color: surface colour (see
            :func:`sphear_core.render.shade.shade`); by default a uniform skin tone.
        background: (3,) RGB in [0, 1].
        supersample: antialiasing factor.
    Returns:
        C images, (H, W, 3) uint8 RGB.
    """
    images, _ = _render(
        vertices, faces, cameras, vertex_colors=vertex_colors, uv=uv, face_uv=face_uv, texture=texture,
        base_color=base_color, background=background, supersample=supersample,
    )
    return images


def default_views(
    vertices, n: int = 16, *, width: int = 512, height: int = 512, max_radius_m: float = 0.15
) -> list[Camera]:
    """:func:`head_views` framing the head of a mesh (V, 3) in SPHEAR axes (metres, +Y up).

    The framed sphere has radius ``min(half the largest bounding-box side, max_radius_m)`` and
    sits as high as it can inside the bounding box, so necks and shoulders do not shrink the face.
    """
    return head_views(*_head_frame(vertices, max_radius_m), n, width=width, height=height)


def _head_frame(vertices, max_radius_m: float = 0.15) -> tuple[np.ndarray, float]:
    """(centre (3,), radius) of the sphere :func:`default_views` frames."""
    V = as_float_array(vertices, "vertices", (None, 3), np.float64)
    if not len(V):
        raise InputError("vertices is empty")
    lo, hi = V.min(axis=0), V.max(axis=0)
    radius = min(0.5 * float(np.max(hi - lo)), float(max_radius_m))
    if radius <= 0:
        raise InputError("vertices span no volume")
    cy = max(0.5 * (lo[1] + hi[1]), hi[1] - radius)
    top = V[V[:, 1] >= cy - radius]
    center = 0.5 * (top.min(axis=0) + top.max(axis=0))
    center[1] = cy
    return center, radius


def axis_orientations() -> list[np.ndarray]:
    """The 24 rotations that take a scan's axes onto SPHEAR's (+Y up, face toward +Z), each a
    (3, 3) matrix ``R`` with ``x_sphear = R @ x_scan``: the identity first, then the scans whose
    up is +Z (Blender's, many scanners'), then the rest. Row 1 of ``R`` is the scan's up, row 2 its front."""
    axes = [np.eye(3)[i] * s for i in range(3) for s in (1.0, -1.0)]
    out = []
    for up in axes:
        for front in axes:
            if abs(up @ front) > 0.5:
                continue
            out.append(np.stack([np.cross(up, front), up, front]))
    return sorted(out, key=lambda R: (not np.allclose(R, np.eye(3)), not np.allclose(R[1], [0, 0, 1]),
                                      not np.allclose(R[1], [0, 1, 0])))


def orientation_name(R: np.ndarray) -> str:
    """A rotation from :func:`axis_orientations` in words: the scan's up and front axes."""
    def axis(v):
        i = int(np.argmax(np.abs(v)))
        return f"{'+' if v[i] > 0 else '-'}{'XYZ'[i]}"

    return f"up {axis(R[1])}, face toward {axis(R[2])}"


def find_orientation(
    vertices,
    faces,
    score: Callable[[np.ndarray], float],
    *,
    accept: float,
    orientations: Sequence[np.ndarray] | None = None,
    n_probe: int = 3,
    detector: FaceMeshDetector | None = None,
    **render_options,
) -> tuple[np.ndarray | None, float]:
    """Search ``orientations`` (default :func:`axis_orientations`) for the one in which FaceMesh
    finds the face: each is rotated into SPHEAR axes, shown in ``n_probe`` frontal views (yaw
    -40 .. 40 degrees, no pitch, 384 px) and its landmarks triangulated; ``score(points3d)``
    (478, 3, NaN where not triangulated; lower is better, inf for no face) rates them. The first
    scoring at most ``accept`` wins, else the best. FaceMesh also "finds" an upright face in an
    upside-down head (its eyes on the mouth), so the score must judge the 3D landmarks, not the
    detections.

    ``render_options``: vertex_colors, uv, face_uv, texture, base_color, background (see
    :func:`render_views`). Returns ``(R, its score)``; R None when no orientation scored finite.
    """
    V = as_float_array(vertices, "vertices", (None, 3), np.float64)
    own = detector is None
    detector = FaceMeshDetector() if own else detector
    best, best_score = None, np.inf
    try:
        for R in axis_orientations() if orientations is None else orientations:
            Vr = V @ np.asarray(R, np.float64).T
            center, radius = _head_frame(Vr)
            cams = head_views(center, radius, n_probe, pitch_values_deg=(0.0,), yaw_range_deg=(-40.0, 40.0),
                              width=384, height=384)
            mv = detect_landmarks_multiview(Vr, faces, cams, supersample=1, detector=detector, **render_options)
            sc = float(score(np.where(mv.valid[:, None], mv.points3d, np.nan))) if mv.detected.sum() >= 2 else np.inf
            log.debug("orientation %s: %d of %d probe views found a face, score %.4g", orientation_name(R),
                      int(mv.detected.sum()), n_probe, sc)
            if sc < best_score:
                best, best_score = np.asarray(R, np.float64), sc
            if sc <= accept:
                break
    finally:
        if own:
            detector.close()
    return best, best_score


def occluded_views(points3d, cameras: Sequence[Camera], depths: Sequence[np.ndarray], tol_m: float) -> np.ndarray:
    """(C, N) bool: the point (N, 3) lies more than ``tol_m`` behind the depth map (H, W) of view c.

    Points that are NaN, behind the camera or outside the image are not marked occluded.
    """
    X = np.asarray(points3d, np.float64)
    check_shape(X, "points3d", (None, 3))
    if len(depths) != len(cameras):
        raise ShapeError(f"{len(depths)} depth maps for {len(cameras)} cameras")
    occ = np.zeros((len(cameras), len(X)), bool)
    finite = np.all(np.isfinite(X), axis=1)
    for c, (cam, depth) in enumerate(zip(cameras, depths, strict=True)):
        if depth.shape != (cam.height, cam.width):
            raise ShapeError(f"depth map {c} is {depth.shape}, camera is {cam.height}x{cam.width}")
        pix, z = cam.project(np.where(finite[:, None], X, 0.0))
        with np.errstate(invalid="ignore"):
            ix = np.floor(pix[:, 0])
            iy = np.floor(pix[:, 1])
        inside = finite & (z > 0) & (ix >= 0) & (ix < cam.width) & (iy >= 0) & (iy < cam.height)
        zb = np.full(len(X), np.inf)
        zb[inside] = depth[iy[inside].astype(np.int64), ix[inside].astype(np.int64)]
        occ[c] = inside & (z > zb + tol_m)
    return occ


def detect_landmarks_multiview(
    vertices,
    faces,
    cameras: Sequence[Camera] | None = None,
    *,
    vertex_colors=None,
    uv=None,
    face_uv=None,
    texture=None,
    base_color=SKIN_RGB,
    background=_BACKGROUND,
    supersample: int = 2,
    detector: FaceMeshDetector | None = None,
    occlusion_tol_m: float = 0.01,
    min_views: int = 2,
    loss: str = "soft_l1",
    f_scale_px: float = 2.0,
) -> MultiViewLandmarks:
    """Find the 478 FaceMesh landmarks on a mesh (face toward +Z, metres).

    Steps: render ``cameras`` (default :func:`default_views`, 16 views), run FaceMesh per view,
    triangulate with every detecting view, mark a view occluded for a landmark when the estimate
    lies more than ``occlusion_tol_m`` behind that view's z-buffer, and triangulate again without
    the occluded observations.

    Args:
        vertices: (V, 3); faces: (F, 3) int.
        cameras: C cameras, or None for :func:`default_views`.
        vertex_colors, uv, face_uv, texture, base_color, background, supersample: see :func:`render_views`.
        detector: a FaceMesh detector to reuse across calls.
        min_views, loss, f_scale_px: see :func:`triangulate`.
    Returns:
        :class:`MultiViewLandmarks`.
    """
    cams = default_views(vertices) if cameras is None else list(cameras)
    images, depths = _render(
        vertices, faces, cams, vertex_colors=vertex_colors, uv=uv, face_uv=face_uv, texture=texture,
        base_color=base_color, background=background, supersample=supersample,
    )
    det = detect_facemesh(images, detector=detector)
    first = triangulate(det.points, cams, min_views=min_views, loss=loss, f_scale_px=f_scale_px)
    occluded = occluded_views(first.points, cams, depths, float(occlusion_tol_m))
    visible = np.all(np.isfinite(det.points), axis=-1) & ~occluded
    final = triangulate(det.points, cams, visibility=visible, min_views=min_views, loss=loss, f_scale_px=f_scale_px)
    log.info(
        "multi-view landmarks: %d/%d views detected a face, %d/%d landmarks valid, %d observations occluded",
        int(det.detected.sum()), len(cams), int(final.valid.sum()), N_FACEMESH_LANDMARKS, int(occluded.sum()),
    )
    return MultiViewLandmarks(
        points3d=final.points,
        valid=final.valid,
        points2d=det.points,
        detected=det.detected,
        visible=visible,
        triangulation=final,
        cameras=cams,
        images=images,
    )


def landmark_contact_sheet(result: MultiViewLandmarks, *, n_cols: int = 4, radius: float = 1.5) -> np.ndarray:
    """Contact sheet of the views: detections in green (grey where not used), reprojections in red.

    Returns an (H', W', 3) uint8 image.
    """
    tiles = []
    inl = result.triangulation.inlier
    for c, (cam, img) in enumerate(zip(result.cameras, result.images, strict=True)):
        pts = result.points2d[c]
        tile = draw_points(img, np.where(~inl[c][:, None], pts, np.nan), (0.6, 0.6, 0.6), radius)
        tile = draw_points(tile, np.where(inl[c][:, None], pts, np.nan), (0.1, 0.9, 0.2), radius)
        proj, z = cam.project(np.nan_to_num(result.points3d))
        proj = np.where((result.valid & (z > 0))[:, None], proj, np.nan)
        tiles.append(draw_points(tile, proj, (0.95, 0.1, 0.1), 0.5))
    return contact_sheet(tiles, n_cols=n_cols)

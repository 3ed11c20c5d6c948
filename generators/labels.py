"""Exact labels of one sample, computed from the model in NumPy (no render engine involved).

The posed head is the template rig's LBS of the rest shape (what Blender's Armature modifier
computes to ~1e-7 m, see docs/addon.md), in SPHEAR world axes (+Y up, face toward +Z). The
camera is OpenCV-style (:class:`sphear_core.render.Camera`: x right, y down, z forward, pixel
``i`` spans ``[i, i + 1)`` with its centre at ``i + 0.5``), and the Blender camera is set from
it exactly (``blender_addon/bridge/scene.py``), so rasterising the posed mesh with
:func:`sphear_core.render.rasterize` at pixel centres gives per-pixel labels that align with
the rendered RGB.

- segmentation: per-pixel class of the nearest opaque surface (:data:`CLASSES`), from the
  template part of the face hit; eyebrows where the interpolated template eyebrow mask > 0.5.
  The cornea is a clear shell: labels look through it (the iris / sclera behind it).
- depth: camera-frame z (metres) of that surface, 0 for background.
- normals: unit outward surface normal (interpolated vertex normals of the posed mesh) in the
  camera frame, 0 for background.
- template coordinates: the template-space rest position (metres) of the surface point each
  pixel sees, i.e. the dense correspondence to the template; alpha 1 where covered.
- landmarks: the template's 478 FaceMesh-semantic and 68 iBUG surface points (triangle +
  barycentric) on the posed mesh, in pixels and camera space, with ``visible`` from an exact
  ray cast from the camera centre to each point against the opaque head (cornea and eyelashes
  do not occlude) and ``in_image``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from blender_addon import posing
from generators.sampling import CameraDraw
from sphear_core.geometry.lbs import lbs
from sphear_core.render import Camera, look_at, rasterize
from sphear_core.render.raster import interpolate, vertex_normals

#: segmentation classes (id, name); ids are what the mask PNG stores
CLASSES: tuple[tuple[int, str], ...] = (
    (0, "background"), (1, "skin"), (2, "lips"), (3, "sclera"), (4, "iris"), (5, "teeth"), (6, "tongue"),
    (7, "hair"), (8, "eyebrows"), (9, "eyelashes"), (10, "ears"), (11, "neck"), (12, "mouth_interior"),
)
CLASS_ID = {name: i for i, name in CLASSES}
#: template part -> class (None: transparent for labels)
PART_CLASS = {
    "face": "skin", "lips": "lips", "ear_left": "ears", "ear_right": "ears", "scalp": "skin", "neck": "neck",
    "mouth_socket": "mouth_interior", "eye_socket_left": "skin", "eye_socket_right": "skin", "neck_cap": "neck",
    "sclera_left": "sclera", "iris_left": "iris", "cornea_left": None,
    "sclera_right": "sclera", "iris_right": "iris", "cornea_right": None,
    "teeth_upper": "teeth", "teeth_lower": "teeth", "gums_upper": "mouth_interior", "gums_lower": "mouth_interior",
    "tongue": "tongue", "eyelashes_left": "eyelashes", "eyelashes_right": "eyelashes",
}
EYEBROW_PARTS = ("face", "scalp")  # parts the template's eyebrow mask may relabel
NON_OCCLUDING = ("cornea_left", "cornea_right", "eyelashes_left", "eyelashes_right")
#: colours for previews (sRGB 0..1), by class id
CLASS_COLORS = np.array([
    [0.00, 0.00, 0.00], [0.93, 0.72, 0.60], [0.80, 0.25, 0.30], [0.95, 0.95, 0.95], [0.20, 0.45, 0.85],
    [1.00, 1.00, 0.55], [0.95, 0.45, 0.60], [0.45, 0.30, 0.15], [0.35, 0.20, 0.10], [0.10, 0.80, 0.80],
    [0.95, 0.60, 0.20], [0.60, 0.75, 0.45], [0.50, 0.05, 0.20],
], np.float32)
VISIBILITY_EPS_M = 1e-3  # a landmark is occluded when a surface lies more than this in front of it


@dataclass(frozen=True)
class Posed:
    """The posed head in SPHEAR world axes: vertices (V, 3), joints (J, 3), transforms (J, 4, 4), rotations (J, 3)."""

    vertices: np.ndarray
    joints: np.ndarray
    transforms: np.ndarray
    rotations: np.ndarray


def compose_rotations(first, then) -> np.ndarray:
    """(J, 3) axis-angle of applying ``first`` (J, 3) and then ``then`` (J, 3) in each joint's local frame
    (``R = R_then @ R_first``, how G composes an expression preset's articulation with a pose)."""
    from sphear_core.geometry.rotations import axis_angle_to_matrix, matrix_to_axis_angle

    A = axis_angle_to_matrix(np.asarray(then, np.float64)) @ axis_angle_to_matrix(np.asarray(first, np.float64))
    return matrix_to_axis_angle(A)


def pose_head(template, rest_vertices, rest_joints, controls: posing.PoseControls, preset_pose=None) -> Posed:
    """LBS of the rest head under the pose controls (the same rotations the armature gets).

    ``preset_pose`` (J, 3): an expression preset's articulation (jaw, eyes), composed with the
    controls as G does (``ExpressionControl.apply``: ``R = R_preset @ R_controls``).
    """
    rot = posing.pose_rotations(controls, template.joint_names)
    if preset_pose is not None:
        rot = compose_rotations(rot, preset_pose).astype(np.float32)
    out = lbs(np.asarray(rest_vertices, np.float64)[None], np.asarray(rest_joints, np.float64)[None],
              template.joint_parents, rot.astype(np.float64)[None], template.weights)
    return Posed(out.vertices[0], out.joints[0], out.transforms[0], rot)


def face_frame(template, posed: Posed, rest_vertices) -> tuple[np.ndarray, float]:
    """(centre (3,) of the posed 478 landmarks' bounding box, forehead-to-chin height of the rest landmarks in m)."""
    lm = template.landmark_points(posed.vertices, "478")
    rest = template.landmark_points(np.asarray(rest_vertices, np.float64), "478")
    return 0.5 * (lm.min(0) + lm.max(0)), float(np.ptp(rest[:, 1]))


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def make_camera(draw: CameraDraw, target, face_height: float, width: int, height: int) -> tuple[Camera, dict]:
    """The OpenCV camera of a sample and a dict describing its placement.

    The camera sits at ``distance`` from ``target`` in direction ``Ry(yaw) Rx(-pitch) (0, 0, 1)``
    (yaw + toward the subject's left, pitch + above), looks at it with world +Y up, is rolled
    about its viewing axis by ``roll`` and shifted parallel to the image plane so the target
    lands ``jitter * (W, H)`` pixels off centre. The principal point is the image centre.
    """
    f_px = draw.focal_mm / draw.sensor_mm * width
    dist = draw.distance_m if draw.distance_m is not None else f_px * face_height / (draw.face_fraction * height)
    d = _rot_y(math.radians(draw.yaw_deg)) @ _rot_x(-math.radians(draw.pitch_deg)) @ np.array([0.0, 0.0, 1.0])
    target = np.asarray(target, np.float64)
    base = look_at(target + dist * d, target, (0.0, 1.0, 0.0), focal_px=f_px, width=width, height=height)
    r = math.radians(draw.roll_deg)
    c, s = math.cos(r), math.sin(r)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ base.R
    # moving the camera by -delta along its x/y moves points at the target depth by +jitter pixels
    centre = base.center - (draw.jitter[0] * width / f_px * dist) * R[0] - (draw.jitter[1] * height / f_px * dist) * R[1]
    cam = Camera(base.K, R, -R @ centre, width, height)
    info = {"distance_m": float(dist), "focal_px": float(f_px), "focal_mm": draw.focal_mm, "sensor_mm": draw.sensor_mm,
            "yaw_deg": draw.yaw_deg, "pitch_deg": draw.pitch_deg, "roll_deg": draw.roll_deg,
            "jitter": list(draw.jitter), "target_world": target.tolist()}
    return cam, info


def euler_yxz(A: np.ndarray) -> tuple[float, float, float]:
    """(yaw, pitch, roll) in degrees with ``A = Ry(yaw) Rx(-pitch) Rz(-roll)`` (posing's convention)."""
    b = math.asin(float(np.clip(-A[1, 2], -1.0, 1.0)))
    a = math.atan2(A[0, 2], A[2, 2])
    c = math.atan2(A[1, 0], A[1, 1])
    return math.degrees(a), -math.degrees(b), -math.degrees(c)


# OpenCV camera axes -> "viewer" axes (x = image right, y = up, z = toward the camera): a head
# facing the camera squarely has rotation identity in viewer axes.
_VIEWER = np.diag([1.0, -1.0, -1.0])


def head_pose(template, posed: Posed, camera: Camera) -> dict:
    """Head rotation/position: world, camera frame, and yaw/pitch/roll relative to the camera."""
    names = list(template.joint_names)
    G = posed.transforms[names.index("head")]
    R_world = G[:3, :3]
    R_cam = camera.R @ R_world
    yaw, pitch, roll = euler_yxz(_VIEWER @ R_cam)
    return {
        "R_world": R_world.tolist(), "R_camera": R_cam.tolist(),
        "position_camera_m": camera.to_camera(posed.joints[names.index("head")]).tolist(),
        "yaw_deg": yaw, "pitch_deg": pitch, "roll_deg": roll,
        "convention": "R_camera maps head axes (x subject's left, y up, z face forward) to OpenCV camera axes; "
                      "yaw/pitch/roll: Ry(yaw) Rx(-pitch) Rz(-roll) = diag(1,-1,-1) R_camera, 0 = facing the camera, "
                      "yaw + = head turned toward its own left, pitch + = looking up, roll + = toward its left shoulder",
    }


def gaze(template, posed: Posed, camera: Camera) -> dict:
    """Per eye: eyeball centre and unit gaze direction (eye joint's +Z) in camera and world axes."""
    names = list(template.joint_names)
    out = {}
    for side in ("left", "right"):
        j = names.index(f"eye_{side}")
        d = posed.transforms[j][:3, :3] @ np.array([0.0, 0.0, 1.0])
        out[side] = {"origin_camera_m": camera.to_camera(posed.joints[j]).tolist(),
                     "direction_camera": (camera.R @ d).tolist(),
                     "origin_world_m": posed.joints[j].tolist(), "direction_world": d.tolist()}
    out["convention"] = "left/right are the subject's; origin = eyeball centre; directions are unit vectors"
    return out


def point_visibility(vertices, faces, camera: Camera, points, *, eps: float = VISIBILITY_EPS_M) -> np.ndarray:
    """(L,) bool: True where nothing of ``faces`` lies more than ``eps`` in front of ``points`` (L, 3).

    An exact ray cast from the camera centre through each point: every triangle whose image
    contains the point's projection is tested at that projection with perspective-correct depth.
    Triangles are binned into a grid of image cells, so each point only meets the few
    triangles near it.
    """
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    P = np.asarray(points, np.float64)
    cam_v = V @ camera.R.T + camera.t
    cam_p = P @ camera.R.T + camera.t
    zv, zp = cam_v[:, 2], cam_p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (cam_v @ camera.K.T)[:, :2] / zv[:, None]
        up = (cam_p @ camera.K.T)[:, :2] / zp[:, None]
    F = F[np.all(zv[F] > 1e-6, axis=1)]
    tri = uv[F]  # (F, 3, 2)
    lo, hi = tri.min(1), tri.max(1)
    ok_p = np.isfinite(up).all(1) & (zp > 0)
    visible = np.ones(len(P), bool)
    if not ok_p.any() or not len(F):
        return visible
    # grid cell size: about the median triangle extent, at least 1 px
    cell = max(1.0, float(np.median((hi - lo).max(1))))
    origin = np.minimum(lo.min(0), up[ok_p].min(0))
    c0 = np.floor((lo - origin) / cell).astype(np.int64)
    c1 = np.floor((hi - origin) / cell).astype(np.int64)
    n_x = int(max(c1[:, 0].max(), np.floor((up[ok_p, 0] - origin[0]) / cell).max())) + 1
    span = c1 - c0 + 1
    n = span[:, 0] * span[:, 1]
    rep = np.repeat(np.arange(len(F)), n)
    local = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
    cx = c0[rep, 0] + local % span[rep, 0]
    cy = c0[rep, 1] + local // span[rep, 0]
    key = cy * n_x + cx
    order = np.argsort(key, kind="stable")
    key, rep = key[order], rep[order]
    pidx = np.nonzero(ok_p)[0]
    pc = np.floor((up[pidx] - origin) / cell).astype(np.int64)
    pkey = pc[:, 1] * n_x + pc[:, 0]
    a = np.searchsorted(key, pkey, "left")
    b = np.searchsorted(key, pkey, "right")
    cnt = b - a
    if cnt.sum() == 0:
        return visible
    pp = np.repeat(pidx, cnt)
    tt = rep[np.repeat(a, cnt) + (np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt))]
    q = up[pp]
    t3 = tri[tt]
    area = ((t3[:, 1, 0] - t3[:, 0, 0]) * (t3[:, 2, 1] - t3[:, 0, 1])
            - (t3[:, 2, 0] - t3[:, 0, 0]) * (t3[:, 1, 1] - t3[:, 0, 1]))

    def edge(i, j):
        return (t3[:, j, 0] - q[:, 0]) * (t3[:, i, 1] - q[:, 1]) - (t3[:, i, 0] - q[:, 0]) * (t3[:, j, 1] - q[:, 1])

    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.stack([edge(2, 1), edge(0, 2), edge(1, 0)], 1) / area[:, None]
        inside = (area != 0) & np.all(w >= -1e-9, axis=1)
        inv_z = (w / zv[F[tt]]).sum(1)
        z = 1.0 / inv_z
    occ = inside & (z < zp[pp] - eps)
    visible[np.unique(pp[occ])] = False
    return visible


@dataclass(frozen=True)
class Labels:
    """Per-pixel maps (H, W[, C]) and per-sample records of one sample (see the module docstring)."""

    segmentation: np.ndarray  # (H, W) uint8 class ids
    depth: np.ndarray  # (H, W) float32 metres, 0 = background
    normals: np.ndarray  # (H, W, 3) float32 camera frame, 0 = background
    coords: np.ndarray  # (H, W, 3) float32 template-space metres, 0 = background
    covered: np.ndarray  # (H, W) bool
    landmarks: dict  # "478" / "68" -> {"image_px", "camera_m", "visible", "in_image"}


class LabelMaker:
    """Label computation for one template (its lookup tables are built once)."""

    def __init__(self, template):
        self.template = template
        names = template.part_names
        unknown = [p for p in names if p not in PART_CLASS]
        if unknown:
            raise ValueError(f"template parts {unknown} have no segmentation class")
        part_cls = np.array([CLASS_ID[PART_CLASS[p]] if PART_CLASS[p] else 255 for p in names], np.uint8)
        self.face_class = part_cls[template.face_part]
        self.opaque = np.nonzero(self.face_class != 255)[0]
        occluding = np.isin(template.face_part, [template.part_id(p) for p in NON_OCCLUDING], invert=True)
        self.occluders = template.faces[occluding]
        self.brow_faces = np.isin(template.face_part, [template.part_id(p) for p in EYEBROW_PARTS])
        self.brow = np.asarray(template.arrays["eyebrow_mask"], np.float64)[:, None]
        self.rest = np.asarray(template.vertices, np.float64)

    def landmarks(self, posed: Posed, camera: Camera) -> dict:
        out = {}
        for which in ("478", "68"):
            pts = self.template.landmark_points(posed.vertices, which)
            px, z = camera.project(pts)
            vis = point_visibility(posed.vertices, self.occluders, camera, pts)
            inside = (px[:, 0] >= 0) & (px[:, 0] < camera.width) & (px[:, 1] >= 0) & (px[:, 1] < camera.height) & (z > 0)
            out[which] = {"image_px": px, "camera_m": camera.to_camera(pts), "visible": vis, "in_image": inside}
        return out

    def __call__(self, posed: Posed, camera: Camera) -> Labels:
        faces = self.template.faces[self.opaque]
        frags = rasterize(posed.vertices, faces, camera)
        m = frags.mask
        fid = self.opaque[frags.face_id[m]]  # template face ids
        seg = np.zeros(m.shape, np.uint8)
        cls = self.face_class[fid].copy()
        brow = interpolate(frags, self.brow)[m][:, 0]
        cls[(brow > 0.5) & self.brow_faces[fid]] = CLASS_ID["eyebrows"]
        seg[m] = cls
        depth = np.where(m, frags.depth, 0.0).astype(np.float32)
        vn = vertex_normals(posed.vertices, faces)
        n_world = interpolate(frags, vn)
        norm = np.linalg.norm(n_world, axis=-1, keepdims=True)
        n_cam = np.where(norm > 0, (n_world / np.where(norm > 0, norm, 1.0)) @ camera.R.T, 0.0).astype(np.float32)
        coords = interpolate(frags, self.rest).astype(np.float32)
        return Labels(seg, depth, n_cam, coords, m, self.landmarks(posed, camera))

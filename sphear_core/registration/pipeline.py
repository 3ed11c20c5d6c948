"""Registering the template to a raw head scan, end to end (paper §3.1, A.1, A.2).

    reg = register(scan_V, scan_F)                 # automatic landmarks
    reg.save("out/")                                # mesh, weights, landmarks, metrics, overlay

Steps: check and clean the scan (units, NaNs, components), find its 478 FaceMesh landmarks
(16 rendered views, detection, robust triangulation, then the surface-constrained refinement
through the scan's own sphere embedding), learn the joint template/scan embedding, and decode
the template's skin vertices with the scan's code: R = g(f(V_t, c_t), c_s). Then (not in the
paper, both on by default) a few rounds of non-rigid ICP from R take out the embedding's local
folds and blur, and the outer skin is snapped onto the scan where it is within 2 mm.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sphear_core._checks import check_shape
from sphear_core.errors import InputError, MeshError
from sphear_core.ops.topology import compact, face_components, manifold_report
from sphear_core.registration.projection import PROJECT_MODES, project_onto_scan

log = logging.getLogger(__name__)

MIN_LANDMARKS = 100  # of the 468 skin landmarks
# The non-rigid ICP after the embedding (register's default; see refine_nricp): its rounds and its
# stiffness, decaying from the first value to the second. Until stop 19: 12 rounds, 30 -> 1; stop 19:
# 20 rounds, 30 -> 10, chosen on the 10 MakeHuman expression targets with noise and holes (face
# correspondence from the saved SR results 5.000 -> 4.701 mm, lower on 9 of 10) and validated on the
# 30 ICT targets. Since stop 21: 30 rounds, 30 -> 20, with the point-to-plane term below (MakeHuman
# 4.477 -> 4.416 mm, lower on 6 of 10; ICT 1.957 -> 1.901 mm, lower on 21 of 30; docs/registration.md,
# benchmarks/results/registration/icp_schedule/ and icp_data_term/).
REFINE_ITERATIONS = 30
REFINE_STIFFNESS = (30.0, 20.0)
# The ICP's data term: None pulls each skin vertex to its closest scan point (until stop 19); a number
# b pulls it to the scan's tangent plane there, keeping b of the point-to-point pull, so the vertex
# slides along the scan and the template prior places it (nricp_deform's point_weight). Chosen on two
# of the MakeHuman targets above; on the 30 ICT targets the face correspondence went 2.282 -> 1.957
# mm, lower on 24 (docs/registration.md, benchmarks/results/registration/icp_data_term/).
REFINE_POINT_WEIGHT = 0.1
# The ICP's prior (nricp_deform's prior): "laplacian" (until stop 23) penalises the change of the template's
# uniform Laplacian coordinates, which a turned or rescaled patch changes, so the skin, free to slide along
# the scan, drifts to where that is least: started from the ground truth it ends 1.50 mm from it on
# clean_neutral_00. "deformation" (since stop 24) is the deformation-gradient prior (Sumner & Popovic 2004),
# which a similarity leaves alike: 1.32 mm from the ground truth there (identity weight 0.01). On the 10 clean ICT
# benchmark targets, not tuned on: 1.75 / 2.04 -> 1.34 / 1.90 mm, neutral / expressions (docs/registration.md).
# "rigid" (stop 31; the default since stop 32) pulls each gradient to its nearest rotation instead of the
# identity, so a patch turned against the template's is not dragged along the scan: on the 30 held-out ICT
# benchmark targets 1.520 -> 1.453 mm, lower on 24. On MakeHuman it scored worse (5 clean: 4.733 -> 4.972 mm; 10
# with noise or holes: 4.464 -> 4.539), but that ground truth is itself a registration refined under the Laplacian
# prior, and a stand-in made so on ICT heads ranks the rigid prior below the deformation prior on 4 of 6 heads where
# the truth ranks it above; and on seven MakeHuman heads the rigid prior leaves 1-31 folded or collapsed faces
# where the deformation prior leaves 28-205 (docs/registration.md, *Stop 31*, *Stop 32*).
REFINE_PRIOR = "rigid"
# The ICP's landmark term (refine_nricp's landmarks; since stop 25): the scan's automatic landmarks of these
# FaceMesh groups pull the template's points of the same index (paired as register's L_lmks pairs them), each
# with REFINE_LANDMARK_WEIGHT times its group's weight here (a skin vertex's pull to the scan is 1). Where the
# mouth is open, pursed or pushed aside the closest points cannot say where on the scan the lips go, and the prior
# puts them where it is least; the face oval, weakly (stop 26), holds the face's extent, which the closest points
# leave free to slide along the scan. Chosen on six ICT heads that are no benchmark target (neutral 100, 101;
# expressions 100, 101, 126 (jawOpen), 139 (mouthPucker)), from their saved SR results: face correspondence,
# neutral / expressions, lips at 0 / 3 / 10: 1.542 / 1.807, 1.510 / 1.710, 1.506 / 1.677 mm; with the face oval
# at 0.5 / 1 / 3 (relative 0.05 / 0.1 / 0.3): 1.416 / 1.644, 1.471 / 1.655, 1.650 / 1.776 mm
# (docs/registration.md, item 8, *Its landmarks*). Other groups, or "others" (OTHER_LANDMARKS: every face-mesh
# point no other named group holds), can be given (register(refine_landmark_groups=)), and any group down-weighted
# each round by 1 / (1 + (r / s)^2) at its distance r from its scan landmark (REFINE_LANDMARK_ROBUST {group: s in
# m}; register(refine_landmark_robust=)). Since stop 29 every other face-mesh point ("others") pulls at the lips'
# weight, it and the oval down-weighted at s = 1 mm, so a landmark the scan's shape and the prior keep away from
# where FaceMesh put it stops pulling (stop 27's candidate; docs/registration.md, *Every face-mesh point,
# down-weighted*). On the six heads above, with stop 28's landmarks, 1.409 / 1.638 -> 1.251 / 1.567 mm; held out,
# from the same SR results and landmarks: 10 clean ICT targets 1.371 / 1.664 -> 1.309 / 1.608 mm (lower on 6),
# 20 with noise or holes 1.604 -> 1.550 (lower on 13; noise alone 1.468 -> 1.501, on 5 of 10), 15 neutral
# MakeHuman ones (clean, noise, holes) 4.726 -> 4.554 (lower on 12): lower on 31 of the 45.
REFINE_LANDMARK_GROUPS = {"lips": 1.0, "face_oval": 0.05, "others": 1.0}
REFINE_LANDMARK_WEIGHT = 10.0
REFINE_LANDMARK_ROBUST: dict[str, float] = {"face_oval": 1e-3, "others": 1e-3}
OTHER_LANDMARKS = "others"  # in REFINE_LANDMARK_GROUPS: every face-mesh point no other group there holds
N_FACE_MESH_POINTS = 468  # FaceMesh's face-mesh points (0-467); 468-477 are the irises
COVER_POINTS = 65536  # scan points at most that the ICP's coverage term looks at (refine_nricp)
TEXTURE_MAX_SIDE = 2048  # larger scan textures are box-filtered down for the landmark renders (512 px views)
MAX_TRAIN_FACES = 2_000_000  # larger scans are subsampled to a point set for training
HEAD_SIZE_M = (0.12, 0.8)  # plausible bounding-box diagonal of a head scan in metres
# Weight of the deformation-smoothness term (train.py, not in the paper; w_def=0 is the paper's
# loss). On a clean ICT benchmark target, 2000 warm steps: with ground-truth landmarks the
# correspondence error went 1.28 -> 1.24 mm (face) and 2.79 -> 2.23 mm (outer skin); with
# automatic landmarks 4.39 -> 4.03 and 5.18 -> 4.42 mm; scan-to-template 0.52 -> 0.63 mm.
# 1e-3 and 1e-2 cost too much surface fit (t2s 0.51 / 0.79 mm).
W_DEF = 1e-4
# register()'s error-driven sampling and learning-rate warm-up (train.py; not in the paper, whose
# setting is adaptive_sampling=0, lr_warmup=0). Chosen on four benchmark targets (clean neutral and
# expression, noise, holes; 2000 warm steps, the same automatic landmarks): the face correspondence
# error after the ICP refinement fell on every one, 2.54 -> 2.36, 1.83 -> 1.74, 2.63 -> 2.41 and
# 3.61 -> 3.41 mm; the benchmark reruns all its ICT targets with them (docs/registration.md).
ADAPTIVE_SAMPLING = 0.25
LR_WARMUP_MAX = 500  # steps; at most a quarter of the run (lr_warmup = min(500, steps // 4))


@dataclass(frozen=True)
class ScanReport:
    """What was done to a scan before registration, and why."""

    n_vertices: int
    n_faces: int
    unit_scale: float  # factor applied to bring the scan to metres
    unit_guess: str
    components: int
    kept_component_faces: int
    nonmanifold_edges: int
    boundary_edges: int
    subsampled: bool
    notes: list = field(default_factory=list)


@dataclass(frozen=True)
class ScanColors:
    """A scan's surface colour, for the automatic landmarks' renders to show: per-vertex
    ``vertex_colors`` (V, 3|4) in [0, 1] or uint8, or a texture: ``uv`` (Vt, 2) with origin
    bottom-left, ``face_uv`` (F, 3) and ``texture`` (H, W, 3|4) uint8 or float in [0, 1] with row 0
    at the top. ``source`` says where it came from."""

    vertex_colors: np.ndarray | None = None
    uv: np.ndarray | None = None
    face_uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    source: str = "given"

    def checked(self, n_vertices: int, n_faces: int, name: str = "scan") -> "ScanColors":
        """The colours as float arrays in [0, 1], RGB; raises InputError naming ``name`` and the array."""
        from sphear_core._checks import as_float_array

        tex = [x is not None for x in (self.uv, self.face_uv, self.texture)]
        if any(tex) and not all(tex):
            raise InputError(f"{name}: a scan texture needs uv, face_uv and texture together")
        if all(tex) and self.vertex_colors is not None:
            raise InputError(f"{name}: give vertex colours or a texture, not both")
        if self.vertex_colors is not None:
            c = np.asarray(self.vertex_colors)
            check_shape(c, f"{name}: vertex_colors", (n_vertices, None))
            return ScanColors(vertex_colors=_unit_rgb(c, f"{name}: vertex_colors"), source=self.source)
        if not all(tex):
            return self
        uv = as_float_array(self.uv, f"{name}: uv", (None, 2), np.float64)
        fuv = np.asarray(self.face_uv)
        check_shape(fuv, f"{name}: face_uv", (n_faces, 3))
        if fuv.size and (fuv.min() < 0 or fuv.max() >= len(uv)):
            raise InputError(f"{name}: face_uv indices outside [0, {len(uv)})")
        shape = np.shape(self.texture)
        t = _fit_texture(self.texture, TEXTURE_MAX_SIDE, f"{name}: texture")
        source = self.source
        if t.shape[:2] != shape[:2]:
            source += f" ({shape[1]}x{shape[0]} filtered to {t.shape[1]}x{t.shape[0]} for the renders)"
        return ScanColors(uv=uv, face_uv=fuv.astype(np.int64), texture=t, source=source)

    def subset(self, used: np.ndarray, kept_faces: np.ndarray) -> "ScanColors":
        """The colours of a scan reduced to vertices ``used`` (old ids, in new order) and faces ``kept_faces``."""
        if self.vertex_colors is not None:
            return ScanColors(vertex_colors=self.vertex_colors[used], source=self.source)
        if self.face_uv is not None:
            return ScanColors(uv=self.uv, face_uv=self.face_uv[kept_faces], texture=self.texture,
                              source=self.source)
        return self

    @property
    def kind(self) -> str:
        return "vertex colours" if self.vertex_colors is not None else "texture" if self.texture is not None else "none"

    def render_kwargs(self) -> dict:
        return {"vertex_colors": self.vertex_colors, "uv": self.uv, "face_uv": self.face_uv, "texture": self.texture}


def _unit_rgb(c: np.ndarray, what: str) -> np.ndarray:
    """(..., 3|4) uint8 or float colours -> float64 RGB in [0, 1]."""
    if c.shape[-1] not in (3, 4):
        raise InputError(f"{what} must have 3 (RGB) or 4 (RGBA) channels, got {c.shape[-1]}")
    if c.dtype == np.uint8:
        return c[..., :3].astype(np.float64) / 255.0
    c = np.asarray(c[..., :3], np.float64)
    if not np.isfinite(c).all():
        raise InputError(f"{what} contain NaN or inf")
    if c.size and (c.min() < 0.0 or c.max() > 1.0):
        raise InputError(f"{what} must be in [0, 1] (or uint8), got [{c.min():.3g}, {c.max():.3g}]")
    return c


def _fit_texture(texture, max_side: int, what: str) -> np.ndarray:
    """A texture (H, W[, C]) of any channel count as RGB float in [0, 1] (grey repeated, alpha
    dropped: it is not shown), box-filtered down (:func:`_shrink_texture`) when a side exceeds
    ``max_side``; raises InputError naming ``what``."""
    t = np.asarray(texture)
    if t.ndim == 2:
        t = t[..., None]
    check_shape(t, what, (None, None, None))
    if t.shape[2] in (1, 2):  # grey, grey + alpha
        t = t[..., :1].repeat(3, axis=2)
    t = t[..., :3]
    if max(t.shape[:2]) > max_side:
        if t.dtype != np.uint8 and t.size and not (t.min() >= 0.0 and t.max() <= 1.0):  # NaN fails too
            _unit_rgb(t, what)  # raises, naming the fault (the filter would hide it)
        small = _shrink_texture(t, max_side)
        t = small / np.float32(255.0) if t.dtype == np.uint8 else small
    return _unit_rgb(t, what)


def _shrink_factor(shape, max_side: int) -> int:
    """The whole factor :func:`_shrink_texture` reduces an image of ``shape`` (H, W, ...) by (1: none)."""
    return -(-max(shape[:2]) // max_side)


def _shrink_texture(t: np.ndarray, max_side: int) -> np.ndarray:
    """A texture (H, W, C) reduced by the smallest whole factor k that brings both sides to at
    most ``max_side``: each output pixel is the mean of a k x k block (the last row and column of
    blocks padded with the edge pixels, so uv move by less than one source pixel)."""
    h, w, c = t.shape
    k = _shrink_factor((h, w), max_side)
    H, W = -(-h // k) * k, -(-w // k) * k
    t = np.pad(t, ((0, H - h), (0, W - w), (0, 0)), mode="edge")
    return t.reshape(H // k, k, W // k, k, c).mean(axis=(1, 3), dtype=np.float32)


UNITS = {"m": 1.0, "dm": 0.1, "cm": 0.01, "mm": 0.001, "in": 0.0254}  # metres per unit
FACE_SCALE_RANGE = (0.6, 1.6)  # a scan's face this many times the template's is not questioned


def prepare_scan(vertices, faces, *, name: str = "scan", units: str = "auto") -> tuple[np.ndarray, np.ndarray, ScanReport]:
    """Validate a scan and bring it to metres; merge vertices at the same position; keep its
    largest component.

    Raises MeshError for no faces, NaN/inf vertices or out-of-range indices, naming ``name``.
    ``units``: "auto" (default) detects m, dm, cm or mm from the bounding box; one of
    :data:`UNITS` ("m", "dm", "cm", "mm", "in") takes the scan to be in it.
    """
    return _prepare_scan(vertices, faces, name, units)[:3]


def _prepare_scan(vertices, faces, name: str, units: str = "auto"):
    """:func:`prepare_scan`, plus the kept vertices (old ids, in their new order) and faces (bool)."""
    if units != "auto" and units not in UNITS:
        raise InputError(f"units must be 'auto' or one of {sorted(UNITS)}, got {units!r}")
    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces)
    if V.ndim != 2 or V.shape[1] != 3:
        raise MeshError(f"{name}: vertices must have shape (V, 3), got {V.shape}")
    if F.size == 0:
        raise MeshError(f"{name}: the mesh has no faces (a point cloud cannot be registered)")
    if F.ndim != 2 or F.shape[1] != 3:
        raise MeshError(f"{name}: faces must have shape (F, 3), got {F.shape}")
    F = F.astype(np.int64)
    if F.min() < 0 or F.max() >= len(V):
        raise MeshError(f"{name}: face indices outside [0, {len(V)})")
    referenced = np.unique(F)
    bad = ~np.isfinite(V[referenced]).all(1)
    if bad.any():
        raise MeshError(f"{name}: {int(bad.sum())} vertices used by faces are NaN or inf")
    notes = []
    F, kept, n_welded = _weld_coincident(V, F, referenced)
    if n_welded:
        notes.append(f"{n_welded} vertices at the same position as another merged (a UV or normal seam's copies)")
        log.info("%s: %s", name, notes[-1])
    if not kept.all():
        notes.append(f"{int((~kept).sum())} degenerate faces (a vertex used twice) left out")
    lab = face_components(F[kept], len(V))
    n_comp = len(np.unique(lab))
    if n_comp > 1:
        tri = V[F[kept]]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        comp_area = np.bincount(lab, weights=area)
        keep = int(np.argmax(comp_area))
        kept[kept] = lab == keep
        notes.append(f"{n_comp} connected components; kept the largest ({comp_area[keep] / comp_area.sum():.1%} of the area)")
        log.warning("%s: %s", name, notes[-1])
    used, F = compact(F[kept], len(V))
    V = V[used]
    diag = float(np.linalg.norm(np.ptp(V, axis=0)))
    if units != "auto":
        scale, unit = UNITS[units], units
        if scale != 1.0:
            notes.append(f"units given as {unit} (diagonal {diag:.4g}); scaled by {scale} to metres")
    else:
        for factor, u in ((1.0, "m"), (0.1, "dm"), (0.01, "cm"), (0.001, "mm")):
            if HEAD_SIZE_M[0] <= diag * factor <= HEAD_SIZE_M[1]:
                scale, unit = factor, u
                break
        else:
            raise MeshError(f"{name}: bounding-box diagonal {diag:.4g} does not look like a head in m, dm, cm or mm; "
                            "give its units (units= / --units)")
        if scale != 1.0:
            notes.append(f"scan looks like it is in {unit} (diagonal {diag:.4g}); scaled by {scale} to metres")
            log.warning("%s: %s", name, notes[-1])
    if scale != 1.0:
        V = V * scale
    rep = manifold_report(F, len(V))
    if rep.nonmanifold_edges:
        notes.append(f"{rep.nonmanifold_edges} non-manifold edges: kept (training samples the surface, it needs no manifold)")
    if rep.boundary_edges:
        notes.append(f"{rep.boundary_edges} boundary edges (holes or an open neck)")
    sub = len(F) > MAX_TRAIN_FACES
    if sub:
        notes.append(f"{len(F)} faces: training samples a fixed subset of {MAX_TRAIN_FACES} faces")
    return V, F, ScanReport(len(V), len(F), scale, unit, n_comp, len(F), rep.nonmanifold_edges,
                            rep.boundary_edges, sub, notes), used, kept


def _weld_coincident(V: np.ndarray, F: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Faces with every vertex that shares its exact position with an earlier one replaced by that
    one (exporters copy vertices along UV and normal seams, and glTF always does: unwelded, each
    UV island would be a component of its own), a bool per face that is False where a face now
    uses a vertex twice, and how many vertices were merged. ``ref``: the vertices ``F`` uses
    (``np.unique(F)``)."""
    _, first, inv = np.unique(V[ref] + 0.0, axis=0, return_index=True, return_inverse=True)  # + 0.0: -0.0 is 0.0
    n_welded = len(ref) - len(first)
    if n_welded:
        to = np.arange(len(V))
        to[ref] = ref[first][inv.ravel()]
        F = to[F]
    kept = (F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])
    return F, kept, n_welded


def _train_faces(V, F, rng):
    if len(F) <= MAX_TRAIN_FACES:
        return F
    tri = V[F]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    pick = rng.choice(len(F), size=MAX_TRAIN_FACES, replace=False, p=area / area.sum())
    return F[np.sort(pick)]


@dataclass
class Registration:
    """The template's skin placed on a scan, with everything that produced it."""

    vertices: np.ndarray  # (V_skin, 3) registered skin vertices, metres
    faces: np.ndarray  # (F_skin, 3) the template's skin faces
    scan_landmarks: np.ndarray  # (478, 3), NaN where not found
    template_landmarks: np.ndarray  # (478, 3) on the template
    embedding: object  # PairEmbedding
    metrics: dict
    scan_vertices: np.ndarray
    scan_faces: np.ndarray
    report: ScanReport
    alignment: object  # Similarity taking the scan into the template's frame (the embedding's scan side)

    def register_points(self, template_points: np.ndarray) -> np.ndarray:
        """Any points on the template skin surface (e.g. a subdivided template) -> the scan, (N, 3).

        One forward pass, no retraining: this is how a finer tessellation is registered. These
        are the embedding's points, without the final projection onto the scan (``project``).
        """
        aligned = self.embedding.register(np.asarray(template_points, np.float32)).astype(np.float64)
        return self.alignment.invert(aligned)

    def save(self, out_dir) -> Path:
        """Write mesh (OBJ, PLY), embedding weights, landmarks, metrics JSON and an overlay PNG.

        The metrics JSON is written last and atomically: its presence marks a finished scan.
        """
        from sphear_core.io.mesh import save_mesh
        from sphear_core.io.png import write_png

        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        save_mesh(out / "registered.obj", self.vertices, self.faces)
        save_mesh(out / "registered.ply", self.vertices, self.faces)
        self.embedding.save(out / "embedding.npz")
        tmp = out / f".landmarks.{os.getpid()}.npy"
        np.save(tmp, self.scan_landmarks.astype(np.float32), allow_pickle=False)
        os.replace(tmp, out / "landmarks.npy")
        write_png(out / "overlay.png", overlay_image(self))
        tmp = out / f".metrics.{os.getpid()}.json"
        tmp.write_text(json.dumps(self.metrics, indent=1))
        os.replace(tmp, out / "metrics.json")
        return out


def overlay_image(reg: Registration, size: int = 384) -> np.ndarray:
    """The scan (grey) with the registered template wireframe (blue), front and side, seen in the
    template's orientation (the alignment's rotation), whatever axes the scan came in."""
    from sphear_core.render import contact_sheet, downsample, look_at, render_wireframe_overlay, shade

    rot = np.asarray(reg.alignment.rotation, np.float64)
    scan_V, reg_V = np.asarray(reg.scan_vertices, np.float64) @ rot.T, np.asarray(reg.vertices, np.float64) @ rot.T
    centre = reg_V.mean(0)
    ims = []
    for yaw in (0.0, 60.0):
        a = np.radians(yaw)
        cam = look_at(centre + 0.7 * np.array([np.sin(a), 0.05, np.cos(a)]), centre, fov_deg=28, width=size, height=size)
        big = cam.scaled(2)
        img = shade(scan_V, reg.scan_faces, big, base_color=(0.78, 0.78, 0.78))
        # the registered skin lies on the scan, so its own visible edges are the ones to draw
        img = render_wireframe_overlay(img, reg_V, reg.faces, big, color=(0.1, 0.3, 0.9), rel_tol=0.01)
        ims.append(downsample(img, 2))
    return contact_sheet(ims, n_cols=2)


REFINE_MODES = ("snap", "embedding", "none")


def _refine_mode(refine) -> str:
    if refine is True:
        return "embedding"
    if refine is False or refine is None:
        return "none"
    if refine not in REFINE_MODES:
        raise InputError(f"refine must be one of {REFINE_MODES} (or True/False), got {refine!r}")
    return refine


def scan_landmarks_auto(V, F, *, refine="snap", refine_steps: int = 1500, seed: int = 0,
                        device="cpu", colors: ScanColors | None = None,
                        orientation: str = "auto", template_points=None, name: str = "scan",
                        correction="default") -> tuple[np.ndarray, dict]:
    """The 478 FaceMesh landmarks of a scan: 16 views, detection, triangulation, then onto the surface.

    The views expect SPHEAR's axes (+Y up, the face toward +Z). ``orientation="auto"`` (default)
    checks that what they found is a face: fitted by a similarity to the template's FaceMesh
    points (``template_points`` (478, 3), default the default template's
    :func:`~sphear_core.landmarks.template_facemesh.reliable_points`), the landmarks must leave at most
    :data:`FACE_FIT_MAX_MM` RMS (:func:`face_fit_mm`). When they do not, the 23 other
    axis-aligned orientations are probed (:func:`~sphear_core.landmarks.multiview.find_orientation`:
    a Z-up scan, one facing -Y, one upside down, ...), the 16 views are rendered in the one that
    fits best, and the landmarks come back in the scan's own axes. A face tilted between the axes
    (more than :data:`UPRIGHT_MIN_DEG` in the views, the rotation of that similarity) is then
    rendered again upright, in its own frame (:func:`_upright_views`). ``info["orientation"]``
    says what was done, ``info["face_fit_mm"]`` gives the fit and ``info["face_tilt_deg"]`` the
    tilt the views saw. "given" renders the scan as it is.

    ``correction`` (not in the paper): the learned correction of what FaceMesh reads wrong about a
    face's shape (:mod:`sphear_core.landmarks.correction`), applied last: "default" the committed
    model for the default template, a :class:`~sphear_core.landmarks.correction.LandmarkCorrection`,
    or None (the landmarks as detected). Its model maps to the template's FaceMesh points, so it
    belongs with ``template_landmarks="facemesh"``. ``info["correction"]`` says what it did.

    ``colors`` (:class:`ScanColors`, checked against V and F): the renders show the scan's own
    colour; without, a uniform skin tone.

    ``refine``: "snap" (default) moves each triangulated point to the closest scan point;
    "embedding" (or True) is the paper's eq. 7 refinement through the scan's own sphere embedding
    (an A.1 fit of ``refine_steps`` steps, then a reprojection solve on the learned surface);
    "none" (or False) keeps the triangulation. The refinement starts from the snapped points, ends
    on the scan and keeps a point's start when it does not lower that point's reprojection error.
    On the clean neutral ICT benchmark target, mean error against the ground truth of the
    detector-consistent template landmarks: triangulation 3.97 mm, snap 3.32 mm, eq. 7 3.25 mm
    (3.52 mm without the final step onto the scan) for 150 s more (the A.1 fit, 1500 steps, one
    core), hence "snap" by default.
    """
    if orientation not in ORIENTATIONS:
        raise InputError(f"orientation must be one of {ORIENTATIONS}, got {orientation!r}")
    t0 = time.time()
    colors = ScanColors() if colors is None else colors.checked(len(V), len(F))
    V = np.asarray(V, np.float64)
    P, info = _scan_landmarks(V, F, refine, refine_steps, seed, device, colors)
    info["orientation"] = "as given (+Y up, face toward +Z)"
    if orientation == "auto":
        from sphear_core.landmarks.multiview import axis_orientations, find_orientation, orientation_name

        if template_points is None:
            from sphear_core.landmarks.template_facemesh import reliable_points
            from sphear_core.template.template import default_template

            template_points = reliable_points(default_template())
        T = np.asarray(template_points, np.float64)
        fit = face_fit_mm(P, T)
        info["face_fit_mm"] = round(fit, 3) if np.isfinite(fit) else None
        M = np.eye(3)  # the rotation the views were rendered in: x_rendered = M @ x_scan
        if not fit <= FACE_FIT_MAX_MM:
            t1 = time.time()
            R, _ = find_orientation(V, F, lambda X: face_fit_mm(X, T, min_points=PROBE_MIN_POINTS),
                                    accept=FACE_FIT_MAX_MM, orientations=axis_orientations()[1:],
                                    **colors.render_kwargs())
            searched = f"{time.time() - t1:.0f} s"
            fit_r = np.inf
            if R is not None:
                P_r, info_r = _scan_landmarks(V @ R.T, F, refine, refine_steps, seed, device, colors)
                fit_r = face_fit_mm(P_r, T)
            found = f"fit a face to {fit:.1f} mm RMS" if np.isfinite(fit) else "are too few to be a face"
            if fit_r < fit:
                P, info, M, fit = P_r @ R, info_r, R, fit_r  # back into the scan's axes
                info["orientation"] = f"rotated: the scan has {orientation_name(R)} (found in {searched})"
                info["face_fit_mm"] = round(fit_r, 3)
                log.warning("%s: as given (+Y up, face toward +Z) the landmarks %s; the scan has %s (fit %.1f mm)",
                            name, found, orientation_name(R), fit_r)
            else:
                info["orientation"] += f"; the landmarks {found} and no other axis-aligned orientation fits better ({searched})"
        if np.isfinite(fit):
            P, info = _upright_views(V, F, P, info, M, T, fit, name, (refine, refine_steps, seed, device, colors))
    if isinstance(correction, str):
        if correction != "default":
            raise InputError(f"correction must be 'default', a LandmarkCorrection or None, got {correction!r}")
        from sphear_core.landmarks.correction import load_correction
        from sphear_core.template.template import default_template

        correction = load_correction(default_template())
    if correction is not None:
        P, info["correction"] = correction.apply(P, V, F)
    else:
        info["correction"] = {"applied": False, "why": "not asked for"}
    info["seconds"] = round(time.time() - t0, 2)
    return P, info


ORIENTATIONS = ("auto", "given")
UPRIGHT_MIN_DEG = 15.0  # a face tilted more than this in the views is rendered again upright (_upright_views)
FACE_FIT_MAX_MM = 8.0  # landmarks fitting the template's FaceMesh points worse than this start the orientation search
PROBE_MIN_POINTS = 300  # of the 468 face landmarks, triangulated from the 3 probe views


def _upright_views(V, F, P, info, M, T, fit, name, options) -> tuple[np.ndarray, dict]:
    """Render the 16 views again with the face upright when the views ``M`` saw it tilted.

    The face's tilt is the rotation of the similarity from the template's FaceMesh points ``T``
    onto the landmarks ``P`` (scan axes), as the views saw it (``M``: x_rendered = M @ x_scan).
    Beyond :data:`UPRIGHT_MIN_DEG` the scan is rendered in the face's own frame (the template's
    pose, as its points were found) and detected again; the new landmarks are kept when they are
    still a face (RMS fit to the template's points at most :data:`FACE_FIT_MAX_MM`, or no worse
    than ``fit``, mm). That RMS does not rank two sets of landmarks of the same face: on the tilt
    benchmark a rule keeping the re-render only when it fitted no worse refused 5 of 45, and in 3
    of them (tilts of 49-57 degrees) the re-render was 0.5-0.8 mm closer to the ground truth. The
    re-render is what makes the landmarks independent of how the scan is posed. The benchmark's
    upright heads tilt up to 10 degrees by their own pose, and re-rendering those in their face's
    frame did not help."""
    from sphear_core.geometry.rotations import matrix_to_axis_angle

    tilt = M @ face_rotation(P, T)
    angle = float(np.degrees(np.linalg.norm(matrix_to_axis_angle(tilt))))
    info["face_tilt_deg"] = round(angle, 2)
    if not angle > UPRIGHT_MIN_DEG:
        return P, info
    t1 = time.time()
    U = tilt.T @ M  # x_upright = U @ x_scan
    P_u, info_u = _scan_landmarks(V @ U.T, F, *options)
    P_u = P_u @ U
    fit_u = face_fit_mm(P_u, T)
    took = f"{time.time() - t1:.0f} s"
    if not fit_u <= max(fit, FACE_FIT_MAX_MM):
        info["orientation"] += (f"; the face is tilted {angle:.0f} degrees, and views rendered upright do not "
                                f"find a face ({fit_u:.1f} against {fit:.1f} mm RMS, {took}): not used")
        return P, info
    info_u["orientation"] = info["orientation"] + f"; the face is tilted {angle:.0f} degrees: views rendered upright ({took})"
    info_u["face_fit_mm"] = round(fit_u, 3)
    info_u["face_tilt_deg"] = info["face_tilt_deg"]
    log.info("%s: the face is tilted %.0f degrees in the views; rendered upright (fit %.1f -> %.1f mm)",
             name, angle, fit, fit_u)
    return P_u, info_u


def face_fit_mm(P: np.ndarray, template_points: np.ndarray, min_points: int = MIN_LANDMARKS) -> float:
    """How face-like landmarks are: the RMS distance (mm, in the template's scale) left by the
    best similarity from the template's points (478, 3) onto ``P`` (478, 3) over the 468 face
    points both have; inf with fewer than ``min_points`` of them. About 3-5 mm for the
    benchmark's heads (neutral and with expressions); tens of mm for what FaceMesh "finds" in
    an upside-down or sideways head."""
    fitted = _face_similarity(P, template_points, min_points)
    if fitted is None:
        return float("inf")
    sim, T, P = fitted
    return float(np.sqrt(np.mean(np.sum((sim.apply(T) - P) ** 2, 1))) / sim.scale * 1e3)


def face_rotation(P: np.ndarray, template_points: np.ndarray, min_points: int = MIN_LANDMARKS) -> np.ndarray:
    """(3, 3) rotation of the similarity from the template's points onto the landmarks ``P`` (as
    :func:`face_fit_mm`): how the face is turned against the template's; the identity when too
    few points fit."""
    fitted = _face_similarity(P, template_points, min_points)
    return np.eye(3) if fitted is None else np.asarray(fitted[0].rotation, np.float64)


def _face_similarity(P, template_points, min_points):
    """(similarity template -> P, the template's points, P's) over the face points both have, or None."""
    from sphear_core.registration.baselines import landmark_procrustes

    P = np.asarray(P, np.float64)[:468]
    T = np.asarray(template_points, np.float64)[:468]
    ok = np.isfinite(P).all(1) & np.isfinite(T).all(1)
    if ok.sum() < max(int(min_points), 4):
        return None
    sim = landmark_procrustes(T[ok], P[ok])
    return (sim, T[ok], P[ok]) if sim.scale > 0 else None


def _scan_landmarks(V, F, refine, refine_steps, seed, device, colors: ScanColors) -> tuple[np.ndarray, dict]:
    """:func:`scan_landmarks_auto` in the scan's axes as given."""
    from sphear_core.landmarks.multiview import default_views, detect_landmarks_multiview

    mode = _refine_mode(refine)
    cams = default_views(V)
    mv = detect_landmarks_multiview(V, F, cams, **colors.render_kwargs())
    info = {"views_detected": int(mv.detected.sum()), "views": len(cams), "colour": colors.kind,
            "triangulated": int(mv.valid.sum()), "refine": mode,
            "triangulation_reproj_px_median": _nanmedian(mv.triangulation.reproj_error_px)}
    P = np.where(mv.valid[:, None], mv.points3d, np.nan).astype(np.float64)
    if mode == "snap" and mv.valid.sum() > 0:
        from sphear_core.ops.proximity import snap_to_surface

        P, _, _, dist = snap_to_surface(P, V, F)
        info["snap_distance_mm_median"] = float(np.nanmedian(dist) * 1e3)
    elif mode == "embedding" and mv.valid.sum() > 0:
        from sphear_core.landmarks.refine import refine_on_surface
        from sphear_core.registration import fit_single

        emb = fit_single(V, F, steps=refine_steps, seed=seed, device=device)
        rr = refine_on_surface(emb, P, mv.points2d, mv.cameras, mv.visible, surface=(V, F))
        P = np.where(rr.valid[:, None], rr.points, P)
        info["refined_reproj_px_median"] = float(np.nanmedian(rr.reproj_error_px))
        info["refine_embedding_steps"] = refine_steps
    return P, info


def _nanmedian(x) -> float:
    """The median of the finite values; NaN (without numpy's warning) when there are none."""
    x = np.asarray(x, np.float64)
    return float(np.median(x[np.isfinite(x)])) if np.isfinite(x).any() else float("nan")


def _surface_distance(A_V, A_F, points) -> np.ndarray:
    from sphear_core.ops.proximity import ExactSurfaceProjector as SurfaceProjector

    return SurfaceProjector(A_V, A_F).project(points)[3]


TEMPLATE_LANDMARKS = ("auto", "defined", "facemesh")


def _mm(d: np.ndarray) -> dict:
    return {"mean": float(d.mean() * 1e3), "median": float(np.median(d) * 1e3)}


def project_registration(template, vertices, scan_V, scan_F, **options):
    """Skin vertices of a registration (V_skin, 3) with the outer skin projected onto the scan
    (:func:`.projection.project_onto_scan`, ``options`` passed on) and the sockets and neck cap
    following by the harmonic extension. Returns ``(vertices (V_skin, 3), ProjectionReport)``.
    For a registration made with ``project="none"``; :func:`register` does the same inline, on
    the outer skin before its one extension into the sockets."""
    from sphear_core.registration.prior import extend_into_sockets, outer_skin

    ids, F_outer = outer_skin(template)
    remap = -np.ones(template.n_vertices, np.int64)
    remap[ids] = np.arange(len(ids))
    R = np.asarray(vertices, np.float64)
    R_outer, report = project_onto_scan(R[ids], remap[F_outer], scan_V, scan_F, **options)
    return extend_into_sockets(template, ids, R_outer), report


def register(scan_V, scan_F, *, template=None, landmarks="auto", steps: int = 10000, seed: int = 0,
             device="cpu", refine_landmarks="snap", template_landmarks="auto", prior="default",
             project="scan", refine_iterations: int = REFINE_ITERATIONS, refine_prior: str = REFINE_PRIOR,
             refine_landmark_weight: float = REFINE_LANDMARK_WEIGHT, refine_landmark_groups: dict | None = None,
             refine_landmark_robust: dict | None = None, progress_callback=None, name: str = "scan",
             colors: ScanColors | None = None, stage_callback=None, orientation: str = "auto",
             units: str = "auto", landmark_correction: bool = True, refine_landmark_reliability: bool = True,
             **train_options) -> Registration:
    """Register the template's skin to a scan.

    ``landmarks``: "auto" or a (478, 3) array in the scan's units (NaN = missing).
    ``units``: the scan's units, "auto" (default: m, dm, cm or mm from its size) or one of
    :data:`UNITS`. A face that comes out outside :data:`FACE_SCALE_RANGE` times the template's
    (the landmark similarity's scale) is noted and logged as a likely unit error.
    ``orientation``: for auto landmarks, "auto" (default) finds the scan's up and front axes when
    it does not come in SPHEAR's (+Y up, face toward +Z) and renders a tilted face upright, "given"
    takes it as it is
    (:func:`scan_landmarks_auto`). With given landmarks any orientation works.
    ``colors``: the scan's vertex colours or texture (:class:`ScanColors`), shown in the automatic
    landmarks' renders; None renders it in a uniform skin tone. Not used with given landmarks.
    ``refine_landmarks``: how auto landmarks are put on the surface (see :func:`scan_landmarks_auto`).
    ``template_landmarks``: the template side of L_lmks. "defined" is the template's own 478
    points; "facemesh" the same points as FaceMesh finds them on the template
    (:mod:`sphear_core.landmarks.template_facemesh`), so a detector's systematic offsets cancel;
    "auto" (default) picks "facemesh" for auto landmarks and "defined" for given ones.
    ``landmark_correction`` (default True; not in the paper): auto landmarks matched to the
    template's FaceMesh points are corrected by the committed model of what FaceMesh reads wrong
    about a face's shape (:mod:`sphear_core.landmarks.correction`; made for the default template,
    so another template's scans are not corrected, which is logged). Not used with given landmarks.
    ``prior``: "default" (the committed template prior, see :mod:`.prior`), a path, or None to
    train from random weights as in the paper. The scan is similarity-aligned to the template by
    its landmarks before training and the result mapped back, so the scan may be in any pose.
    ``project``: "scan" (default) snaps the registered outer skin onto the scan where it is within
    2 mm (:func:`.projection.project_onto_scan`, not in the paper); "none" keeps the embedding's
    R = g(f(V_t, c_t), c_s) as it is. Either way ``metrics`` reports the embedding's own fit too.
    ``refine_iterations`` (default :data:`REFINE_ITERATIONS`; not in the paper) rounds of
    non-rigid ICP (:func:`refine_nricp`, point-to-plane) run from the registration before the
    projection: the embedding gives the global correspondence, the ICP takes out its local folds
    and blur. On the benchmark's clean ICT targets this lowers the face correspondence error from
    ~2.5 / 2.9 to ~1.4 / 1.7 mm (neutral / expressions) and scan-to-template from ~0.4 to ~0.1
    mm. ``refine_iterations=0, project="none"`` gives the paper's ``R = g(f(V_t, c_t), c_s)``
    unchanged. ``refine_prior`` (default :data:`REFINE_PRIOR`): the ICP's smoothness prior,
    "rigid", "deformation" or "laplacian" (:func:`.nricp.nricp_deform`). ``refine_landmark_weight`` (default
    :data:`REFINE_LANDMARK_WEIGHT`; 0 leaves the term out): the ICP also pulls the template's
    face-mesh landmarks to the scan's (paired as in L_lmks), the face oval's a twentieth as hard, and
    all but the lips' less the farther they stay off (:data:`REFINE_LANDMARK_GROUPS`,
    :data:`REFINE_LANDMARK_ROBUST`). ``refine_landmark_groups`` ({group: weight relative to
    ``refine_landmark_weight``}, "others" for the rest of the face mesh) and
    ``refine_landmark_robust`` ({group: scale in m}: its landmarks pull less round by round the
    farther they stay off; {} for none) change them (:func:`refine_landmark_pairs`).
    ``refine_landmark_reliability`` (default True; stop 36): with corrected automatic landmarks, each
    pair's weight is also scaled by how well the correction places its landmark (:func:`icp_point_weights`).
    ``progress_callback(step, steps, losses)`` follows the training; ``stage_callback(text)`` is
    told each stage as it starts ("checking the scan", "landmarks: ...", "training", "non-rigid
    ICP", "projection onto the scan", "metrics"), and ``metrics["stage_seconds"]`` records them.
    ``train_options`` are :class:`.train.TrainConfig` fields. Where not given, register() departs
    from the paper's training in three (see the constants above): ``w_def`` (``W_DEF``),
    error-driven sampling (``adaptive_sampling=ADAPTIVE_SAMPLING``) and a learning-rate warm-up
    (``lr_warmup=min(LR_WARMUP_MAX, steps // 4)``); pass ``w_def=0, adaptive_sampling=0,
    lr_warmup=0, prior=None`` for the paper's.
    """
    from dataclasses import replace

    from sphear_core.registration.baselines import landmark_procrustes
    from sphear_core.registration.nricp import check_weight
    from sphear_core.registration.prior import (
        WARM_W_REG_START,
        extend_into_sockets,
        load_prior,
        template_surface,
        warm_start,
    )
    from sphear_core.registration.train import PairTrainer, TrainConfig
    from sphear_core.template.template import default_template

    t0 = time.time()
    if project not in PROJECT_MODES:
        raise InputError(f"project must be one of {PROJECT_MODES}, got {project!r}")
    if template_landmarks not in TEMPLATE_LANDMARKS:
        raise InputError(f"template_landmarks must be one of {TEMPLATE_LANDMARKS}, got {template_landmarks!r}")
    if orientation not in ORIENTATIONS:
        raise InputError(f"orientation must be one of {ORIENTATIONS}, got {orientation!r}")
    _check_refine_iterations(refine_iterations)  # before the training, not after it
    _check_refine_prior(refine_prior)
    check_weight(refine_landmark_weight, "refine_landmark_weight")
    stages = _Stages(stage_callback)
    stages.start("checking the scan")
    tpl = template or default_template()
    lm_groups = dict(REFINE_LANDMARK_GROUPS if refine_landmark_groups is None else refine_landmark_groups)
    lm_robust = dict(REFINE_LANDMARK_ROBUST if refine_landmark_robust is None else refine_landmark_robust)
    if refine_iterations and refine_landmark_weight > 0:  # bad groups: refused now, not after the training
        check_landmark_groups(tpl, lm_groups, lm_robust)
    V, F, rep, used, kept = _prepare_scan(scan_V, scan_F, name, units)
    if colors is not None:  # against the scan as given, then cut as the scan was
        colors = colors.checked(len(scan_V), len(scan_F), name).subset(used, kept)
    auto = isinstance(landmarks, str)
    if auto and landmarks != "auto":
        raise InputError(f"landmarks must be 'auto' or an array (478, 3), got {landmarks!r}")
    if template_landmarks == "auto":
        template_landmarks = "facemesh" if auto else "defined"
    # the template's FaceMesh points, computed once (a template without its committed file renders them): the
    # template side of L_lmks, and what the automatic landmarks' orientation check fits
    from sphear_core.landmarks.template_facemesh import template_facemesh_landmarks

    fm_landmarks = fm_points = None
    if template_landmarks == "facemesh" or (auto and orientation == "auto"):
        fm_landmarks = template_facemesh_landmarks(tpl).reliable(tpl)  # as reliable_points() gives them
        fm_points = fm_landmarks.points(tpl.vertices, tpl.faces)
    if auto:
        stages.start("landmarks: 16 views, FaceMesh, triangulation")
        correction = None
        if landmark_correction and template_landmarks == "facemesh":
            from sphear_core.landmarks.correction import load_correction

            correction = load_correction(tpl)
        P, lm_info = scan_landmarks_auto(V, F, refine=refine_landmarks, seed=seed, device=device,
                                         colors=colors, orientation=orientation, template_points=fm_points, name=name,
                                         correction=correction)
        if correction is None and landmark_correction:
            lm_info["correction"]["why"] = ("the template side is the defined points" if template_landmarks == "defined"
                                            else "no model for this template")
        if colors is not None:
            lm_info["colour_source"] = colors.source
    else:
        P = np.asarray(landmarks, np.float64) * rep.unit_scale
        check_shape(P, "landmarks", (478, 3))
        lm_info = {"source": "given"}
    Vt, Ft, Pt, outer_ids = template_surface(tpl)
    Pt_all = tpl.landmark_points(tpl.vertices.astype(np.float64), "478")
    if template_landmarks == "facemesh":
        Pt_all = fm_points
        Pt = Pt_all[:468]
    lm_info["template_landmarks"] = template_landmarks
    use = np.isfinite(P).all(1)[:468] & np.isfinite(Pt).all(1)
    if use.sum() < MIN_LANDMARKS:
        seen = f" (orientation: {lm_info['orientation']})" if "orientation" in lm_info else ""
        raise InputError(f"{name}: only {int(use.sum())} usable skin landmarks (need at least {MIN_LANDMARKS}); "
                         f"the face may be hidden, cut off or not frontal enough in the rendered views{seen}")
    P_skin = P[:468]
    sim = landmark_procrustes(P_skin[use], Pt[use])  # scan -> template frame
    face_scale = 1.0 / sim.scale  # the scan's face over the template's
    if not FACE_SCALE_RANGE[0] <= face_scale <= FACE_SCALE_RANGE[1]:
        rep.notes.append(f"the face is {face_scale:.2f} times the template's: are the units right? (read as "
                         f"{rep.unit_guess}; give them with units= / --units)")
        log.warning("%s: %s", name, rep.notes[-1])
    rng = np.random.default_rng(seed)
    F_train = _train_faces(V, F, rng)
    warm = load_prior(None if prior == "default" else prior, template=tpl, device=device) if prior else None
    fields = set(TrainConfig.__dataclass_fields__)
    unknown = sorted(set(train_options) - fields)
    if unknown:
        raise InputError(f"unknown training options {unknown}")
    cfg = replace(TrainConfig(), steps=steps, seed=seed, **train_options)
    if warm is not None and "w_reg_start" not in train_options:
        cfg = replace(cfg, w_reg_start=WARM_W_REG_START)
    if "w_def" not in train_options:
        cfg = replace(cfg, w_def=W_DEF)
    if "adaptive_sampling" not in train_options:
        cfg = replace(cfg, adaptive_sampling=ADAPTIVE_SAMPLING)
    if "lr_warmup" not in train_options:
        cfg = replace(cfg, lr_warmup=min(LR_WARMUP_MAX, int(steps) // 4))
    stages.start("training")
    trainer = PairTrainer(Vt, Ft, sim.apply(V), F_train, Pt[use], sim.apply(P_skin[use]), cfg, device=device)
    if warm is not None:
        warm_start(trainer, warm)
    trainer.run(progress_callback)
    emb = trainer.result()
    emb.info["scan_to_template_similarity"] = sim.to_dict()
    R_outer = sim.invert(emb.register(Vt[: len(outer_ids)].astype(np.float32)).astype(np.float64))
    skin_F = tpl.faces[tpl.skin_faces]
    outer_F = Ft[np.all(Ft < len(outer_ids), axis=1)]  # the outer skin's faces (the same as outer_skin's)
    s2t_points = V[rng.choice(len(V), size=min(len(V), 20000), replace=False)]
    fit = {}
    proj_report = None
    if project == "scan" or refine_iterations:
        # the embedding's own surface fit, then the refinement's / projection's
        fit["embedding_template_to_scan_mm"] = _mm(_surface_distance(V, F, R_outer))
        fit["embedding_scan_to_template_mm"] = _mm(_surface_distance(R_outer, outer_F, s2t_points))
    marks = point_weights = None
    if refine_iterations:
        stages.start("non-rigid ICP")
        if refine_landmark_weight > 0:  # the template side as L_lmks has it
            point_weights = icp_point_weights(correction, lm_info) if auto and refine_landmark_reliability else None
            marks = refine_landmark_pairs(tpl, P, fm_landmarks if template_landmarks == "facemesh" else None,
                                          lm_groups, lm_robust, point_weights=point_weights)
        R_outer = refine_nricp(tpl, outer_ids, extend_into_sockets(tpl, outer_ids, R_outer), V, F, sim,
                               iterations=refine_iterations, prior=refine_prior, landmarks=marks,
                               landmark_weight=refine_landmark_weight)[outer_ids]
    if project == "scan":
        stages.start("projection onto the scan")
        R_outer, proj_report = project_onto_scan(R_outer, outer_F, V, F)
    stages.start("metrics")
    R = extend_into_sockets(tpl, outer_ids, R_outer)
    d_t2s = _surface_distance(V, F, R_outer)
    d_s2t = _surface_distance(R_outer, outer_F, s2t_points)
    metrics = {
        "scan": name, "steps": steps, "seed": seed, "device": str(device), "warm_start": warm is not None,
        "seconds": round(time.time() - t0, 2),
        "landmarks": {**lm_info, "used": int(use.sum()), "face_scale": round(float(face_scale), 4)},
        "template_to_scan_mm": _mm(d_t2s), "scan_to_template_mm": _mm(d_s2t),
        # the same scan points against the whole written mesh: the outer skin above leaves out the
        # sockets and the neck cap, so a scan's bottom (below the neck) counts as error there
        "scan_to_written_mesh_mm": _mm(_surface_distance(R, skin_F, s2t_points)), **fit,
        "projection": proj_report.to_dict() if proj_report is not None else None,
        "refine_iterations": int(refine_iterations),
        "refine_stiffness": list(REFINE_STIFFNESS), "refine_point_weight": REFINE_POINT_WEIGHT,
        "refine_prior": refine_prior,
        "refine_landmarks": None if marks is None else {"groups": lm_groups, "robust_m": lm_robust,
                                                        "weight": float(refine_landmark_weight), "pairs": len(marks[0]),
                                                        "point_weights": None if point_weights is None
                                                        else POINT_WEIGHTS_SOURCE},
        "scan_report": {k: v for k, v in rep.__dict__.items()},
        "template_hash": tpl.hash,
    }
    metrics["stage_seconds"] = stages.finish()
    return Registration(R, skin_F, P, Pt_all, emb, metrics, V, F, rep, sim)


class _Stages:
    """Seconds per stage of a registration, each stage told to ``callback`` as it starts."""

    def __init__(self, callback=None):
        self.callback, self.seconds, self.current, self.t = callback, {}, None, time.time()

    def start(self, label: str | None) -> None:
        now = time.time()
        if self.current is not None:
            self.seconds[self.current] = round(self.seconds.get(self.current, 0.0) + now - self.t, 2)
        self.current, self.t = label, now
        if label is not None and self.callback is not None:
            self.callback(label)

    def finish(self) -> dict:
        self.start(None)
        return dict(self.seconds)


def _check_refine_iterations(n) -> None:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
        raise InputError(f"refine_iterations must be an integer >= 0, got {n!r}")


POINT_WEIGHTS_SOURCE = "the landmark correction's held-out error per point"


def icp_point_weights(correction, lm_info: dict) -> np.ndarray | None:
    """(478,) weights of the ICP's landmark pairs for automatic landmarks (``lm_info``: what
    :func:`scan_landmarks_auto` says of them), when ``correction`` corrected them: how well it places
    each point on held-out heads (:meth:`~sphear_core.landmarks.correction.LandmarkCorrection.point_weights`,
    the inverse of its squared error, 1 at the median point, 0.25-4), since a pair pulls the skin as
    hard as its landmark is trusted. None (every pair as its group weighs it) when the landmarks were
    not corrected or the model does not carry its errors. Chosen on the six tuning heads of index 100,
    then run on the benchmark's 30 ICT targets (docs/registration.md, *Stop 36*)."""
    if correction is None or not lm_info.get("correction", {}).get("applied"):
        return None
    return correction.point_weights()


def refine_landmark_pairs(template, P: np.ndarray, surface_landmarks=None, groups=REFINE_LANDMARK_GROUPS,
                          robust=REFINE_LANDMARK_ROBUST, point_weights: np.ndarray | None = None):
    """``(face, bary, points, weights, scales)`` for :func:`refine_nricp`'s landmark term: the
    template's points of the FaceMesh landmark ``groups`` and the scan's landmarks ``P`` (478, 3) of
    the same index, each pair's weight relative to the term's (``groups`` {name: relative weight},
    or names, each then 1; the name "others" stands for every face-mesh point, 0-467, that no other
    named group holds) and its robust scale (``robust`` {name: scale}, in m in the template's frame,
    where the ICP runs; a pair of a group
    not in it: inf, never down-weighted; see :func:`~sphear_core.registration.nricp.nricp_deform`'s
    ``landmark_scale``). ``surface_landmarks`` (a
    :class:`~sphear_core.landmarks.template_facemesh.SurfaceLandmarks`, as register's L_lmks uses
    them with ``template_landmarks="facemesh"``: where FaceMesh finds them on the template, its
    reliable ones) are the template's points; None: its defined ones. ``point_weights`` (478,), when
    given, scale each landmark's pair weight (:func:`icp_point_weights`). Pairs missing on either side
    are left out."""
    P = np.asarray(P, np.float64)
    check_shape(P, "landmarks", (478, 3))
    if surface_landmarks is None:
        face, bary = template.landmarks478
        valid = np.ones(len(face), bool)
    else:
        face, bary, valid = surface_landmarks.face, surface_landmarks.bary, surface_landmarks.valid
    relative, robust = check_landmark_groups(template, groups, robust)
    members = {g: template.landmark_groups[g] for g in (*relative, *robust) if g != OTHER_LANDMARKS}
    if OTHER_LANDMARKS in relative or OTHER_LANDMARKS in robust:
        named = np.zeros(len(face), bool)
        named[[i for g in relative if g != OTHER_LANDMARKS for i in template.landmark_groups[g]]] = True
        named[N_FACE_MESH_POINTS:] = True  # the irises are no face-mesh point
        members[OTHER_LANDMARKS] = np.nonzero(~named)[0]
    weight = np.zeros(len(face))
    for g, w in relative.items():
        weight[members[g]] = np.maximum(weight[members[g]], w)
    if point_weights is not None:
        from sphear_core.registration.nricp import check_weights

        check_shape(point_weights, "point_weights", (len(face),))
        weight = weight * check_weights(point_weights, len(face), "point_weights")
    scale = np.full(len(face), np.inf)
    for g, sc in robust.items():
        scale[members[g]] = np.minimum(scale[members[g]], sc)
    keep = (weight > 0) & valid & np.isfinite(P).all(1)
    return np.asarray(face)[keep], np.asarray(bary)[keep], P[keep], weight[keep], scale[keep]


def check_landmark_groups(template, groups, robust) -> tuple[dict, dict]:
    """``(groups, robust)`` of :func:`refine_landmark_pairs` as two dicts ({name: relative weight},
    {name: scale}; plain names weigh 1), refused by the group's name when a group is unknown (neither
    the template's nor "others"), a weight is not a number >= 0 or a scale not one > 0."""
    from sphear_core.registration.nricp import check_weight

    relative = dict(groups) if isinstance(groups, dict) else dict.fromkeys(groups, 1.0)
    robust = dict(robust or {})
    for g in (*relative, *robust):
        if g != OTHER_LANDMARKS and g not in template.landmark_groups:
            raise InputError(f"unknown landmark group {g!r}; the template has {sorted(template.landmark_groups)} "
                             f"and {OTHER_LANDMARKS!r}")
    for g, w in relative.items():
        check_weight(w, f"the weight of landmark group {g!r}")
    for g, sc in robust.items():
        check_weight(sc, f"the robust scale of landmark group {g!r}")
        if not sc > 0:
            raise InputError(f"the robust scale of landmark group {g!r} must be > 0 (leave the group out for none)")
    return relative, robust


def _check_refine_prior(prior) -> None:
    from sphear_core.registration.nricp import PRIORS

    if prior not in PRIORS:
        raise InputError(f"refine_prior must be one of {PRIORS}, got {prior!r}")


def refine_nricp(template, outer_ids, R, scan_V, scan_F, sim, *, iterations: int = REFINE_ITERATIONS,
                 stiffness=REFINE_STIFFNESS, cover: bool = True, cover_points: int | None = None,
                 point_weight: float | None = REFINE_POINT_WEIGHT, prior: str = REFINE_PRIOR,
                 landmarks: tuple[np.ndarray, ...] | None = None,
                 landmark_weight: float = REFINE_LANDMARK_WEIGHT) -> np.ndarray:
    """Non-rigid ICP of a registration ``R`` (template vertices in scan coordinates) onto the scan.

    In the template frame (``sim``: scan -> template), the outer skin ``outer_ids`` is pulled to
    its closest scan points, not to faces on a hole's border, against the template's own shape
    as the smoothness prior (:func:`sphear_core.registration.nricp.nricp_deform`, the stiffness
    decaying from ``stiffness[0]`` to ``stiffness[1]``, default :data:`REFINE_STIFFNESS`); scan
    points the skin does not reach (1-10 mm off, not on a hole's border) pull their closest skin
    points in turn (the coverage term; ``cover=False`` leaves it out), at
    most ``cover_points`` of them (default :data:`COVER_POINTS`). ``point_weight`` (default
    :data:`REFINE_POINT_WEIGHT`): the skin is pulled to the scan's tangent planes there, free to
    slide along them (:func:`~sphear_core.registration.nricp.nricp_deform`); None pulls it to the
    closest points themselves. ``prior`` (default :data:`REFINE_PRIOR`): the smoothness prior, "rigid"
    (deformation gradients, each pulled to its nearest rotation), "deformation" (the same, pulled to the
    identity) or "laplacian" (the template's Laplacian coordinates).
    ``landmarks`` ``(face (K,), bary (K, 3), points (K, 3)[, weights (K,)[, scales (K,)]])``: template
    surface points (faces of ``template.faces`` on the skin, barycentric) and the scan landmarks they
    belong at (scan coordinates; rows with a NaN point are left out), each pulled there with
    ``landmark_weight`` (default :data:`REFINE_LANDMARK_WEIGHT`; a skin vertex's own pull to the scan
    is 1) times its own weight (default 1), down-weighted round by round at its robust scale (m in the
    template frame; default inf, never; see :func:`~sphear_core.registration.nricp.nricp_deform`'s
    ``landmark_scale``); :func:`refine_landmark_pairs` gives both.
    Returns the refined skin vertices in scan coordinates.
    """
    from sphear_core.ops.proximity import ExactSurfaceProjector
    from sphear_core.ops.topology import vertex_normals
    from sphear_core.registration.nricp import check_scales, check_weight, check_weights, nricp_deform
    from sphear_core.registration.projection import _border_faces

    ns = template.n_skin_vertices
    _check_refine_iterations(iterations)
    _check_refine_prior(prior)
    stiff = np.asarray(stiffness, np.float64) if np.ndim(stiffness) == 1 else np.zeros(0)
    if stiff.shape != (2,) or not np.all(np.isfinite(stiff) & (stiff > 0)):
        raise InputError(f"stiffness must be two positive numbers (first round, last round), got {stiffness!r}")
    V = sim.apply(np.asarray(scan_V, np.float64))
    proj = ExactSurfaceProjector(V, scan_F)
    border = _border_faces(scan_F, len(V))
    pts = None
    if cover:
        # the scan points that pull the skin where it does not reach them: on a face, off the
        # holes' borders, at most COVER_POINTS of them
        usable = np.zeros(len(V), bool)
        usable[scan_F.ravel()] = True
        usable[scan_F[border].ravel()] = False
        pick = np.nonzero(usable)[0]
        n_cover = COVER_POINTS if cover_points is None else int(cover_points)
        if n_cover < 1:
            raise InputError(f"cover_points must be at least 1 (cover=False leaves the term out), got {cover_points!r}")
        if len(pick) > n_cover:
            pick = np.sort(np.random.default_rng(0).choice(pick, n_cover, replace=False))
        pts = (V[pick], vertex_normals(V, scan_F)[pick])
    marks = landmark_scale = None
    if landmarks is not None:
        if len(landmarks) not in (3, 4, 5):
            raise InputError("landmarks must be (face (K,), bary (K, 3), points (K, 3)[, weights (K,)[, scales (K,)]])")
        face, bary, P = (np.asarray(a) for a in landmarks[:3])
        if face.ndim != 1 or not np.issubdtype(face.dtype, np.integer) or (
                len(face) and (face.min() < 0 or face.max() >= len(template.faces))):
            raise InputError(f"landmarks: face must be (K,) indices of the template's {len(template.faces)} faces")
        check_shape(bary, "landmark bary", (len(face), 3))
        check_shape(P, "landmark points", (len(face), 3))
        own = np.ones(len(face)) if len(landmarks) == 3 else check_weights(landmarks[3], len(face), "landmarks: weights")
        scales = np.full(len(face), np.inf) if len(landmarks) < 5 else check_scales(landmarks[4], len(face),
                                                                                     "landmarks: scales")
        check_weight(landmark_weight, "landmark_weight")
        keep = np.isfinite(P.astype(np.float64)).all(1)
        marks = (template.faces[face[keep]], bary[keep], sim.apply(P[keep].astype(np.float64)))
        landmark_weight = float(landmark_weight) * own[keep]
        landmark_scale = scales[keep] if np.isfinite(scales[keep]).any() else None
    x = nricp_deform(template, proj, sim.apply(np.asarray(R, np.float64)[:ns]), np.asarray(outer_ids),
                     iterations=iterations, stiffness=tuple(stiff), exclude_faces=border, cover=pts,
                     point_weight=point_weight, prior=prior, landmarks=marks, landmark_weight=landmark_weight,
                     landmark_scale=landmark_scale)
    return sim.invert(x)


def scan_colors(mesh, path) -> ScanColors | None:
    """The colour a loaded scan (:class:`~sphear_core.io.mesh.MeshData` from ``path``) carries: its
    vertex colours, or its base-colour texture (embedded in the file, as a GLB's, or read from
    disk; several, as a photogrammetry scan's, are packed into one by :func:`texture_atlas`); None
    when it has neither. A texture that is missing or unreadable is logged and left out (the
    geometry still registers; with several, its faces show the renders' skin tone); the returned
    colours' ``source`` says why."""
    if mesh.vertex_colors is not None:
        return ScanColors(vertex_colors=mesh.vertex_colors, source=f"vertex colours of {Path(path).name}")
    if mesh.uv is None:
        return None
    if mesh.textures is not None:
        return _atlas_colors(mesh, path)
    if mesh.texture_path is None and mesh.texture_bytes is None:
        return None
    image, what, error = _read_texture(mesh.texture_bytes if mesh.texture_path is None else mesh.texture_path, path)
    if image is None:
        return ScanColors(source=f"none: {what} unreadable ({error})")
    return ScanColors(uv=mesh.uv, face_uv=mesh.face_uv, texture=image, source=what)


def _read_texture(source, path) -> tuple[np.ndarray | None, str, str | None]:
    """(image or None, what it is, why it is not read) for a texture ``source`` of the scan
    ``path``: a Path (relative: to the scan's folder), embedded bytes, or None (a broken embedded image)."""
    from sphear_core.io.image import decode_image, read_image

    what = f"texture embedded in {Path(path).name}"
    try:
        if source is None:
            raise InputError("the file's embedded image is broken")
        if isinstance(source, bytes):
            return decode_image(source, f"{path}: embedded texture"), what, None
        tex_path = Path(source) if Path(source).is_absolute() else Path(path).parent / source
        what = f"texture {tex_path.name}"
        return read_image(tex_path), what, None
    except (OSError, InputError) as e:
        log.warning("%s: texture left out of the landmark renders: %s", path, e)
        return None, what, str(e)


def _atlas_colors(mesh, path) -> ScanColors:
    """:func:`scan_colors` for a scan whose faces use several textures: one atlas of them all,
    each image read only when its cell is filled (a photogrammetry export's 8K pages do not all
    sit in memory at once)."""
    from sphear_core.landmarks.multiview import SKIN_RGB

    names, errors = [], []

    def reader(src):
        def read():
            image, what, error = _read_texture(src, path)
            names.append(what.removeprefix("texture "))
            errors.append(error)
            return image
        return read

    texture, uv, face_uv = texture_atlas([reader(src) for src in mesh.textures], mesh.uv, mesh.face_uv,
                                         mesh.face_texture, SKIN_RGB)
    if all(e is not None for e in errors):
        return ScanColors(source=f"none: its {len(errors)} textures are unreadable ({errors[0]}, ...)")
    source = (f"{len(names)} textures ({', '.join(names[:3])}{', ...' if len(names) > 3 else ''}) "
              f"packed into one {texture.shape[1]}x{texture.shape[0]} image")
    bad = [n for n, e in zip(names, errors, strict=True) if e is not None]
    if bad:
        source += f"; {', '.join(bad)} unreadable, its faces in skin tone"
    return ScanColors(uv=uv, face_uv=face_uv, texture=texture, source=source)


def texture_atlas(images, uv, face_uv, face_texture, fill_rgb, *, max_side: int = TEXTURE_MAX_SIDE, pad: int = 2):
    """Pack the textures of a mesh whose faces use several into one image, for the renders.

    ``images``: a sequence of (H, W, C) images (uint8 or float in [0, 1]; grey, RGB or RGBA), None
    where one could not be read, or zero-argument callables returning one (each called once, when
    its cell is filled, so only one full-size image is held at a time); ``uv`` (Vt, 2) (origin
    bottom-left), ``face_uv`` (F, 3) and ``face_texture`` (F,) (the index of each face's image, -1
    for none). Each image is box-filtered by a whole factor into a cell of a square grid no larger
    than ``max_side`` (and no larger than the images need), its border repeated ``pad`` pixels
    out so filtering does not bleed between cells; faces without a readable image map to a cell
    of ``fill_rgb``. A face's uv are shifted by whole units to start in [0, 1) (a repeating
    texture) and clamped to it. Returns (atlas (H, W, 3) float32, uv (3F, 2), face_uv (F, 3))."""
    face_texture = np.asarray(face_texture, np.int64)
    n = len(images) + 1  # and the fill cell, last
    cols = int(np.ceil(np.sqrt(n)))
    rows = -(-n // cols)
    inner = max_side // cols - 2 * pad
    if inner < 1:
        raise InputError(f"{len(images)} textures do not fit one {max_side}-pixel atlas")
    tiles = {}  # image index -> (its filtered pixels, the source image's extent in them: width, height)
    for k, item in enumerate(images):
        image = item() if callable(item) else item
        if image is not None:
            h, w = np.shape(image)[:2]
            factor = _shrink_factor((h, w), inner)
            tiles[k] = (_fit_texture(image, inner, f"texture {k}").astype(np.float32), w / factor, h / factor)
            del image
    cell = max([max(t.shape[:2]) for t, _, _ in tiles.values()] + [1]) + 2 * pad  # no larger than needed
    atlas = np.empty((rows * cell, cols * cell, 3), np.float32)
    atlas[:] = np.asarray(fill_rgb, np.float32)
    place = np.zeros((n, 4))  # per image (the last: the fill): x0, y0 (pixels), width, height
    for k, (small, w, h) in tiles.items():
        y0, x0 = (k // cols) * cell + pad, (k % cols) * cell + pad
        hs, ws = small.shape[:2]
        atlas[y0 - pad:y0 + hs + pad, x0 - pad:x0 + ws + pad] = np.pad(small, ((pad, pad), (pad, pad), (0, 0)), mode="edge")
        place[k] = (x0, y0, w, h)  # the source image's own extent (the filter pads it to whole blocks)
    y0, x0 = ((n - 1) // cols) * cell + pad, ((n - 1) % cols) * cell + pad
    place[-1] = (x0 + 0.5, y0 + 0.5, 0.0, 0.0)  # every uv of an untextured face: the fill cell's first pixel
    which = np.where(np.isin(face_texture, list(tiles)), face_texture, -1)
    c = np.asarray(uv, np.float64)[np.asarray(face_uv)]  # (F, 3, 2)
    c = np.clip(c - np.floor(c.min(axis=1, keepdims=True)), 0.0, 1.0)
    x = place[which, 0][:, None] + c[..., 0] * place[which, 2][:, None]
    y = place[which, 1][:, None] + (1.0 - c[..., 1]) * place[which, 3][:, None]
    H, W = atlas.shape[:2]
    out = np.stack([x / W, 1.0 - y / H], axis=-1).reshape(-1, 2)
    return atlas, out, np.arange(len(out)).reshape(-1, 3)


def register_file(scan_path, out_dir, *, use_colors: bool = False, **kw) -> Registration:
    """Load a scan (OBJ/PLY/GLB/STL), register it and save the results into ``out_dir``.

    ``use_colors``: the automatic landmarks' renders show the scan's vertex colours or texture
    (:func:`scan_colors`) when it has them. Off by default: the template side of the landmarks is
    found on untextured renders, and on 10 benchmark targets painted with lips, brows and lash
    lines, colour on the scan side alone raised the landmark error from 2.68 to 3.27 mm (the same
    paint on both sides: 2.61 mm; ``benchmarks/landmark_colors.py``, docs/registration.md)."""
    from sphear_core.io.mesh import load_mesh

    m = load_mesh(scan_path)
    lm = kw.pop("landmarks", "auto")
    if isinstance(lm, (str, Path)) and str(lm) != "auto":
        lm = np.load(lm, allow_pickle=False)
    colors = scan_colors(m, scan_path) if use_colors and isinstance(lm, str) else None
    reg = register(m.vertices, m.faces, landmarks=lm, name=Path(scan_path).name, colors=colors, **kw)
    reg.save(out_dir)
    return reg


SCAN_SUFFIXES = (".obj", ".ply", ".glb", ".gltf", ".stl")


def register_folder(in_dir, out_dir, **kw) -> list[dict]:
    """Register every scan in ``in_dir`` into ``out_dir/<stem>/``; finished scans are skipped.

    A scan is finished when its ``metrics.json`` exists (written last, atomically), so a killed
    run restarted with the same command resumes where it stopped. Failures are recorded in
    ``<stem>/error.json`` and the batch goes on.
    """
    out = Path(out_dir)
    results = []
    for scan in sorted(p for p in Path(in_dir).iterdir() if p.suffix.lower() in SCAN_SUFFIXES):
        dest = out / scan.stem
        if (dest / "metrics.json").is_file():
            results.append({"scan": scan.name, "status": "skipped (done)"})
            continue
        try:
            reg = register_file(scan, dest, **kw)
            results.append({"scan": scan.name, "status": "ok", "seconds": reg.metrics["seconds"]})
        except (InputError, MeshError) as exc:
            dest.mkdir(parents=True, exist_ok=True)
            (dest / "error.json").write_text(json.dumps({"scan": scan.name, "error": str(exc)}))
            results.append({"scan": scan.name, "status": f"error: {exc}"})
    return results

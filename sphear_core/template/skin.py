"""The template skin: a graded re-tessellation of the ICT-FaceKit neutral head (build time).

The source surface is ICT's face, back of head and neck, mouth socket and eye sockets: an open
disk whose one boundary loop is the neck. Capping that loop gives a closed genus-0 surface,
which :func:`sphear_core.template.remesh.graded_remesh` re-tessellates with SPHEAR's own
vertices and faces: about 3 mm edges around the eyes, nose and mouth, 3.4 mm on the ears,
5 mm on the rest of the face, 6.5 mm on the neck and 8 mm on the scalp.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from sphear_core.ops.topology import boundary_loops, compact
from sphear_core.template.remesh import RemeshResult, graded_remesh
from sphear_core.template.sources import IctFaceKit

SOURCE_PARTS = ("face", "head_and_neck", "mouth_socket", "eye_socket_left", "eye_socket_right")
CAP_LABEL = len(SOURCE_PARTS)  # label of the neck-cap faces in the source surface

# target edge lengths (metres)
H_INNER_FACE = 3.0e-3
H_OUTER_FACE = 5.0e-3
H_EAR = 3.4e-3
H_EYE_SOCKET = 3.3e-3
H_MOUTH_DEEP = 6.0e-3
H_NECK = 6.5e-3
H_SCALP = 8.0e-3
H_CAP = 9.0e-3
GRADING = 0.25  # max increase of edge length per metre of surface
LEVELS = (3.0e-3, 3.5e-3, 4.1e-3, 4.8e-3, 5.6e-3, 6.6e-3, 8.0e-3)
# remeshing pose: lips and lids slightly apart so projection never jumps between them
OPEN_POSE = {"jawOpen": 0.12, "eyeWide_L": 0.6, "eyeWide_R": 0.6}


@dataclass(frozen=True)
class SourceSkin:
    vertices: np.ndarray  # (V, 3) rest pose, metres; last vertex is the cap centre
    open_vertices: np.ndarray  # (V, 3) the remeshing pose
    faces: np.ndarray  # (F, 3)
    face_label: np.ndarray  # (F,) index into SOURCE_PARTS, CAP_LABEL for the cap
    ict_vertex: np.ndarray  # (V,) ICT vertex id, -1 for the cap centre


def source_skin(ict: IctFaceKit) -> SourceSkin:
    """ICT's skin parts as one surface, capped at the neck (closed, genus 0)."""
    tri = ict.part_triangles(*SOURCE_PARTS)
    used, F = compact(ict.triangles[tri], len(ict.vertices))
    label = np.searchsorted([ict.part_names.index(p) for p in SOURCE_PARTS], ict.triangle_part[tri])
    loops = boundary_loops(F)
    if len(loops) != 1:
        raise RuntimeError(f"ICT skin should have exactly one boundary loop (the neck), found {len(loops)}")
    loop = loops[0]
    V = ict.vertices[used]
    centre = len(V)
    # the loop follows the faces' orientation, so (b, a, centre) closes it consistently
    cap = np.stack([np.roll(loop, -1), loop, np.full(len(loop), centre)], axis=1)
    names = list(ict.expression_names)
    delta = sum(w * ict.expression_delta[names.index(n)] for n, w in OPEN_POSE.items())
    V_rest = np.vstack([V, V[loop].mean(0)])
    V_open = np.vstack([V + delta[used], (V + delta[used])[loop].mean(0)])
    return SourceSkin(
        vertices=V_rest, open_vertices=V_open, faces=np.vstack([F, cap]),
        face_label=np.concatenate([label, np.full(len(cap), CAP_LABEL)]),
        ict_vertex=np.concatenate([used, [-1]]),
    )


def _smoothstep(x, a, b):
    t = np.clip((x - a) / (b - a), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def sizing_field(src: SourceSkin, ict: IctFaceKit) -> np.ndarray:
    """Target edge length (V,) on the source vertices, graded to change slowly over the surface."""
    V, F = src.vertices, src.faces
    lm = ict.vertices[ict.landmarks68_vertex]
    d_features, _ = cKDTree(lm[17:]).query(V)  # brows, nose, eyes, mouth
    d_lips, _ = cKDTree(lm[48:]).query(V)
    vlabel = np.full(len(V), CAP_LABEL)
    for lab in range(CAP_LABEL):
        vlabel[np.unique(F[src.face_label == lab])] = lab
    h = H_INNER_FACE + (H_OUTER_FACE - H_INNER_FACE) * _smoothstep(d_features, 0.012, 0.035)
    h = np.where((vlabel == 0) & (np.abs(V[:, 0]) > 0.062), H_EAR, h)
    h = np.where(vlabel == 1, H_SCALP, h)
    h = np.where(vlabel == CAP_LABEL, H_CAP, h)
    h = np.where(vlabel == 2, np.where(d_lips < 0.012, H_INNER_FACE, H_MOUTH_DEEP), h)
    h = np.where((vlabel == 3) | (vlabel == 4), H_EYE_SOCKET, h)
    h = np.where((vlabel == 0) & (V[:, 1] < -0.095), np.maximum(h, H_NECK), h)
    # Lipschitz grading along edges: h(x) <= h(y) + GRADING * |x - y|
    E = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    L = np.linalg.norm(V[E[:, 0]] - V[E[:, 1]], axis=1)
    for _ in range(1000):
        h_new = h.copy()
        np.minimum.at(h_new, E[:, 0], h[E[:, 1]] + GRADING * L)
        np.minimum.at(h_new, E[:, 1], h[E[:, 0]] + GRADING * L)
        if np.array_equal(h_new, h):
            break
        h = h_new
    return h


def build_skin(ict: IctFaceKit) -> tuple[SourceSkin, RemeshResult]:
    """Re-tessellate the capped ICT skin; returns the source and the new skin (rest pose)."""
    src = source_skin(ict)
    h = sizing_field(src, ict)
    # ICT's 68 landmark vertices stay vertices, so the iBUG-68 set is exact on the template
    pos = {int(v): i for i, v in enumerate(src.ict_vertex)}
    anchors = np.array([pos[int(v)] for v in ict.landmarks68_vertex])
    res = graded_remesh(src.open_vertices, src.faces, src.face_label, h, list(LEVELS), V_rest=src.vertices,
                        ignore_label_pairs={(0, 1)}, keep_vertices=anchors)
    return src, res

"""Build the SPHEAR template head from the open data in ``../shared/data``.

    python -m sphear_core.template.build --shared ../shared/data --out sphear_core/assets/template

Deterministic: the same inputs give a byte-identical ``template.npz``. The topology is
SPHEAR's own (see :mod:`sphear_core.template.skin` and :mod:`sphear_core.template.procedural`);
ICT-FaceKit's neutral head only supplies the surface the skin is fitted to, its teeth shapes
and its 68 landmark positions; MediaPipe's canonical face supplies the meaning of the 478
FaceMesh landmark indices.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import numpy as np

from sphear_core.ops.proximity import SurfaceProjector
from sphear_core.ops.topology import boundary_loops, manifold_report, vertex_normals
from sphear_core.template import landmark_fit, mouth, procedural, rig, skin, uv
from sphear_core.template.parts import PART, PART_NAMES, SKIN_PARTS
from sphear_core.template.sources import load_ict, load_mediapipe_canonical

log = logging.getLogger("sphear.template.build")

ATTRIBUTION = [
    "Skin surface fitted to ICT-FaceKit Light (MIT, (c) 2020 USC Institute for Creative Technologies)",
    "Teeth shapes re-tessellated from ICT-FaceKit Light (MIT)",
    "FaceMesh landmark semantics from MediaPipe face geometry (Apache-2.0, Google)",
]


class Assembly:
    """Accumulates part meshes into one vertex/face array with part labels and UVs."""

    def __init__(self):
        self.V, self.F, self.vpart, self.fpart, self.UV, self.FUV = [], [], [], [], [], []
        self.nv = 0
        self.nt = 0

    def add(self, V, F, face_part, uv, face_uv, tile: int, vertex_part=None) -> np.ndarray:
        face_part = np.asarray(face_part)
        if face_part.dtype.kind in "US":
            face_part = np.array([PART[p] for p in face_part])
        if vertex_part is None:
            vertex_part = np.zeros(len(V), np.int64)
            vertex_part[F[:, 0]] = face_part
            vertex_part[F[:, 1]] = face_part
            vertex_part[F[:, 2]] = face_part
        idx = np.arange(self.nv, self.nv + len(V))
        self.V.append(np.asarray(V, np.float64))
        self.F.append(np.asarray(F, np.int64) + self.nv)
        self.vpart.append(np.asarray(vertex_part))
        self.fpart.append(face_part)
        self.UV.append(np.asarray(uv, np.float64) + [tile, 0.0])
        self.FUV.append(np.asarray(face_uv, np.int64) + self.nt)
        self.nv += len(V)
        self.nt += len(uv)
        return idx

    def arrays(self):
        return (np.concatenate(self.V), np.concatenate(self.F), np.concatenate(self.vpart),
                np.concatenate(self.fpart), np.concatenate(self.UV), np.concatenate(self.FUV))


def _fit_sphere(P):
    A = np.c_[2 * P, np.ones(len(P))]
    b = (P ** 2).sum(1)
    x = np.linalg.lstsq(A, b, rcond=None)[0]
    c = x[:3]
    return c, float(np.sqrt(x[3] + c @ c))


def fit_eyes(ict, skin_V, skin_F, skin_label):
    """Eye centres from ICT's scleras (excluding the corneal bulge), radius fitted inside the sockets."""
    centres, radii = {}, {}
    for side, sign in (("left", 1.0), ("right", -1.0)):
        vid = ict.part_vertices(f"eyeball_{side}")
        P = ict.vertices[vid]
        c0, _ = _fit_sphere(P)
        d = P - c0
        back = d[:, 2] / np.linalg.norm(d, axis=1) < np.cos(np.radians(45))
        c, r = _fit_sphere(P[back])
        c[0] = sign * abs(c[0])
        centres[side] = c
        radii[side] = r
    # symmetric eyes, radius clear of the skin around the eye (sockets and lids)
    c_mean = 0.5 * (centres["left"] * [1, 1, 1] + centres["right"] * [-1, 1, 1])
    centres = {"left": c_mean, "right": c_mean * [-1, 1, 1]}
    near = np.isin(skin_label, [PART["eye_socket_left"], PART["eye_socket_right"], PART["face"]])
    verts = np.unique(skin_F[near])
    clear = min(np.linalg.norm(skin_V[verts] - centres[s], axis=1).min() for s in centres)
    r = min(0.5 * (radii["left"] + radii["right"]), clear - 0.3e-3)
    return centres, float(r)


def eye_opening_loops(F: np.ndarray, src_label: np.ndarray) -> dict[str, np.ndarray]:
    """Ordered vertex loops where the outer face meets each eye socket (the lid margins)."""
    out = {}
    for side, lab in (("left", 3), ("right", 4)):
        loops = boundary_loops(F[src_label == lab])
        if len(loops) != 1:
            raise RuntimeError(f"eye socket {side} should have one opening, found {len(loops)}")
        out[side] = loops[0]
    return out


def mouth_loop(F: np.ndarray, src_label: np.ndarray) -> np.ndarray:
    loops = [lp for lp in boundary_loops(F[src_label == 2])]
    return max(loops, key=len)


def _resample(poly: np.ndarray, n: int) -> np.ndarray:
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    t = np.linspace(0, s[-1], n)
    return np.stack([np.interp(t, s, poly[:, k]) for k in range(3)], 1)


def build_lashes(skin_V, skin_F, src_label, loop, side, eye_centre):
    """Upper and lower lash ribbons rooted on the front of the lid margin, leaving along the lid's normal."""
    P = skin_V[loop]
    vn = vertex_normals(skin_V, skin_F)
    # the anterior lid margin: halfway to the face-side neighbours of each margin vertex
    face_f = skin_F[src_label == 0]
    on_loop = np.zeros(len(skin_V), bool)
    on_loop[loop] = True
    e = np.concatenate([face_f[:, [0, 1]], face_f[:, [1, 2]], face_f[:, [2, 0]]])
    e = np.concatenate([e, e[:, ::-1]])
    e = e[on_loop[e[:, 0]] & ~on_loop[e[:, 1]]]
    acc = np.zeros((len(skin_V), 3))
    cnt = np.zeros(len(skin_V))
    np.add.at(acc, e[:, 0], skin_V[e[:, 1]])
    np.add.at(cnt, e[:, 0], 1)
    nb = np.where(cnt[loop, None] > 0, acc[loop] / np.maximum(cnt[loop, None], 1), P)
    front = P + 0.4 * (nb - P)
    nrm = vn[loop]
    i_med = int(np.argmin(np.abs(P[:, 0])))
    i_lat = int(np.argmax(np.abs(P[:, 0])))
    n = len(loop)
    a = [(i_med + k) % n for k in range(((i_lat - i_med) % n) + 1)]
    b = [(i_lat + k) % n for k in range(((i_med - i_lat) % n) + 1)]
    arcs = [np.array(a), np.array(b)]
    upper_arc = max(arcs, key=lambda ix: P[ix, 1].mean())
    lower_arc = min(arcs, key=lambda ix: P[ix, 1].mean())
    meshes = []
    for arc, up, n_roots, L, curl in ((upper_arc, 1.0, 26, 8.0e-3, 1.0), (lower_arc, -1.0, 20, 4.5e-3, 0.6)):
        arc = arc[:: 1 if P[arc[-1], 0] > P[arc[0], 0] else -1]  # order by +x
        roots = _resample(front[arc], n_roots)[1:-1]
        out = _resample(nrm[arc], n_roots)[1:-1]
        radial = roots - eye_centre
        radial[:, 2] = 0.0
        radial /= np.linalg.norm(radial, axis=1, keepdims=True)
        del out  # the margin's normal turns into the eye; lashes leave forward and away from it
        outward = np.array([0.0, 0.35 * up, 1.0]) + 0.25 * radial
        outward /= np.linalg.norm(outward, axis=1, keepdims=True)
        lift = np.array([0.0, up, 0.0]) - (outward @ [0.0, up, 0.0])[:, None] * outward
        lift /= np.linalg.norm(lift, axis=1, keepdims=True)
        u = np.linspace(0, 1, len(roots))
        length = L * (0.45 + 0.55 * np.sin(np.pi * u))
        meshes.append(procedural.eyelash_ribbon(roots, outward, lift, length, curl))
    return meshes


def label_skin(V, F, src_label, lm68, mp_lips_outer, v_uv, on_face):
    """Face labels of the skin: sockets and cap from the source, lips/ears/scalp/neck by geometry."""
    lab = np.full(len(F), PART["face"])
    lab[src_label == 2] = PART["mouth_socket"]
    lab[src_label == 3] = PART["eye_socket_left"]
    lab[src_label == 4] = PART["eye_socket_right"]
    lab[src_label == skin.CAP_LABEL] = PART["neck_cap"]
    outer = lab == PART["face"]
    c = V[F].mean(1)
    # lips: inside the outer lip contour seen from the front, and in front of the teeth
    from matplotlib.path import Path as MplPath

    lips_poly = MplPath(mp_lips_outer[:, :2])
    in_lips = lips_poly.contains_points(c[:, :2]) & (c[:, 2] > mp_lips_outer[:, 2].min() - 8e-3)
    lab[outer & in_lips] = PART["lips"]
    # ears: the two lobes that stick out of the sides of ICT's face UV tile
    fuv = v_uv[F].mean(1)
    ear_zone = on_face[F].all(1) & ((fuv[:, 0] < 0.115) | (fuv[:, 0] > 0.885)) & (fuv[:, 1] > 0.44) & (fuv[:, 1] < 0.71)
    lab[outer & ear_zone & (c[:, 0] > 0)] = PART["ear_left"]
    lab[outer & ear_zone & (c[:, 0] < 0)] = PART["ear_right"]
    outer = lab == PART["face"]
    # scalp: above a hairline that runs from the forehead over the ears to the nape
    ang = np.degrees(np.arctan2(c[:, 0], c[:, 2]))  # 0 = front
    a = np.abs(ang)
    brow_y = lm68[17:27, 1].mean()
    hair_y = np.interp(a, [0, 35, 70, 100, 140, 180], [brow_y + 0.052, brow_y + 0.045, brow_y + 0.005,
                                                       brow_y - 0.005, brow_y - 0.035, brow_y - 0.075])
    lab[outer & (c[:, 1] > hair_y)] = PART["scalp"]
    outer = lab == PART["face"]
    # neck: below the jaw line (under the chin, sloping up toward the nape)
    chin = lm68[8]
    neck_y = chin[1] - 0.012 + 0.35 * (chin[2] - c[:, 2])
    neck_y = np.minimum(neck_y, brow_y - 0.09)
    lab[outer & (c[:, 1] < neck_y)] = PART["neck"]
    return lab


def vertex_labels_from_faces(n, F, flab, priority):
    """Vertex label = label of its incident face that comes first in ``priority``."""
    rank = np.full(len(PART_NAMES), len(priority))
    for r, p in enumerate(priority):
        rank[PART[p]] = r
    best = np.full(n, len(priority) + 1)
    vl = np.zeros(n, np.int64)
    for k in range(3):
        v = F[:, k]
        rk = rank[flab]
        better = rk < best[v]
        # resolve duplicates deterministically: process in face order
        order = np.nonzero(better)[0]
        for f in order:
            if rk[f] < best[v[f]]:
                best[v[f]] = rk[f]
                vl[v[f]] = flab[f]
    return vl


def build(shared: Path | str | None) -> dict:
    t0 = time.time()
    ict = load_ict(shared)
    canon, canon_faces = load_mediapipe_canonical(shared)

    # ---- skin
    src, res = skin.build_skin(ict)
    sV, sF = res.vertices, res.faces
    src_label = src.face_label[res.face_source]
    log.info("skin: %d vertices, %d faces (%.0f s)", len(sV), len(sF), time.time() - t0)
    skin_proj = SurfaceProjector(sV, sF)

    # ---- 68 landmarks: ICT's vertices projected on the skin
    lm68_pts = ict.vertices[ict.landmarks68_vertex]
    lm68_on, lm68_face, lm68_bary, lm68_dist = skin_proj.project(lm68_pts)

    # ---- 478 landmarks: canonical face deformed onto the skin (outer face only)
    outer_faces = np.nonzero(np.isin(src_label, [0, 1]))[0]
    outer_proj = SurfaceProjector(sV, sF[outer_faces])
    targets = {mp: lm68_on[ib] for mp, ib in landmark_fit.MP_TO_IBUG}
    fitted = landmark_fit.fit_canonical(canon, canon_faces, outer_proj, targets)
    mp_on, mp_f_local, mp_bary, _ = outer_proj.project(fitted)
    mp_face = outer_faces[mp_f_local]

    from mediapipe.python.solutions import face_mesh_connections as fmc

    groups = {
        "lips": fmc.FACEMESH_LIPS, "left_eye": fmc.FACEMESH_LEFT_EYE, "right_eye": fmc.FACEMESH_RIGHT_EYE,
        "left_eyebrow": fmc.FACEMESH_LEFT_EYEBROW, "right_eyebrow": fmc.FACEMESH_RIGHT_EYEBROW,
        "face_oval": fmc.FACEMESH_FACE_OVAL, "nose": fmc.FACEMESH_NOSE,
        "left_iris": fmc.FACEMESH_LEFT_IRIS, "right_iris": fmc.FACEMESH_RIGHT_IRIS,
    }
    lm478_groups = {k: sorted({int(i) for e in v for i in e}) for k, v in groups.items()}
    lm478_edges = {k: sorted([sorted(map(int, e)) for e in v]) for k, v in groups.items()}
    lips_outer_idx = _lips_outer_contour(lm478_edges["lips"])
    mp_lips_outer = mp_on[lips_outer_idx] if len(mp_on) > 0 else None

    # ---- skin labels
    v_uv, on_face = uv.ict_face_uv(sV, ict)
    flab_skin = label_skin(sV, sF, src_label, lm68_on, mp_lips_outer, v_uv, on_face)

    # ---- eyes
    centres, r_eye = fit_eyes(ict, sV, sF, flab_skin)
    log.info("eyes: radius %.2f mm, centres %s", r_eye * 1e3, {k: (v * 1e3).round(1).tolist() for k, v in centres.items()})

    # ---- mouth
    teeth = mouth.build_teeth(ict)
    gums = mouth.build_gums(teeth)
    tongue, tongue_line = mouth.build_tongue(teeth)

    # ---- lashes
    loops = eye_opening_loops(sF, src_label)
    lashes = {side: build_lashes(sV, sF, src_label, loops[side], side, centres[side]) for side in ("left", "right")}

    # ---- assemble (skin first, so skin vertex ids are 0..Vs-1)
    asm = Assembly()
    skin_uv, skin_fuv, face_chart = uv.skin_uvs(sV, sF, flab_skin, v_uv, on_face)
    vlab_skin = vertex_labels_from_faces(len(sV), sF, flab_skin, SKIN_PARTS)
    asm.add(sV, sF, flab_skin, skin_uv, skin_fuv, tile=0, vertex_part=vlab_skin)
    eye_ids = {}
    for side, ox in (("left", 0.0), ("right", 0.5)):
        e = procedural.eyeball(centres[side], r_eye)
        parts = np.array([f"{p}_{side}" for p in e.face_part])
        euv = e.uv * 0.5 + [ox, 0.25]
        eye_ids[side] = asm.add(e.vertices, e.faces, parts, euv, e.face_uv, tile=uv.TILES["eyes"])
    mouth_meshes = []
    for t in teeth:
        mouth_meshes.append((t.vertices, t.faces, np.array(["teeth_upper" if t.upper else "teeth_lower"] * len(t.faces))))
    mouth_meshes.append((gums.vertices, gums.faces, gums.face_part))
    mouth_meshes.append((tongue.vertices, tongue.faces, tongue.face_part))
    mV = np.concatenate([m[0] for m in mouth_meshes])
    offs = np.cumsum([0] + [len(m[0]) for m in mouth_meshes])
    mF = np.concatenate([m[1] + o for m, o in zip(mouth_meshes, offs[:-1], strict=True)])
    mP = np.concatenate([m[2] for m in mouth_meshes])
    m_uv, m_fuv = uv.atlas(mV, mF)
    mouth_ids = asm.add(mV, mF, mP, m_uv, m_fuv, tile=uv.TILES["mouth"])
    lash_ids = {}
    for side, ox in (("left", 0.0), ("right", 0.5)):
        ids = []
        for k, m in enumerate(lashes[side]):
            luv = m.uv * [0.5, 0.5] + [ox, 0.5 if k == 0 else 0.0]
            ids.append(asm.add(m.vertices, m.faces, np.array([f"eyelashes_{side}"] * len(m.faces)), luv, m.face_uv,
                               tile=uv.TILES["eyelashes"]))
        lash_ids[side] = ids
    V, F, vpart, fpart, UV, FUV = asm.arrays()

    # ---- iris landmarks on the iris faces
    lm478_face = np.zeros(478, np.int64)
    lm478_bary = np.zeros((478, 3))
    lm478_face[:468] = mp_face
    lm478_bary[:468] = mp_bary
    z_limbus = r_eye * np.cos(np.arcsin(procedural.LIMBUS_RADIUS / r_eye))
    for side, (ci, ring) in landmark_fit.IRIS.items():
        iris_faces = np.nonzero(fpart == PART[f"iris_{side}"])[0]
        proj = SurfaceProjector(V, F[iris_faces])
        centre = centres[side] + [0, 0, z_limbus - procedural.IRIS_RECESS]
        pts = landmark_fit.iris_points(centre, procedural.LIMBUS_RADIUS * 0.98)
        pts[1:, 2] = centres[side][2] + z_limbus
        _, fl, bary, _ = proj.project(pts)
        lm478_face[[ci, *ring]] = iris_faces[fl]
        lm478_bary[[ci, *ring]] = bary

    # ---- rig
    joints, weights = build_rig(ict, V, F, vpart, fpart, sV, sF, flab_skin, loops, lm68_on, centres,
                                teeth, tongue_line, eye_ids, mouth_ids, mP, lash_ids)

    # ---- scalp and eyebrows
    from sphear_core.template import scalp as scalp_mod

    scalp_faces = np.nonzero(fpart == PART["scalp"])[0]
    scalp_vertices, scalp_uv = scalp_mod.parametrize_scalp(V, F[scalp_faces], front=np.array([0, 0, 1.0]))
    brow_pts = lm68_on[17:27]
    eyebrow_mask = scalp_mod.eyebrow_region(V, F, fpart, brow_pts, loops, sV)

    # ---- ICT correspondence of the skin (ground truth for registration benchmarks)
    src_face_ict = np.full(len(V), -1, np.int64)
    src_bary_ict = np.zeros((len(V), 3))
    ict_tri_of_src = _src_face_to_ict_triangle(src, ict)
    ok = ict_tri_of_src[res.vertex_source_face] >= 0
    src_face_ict[: len(sV)][ok] = ict_tri_of_src[res.vertex_source_face][ok]
    src_bary_ict[: len(sV)][ok] = res.vertex_source_bary[ok]

    arrays = {
        "vertices": V.astype(np.float32),
        "faces": F.astype(np.int32),
        "vertex_part": vpart.astype(np.int16),
        "face_part": fpart.astype(np.int16),
        "uv": UV.astype(np.float32),
        "face_uv": FUV.astype(np.int32),
        "face_chart_faces": np.nonzero(face_chart)[0].astype(np.int32),
        "joint_positions": joints.astype(np.float32),
        "joint_parents": np.asarray(rig.JOINT_PARENTS, np.int32),
        "weights": weights.astype(np.float32),
        "landmarks478_face": lm478_face.astype(np.int32),
        "landmarks478_bary": lm478_bary.astype(np.float32),
        "landmarks68_face": lm68_face.astype(np.int32),
        "landmarks68_bary": lm68_bary.astype(np.float32),
        "scalp_faces": scalp_faces.astype(np.int32),
        "scalp_vertices": scalp_vertices.astype(np.int32),
        "scalp_uv": scalp_uv.astype(np.float32),
        "eyebrow_mask": eyebrow_mask,
        "ict_source_triangle": src_face_ict.astype(np.int32),
        "ict_source_bary": src_bary_ict.astype(np.float32),
        "eye_opening_left": loops["left"].astype(np.int32),
        "eye_opening_right": loops["right"].astype(np.int32),
        "mouth_opening": mouth_loop(sF, src_label).astype(np.int32),
    }
    meta = {
        "part_names": list(PART_NAMES),
        "joint_names": list(rig.JOINT_NAMES),
        "landmarks478_groups": lm478_groups,
        "landmarks478_edges": lm478_edges,
        "landmarks68_groups": IBUG68_GROUPS,
        "uv_tiles": uv.TILES,
        "eye_radius_m": r_eye,
        "limbus_radius_m": procedural.LIMBUS_RADIUS,
    }
    return {"arrays": arrays, "meta": meta}


IBUG68_GROUPS = {
    "jaw": list(range(0, 17)), "right_eyebrow": list(range(17, 22)), "left_eyebrow": list(range(22, 27)),
    "nose": list(range(27, 36)), "right_eye": list(range(36, 42)), "left_eye": list(range(42, 48)),
    "lips_outer": list(range(48, 60)), "lips_inner": list(range(60, 68)),
}


def _lips_outer_contour(lip_edges):
    """Ordered outer lip contour from MediaPipe's lip edges (the longer of the two cycles)."""
    adj = {}
    for a, b in lip_edges:
        adj.setdefault(a, []).append(b)
        adj.setdefault(b, []).append(a)
    seen, cycles = set(), []
    for s in sorted(adj):
        if s in seen:
            continue
        cyc, prev, cur = [s], None, s
        seen.add(s)
        while True:
            nxt = [x for x in adj[cur] if x != prev]
            if not nxt or nxt[0] == s:
                break
            prev, cur = cur, nxt[0]
            if cur in seen:
                break
            cyc.append(cur)
            seen.add(cur)
        cycles.append(cyc)
    return np.array(max(cycles, key=len))


def _src_face_to_ict_triangle(src, ict):
    """Map source-skin faces to ICT triangle ids (-1 for the neck cap)."""
    tri = ict.part_triangles(*skin.SOURCE_PARTS)
    out = np.full(len(src.faces), -1, np.int64)
    out[: len(tri)] = tri
    return out


def build_rig(ict, V, F, vpart, fpart, sV, sF, flab_skin, loops, lm68, centres, teeth, tongue_line,
              eye_ids, mouth_ids, mP, lash_ids):
    """Joint rest positions (15, 3) and weights (V, 15)."""
    Jn = rig.J
    nJ = len(rig.JOINT_NAMES)
    joints = np.zeros((nJ, 3))
    # jaw pivot from the rigid motion of ICT's lower teeth under jawOpen
    tooth_v = ict.part_vertices("teeth")
    lower = tooth_v[ict.vertices[tooth_v, 1] < np.median(ict.vertices[tooth_v, 1])]
    # a small opening: ICT's full jawOpen also slides the jaw forward, which would bias the hinge
    d_open = 0.2 * ict.expression_delta[list(ict.expression_names).index("jawOpen")]
    jaw = rig.hinge_pivot(ict.vertices[lower], ict.vertices[lower] + d_open[lower])
    joints[Jn["jaw"]] = jaw
    ears = np.isin(flab_skin, [PART["ear_left"], PART["ear_right"]])
    ear_c = sV[np.unique(sF[ears])].mean(0)
    head = np.array([0.0, ear_c[1] - 0.03, ear_c[2] - 0.012])
    cap = sV[np.unique(sF[flab_skin == PART["neck_cap"]])]
    base = np.array([0.0, cap[:, 1].mean() + 0.01, cap[:, 2].mean() - 0.012])
    neck = 0.5 * (head + base)
    joints[Jn["neck_base"]], joints[Jn["neck"]], joints[Jn["head"]] = base, neck, head
    for side in ("left", "right"):
        for nm in (f"eye_{side}", f"lid_upper_{side}", f"lid_lower_{side}"):
            joints[Jn[nm]] = centres[side]
    upper_t = np.concatenate([t.vertices for t in teeth if t.upper])
    lower_t = np.concatenate([t.vertices for t in teeth if not t.upper])
    joints[Jn["teeth_upper"]] = upper_t.mean(0)
    joints[Jn["teeth_lower"]] = lower_t.mean(0)
    n_line = len(tongue_line)
    for k, frac in enumerate((0.1, 0.45, 0.75)):
        joints[Jn[f"tongue_{k}"]] = tongue_line[int(round(frac * (n_line - 1)))]

    W = np.zeros((len(V), nJ))
    # ---- skin: harmonic weights with region constraints
    ns = len(sV)
    cons = np.full(ns, -1)
    vs = sV
    # neck base: lowest ring of the neck and the cap
    cap_v = np.unique(sF[flab_skin == PART["neck_cap"]])
    cons[vs[:, 1] < cap[:, 1].max() + 0.012] = Jn["neck_base"]
    cons[cap_v] = Jn["neck_base"]
    # neck: a band around the mid-neck joint's height on the neck
    neck_v = np.unique(sF[flab_skin == PART["neck"]])
    # only the back and sides: under the chin the skin must stay free to stretch with the jaw
    band = neck_v[(np.abs(vs[neck_v, 1] - neck[1]) < 0.006) & (vs[neck_v, 2] < neck[2] + 0.02)]
    cons[band] = Jn["neck"]
    # head: cranium, forehead, nose, upper lip, ears, upper cheeks
    brow_y = lm68[17:27, 1].mean()
    eye_y = lm68[36:48, 1].mean()
    nose = lm68[27:36]
    d_nose = np.linalg.norm(vs[:, None] - nose[None], axis=2).min(1)
    mouth_y = lm68[[48, 54, 62, 66], 1].mean()
    head_c = (vs[:, 1] > eye_y + 0.02) & (vs[:, 2] > head[2] - 0.2)
    head_c |= (vs[:, 1] > head[1] + 0.035) & (vs[:, 2] < ear_c[2] + 0.01)  # back of skull
    head_c |= d_nose < 0.015
    head_c |= (vs[:, 1] > mouth_y + 0.003) & (vs[:, 1] < nose[:, 1].min()) & (np.abs(vs[:, 0]) < 0.012) & (vs[:, 2] > 0.09)
    head_c |= np.isin(np.arange(ns), np.unique(sF[ears]))
    head_c |= (vs[:, 1] > eye_y - 0.022) & (np.abs(vs[:, 0]) > 0.045)  # cheekbones / temples
    # jaw: the chin (jaw contour points 6..10) and the lower lip centre; the rest of the
    # mandible and the skin under it blend freely toward head and neck
    chin = lm68[6:11]
    d_jaw = np.linalg.norm(vs[:, None] - chin[None], axis=2).min(1)
    jaw_c = (d_jaw < 0.012) & (vs[:, 2] > lm68[8, 2] - 0.03)
    jaw_c |= (vs[:, 1] < mouth_y - 0.004) & (np.abs(vs[:, 0]) < 0.010) & (vs[:, 2] > 0.085) & (vs[:, 1] > lm68[8, 1] - 0.01)
    # mouth socket: roof with the head, floor with the jaw, sides free
    ms_v = np.unique(sF[flab_skin == PART["mouth_socket"]])
    occl = 0.5 * (upper_t[:, 1].min() + lower_t[:, 1].max())
    head_c[ms_v[vs[ms_v, 1] > occl + 0.012]] = True
    jaw_c[ms_v[vs[ms_v, 1] < occl - 0.012]] = True
    # eyelids: margins follow the lids; the deep sockets stay with the head
    lid_c = np.full(ns, -1)
    for side in ("left", "right"):
        loop = loops[side]
        P = vs[loop]
        cy = 0.5 * (P[:, 1].max() + P[:, 1].min())
        med = np.abs(P[:, 0]).min()
        lat = np.abs(P[:, 0]).max()
        core = (np.abs(P[:, 0]) > med + 0.15 * (lat - med)) & (np.abs(P[:, 0]) < lat - 0.15 * (lat - med))
        lid_c[loop[core & (P[:, 1] >= cy)]] = Jn[f"lid_upper_{side}"]
        lid_c[loop[core & (P[:, 1] < cy)]] = Jn[f"lid_lower_{side}"]
        sock = np.unique(sF[flab_skin == PART[f"eye_socket_{side}"]])
        d_margin = np.linalg.norm(vs[sock][:, None] - P[None], axis=2).min(1)
        deep = sock[d_margin > 0.008]  # the back of the pocket, away from the lids
        head_c[deep] = True
        near_eye = np.linalg.norm(vs - centres[side], axis=1) < 0.026
        head_c &= ~(near_eye & (vs[:, 1] < brow_y - 0.004) & ~np.isin(np.arange(ns), deep))
    cons[head_c & (cons < 0)] = Jn["head"]
    cons[jaw_c & (cons < 0)] = Jn["jaw"]
    cons[lid_c >= 0] = lid_c[lid_c >= 0]
    W[:ns] = rig.harmonic_weights(sV, sF, cons, nJ)

    # ---- rigid and chained parts
    for side in ("left", "right"):
        W[eye_ids[side], Jn[f"eye_{side}"]] = 1.0
    mid = np.asarray(mouth_ids)
    for part, joint in (("teeth_upper", "teeth_upper"), ("teeth_lower", "teeth_lower"),
                        ("gums_upper", "teeth_upper"), ("gums_lower", "teeth_lower")):
        sel = mid[vpart[mid] == PART[part]]
        W[sel, Jn[joint]] = 1.0
    tv = mid[vpart[mid] == PART["tongue"]]
    W[tv] = tongue_weights(V[tv], joints, nJ)
    for side in ("left", "right"):
        up_ids, low_ids = lash_ids[side]
        W[up_ids, Jn[f"lid_upper_{side}"]] = 1.0
        W[low_ids, Jn[f"lid_lower_{side}"]] = 1.0
    return joints, W


def tongue_weights(P, joints, nJ):
    """Smooth chain weights along the tongue: jaw at the root, then tongue_0..2 toward the tip."""
    Jn = rig.J
    chain = [Jn["jaw"], Jn["tongue_0"], Jn["tongue_1"], Jn["tongue_2"]]
    z_nodes = np.array([joints[Jn["tongue_0"], 2] - 0.01, joints[Jn["tongue_0"], 2], joints[Jn["tongue_1"], 2],
                        joints[Jn["tongue_2"], 2]])
    W = np.zeros((len(P), nJ))
    z = np.clip(P[:, 2], z_nodes[0], z_nodes[-1])
    for k in range(len(chain) - 1):
        a, b = z_nodes[k], z_nodes[k + 1]
        inside = (z >= a) & (z <= b)
        t = (z[inside] - a) / (b - a)
        t = t * t * (3 - 2 * t)
        W[inside, chain[k]] += 1 - t
        W[inside, chain[k + 1]] += t
    W /= W.sum(1, keepdims=True)
    return W


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shared", default=None, help="path to ../shared/data")
    ap.add_argument("--out", default="sphear_core/assets/template", help="output folder")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(message)s")
    out = Path(args.out)
    t0 = time.time()
    result = build(args.shared)
    from sphear_core.io.modelfile import save_model_file
    from sphear_core.template.template import TEMPLATE_FILE, template_hash

    arrays, meta = result["arrays"], result["meta"]
    h = template_hash(arrays["faces"], arrays["vertex_part"], len(arrays["vertices"]))
    rep = manifold_report(arrays["faces"][np.isin(arrays["face_part"], [PART[p] for p in SKIN_PARTS])])
    meta["skin_report"] = {"vertices": rep.n_vertices, "faces": rep.n_faces, "euler": rep.euler,
                           "boundary_edges": rep.boundary_edges, "nonmanifold_edges": rep.nonmanifold_edges}
    save_model_file(out / TEMPLATE_FILE, arrays, component="template",
                    dims={"vertices": int(len(arrays["vertices"])), "faces": int(len(arrays["faces"])),
                          "joints": len(rig.JOINT_NAMES), "skin_vertices": rep.n_vertices},
                    template_hash=h, attribution=ATTRIBUTION, extra={"meta": meta})
    print(json.dumps({"template_hash": h, "vertices": len(arrays["vertices"]), "faces": len(arrays["faces"]),
                      "skin": meta["skin_report"], "seconds": round(time.time() - t0, 1)}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""What follows the identity's shape besides the skin: rigid parts, geometric joints, the joint regressor (NumPy).

**Rigid parts** (:class:`RigidPlacement`). Eyeballs, teeth, gums and tongue have no source
correspondence, so they are placed from the skin:

- each eyeball is scaled and moved (no rotation: the gaze stays forward) by the least-squares
  ``x -> s (x - c0) + c`` that best maps the template's eye-socket and lid-margin vertices onto the
  identity's; ``s`` is then capped so that no skin vertex near the eye is inside the sphere
  (0.3 mm clearance, as the template is built);
- the mouth parts follow a similarity (Umeyama) fitted to the mouth-socket vertices;
  :meth:`RigidPlacement.fix_mouth` then pushes them back if an upper or lower incisor ends up in
  front of the lips.

**Geometric joints** (:func:`geometric_joints`), the regression targets: eye and lid joints at the
fitted eye centres, teeth and tongue joints moved with the mouth similarity, and jaw / neck_base /
neck / head as fixed sparse affine combinations of the skin vertices nearest to each joint (the
minimum-norm weights summing to 1 that reproduce the template's joint, so they follow
translation, rotation and scale of that neighbourhood exactly).

**Joint regressor** (:class:`JointRegressor`): a sparse linear map (J, Vd) from neutral
deformable vertices to joints, one weight row per joint shared by x, y and z and summing to 1,
fitted by ridge regression (toward the geometric anchor weights) on training identities.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sphear_core.errors import InputError, ShapeError

__all__ = ["Placement", "RigidPlacement", "geometric_joints", "anchor_weights", "JointRegressor", "EYE_CLEARANCE"]

#: Minimum gap between an eyeball and the skin around it (metres), as in the template build.
EYE_CLEARANCE = 0.3e-3
_ANCHOR_JOINTS = ("neck_base", "neck", "head", "jaw")


@dataclass
class Placement:
    """Rigid-part placement of a batch of identities.

    eye_centre: (B, 2, 3) left, right. eye_scale: (B, 2).
    mouth_scale: (B,), mouth_rotation: (B, 3, 3), mouth_translation: (B, 3): x -> s R x + t.
    """

    eye_centre: np.ndarray
    eye_scale: np.ndarray
    mouth_scale: np.ndarray
    mouth_rotation: np.ndarray
    mouth_translation: np.ndarray

    def mouth_apply(self, x: np.ndarray) -> np.ndarray:
        """(B, N, 3) or (N, 3) template points -> (B, N, 3) moved with each identity's mouth."""
        x = np.broadcast_to(x, (len(self.mouth_scale),) + np.shape(x)[-2:])
        return self.mouth_scale[:, None, None] * np.einsum("bij,bnj->bni", self.mouth_rotation, x) + \
            self.mouth_translation[:, None]


def anchor_weights(points: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Minimum-norm affine weights w (K,) with sum(w) = 1 and w @ points = target."""
    A = np.vstack([np.asarray(points, np.float64).T, np.ones(len(points))])  # (4, K)
    b = np.append(np.asarray(target, np.float64), 1.0)
    return A.T @ np.linalg.solve(A @ A.T, b)


def _similarity_batch(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batched Umeyama: a (N, 3) template points, b (B, N, 3) -> s (B,), R (B, 3, 3), t (B, 3) with b ~ s R a + t."""
    ma = a.mean(0)
    mb = b.mean(1)
    A = a - ma
    Bc = b - mb[:, None]
    C = np.einsum("bni,nj->bij", Bc, A)
    U, S, Vt = np.linalg.svd(C)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.ones((len(b), 3))
    D[:, 2] = d
    R = np.einsum("bij,bj,bjk->bik", U, D, Vt)
    s = (S * D).sum(1) / (A ** 2).sum()
    t = mb - s[:, None] * np.einsum("bij,j->bi", R, ma)
    return s, R, t


def _runs(idx: np.ndarray) -> list[tuple[slice, slice]]:
    """(destination slice, source slice) pairs covering ``out[idx] = src`` by contiguous runs of idx."""
    idx = np.asarray(idx, np.int64)
    breaks = np.nonzero(np.diff(idx) != 1)[0] + 1
    starts = np.concatenate([[0], breaks])
    stops = np.concatenate([breaks, [len(idx)]])
    return [(slice(int(idx[a]), int(idx[b - 1]) + 1), slice(int(a), int(b))) for a, b in zip(starts, stops, strict=True)]


class RigidPlacement:
    """Fits and applies the rigid-part placement for a template (see the module docstring)."""

    def __init__(self, template):
        self.template = template
        jn = list(template.joint_names)
        self.jn = jn
        ns = template.n_skin_vertices
        self.n_skin = ns
        V = template.vertices.astype(np.float64)
        self.radius = float(template.meta["eye_radius_m"])
        self.eye_c0 = np.stack([template.joint_positions[jn.index(f"eye_{s}")].astype(np.float64)
                                for s in ("left", "right")])
        self.eye_anchor = []
        self.eye_clear = []
        self.eye_parts = []
        for k, side in enumerate(("left", "right")):
            sock = template.part_vertices(f"eye_socket_{side}")
            loop = template.arrays[f"eye_opening_{side}"].astype(np.int64)
            self.eye_anchor.append(np.unique(np.concatenate([sock, loop])))
            near = np.nonzero(np.linalg.norm(V[:ns] - self.eye_c0[k], axis=1) < 0.03)[0]
            self.eye_clear.append(near)
            self.eye_parts.append(template.part_vertices(f"sclera_{side}", f"iris_{side}", f"cornea_{side}"))
        self.mouth_anchor = template.part_vertices("mouth_socket")
        self.mouth_groups = (
            (template.part_vertices("teeth_upper", "gums_upper"), jn.index("teeth_upper")),
            (template.part_vertices("teeth_lower", "gums_lower"), jn.index("teeth_lower")),
            (template.part_vertices("tongue"), jn.index("tongue_0")),
        )
        self.teeth = template.part_vertices("teeth_upper", "teeth_lower")
        self.mouth_joints = [jn.index(n) for n in ("teeth_upper", "teeth_lower", "tongue_0", "tongue_1", "tongue_2")]
        self._skin_faces = template.faces[template.skin_faces]
        self._lip_socket = np.unique(template.faces[template.part_faces("lips", "mouth_socket")])
        self.rest = V
        self._anchors = None
        self._lip_normals = None

    @property
    def anchors(self) -> dict:
        """{joint name: (skin vertex ids (96,), affine weights (96,))} for neck_base, neck, head, jaw (needs scipy)."""
        if self._anchors is None:
            from scipy.spatial import cKDTree

            tree = cKDTree(self.rest[: self.n_skin])
            out = {}
            for name in _ANCHOR_JOINTS:
                j = self.template.joint_positions[self.jn.index(name)].astype(np.float64)
                _, idx = tree.query(j, k=96)
                idx = np.sort(idx)
                out[name] = (idx, anchor_weights(self.rest[idx], j))
            self._anchors = out
        return self._anchors

    # ------------------------------------------------------------------ fitting
    def _constants(self) -> dict:
        """Template-side quantities of :meth:`fit` and :meth:`assemble`, computed once."""
        if getattr(self, "_const", None) is None:
            from sphear_core.geometry.data import deformable_vertices

            c = {"eyes": []}
            for k in range(2):
                P = self.rest[self.eye_anchor[k]] - self.eye_c0[k]
                Pm = P - P.mean(0)
                # only skin near the sphere can limit its size: within 12 mm of the template eyeball's surface
                d0 = np.linalg.norm(self.rest[self.eye_clear[k]] - self.eye_c0[k], axis=1)
                clear = self.eye_clear[k][d0 < self.radius + 0.012]
                c["eyes"].append((P.mean(0), Pm, float((Pm ** 2).sum()), clear,
                                  self.rest[self.eye_parts[k]] - self.eye_c0[k]))
            a = self.rest[self.mouth_anchor]
            c["mouth"] = (a.mean(0), a - a.mean(0), float(((a - a.mean(0)) ** 2).sum()))
            c["mouth_rel"] = [(ids, jref, self.rest[ids] - self.rest_joint(jref)) for ids, jref in self.mouth_groups]
            c["deformable"] = _runs(deformable_vertices(self.template))
            c["rest32"] = self.rest.astype(np.float32)
            c["eye_joint"] = [self.jn.index("eye_left"), self.jn.index("eye_right")]
            self._const = c
        return self._const

    def fit(self, skin: np.ndarray) -> Placement:
        """skin: (B, Vs, 3) neutral skin vertices -> Placement."""
        skin = np.asarray(skin)
        if skin.ndim != 3 or skin.shape[1] < self.n_skin:
            raise ShapeError(f"skin must be (B, {self.n_skin}, 3), got {skin.shape}")
        c = self._constants()
        B = len(skin)
        centre = np.zeros((B, 2, 3))
        scale = np.zeros((B, 2))
        for k in range(2):
            Pmean, Pm, Pss, clear, _ = c["eyes"][k]
            Q = skin[:, self.eye_anchor[k]].astype(np.float64) - self.eye_c0[k]
            Qmean = Q.mean(1)
            s = np.einsum("nd,bnd->b", Pm, Q - Qmean[:, None]) / Pss
            cen = self.eye_c0[k] + Qmean - s[:, None] * Pmean
            d = np.sqrt(((skin[:, clear].astype(np.float64) - cen[:, None]) ** 2).sum(2)).min(1)
            centre[:, k] = cen
            scale[:, k] = np.minimum(s, (d - EYE_CLEARANCE) / self.radius)
        ma, A, Ass = c["mouth"]
        b = skin[:, self.mouth_anchor].astype(np.float64)
        mb = b.mean(1)
        C = np.swapaxes(b - mb[:, None], 1, 2) @ A
        U, S, Vt = np.linalg.svd(C)
        D = np.ones((B, 3))
        D[:, 2] = np.sign(np.linalg.det(U @ Vt))
        R = (U * D[:, None, :]) @ Vt
        ms = (S * D).sum(1) / Ass
        mt = mb - ms[:, None] * np.einsum("bij,j->bi", R, ma)
        return Placement(centre, scale, ms, R, mt)

    def _teeth_penetration(self, skin_b: np.ndarray, teeth_b: np.ndarray) -> np.ndarray:
        """Signed depth (N,) of teeth points through the lips / mouth socket (> 0: on the head's solid side).

        Lip and socket normals point out of the solid, i.e. into the mouth cavity, so a tooth point
        behind the nearest lip/socket vertex's tangent plane has gone through the skin.
        """
        from scipy.spatial import cKDTree

        if self._lip_normals is None:
            from sphear_core.geometry.data import vertex_normal_operator

            self._lip_normals = vertex_normal_operator(self._skin_faces, self.n_skin, self._lip_socket)
        q = skin_b[self._lip_socket]
        n = self._lip_normals(skin_b)
        _, i = cKDTree(q).query(teeth_b, k=1)
        return -((teeth_b - q[i]) * n[i]).sum(1)

    def fix_mouth(self, skin: np.ndarray, pl: Placement, *, margin: float = 0.3e-3, iterations: int = 4) -> Placement:
        """Keep the teeth inside the mouth: push them back (-z) while a front tooth is through the lips,
        then shrink them about their centroid while a back tooth is through the socket's side walls."""
        skin = np.asarray(skin, np.float64)
        for b in range(len(skin)):
            for _ in range(iterations):
                teeth = pl.mouth_scale[b] * (self.rest[self.teeth] @ pl.mouth_rotation[b].T) + pl.mouth_translation[b]
                depth = self._teeth_penetration(skin[b], teeth)
                bad = depth > 0
                if not bad.any():
                    break
                front = teeth[:, 2] > np.percentile(teeth[:, 2], 60)
                if np.any(bad & front):
                    pl.mouth_translation[b, 2] -= float(depth[bad & front].max()) + margin
                    continue
                centre = teeth.mean(0)
                reach = float(np.linalg.norm((teeth[bad] - centre)[:, :2], axis=1).max())
                f = max(0.9, 1.0 - (float(depth[bad].max()) + margin) / max(reach, 1e-3))
                pl.mouth_scale[b] *= f
                pl.mouth_translation[b] = centre + f * (pl.mouth_translation[b] - centre)
        return pl

    def _fast_mouth_constants(self, stride: int = 6):
        """Every ``stride``-th tooth vertex (plus each tooth part's front-most ones) and the lip/socket normal operator."""
        if getattr(self, "_fast_mouth", None) is None:
            t = self.rest[self.teeth]
            pick = set(range(0, len(t), stride))
            pick.update(np.argsort(-t[:, 2])[:64].tolist())  # the incisors' tips and faces always count
            rows = self._lip_socket
            inv = -np.ones(self.n_skin, np.int64)
            inv[rows] = np.arange(len(rows))
            fk = self._skin_faces[(inv[self._skin_faces] >= 0).any(1)]
            r = inv[fk].reshape(-1)
            c = np.repeat(np.arange(len(fk)), 3)
            ok = r >= 0
            r, c, L = r[ok], c[ok], len(rows)

            def normals_of(v: np.ndarray) -> np.ndarray:  # area-weighted unit normals of the lip/socket vertices
                fn = np.cross(v[fk[:, 1]] - v[fk[:, 0]], v[fk[:, 2]] - v[fk[:, 0]])[c]
                vn = np.stack([np.bincount(r, weights=fn[:, d], minlength=L) for d in range(3)], 1)
                ln = np.linalg.norm(vn, axis=1, keepdims=True)
                return np.divide(vn, ln, out=np.zeros_like(vn), where=ln > 0)

            # only lip/socket vertices within 15 mm of a tooth on the template can be the nearest one
            q0 = self.rest[rows]
            d2 = ((t[::4, None, :] - q0[None]) ** 2).sum(-1).min(0)
            near = np.nonzero(d2 < 0.015 ** 2)[0]
            self._fast_mouth = (np.array(sorted(pick)), normals_of, near)
        return self._fast_mouth

    def fix_mouth_fast(self, skin: np.ndarray, pl: Placement, *, margin: float = 0.5e-3, iterations: int = 4) -> Placement:
        """:meth:`fix_mouth` for run time: the same push-back / shrink rule on a subset of the tooth
        vertices (one in six plus the 64 front-most), with brute-force nearest lip/socket vertices
        (NumPy only, no KD-tree). Returns a new Placement; the input is not changed.
        """
        sub, normals_of, near = self._fast_mouth_constants()
        skin = np.asarray(skin, np.float64)
        ms, mt = pl.mouth_scale.astype(np.float64).copy(), pl.mouth_translation.astype(np.float64).copy()
        rest_t = self.rest[self.teeth][sub]
        for b in range(len(skin)):
            q = skin[b, self._lip_socket[near]]
            n = normals_of(skin[b])[near]
            q32 = q.astype(np.float32)
            qq = (q32 ** 2).sum(1)
            for _ in range(iterations):
                teeth = ms[b] * (rest_t @ pl.mouth_rotation[b].T) + mt[b]
                j = np.argmin(qq[None] - 2.0 * teeth.astype(np.float32) @ q32.T, axis=1)
                depth = -((teeth - q[j]) * n[j]).sum(1)
                bad = depth > 0
                if not bad.any():
                    break
                front = teeth[:, 2] > np.percentile(teeth[:, 2], 60)
                if np.any(bad & front):
                    mt[b, 2] -= float(depth[bad & front].max()) + margin
                    continue
                centre = teeth.mean(0)
                reach = float(np.linalg.norm((teeth[bad] - centre)[:, :2], axis=1).max())
                f = max(0.9, 1.0 - (float(depth[bad].max()) + margin) / max(reach, 1e-3))
                ms[b] *= f
                mt[b] = centre + f * (mt[b] - centre)
        return Placement(pl.eye_centre, pl.eye_scale, ms, pl.mouth_rotation, mt)

    def mouth_joints_of(self, pl: Placement) -> np.ndarray:
        """(B, 5, 3) teeth and tongue joints carried by the mouth placement (the data's geometric joints)."""
        return pl.mouth_apply(self.template.joint_positions[self.mouth_joints].astype(np.float64))

    # ------------------------------------------------------------------ applying
    def assemble(self, deformable: np.ndarray, pl: Placement, joints: np.ndarray) -> np.ndarray:
        """Whole-head rest vertices (B, V, 3) from deformable (B, Vd, 3), the placement and the joints (B, J, 3).

        Eyeballs are centred on the eye joints; each mouth group is placed relative to its joint, so
        a rigid part always turns about its own joint.
        """
        c = self._constants()
        deformable = np.asarray(deformable)
        dtype = deformable.dtype if deformable.dtype in (np.float32, np.float64) else np.float64
        B = len(deformable)
        out = np.empty((B,) + self.rest.shape, dtype)
        out[:] = c["rest32"] if dtype == np.float32 else self.rest
        for dst, src in c["deformable"]:  # contiguous runs: slices are much faster than fancy indexing
            out[:, dst] = deformable[:, src]
        for k in range(2):
            rel = c["eyes"][k][4]
            j = joints[:, c["eye_joint"][k]]
            out[:, self.eye_parts[k]] = pl.eye_scale[:, k, None, None] * rel + j[:, None]
        for ids, jref, rel in c["mouth_rel"]:
            out[:, ids] = pl.mouth_scale[:, None, None] * (rel @ np.swapaxes(pl.mouth_rotation, 1, 2)) + \
                joints[:, jref, None]
        return out

    def rest_joint(self, j: int) -> np.ndarray:
        return self.template.joint_positions[j].astype(np.float64)

    def intersections(self, full: np.ndarray, pl: Placement) -> dict[str, np.ndarray]:
        """Per-identity counts: skin vertices inside an eyeball, teeth vertices through the lips/socket."""
        B = len(full)
        eye = np.zeros(B, np.int64)
        for k in range(2):
            d = np.linalg.norm(full[:, self.eye_clear[k]] - pl.eye_centre[:, k, None], axis=2)
            eye += (d < pl.eye_scale[:, k, None] * self.radius).sum(1)
        teeth = np.zeros(B, np.int64)
        for b in range(B):
            depth = self._teeth_penetration(full[b, : self.n_skin], full[b, self.teeth])
            teeth[b] = int((depth > 0).sum())
        return {"skin_in_eyeball": eye, "teeth_through_skin": teeth}


def geometric_joints(template, deformable: np.ndarray, pl: Placement, placement: RigidPlacement) -> np.ndarray:
    """Joint targets (B, J, 3) of neutral identities (see the module docstring)."""
    d = np.asarray(deformable, np.float64)
    B = len(d)
    jn = placement.jn
    out = np.zeros((B, len(jn), 3))
    for name, (idx, w) in placement.anchors.items():
        out[:, jn.index(name)] = np.einsum("k,bkd->bd", w, d[:, idx])
    for k, side in enumerate(("left", "right")):
        for n in (f"eye_{side}", f"lid_upper_{side}", f"lid_lower_{side}"):
            out[:, jn.index(n)] = pl.eye_centre[:, k]
    j0 = template.joint_positions[placement.mouth_joints].astype(np.float64)
    out[:, placement.mouth_joints] = pl.mouth_apply(j0)
    return out


class JointRegressor:
    """Sparse linear joints from neutral deformable vertices: ``joints[b, j] = sum_k w[j, k] V[b, idx[j, k]]``.

    index: (J, K) int vertex indices into the deformable vertices; weight: (J, K) float, rows sum to 1.
    """

    def __init__(self, index: np.ndarray, weight: np.ndarray):
        index = np.asarray(index, np.int64)
        weight = np.asarray(weight, np.float64)
        if index.shape != weight.shape or index.ndim != 2:
            raise ShapeError(f"index and weight must both be (J, K), got {index.shape} and {weight.shape}")
        self.index = index
        self.weight = weight.astype(np.float32)

    def __call__(self, vertices: np.ndarray) -> np.ndarray:
        """vertices: (B, Vd, 3) -> (B, J, 3)."""
        v = np.asarray(vertices)
        return np.einsum("jk,bjkd->bjd", self.weight.astype(v.dtype, copy=False), v[:, self.index])

    @classmethod
    def candidates(cls, template, placement: RigidPlacement, k: int = 96) -> list[np.ndarray]:
        """Per joint, the deformable-vertex candidates: eye anchors for eyes/lids, else the k skin vertices nearest the joint."""
        from scipy.spatial import cKDTree

        V = template.vertices[: template.n_skin_vertices].astype(np.float64)
        tree = cKDTree(V)
        out = []
        for j, name in enumerate(template.joint_names):
            side = 0 if name.endswith("left") else 1 if name.endswith("right") else None
            if side is not None:
                out.append(np.sort(placement.eye_anchor[side]))
            else:
                _, idx = tree.query(template.joint_positions[j], k=k)
                out.append(np.sort(idx))
        return out

    @classmethod
    def fit(cls, neutral: np.ndarray, joints: np.ndarray, template, placement: RigidPlacement | None = None,
            ridge: float = 1e-4) -> "JointRegressor":
        """Fit on identities: neutral (N, Vd, 3) deformable vertices, joints (N, J, 3) targets.

        Each row minimises ``sum_b |w . dV_b - dj_b|^2 + ridge * tr(G) / K * |w - w0|^2`` over the
        offsets from the template (dV, dj), subject to ``sum(w) = 1`` and ``w . V_template = j_template``
        (the template maps to its own joints exactly), with ``w0`` the minimum-norm such weights.
        """
        placement = placement or RigidPlacement(template)
        V = np.asarray(neutral, np.float64)
        Jt = np.asarray(joints, np.float64)
        if V.ndim != 3 or Jt.ndim != 3 or len(V) != len(Jt) or Jt.shape[1] != template.n_joints:
            raise ShapeError(f"neutral must be (N, Vd, 3) and joints (N, {template.n_joints}, 3), got {V.shape}, {Jt.shape}")
        if len(V) < 1:
            raise InputError("need at least one identity to fit the joint regressor")
        cands = cls.candidates(template, placement)
        K = max(len(c) for c in cands)
        index = np.zeros((len(cands), K), np.int64)
        weight = np.zeros((len(cands), K))
        rest = template.vertices.astype(np.float64)
        for j, c in enumerate(cands):
            j0 = template.joint_positions[j].astype(np.float64)
            dP = V[:, c] - rest[c]  # (N, k, 3)
            dj = Jt[:, j] - j0
            G = np.einsum("nkd,nld->kl", dP, dP)
            h = np.einsum("nkd,nd->k", dP, dj)
            w0 = anchor_weights(rest[c], j0)
            kk = len(c)
            lam = ridge * max(np.trace(G), 1e-30) / kk
            A = np.vstack([rest[c].T, np.ones(kk)])  # (4, k) exact-template constraints
            M = np.zeros((kk + 4, kk + 4))
            M[:kk, :kk] = G + lam * np.eye(kk)
            M[:kk, kk:] = A.T
            M[kk:, :kk] = A
            rhs = np.concatenate([h + lam * w0, j0, [1.0]])
            w = np.linalg.lstsq(M, rhs, rcond=None)[0][:kk]
            index[j, : len(c)] = c
            index[j, len(c):] = c[0]
            weight[j, : len(c)] = w
        return cls(index, weight)

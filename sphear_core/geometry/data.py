"""Training data for G: source identities and expressions carried onto the template through correspondence maps.

The pipeline, per identity:

1. **Identity** on a source topology (ICT-FaceKit identity PCA with w ~ N(0, 1), a MakeHuman macro +
   detail mix, or a blend of the two) becomes a displacement of the template's skin through a
   :class:`SourceMap` (template vertex -> source triangle + barycentrics, made by the
   registration): ``D = A (interp(source) - interp(source reference))`` with ``A`` the linear part
   of the map's source -> template similarity. Offsets from each source's own reference (ICT's
   neutral, MakeHuman's default character) are what is transferred, so two sources mix by
   blending their offsets from the template. Skin vertices the map leaves out (-1: the neck cap,
   sockets the source lacks) get the harmonic extension of the displacement.
2. **Parts without correspondence** (:class:`IdentityBuilder`): eyelashes follow the lid margins
   (per-vertex offsets interpolated from the nearest margin skin vertices); eyeballs, teeth, gums
   and tongue are placed rigidly by :class:`sphear_core.geometry.regressor.RigidPlacement` (eyes
   scaled and moved to fit each socket and kept clear of the lids; mouth parts follow a similarity
   fitted to the mouth socket and are pushed back behind the lips if needed). The geometric joint
   targets follow from the same placement (:func:`sphear_core.geometry.regressor.geometric_joints`).
3. **Expressions** (:class:`ExpressionTransfer`): ICT's ARKit blendshapes, interpolated through the
   ICT map into a delta field on the template, adapted to each identity by the local deformation
   gradient of template -> identity, in sparse random combinations. They are stored
   *disarticulated*: the jaw rotation (fitted to ICT's lower teeth) and the eyeball rotations
   (from the eyeLook* weights) go to the rig's pose, and the offsets are what remains in the
   neutral pose, so ``lbs(neutral + offsets, pose) == expression mesh`` exactly on the skin.

:func:`generate_dataset` writes the result in the :mod:`sphear_core.geometry.dataset` format;
sample ``i`` depends only on ``(seed, i)``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sphear_core.errors import InputError, ModelFileError, ShapeError
from sphear_core.io.modelfile import load_model_file, save_model_file

__all__ = [
    "SourceMap",
    "MapTransfer",
    "IdentityBuilder",
    "ExpressionTransfer",
    "IctIdentities",
    "MakeHumanIdentities",
    "deformable_vertices",
    "skin_adjacency",
    "lash_interpolation",
    "local_jacobians",
    "JacobianField",
    "vertex_normal_operator",
    "sample_expression_weights",
    "EXPRESSION_SAMPLED",
    "EYE_LOOK_DEG",
    "generate_dataset",
    "generator_components",
    "GenerationConfig",
]

log = logging.getLogger(__name__)

#: Eye rotation (degrees) at full weight of each eyeLook* shape; ICT's shapes move only the lids,
#: the rig turns the eyeballs.
EYE_LOOK_DEG = {"Up": 25.0, "Down": 30.0, "In": 32.0, "Out": 35.0}


# --------------------------------------------------------------------------------------------
# correspondence maps


@dataclass(frozen=True)
class SourceMap:
    """Dense template -> source correspondence.

    triangle: (V,) int, a triangle index into the source's triangle list, -1 where the template
        vertex has no correspondence.
    bary: (V, 3) barycentric coordinates on that triangle.
    source_name: e.g. ``"ict_facekit_light"``, ``"makehuman_hm08"``.
    alignment: (4, 4) similarity taking source coordinates into the template frame (identity
        when the source already is in it).
    """

    triangle: np.ndarray
    bary: np.ndarray
    source_name: str
    alignment: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        tri = np.asarray(self.triangle)
        bary = np.asarray(self.bary, np.float64)
        if tri.ndim != 1 or not np.issubdtype(tri.dtype, np.integer):
            raise ShapeError(f"SourceMap.triangle must be an integer (V,) array, got {tri.shape} {tri.dtype}")
        if bary.shape != (len(tri), 3):
            raise ShapeError(f"SourceMap.bary must have shape ({len(tri)}, 3), got {bary.shape}")
        if not np.all(np.isfinite(bary)):
            raise InputError("SourceMap.bary contains NaN or inf")
        al = np.asarray(self.alignment, np.float64)
        if al.shape != (4, 4) or not np.all(np.isfinite(al)):
            raise ShapeError(f"SourceMap.alignment must be a finite (4, 4) matrix, got {al.shape}")
        object.__setattr__(self, "triangle", tri.astype(np.int64))
        object.__setattr__(self, "bary", bary)
        object.__setattr__(self, "alignment", al)

    @property
    def mapped(self) -> np.ndarray:
        """(V,) bool: which template vertices have a correspondence."""
        return self.triangle >= 0

    @classmethod
    def from_template_ict(cls, template) -> "SourceMap":
        """The template's own exact ICT map of the skin (from its build), for development and tests."""
        return cls(template.arrays["ict_source_triangle"], template.arrays["ict_source_bary"], "ict_facekit_light")

    def save(self, path, template_hash: str | None = None) -> Path:
        return save_model_file(path, {"triangle": self.triangle.astype(np.int32), "bary": self.bary.astype(np.float32),
                                      "alignment": self.alignment}, component="source-map",
                               dims={"vertices": int(len(self.triangle))}, template_hash=template_hash,
                               extra={"source_name": self.source_name})

    @classmethod
    def load(cls, path, template_hash: str | None = None) -> "SourceMap":
        """Load a map; ``template_hash`` given -> TemplateMismatchError if it was made for another template."""
        mf = load_model_file(path, component="source-map", template_hash=template_hash)
        try:
            return cls(np.array(mf["triangle"]), np.array(mf["bary"]), str(mf.header.get("source_name", "")),
                       np.array(mf["alignment"]))
        except (ShapeError, InputError) as exc:
            raise ModelFileError(f"{path}: invalid source map ({exc})") from None


def skin_adjacency(faces: np.ndarray, n: int):
    """Symmetric (n, n) scipy CSR vertex adjacency (1 per edge) of a triangle list."""
    from scipy.sparse import coo_matrix

    f = np.asarray(faces, np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = np.concatenate([e, e[:, ::-1]])
    A = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    A.data[:] = 1.0
    return A


def deformable_vertices(template) -> np.ndarray:
    """Indices of the vertices the decoders produce: the skin (0..Vs-1) and the eyelashes."""
    lash = template.part_vertices("eyelashes_left", "eyelashes_right")
    return np.concatenate([np.arange(template.n_skin_vertices), lash]).astype(np.int64)


class MapTransfer:
    """Carries source displacement fields onto the template's skin through one :class:`SourceMap`.

    source_triangles: (T, 3) the source's triangle list the map indexes.
    n_source_vertices: number of source vertices.
    fill_radius: mapped vertices within this distance (metres) of an unmapped region fit its affine motion.

    Unmapped skin vertices (the neck cap; sockets a source lacks) form connected regions. Each
    region moves with the least-squares affine motion of the mapped skin around it, plus the
    harmonic extension of what that affine motion leaves over on its border. The affine part keeps a
    socket inside a head that is scaled (a child's) instead of merely translating it along.
    """

    def __init__(self, template, source_map: SourceMap, source_triangles: np.ndarray, n_source_vertices: int,
                 fill_radius: float = 0.03):
        from scipy.sparse import csr_matrix
        from scipy.sparse.csgraph import connected_components
        from scipy.sparse.linalg import splu
        from scipy.spatial import cKDTree

        from sphear_core.template.rig import cotangent_laplacian

        ns = template.n_skin_vertices
        if len(source_map.triangle) != template.n_vertices:
            raise ShapeError(f"map has {len(source_map.triangle)} vertices, the template {template.n_vertices}")
        tris = np.asarray(source_triangles, np.int64)
        tri = source_map.triangle[:ns]
        if tri.max() >= len(tris):
            raise InputError(f"map references triangle {tri.max()} but the source has {len(tris)}")
        if not np.any(tri >= 0):
            raise InputError("map has no mapped skin vertex")
        self.n_skin = ns
        self.n_source = int(n_source_vertices)
        self.linear = source_map.alignment[:3, :3].copy()
        self.mapped = np.nonzero(tri >= 0)[0]
        self.free = np.nonzero(tri < 0)[0]
        corners = tris[tri[self.mapped]]  # (M, 3)
        rows = np.repeat(np.arange(len(self.mapped)), 3)
        self.interp = csr_matrix((source_map.bary[self.mapped].reshape(-1), (rows, corners.reshape(-1))),
                                 shape=(len(self.mapped), self.n_source))
        self._solve = None
        self.rest = template.vertices[:ns].astype(np.float64)
        if len(self.free):
            faces = template.faces[template.skin_faces]
            L = cotangent_laplacian(self.rest, faces).tocsr()
            self._Lfk = L[self.free][:, self.mapped].tocsr()
            self._solve = splu(L[self.free][:, self.free].tocsc())
            A = skin_adjacency(faces, ns)[self.free][:, self.free]
            n_comp, label = connected_components(A, directed=False)
            tree = cKDTree(self.rest[self.mapped])
            self.regions = []
            for c in range(n_comp):
                rows_c = np.nonzero(label == c)[0]
                near = np.unique(np.concatenate(tree.query_ball_point(self.rest[self.free[rows_c]], fill_radius)))
                near = near.astype(np.int64)
                if len(near) < 4:
                    near = np.unique(tree.query(self.rest[self.free[rows_c]], k=4)[1].ravel())
                X = np.c_[self.rest[self.mapped[near]], np.ones(len(near))]
                self.regions.append((rows_c, near, np.linalg.pinv(X)))

    def displacement(self, source_delta: np.ndarray) -> np.ndarray:
        """Template skin displacement (B, Vs, 3) from a source displacement field (B, Vsrc, 3) or (Vsrc, 3).

        ``source_delta`` is the source sample minus the source's reference shape, in source
        coordinates; it is interpolated through the map, rotated/scaled into the template frame and
        extended over the unmapped skin vertices (see the class docstring).
        """
        d = np.asarray(source_delta, np.float64)
        single = d.ndim == 2
        if single:
            d = d[None]
        if d.ndim != 3 or d.shape[1:] != (self.n_source, 3):
            raise ShapeError(f"source_delta must be (B, {self.n_source}, 3) or ({self.n_source}, 3), got {np.shape(source_delta)}")
        B = len(d)
        flat = d.transpose(1, 0, 2).reshape(self.n_source, B * 3)
        known = (self.interp @ flat).reshape(len(self.mapped), B, 3) @ self.linear.T  # (M, B, 3)
        out = np.zeros((B, self.n_skin, 3))
        out[:, self.mapped] = known.transpose(1, 0, 2)
        if self._solve is not None:
            xk = self.rest[self.mapped]
            xf = self.rest[self.free]
            rhs = np.zeros((len(self.free), B, 3))
            base = np.zeros((len(self.free), B, 3))
            for rows_c, near, pinv in self.regions:
                # affine motion of the surrounding mapped skin: x -> x + [x 1] @ coef
                coef = np.einsum("kn,nbd->bkd", pinv, known[near])  # (B, 4, 3)
                aff_k = np.einsum("nk,bkd->nbd", np.c_[xk, np.ones(len(xk))], coef)
                resid = (known - aff_k).reshape(len(xk), B * 3)
                rhs[rows_c] = -(self._Lfk[rows_c] @ resid).reshape(len(rows_c), B, 3)
                base[rows_c] = np.einsum("nk,bkd->nbd", np.c_[xf[rows_c], np.ones(len(rows_c))], coef)
            harm = self._solve.solve(rhs.reshape(len(self.free), B * 3)).reshape(len(self.free), B, 3)
            out[:, self.free] = (base + harm).transpose(1, 0, 2)
        return out[0] if single else out


# --------------------------------------------------------------------------------------------
# the parts that have no correspondence


def lash_interpolation(template, k: int = 4):
    """Sparse (n_lash, Vs) inverse-distance weights from each lash vertex to its k nearest lid-margin skin vertices."""
    from scipy.sparse import csr_matrix
    from scipy.spatial import cKDTree

    ns = template.n_skin_vertices
    lash = template.part_vertices("eyelashes_left", "eyelashes_right")
    V = template.vertices.astype(np.float64)
    loops = np.concatenate([template.arrays["eye_opening_left"], template.arrays["eye_opening_right"]]).astype(np.int64)
    # the margin and its first ring, so roots on the anterior margin interpolate across it
    A = skin_adjacency(template.faces[template.skin_faces], ns)
    ring = np.unique(np.concatenate([loops, A[loops].indices]))
    tree = cKDTree(V[ring])
    dist, idx = tree.query(V[lash], k=k)
    w = 1.0 / np.maximum(dist, 1e-5) ** 2
    w /= w.sum(1, keepdims=True)
    return csr_matrix((w.reshape(-1), (np.repeat(np.arange(len(lash)), k), ring[idx].reshape(-1))), shape=(len(lash), ns))


class IdentityBuilder:
    """Turns skin displacements into complete neutral identities (deformable vertices, rigid parts, joints)."""

    def __init__(self, template):
        from sphear_core.geometry.regressor import RigidPlacement

        self.template = template
        self.deformable = deformable_vertices(template)
        self.n_skin = template.n_skin_vertices
        self.lash = lash_interpolation(template)
        self.placement = RigidPlacement(template)
        self.rest_deformable = template.vertices[self.deformable].astype(np.float64)

    def deformable_offsets(self, skin_displacement: np.ndarray) -> np.ndarray:
        """(B, Vs, 3) skin displacement -> (B, Vd, 3) displacement of skin + lashes."""
        D = np.asarray(skin_displacement, np.float64)
        if D.ndim != 3 or D.shape[1:] != (self.n_skin, 3):
            raise ShapeError(f"skin displacement must be (B, {self.n_skin}, 3), got {D.shape}")
        B = len(D)
        lash = (self.lash @ D.transpose(1, 0, 2).reshape(self.n_skin, B * 3)).reshape(-1, B, 3).transpose(1, 0, 2)
        return np.concatenate([D, lash], axis=1)

    def build(self, skin_displacement: np.ndarray, *, fix_intersections: bool = True) -> dict:
        """Complete neutral identities.

        skin_displacement: (B, Vs, 3). Returns a dict with ``offsets`` (B, Vd, 3) of the deformable
        vertices, ``vertices`` (B, V, 3) the whole head, ``joints`` (B, J, 3) the geometric joint
        targets, ``placement`` (a :class:`~sphear_core.geometry.regressor.Placement`) and
        ``intersections`` (per-sample counts of skin vertices inside an eyeball and of mouth-part
        vertices in front of the lips / through the socket wall).
        """
        from sphear_core.geometry.regressor import geometric_joints

        off = self.deformable_offsets(skin_displacement)
        deform = self.rest_deformable[None] + off
        pl = self.placement.fit(deform[:, : self.n_skin])
        if fix_intersections:
            pl = self.placement.fix_mouth(deform[:, : self.n_skin], pl)
        joints = geometric_joints(self.template, deform, pl, self.placement)
        full = self.placement.assemble(deform, pl, joints)
        inter = self.placement.intersections(full, pl)
        return {"offsets": off, "vertices": full, "joints": joints, "placement": pl, "intersections": inter}


def vertex_normal_operator(faces: np.ndarray, n: int, rows: np.ndarray | None = None):
    """A function (V, 3) -> (len(rows), 3) of area-weighted unit vertex normals (only ``rows``, default all).

    The face-to-vertex incidence is a precomputed sparse matrix, which is much faster than
    scattering with ``np.add.at`` when the same mesh is evaluated many times.
    """
    from scipy.sparse import coo_matrix

    f = np.asarray(faces, np.int64)
    rows = np.arange(n) if rows is None else np.asarray(rows, np.int64)
    inv = -np.ones(n, np.int64)
    inv[rows] = np.arange(len(rows))
    keep = (inv[f] >= 0).any(1)
    fk = f[keep]
    r = inv[fk].reshape(-1)
    c = np.repeat(np.arange(len(fk)), 3)
    ok = r >= 0
    S = coo_matrix((np.ones(ok.sum()), (r[ok], c[ok])), shape=(len(rows), len(fk))).tocsr()

    def normals(v: np.ndarray) -> np.ndarray:
        fn = np.cross(v[fk[:, 1]] - v[fk[:, 0]], v[fk[:, 2]] - v[fk[:, 0]])
        vn = S @ fn
        ln = np.linalg.norm(vn, axis=1, keepdims=True)
        return np.divide(vn, ln, out=np.zeros_like(vn), where=ln > 0)

    return normals


class JacobianField:
    """Per-vertex deformation gradients of a fixed rest mesh, for many deformed copies (see :func:`local_jacobians`)."""

    def __init__(self, rest: np.ndarray, faces: np.ndarray, smooth: int = 2, clamp: tuple[float, float] = (0.5, 1.6)):
        from scipy.sparse import coo_matrix

        X0 = np.asarray(rest, np.float64)
        n = len(X0)
        f = np.asarray(faces, np.int64)
        e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        e = np.unique(np.sort(e, 1), axis=0)
        self.e = np.concatenate([e, e[:, ::-1]])
        self.S = coo_matrix((np.ones(len(self.e)), (self.e[:, 0], np.arange(len(self.e)))), shape=(n, len(self.e))).tocsr()
        self.A = coo_matrix((np.ones(len(self.e)), (self.e[:, 0], self.e[:, 1])), shape=(n, n)).tocsr()
        self.deg = np.asarray(self.A.sum(1)).ravel()
        self.normals = vertex_normal_operator(f, n)
        self.e0 = X0[self.e[:, 1]] - X0[self.e[:, 0]]
        ell = np.linalg.norm(self.e0, axis=1).mean()
        self.n0 = self.normals(X0) * ell
        G0 = (self.S @ np.einsum("ei,ej->eij", self.e0, self.e0).reshape(-1, 9)).reshape(n, 3, 3) + np.einsum(
            "vi,vj->vij", self.n0, self.n0)
        self.G0inv = np.linalg.inv(G0 + 1e-12 * np.eye(3))
        self.n = n
        self.smooth = smooth
        self.clamp = clamp

    def __call__(self, deformed: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """deformed (B, V, 3) -> (B, V, 3, 3); ``rows`` limits the singular-value clamp (the costly part)
        to those vertices, the others keep the unclamped gradient."""
        X = np.asarray(deformed, np.float64)
        n, e = self.n, self.e
        out = np.empty((len(X), n, 3, 3))
        for b, Xb in enumerate(X):
            eb = Xb[e[:, 1]] - Xb[e[:, 0]]
            nb = self.normals(Xb) * np.linalg.norm(eb, axis=1).mean()
            outer = (eb[:, :, None] * self.e0[:, None, :]).reshape(-1, 9)
            M = (self.S @ outer).reshape(n, 3, 3) + nb[:, :, None] * self.n0[:, None, :]
            J = M @ self.G0inv
            for _ in range(self.smooth):
                J = 0.5 * J + 0.5 * (self.A @ J.reshape(n, 9)).reshape(n, 3, 3) / self.deg[:, None, None]
            r = np.arange(n) if rows is None else np.asarray(rows)
            # Weyl: |sigma_i(J) - 1| <= |J - I|_F, so only gradients that far from I can need the clamp
            dev = np.sqrt(((J[r] - np.eye(3)) ** 2).sum(axis=(1, 2)))
            r = r[dev >= min(1.0 - self.clamp[0], self.clamp[1] - 1.0)]
            if len(r):
                U, sv, Vt = np.linalg.svd(J[r])
                J[r] = np.einsum("vij,vj,vjk->vik", U, np.clip(sv, *self.clamp), Vt)
            out[b] = J
        return out


def local_jacobians(rest: np.ndarray, deformed: np.ndarray, faces: np.ndarray, smooth: int = 2,
                    clamp: tuple[float, float] = (0.5, 1.6)) -> np.ndarray:
    """Per-vertex deformation gradients (B, V, 3, 3) of rest (V, 3) -> deformed (B, V, 3).

    Least squares over each vertex's one-ring edges plus its normal (scaled to the mean edge
    length, so the normal direction is stretched like the surface), then ``smooth`` rounds of
    one-ring averaging; singular values are clamped to ``clamp`` so that a badly registered spot
    cannot blow an expression up.
    """
    return JacobianField(rest, faces, smooth, clamp)(deformed)


# --------------------------------------------------------------------------------------------
# expressions

#: ICT shapes that the generator samples (PupilDilate moves only ICT's own eyeball).
EXPRESSION_SAMPLED = (
    "browDown_L", "browDown_R", "browInnerUp_L", "browInnerUp_R", "browOuterUp_L", "browOuterUp_R",
    "cheekPuff_L", "cheekPuff_R", "cheekSquint_L", "cheekSquint_R", "eyeBlink_L", "eyeBlink_R",
    "eyeLookDown_L", "eyeLookDown_R", "eyeLookIn_L", "eyeLookIn_R", "eyeLookOut_L", "eyeLookOut_R",
    "eyeLookUp_L", "eyeLookUp_R", "eyeSquint_L", "eyeSquint_R", "eyeWide_L", "eyeWide_R", "jawForward",
    "jawLeft", "jawOpen", "jawRight", "mouthClose", "mouthDimple_L", "mouthDimple_R", "mouthFrown_L",
    "mouthFrown_R", "mouthFunnel", "mouthLeft", "mouthLowerDown_L", "mouthLowerDown_R", "mouthPress_L",
    "mouthPress_R", "mouthPucker", "mouthRight", "mouthRollLower", "mouthRollUpper", "mouthShrugLower",
    "mouthShrugUpper", "mouthSmile_L", "mouthSmile_R", "mouthStretch_L", "mouthStretch_R", "mouthUpperUp_L",
    "mouthUpperUp_R", "noseSneer_L", "noseSneer_R", "cheekRaiser_L", "cheekRaiser_R",
)

_BILATERAL = ("browDown", "browInnerUp", "browOuterUp", "cheekPuff", "cheekSquint", "eyeSquint", "eyeWide",
              "mouthDimple", "mouthFrown", "mouthLowerDown", "mouthPress", "mouthSmile", "mouthStretch",
              "mouthUpperUp", "noseSneer", "cheekRaiser")
_GROUPS = {
    "brow": ("browDown", "browInnerUp", "browOuterUp"),
    "eyes": ("eyeSquint", "eyeWide"),
    "cheek": ("cheekPuff", "cheekSquint", "cheekRaiser"),
    "nose": ("noseSneer",),
    "mouth": ("mouthDimple", "mouthFrown", "mouthLowerDown", "mouthPress", "mouthSmile", "mouthStretch",
              "mouthUpperUp", "mouthFunnel", "mouthPucker", "mouthRollLower", "mouthRollUpper", "mouthShrugLower",
              "mouthShrugUpper", "mouthLeft", "mouthRight"),
}


def sample_expression_weights(rng: np.random.Generator, names=EXPRESSION_SAMPLED, *,
                              neutral_prob: float = 0.05) -> np.ndarray:
    """Sparse random ARKit-style weights (len(names),) in [0, 1].

    1-4 actions among jaw (open, with sideways/forward and lip closure), blinks (both, one, or
    different per eye), gaze (a consistent direction: eyeLook on both eyes), brows, eyes (squint /
    wide), cheeks, nose and mouth shapes; bilateral shapes are symmetric (55 %), one-sided (25 %) or
    with independent weights (20 %). ``neutral_prob`` of the draws are all zero.
    """
    idx = {n: i for i, n in enumerate(names)}
    w = np.zeros(len(names))
    if rng.random() < neutral_prob:
        return w

    def put(name, value):
        if name in idx:
            w[idx[name]] = max(w[idx[name]], float(np.clip(value, 0.0, 1.0)))

    def bilateral(base, value):
        r = rng.random()
        if r < 0.55:
            put(base + "_L", value)
            put(base + "_R", value)
        elif r < 0.8:
            put(base + ("_L" if rng.random() < 0.5 else "_R"), value)
        else:
            put(base + "_L", value)
            put(base + "_R", rng.uniform(0.1, 1.0))

    kinds = ["jaw", "blink", "gaze", "brow", "eyes", "cheek", "nose", "mouth", "mouth"]
    for kind in rng.choice(kinds, size=int(rng.integers(1, 5)), replace=True):
        v = rng.uniform(0.15, 1.0)
        if kind == "jaw":
            put("jawOpen", v)
            r = rng.random()
            if r < 0.15:
                put("jawLeft" if rng.random() < 0.5 else "jawRight", rng.uniform(0.1, 0.8))
            elif r < 0.25:
                put("jawForward", rng.uniform(0.1, 0.8))
            if v > 0.25 and rng.random() < 0.2:
                put("mouthClose", rng.uniform(0.1, v))
        elif kind == "blink":
            bilateral("eyeBlink", v)
            if "eyeBlink_L" not in idx:
                continue
        elif kind == "gaze":
            yaw, pitch = rng.uniform(-1, 1) * v, rng.uniform(-1, 1) * v
            # looking to the subject's left (+x): left eye out, right eye in
            put("eyeLookOut_L", yaw)
            put("eyeLookIn_R", yaw)
            put("eyeLookIn_L", -yaw)
            put("eyeLookOut_R", -yaw)
            put("eyeLookUp_L", pitch)
            put("eyeLookUp_R", pitch)
            put("eyeLookDown_L", -pitch)
            put("eyeLookDown_R", -pitch)
        elif kind == "nose" or kind in _GROUPS:
            base = str(rng.choice(_GROUPS[kind]))
            if base in _BILATERAL:
                bilateral(base, v)
            else:
                if base in ("mouthLeft", "mouthRight") and (w[idx.get("mouthLeft", 0)] or w[idx.get("mouthRight", 0)]):
                    continue
                put(base, v)
    if not w.any():
        put("jawOpen", rng.uniform(0.15, 1.0))
    return w


class ExpressionTransfer:
    """ICT's blendshapes on any identity, disarticulated into (offsets in neutral pose, rig pose).

    template, ict (:class:`~sphear_core.template.sources.IctFaceKit`), ict_map (a :class:`SourceMap`
    onto ICT's triangles); names: which ICT shapes the weight vectors refer to.
    """

    def __init__(self, template, ict, ict_map: SourceMap, names=EXPRESSION_SAMPLED, *, builder: IdentityBuilder | None = None):
        self.template = template
        self.names = tuple(names)
        ict_names = list(ict.expression_names)
        missing = [n for n in self.names if n not in ict_names]
        if missing:
            raise InputError(f"ICT has no expression shapes {missing}")
        sel = [ict_names.index(n) for n in self.names]
        transfer = MapTransfer(template, ict_map, ict.triangles, len(ict.vertices))
        self.builder = builder or IdentityBuilder(template)
        # (K, Vd, 3) delta field of each shape on the template's skin and lashes
        skin = transfer.displacement(ict.expression_delta[sel])
        self.delta = self.builder.deformable_offsets(skin)
        teeth = ict.part_vertices("teeth")
        lower = teeth[ict.vertices[teeth, 1] < np.median(ict.vertices[teeth, 1])]
        self._teeth_rest = (ict_map.alignment[:3, :3] @ ict.vertices[lower].T).T
        self._teeth_delta = np.einsum("kvd,ed->kve", ict.expression_delta[sel][:, lower], ict_map.alignment[:3, :3])
        self._look = {}
        for side in ("L", "R"):
            for d in EYE_LOOK_DEG:
                n = f"eyeLook{d}_{side}"
                self._look[n] = self.names.index(n) if n in self.names else None
        jn = list(template.joint_names)
        self.j_jaw = jn.index("jaw")
        self.j_eye = {"L": jn.index("eye_left"), "R": jn.index("eye_right")}
        self.faces_skin = template.faces[template.skin_faces]

    def jaw_rotation(self, weights: np.ndarray) -> np.ndarray:
        """(B, K) weights -> (B, 3) axis-angle of the rigid motion of ICT's lower teeth."""
        from sphear_core.geometry.rotations import matrix_to_axis_angle
        from sphear_core.template.rig import rigid_fit

        W = np.atleast_2d(weights)
        out = np.zeros((len(W), 3))
        for b, w in enumerate(W):
            if not np.any(w):
                continue
            moved = self._teeth_rest + np.einsum("k,kvd->vd", w, self._teeth_delta)
            R, _ = rigid_fit(self._teeth_rest, moved)
            out[b] = matrix_to_axis_angle(R)
        return out

    def eye_rotations(self, weights: np.ndarray) -> np.ndarray:
        """(B, K) -> (B, 2, 3) axis-angle of the left and right eyeballs from the eyeLook* weights."""
        from sphear_core.geometry.rotations import euler_to_matrix, matrix_to_axis_angle

        W = np.atleast_2d(weights)
        out = np.zeros((len(W), 2, 3))

        def g(name):
            i = self._look.get(name)
            return W[:, i] if i is not None else np.zeros(len(W))

        for k, (side, lateral) in enumerate((("L", 1.0), ("R", -1.0))):
            yaw = np.radians(EYE_LOOK_DEG["Out"]) * g(f"eyeLookOut_{side}") - np.radians(EYE_LOOK_DEG["In"]) * g(
                f"eyeLookIn_{side}")
            yaw = lateral * yaw  # +y rotation turns the gaze toward +x
            pitch = np.radians(EYE_LOOK_DEG["Down"]) * g(f"eyeLookDown_{side}") - np.radians(EYE_LOOK_DEG["Up"]) * g(
                f"eyeLookUp_{side}")
            R = euler_to_matrix(np.stack([np.zeros_like(yaw), yaw, np.zeros_like(yaw)], -1), "XYZ") @ euler_to_matrix(
                np.stack([pitch, np.zeros_like(pitch), np.zeros_like(pitch)], -1), "XYZ")
            out[:, k] = matrix_to_axis_angle(R)
        return out

    def transfer(self, neutral: np.ndarray, joints: np.ndarray, weights: np.ndarray,
                 jacobians: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Expressions of one identity.

        neutral: (Vd, 3) the identity's deformable vertices; joints: (J, 3) its joints;
        weights: (B, K) shape weights; jacobians: (Vs, 3, 3) local deformation gradients of the
        identity (None = identity matrices, i.e. the template itself).
        Returns offsets (B, Vd, 3) in the neutral pose and pose (B, J, 3) axis-angle, such that
        ``lbs(neutral + offsets, joints, pose)`` is the posed expression on the skin.
        """
        from sphear_core.geometry.lbs import batch_rigid_transform
        from sphear_core.geometry.rotations import axis_angle_to_matrix

        W = np.atleast_2d(np.asarray(weights, np.float64))
        if W.shape[1] != len(self.names):
            raise ShapeError(f"weights must have {len(self.names)} columns, got {W.shape}")
        ns = self.template.n_skin_vertices
        d = np.einsum("bk,kvd->bvd", W, self.delta)  # (B, Vd, 3) on the template
        if jacobians is not None:
            d = self.builder.deformable_offsets(np.einsum("vij,bvj->bvi", jacobians, d[:, :ns]))
        B = len(W)
        J = len(self.template.joint_names)
        pose = np.zeros((B, J, 3))
        pose[:, self.j_jaw] = self.jaw_rotation(W)
        eyes = self.eye_rotations(W)
        pose[:, self.j_eye["L"]] = eyes[:, 0]
        pose[:, self.j_eye["R"]] = eyes[:, 1]
        posed = neutral[None] + d
        # undo the jaw: x_posed = A_v x_rest + b_v with the blended transform of each vertex
        rot = axis_angle_to_matrix(pose)
        _, T = batch_rigid_transform(rot, np.broadcast_to(joints, (B, J, 3)).copy(), self.template.joint_parents)
        w = self.template.weights[self.builder.deformable].astype(np.float64)
        blended = np.einsum("vj,bjmn->bvmn", w, T[:, :, :3, :])
        A = blended[..., :3]
        b = blended[..., 3]
        rest = np.linalg.solve(A, (posed - b)[..., None])[..., 0]
        return rest - neutral[None], pose


# --------------------------------------------------------------------------------------------
# identity sources


class IctIdentities:
    """ICT-FaceKit identity PCA (w ~ N(0, 1)) through a map."""

    name = "ict"

    def __init__(self, template, ict, ict_map: SourceMap, n_components: int | None = None):
        self.transfer = MapTransfer(template, ict_map, ict.triangles, len(ict.vertices))
        basis = ict.identity_delta if n_components is None else ict.identity_delta[:n_components]
        flat = basis.reshape(len(basis), -1).astype(np.float64)
        # the transfer is linear: carry each component once
        self.basis = self.transfer.displacement(flat.reshape(len(basis), -1, 3)).reshape(len(basis), -1)
        self.n_components = len(basis)

    def sample(self, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
        """One identity: skin displacement (Vs, 3) and its labels (ICT has none: NaN)."""
        w = rng.standard_normal(self.n_components)
        return (w @ self.basis).reshape(-1, 3), {}


class MakeHumanIdentities:
    """MakeHuman macro + detail identities through a map, as offsets from MakeHuman's default character."""

    name = "makehuman"

    def __init__(self, template, mh, mh_map: SourceMap, **sample_kwargs):
        from sphear_core.geometry.makehuman import MakeHumanBlender, head_alignment_vertices

        self.blender = MakeHumanBlender(mh)
        self.transfer = MapTransfer(template, mh_map, mh.triangles, len(mh.vertices))
        self.reference = self.blender.default_vertices()
        self.align_idx = head_alignment_vertices(mh)
        self.sample_kwargs = sample_kwargs

    def displacement(self, ident) -> np.ndarray:
        """Template skin displacement (Vs, 3) of a :class:`~sphear_core.geometry.makehuman.MakeHumanIdentity`.

        The identity is first aligned rigidly to the default character on the cranium and face, since
        MakeHuman's macros also move the head with body height and posture.
        """
        from sphear_core.geometry.makehuman import rigid_align

        v = rigid_align(self.blender.identity_vertices(ident), self.reference, self.align_idx)
        return self.transfer.displacement(v - self.reference)

    def sample(self, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
        ident = self.blender.sample_identity(rng, **self.sample_kwargs)
        return self.displacement(ident), dict(ident.macro.as_dict())


# --------------------------------------------------------------------------------------------
# the generator

ATTRIBUTE_NAMES = ("age", "gender", "muscle", "weight", "african", "asian", "caucasian", "mh_fraction")


@dataclass
class GenerationConfig:
    """What :func:`generate_dataset` makes. Identities are laid out ICT, then MakeHuman, then mixes."""

    n_ict: int = 800
    n_makehuman: int = 800
    n_mixed: int = 400
    expressions_per_identity: int = 10
    test_fraction: float = 0.1
    seed: int = 0
    chunk: int = 16


def _identity_kind(cfg: GenerationConfig, i: int) -> str:
    if i < cfg.n_ict:
        return "ict"
    if i < cfg.n_ict + cfg.n_makehuman:
        return "makehuman"
    return "mixed"


def generator_components(template, ict, ict_map: SourceMap, mh=None, mh_map: SourceMap | None = None) -> dict:
    """The reusable, data-independent parts of the generator (a few seconds to build; pass to several runs)."""
    builder = IdentityBuilder(template)
    comps = {"builder": builder, "expr": ExpressionTransfer(template, ict, ict_map, builder=builder),
             "sources": {"ict": IctIdentities(template, ict, ict_map)}, "ict_map": ict_map.source_name,
             "mh_map": None}
    if mh is not None and mh_map is not None:
        comps["sources"]["makehuman"] = MakeHumanIdentities(template, mh, mh_map)
        comps["mh_map"] = mh_map.source_name
    return comps


def generate_dataset(out_dir, template, ict=None, ict_map: SourceMap | None = None, mh=None,
                     mh_map: SourceMap | None = None, config: GenerationConfig | None = None, progress=None, *,
                     components: dict | None = None, shard: tuple[int, int] = (0, 1)) -> Path:
    """Generate (or resume) a geometry dataset folder; see :mod:`sphear_core.geometry.dataset`.

    ict / ict_map: ICT-FaceKit and its map; mh / mh_map: MakeHuman head and its map (without them
    ``n_makehuman`` and ``n_mixed`` must be 0). ``components`` from :func:`generator_components`
    replaces all four. progress: optional callable(n_done_identities, n_total).
    shard ``(k, n)``: this process writes the identities ``i % n == k`` (run the n shards in parallel
    on one folder; the first process to create it must finish creating it before the others start).
    Identity ``i`` and its expressions depend only on ``(config.seed, i)``; the held-out split is by identity.
    """
    from sphear_core.geometry.dataset import DatasetWriter

    cfg = config or GenerationConfig()
    if components is None:
        if ict is None or ict_map is None:
            raise InputError("generate_dataset needs ict and ict_map (or components)")
        components = generator_components(template, ict, ict_map, mh, mh_map)
    builder, expr, sources = components["builder"], components["expr"], components["sources"]
    if (cfg.n_makehuman or cfg.n_mixed) and "makehuman" not in sources:
        raise InputError("MakeHuman identities need mh and mh_map")
    n_id = cfg.n_ict + cfg.n_makehuman + cfg.n_mixed
    if n_id <= 0:
        raise InputError("the config asks for no identities")
    E = cfg.expressions_per_identity
    split_rng = np.random.default_rng([cfg.seed, 7_000_001])
    split = (split_rng.random(n_id) < cfg.test_fraction).astype(np.uint8)
    writer = DatasetWriter.create_or_resume(
        out_dir, template_hash=template.hash, n_identities=n_id, n_expressions=n_id * E,
        n_vertices=len(builder.deformable), n_joints=template.n_joints, attribute_names=ATTRIBUTE_NAMES,
        expression_names=expr.names, joint_names=template.joint_names,
        meta={"generator": "sphear_core.geometry.data.generate_dataset", "config": cfg.__dict__,
              "maps": {"ict": components["ict_map"], "makehuman": components["mh_map"]},
              "eye_look_deg": EYE_LOOK_DEG})
    writer.write_split(split)
    rest_skin = template.vertices[: template.n_skin_vertices].astype(np.float64)
    jfield = components.get("jacobians")
    if jfield is None:
        jfield = components["jacobians"] = JacobianField(rest_skin, template.faces[template.skin_faces])
    active = np.nonzero(np.abs(expr.delta[:, : template.n_skin_vertices]).max(axis=(0, 2)) > 0)[0]
    k_shard, n_shard = shard
    if not 0 <= k_shard < n_shard:
        raise InputError(f"shard must be (k, n) with 0 <= k < n, got {shard}")
    todo = [i for i in range(k_shard, n_id, n_shard) if not writer.identity_done(i)]
    for s in range(0, len(todo), cfg.chunk):
        ids = todo[s: s + cfg.chunk]
        disp, labels = [], []
        for i in ids:
            rng = np.random.default_rng([cfg.seed, i])
            kind = _identity_kind(cfg, i)
            lab = np.full(len(ATTRIBUTE_NAMES), np.nan)
            if kind == "ict":
                d, _ = sources["ict"].sample(rng)
                lab[ATTRIBUTE_NAMES.index("mh_fraction")] = 0.0
            elif kind == "makehuman":
                d, m = sources["makehuman"].sample(rng)
                for k, v in m.items():
                    lab[ATTRIBUTE_NAMES.index(k)] = v
                lab[ATTRIBUTE_NAMES.index("mh_fraction")] = 1.0
            else:
                a = rng.uniform(0.2, 0.8)
                d1, _ = sources["ict"].sample(rng)
                d2, _ = sources["makehuman"].sample(rng)
                d = a * d1 + (1 - a) * d2
                lab[ATTRIBUTE_NAMES.index("mh_fraction")] = 1 - a
            disp.append(d)
            labels.append(lab)
        ident = builder.build(np.stack(disp))
        jac = jfield(rest_skin[None] + np.stack(disp), rows=active)
        for k, i in enumerate(ids):
            rng = np.random.default_rng([cfg.seed, i, 1])
            W = np.stack([sample_expression_weights(rng, expr.names) for _ in range(E)])
            neutral = builder.rest_deformable + ident["offsets"][k]
            off, pose = expr.transfer(neutral, ident["joints"][k], W, jac[k])
            inter = {key: int(v[k]) for key, v in ident["intersections"].items()}
            writer.write_identity(i, offsets=ident["offsets"][k], joints=ident["joints"][k], attributes=labels[k],
                                  source={"ict": 0, "makehuman": 1, "mixed": 2}[_identity_kind(cfg, i)],
                                  expr_offsets=off, expr_pose=pose, expr_weights=W, intersections=inter)
        writer.flush()
        if progress is not None:
            progress(writer.n_done(), n_id)
    writer.finish()
    return Path(out_dir)

"""The geometry model G(beta_s, beta_e, theta) in NumPy: what Blender (no torch) and the CLIs run.

``HeadModel(path).forward(HeadParams(shape, expression, pose, translation)) -> HeadOutput``:

1. the shape decoder gives the neutral skin + eyelashes ``T + S(beta_s)`` (offsets from the template);
2. the expression decoder adds disarticulated offsets ``E(beta_e, beta_s)`` (zero at ``beta_e = 0``);
3. the joint regressor gives the rest joints from the *neutral* shape;
4. eyeballs, teeth, gums and tongue are placed rigidly from the neutral skin (eye scale and
   mouth similarity, :class:`~sphear_core.geometry.regressor.RigidPlacement`) about their joints;
5. linear blend skinning with the template's weights applies ``pose`` (B, 15, 3) axis-angle and
   ``translation``; landmarks are read off the posed surface.

Codes are whitened (~N(0, I) over the training data). Out-of-range codes (``|beta| > 5``, i.e. 5
sigma) are clamped to +-5 with a logged warning by default; ``out_of_range="raise"`` makes them an
:class:`~sphear_core.errors.InputError` and ``"ignore"`` passes them through. Wrong code lengths
or shapes raise :class:`~sphear_core.errors.ShapeError`, NaN/inf :class:`~sphear_core.errors.InputError`,
and a model file from another template :class:`~sphear_core.errors.TemplateMismatchError`.

The maths is in pure functions (:func:`mlp`, :func:`decode_offsets`, :func:`skin_vertices`); the
class holds the immutable arrays. The torch twin is :mod:`sphear_core.geometry.model_torch`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sphear_core.errors import InputError, ModelFileError, ShapeError

__all__ = ["HeadParams", "HeadOutput", "HeadModel", "mlp", "silu", "decode_offsets", "encode_code", "skin_vertices",
           "default_model_path", "MAX_SIGMA", "CLAMP_SIGMA", "out_of_range_warning"]

log = logging.getLogger(__name__)

DEFAULT_MODEL = Path(__file__).resolve().parents[1] / "assets" / "geometry" / "geometry.npz"
#: Codes beyond this many standard deviations are out of distribution.
MAX_SIGMA = 5.0
#: Where the "clamp" policy clamps each code (in sigma): shape codes at MAX_SIGMA; expression codes
#: further out, because ARKit presets at full weight legitimately reach ~9 sigma in the whitened
#: expression space (the VAE trained on sparse mixes, where single full-weight shapes are rare).
CLAMP_SIGMA = {"shape": MAX_SIGMA, "expression": 12.0}
_POLICIES = ("clamp", "raise", "ignore")


def default_model_path() -> Path:
    return DEFAULT_MODEL


@dataclass
class HeadParams:
    """Inputs of G, batch-first (NumPy arrays or, for the torch model, tensors).

    shape: (B, S) shape code beta_s. expression: (B, E) expression code beta_e, or None (neutral).
    pose: (B, J, 3) axis-angle local joint rotations (template joint order), or None (rest).
    translation: (B, 3) metres, or None.
    """

    shape: object
    expression: object = None
    pose: object = None
    translation: object = None

    @classmethod
    def zeros(cls, model, batch: int = 1) -> "HeadParams":
        """The mean head in the rest pose with a neutral expression."""
        return cls(np.zeros((batch, model.shape_dim), np.float32), np.zeros((batch, model.expression_dim), np.float32),
                   np.zeros((batch, model.n_joints, 3), np.float32), np.zeros((batch, 3), np.float32))


@dataclass
class HeadOutput:
    """What G returns (all batch-first).

    vertices: (B, V, 3) posed. joints: (B, J, 3) posed. landmarks478: (B, 478, 3), landmarks68:
    (B, 68, 3) on the posed surface. rest_vertices: (B, V, 3) with the expression, before posing;
    rest_joints: (B, J, 3) the identity's rest joints (what an armature is built from).
    """

    vertices: object
    joints: object
    landmarks478: object
    landmarks68: object
    rest_vertices: object = None
    rest_joints: object = None


def silu(x: np.ndarray) -> np.ndarray:
    """x * sigmoid(x), written with tanh so it never overflows."""
    return 0.5 * x * (1.0 + np.tanh(0.5 * x))


def mlp(x: np.ndarray, layers) -> np.ndarray:
    """Apply Linear-SiLU-...-Linear: layers is a list of (W (out, in), b (out,))."""
    for i, (W, b) in enumerate(layers):
        x = x @ W.T + b
        if i < len(layers) - 1:
            x = silu(x)
    return x


def decode_offsets(code: np.ndarray, layers, basis: np.ndarray, mean: np.ndarray | None = None,
                   cond: np.ndarray | None = None, anchored: bool = False, skip=None) -> np.ndarray:
    """Decoder: (B, L) code [+ (B, C) condition] -> (B, D) offsets = mean + (MLP(code) + skip(code)) @ basis.

    skip: (W (P, L), b (P,)), the linear path, or None. ``anchored`` subtracts the decoder at a zero
    code, so a zero code gives zero offsets (``mean`` is then unused).
    """
    x = code if cond is None else np.concatenate([code, cond], -1)
    c = mlp(x, layers)
    if skip is not None:
        c = c + code @ skip[0].T + skip[1]
    if anchored:
        z = np.zeros_like(code)
        c = c - mlp(z if cond is None else np.concatenate([z, cond], -1), layers)
        if skip is not None:
            c = c - skip[1]
        return c @ basis
    return c @ basis + (0.0 if mean is None else mean)


def encode_code(x: np.ndarray, layers, skip=None) -> np.ndarray:
    """Encoder mean: (B, P [+ C]) whitened coefficients [+ condition] -> (B, L) codes."""
    out = mlp(x, layers)
    return out if skip is None else out + x @ skip[0].T


def skin_vertices(vertices: np.ndarray, joints: np.ndarray, parents, pose: np.ndarray, weights: np.ndarray,
                  translation: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Linear blend skinning, the same maths as :func:`sphear_core.geometry.lbs.lbs` but faster for one mesh.

    vertices (B, V, 3), joints (B, J, 3), pose (B, J, 3) axis-angle, weights (V, J), translation (B, 3).
    Returns posed vertices (B, V, 3) and posed joints (B, J, 3). The blended per-vertex transform is a
    BLAS product ``weights @ (T - I)`` and its action is four fused multiply-adds.
    """
    from sphear_core.geometry.lbs import batch_rigid_transform
    from sphear_core.geometry.rotations import axis_angle_to_matrix

    dtype = vertices.dtype
    rot = axis_angle_to_matrix(pose).astype(dtype, copy=False)
    posed_j, T = batch_rigid_transform(rot, joints.astype(dtype, copy=False), parents, validate=False)
    d = T[:, :, :3, :] - np.eye(3, 4, dtype=dtype)
    B, J = d.shape[:2]
    blend = np.matmul(weights.astype(dtype, copy=False), d.reshape(B, J, 12))  # (B, V, 12): rows of a 3x4
    blend = blend.reshape(B, -1, 3, 4)
    x = vertices
    out = x + blend[..., 0] * x[..., 0:1] + blend[..., 1] * x[..., 1:2] + blend[..., 2] * x[..., 2:3] + blend[..., 3]
    if translation is not None:
        out = out + translation[:, None, :]
        posed_j = posed_j + translation[:, None, :]
    return out, posed_j


def _layers(arrays, prefix: str, path) -> list[tuple[np.ndarray, np.ndarray]]:
    out = []
    i = 0
    while f"{prefix}/{i}/W" in arrays:
        out.append((np.ascontiguousarray(arrays[f"{prefix}/{i}/W"], np.float32),
                    np.ascontiguousarray(arrays[f"{prefix}/{i}/b"], np.float32)))
        i += 1
    if not out:
        raise ModelFileError(f"{path}: model file has no {prefix} layers")
    return out


def out_of_range_warning(model, name: str, msg: str, limit: float) -> None:
    """Log an out-of-range code once per model and code name (a slider held past 5 sigma must not flood the log)."""
    warned = model.__dict__.setdefault("_warned_out_of_range", set())
    if name not in warned:
        warned.add(name)
        log.warning("%s; clamped to +-%g (warned once per model)", msg, limit)


class HeadModel:
    """The geometry model G in NumPy.

    path: a ``geometry`` model file (default: the embedded one). template: the template it was
    trained on (default: the embedded one); a file from another template raises
    TemplateMismatchError. out_of_range: what to do with codes beyond +-MAX_SIGMA (5): "clamp" (default:
    warn once, clamp shape codes at 5 sigma and expression codes at CLAMP_SIGMA["expression"]),
    "raise" (InputError) or "ignore".
    """

    def __init__(self, path=None, template=None, *, out_of_range: str = "clamp"):
        from sphear_core.geometry.regressor import JointRegressor, RigidPlacement
        from sphear_core.io.modelfile import load_model_file
        from sphear_core.template.template import default_template

        if out_of_range not in _POLICIES:
            raise InputError(f"out_of_range must be one of {_POLICIES}, got {out_of_range!r}")
        self.out_of_range = out_of_range
        self.path = Path(path) if path is not None else DEFAULT_MODEL
        if self.path.is_dir():
            self.path = self.path / "geometry.npz"
        self.template = template if template is not None else default_template()
        mf = load_model_file(self.path, component="geometry", template_hash=self.template.hash)
        self.header = mf.header
        a = mf.arrays
        from sphear_core.geometry.data import deformable_vertices

        self.deformable = np.asarray(a["deformable_index"], np.int64) if "deformable_index" in a else None
        if self.deformable is None or not np.array_equal(self.deformable, deformable_vertices(self.template)):
            raise ModelFileError(f"{self.path}: deformable vertex set does not match the template")
        self.shape_layers = _layers(a, "shape/dec", self.path)
        self.expr_layers = _layers(a, "expression/dec", self.path)
        self.shape_enc = _layers(a, "shape/enc", self.path)
        self.expr_enc = _layers(a, "expression/enc", self.path)
        def skip(prefix):
            if f"{prefix}/W" not in a:
                return None
            b = np.asarray(a[f"{prefix}/b"], np.float32) if f"{prefix}/b" in a else None
            return (np.ascontiguousarray(a[f"{prefix}/W"], np.float32), b)

        self.shape_skip = skip("shape/dec_skip")
        self.expr_skip = skip("expression/dec_skip")
        self.shape_enc_skip = skip("shape/enc_skip")
        self.expr_enc_skip = skip("expression/enc_skip")
        self.shape_basis = np.ascontiguousarray(a["shape/basis"], np.float32)
        self.expr_basis = np.ascontiguousarray(a["expression/basis"], np.float32)
        self.shape_mean = np.asarray(a["shape/mean"], np.float32)
        self.expr_mean = np.asarray(a["expression/mean"], np.float32)
        self.shape_pca_std = np.asarray(a["shape/pca_std"], np.float32)
        self.expr_pca_std = np.asarray(a["expression/pca_std"], np.float32)
        dec = self.header.get("decoder", {})
        self.conditioned = bool(dec.get("conditioned", True))
        dims = self.header.get("dims", {})
        self.shape_dim = int(dims.get("shape", self.shape_layers[0][0].shape[1]))
        self.expression_dim = int(dims.get("expression", self.expr_enc[-1][0].shape[0]))
        self.regressor = JointRegressor(np.asarray(a["joints/index"]), np.asarray(a["joints/weight"]))
        self.placement = RigidPlacement(self.template)
        self.arrays = a
        t = self.template
        self.n_joints = t.n_joints
        self.n_vertices = t.n_vertices
        self.n_skin = t.n_skin_vertices
        self.parents = np.asarray(t.joint_parents, np.int64)
        self.weights = np.ascontiguousarray(t.weights, np.float32)
        self.rest_deformable = t.vertices[self.deformable].astype(np.float32)
        self.faces = t.faces
        for name, (W, _) in (("shape", self.shape_layers[-1]), ("expression", self.expr_layers[-1])):
            basis = self.shape_basis if name == "shape" else self.expr_basis
            if W.shape[0] != basis.shape[0] or basis.shape[1] != 3 * len(self.deformable):
                raise ModelFileError(f"{self.path}: {name} decoder and basis sizes disagree")

    # ------------------------------------------------------------------ inputs
    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.template.joint_names

    def _code(self, x, name: str, dim: int, batch: int | None) -> np.ndarray:
        if x is None:
            if batch is None:
                raise InputError(f"{name} is required")
            return np.zeros((batch, dim), np.float32)
        arr = np.asarray(x, dtype=np.float32)
        if arr.ndim != 2 or arr.shape[1] != dim or (batch is not None and arr.shape[0] != batch):
            want = f"({batch if batch is not None else 'B'}, {dim})"
            raise ShapeError(f"{name} must have shape {want} (batch-first), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            bad = np.argwhere(~np.isfinite(arr))[0]
            raise InputError(f"{name} contains NaN or inf (first at index {tuple(bad)})")
        big = np.abs(arr) > MAX_SIGMA
        if big.any() and self.out_of_range != "ignore":
            msg = (f"{name} has {int(big.sum())} entries beyond +-{MAX_SIGMA:g} sigma (max |value| "
                   f"{float(np.abs(arr).max()):.3g}); codes are ~N(0, 1)")
            if self.out_of_range == "raise":
                raise InputError(msg)
            limit = CLAMP_SIGMA.get(name, MAX_SIGMA)
            out_of_range_warning(self, name, msg, limit)
            arr = np.clip(arr, -limit, limit)
        return arr

    def check_params(self, params: HeadParams) -> HeadParams:
        """Validated float32 copy of ``params`` with defaults filled in (see the module docstring for errors)."""
        if not isinstance(params, HeadParams):
            raise InputError(f"expected HeadParams, got {type(params).__name__}")
        shape = self._code(params.shape, "shape", self.shape_dim, None)
        B = len(shape)
        if B == 0:
            raise ShapeError("shape must have at least one row")
        expr = self._code(params.expression, "expression", self.expression_dim, B)
        pose = np.zeros((B, self.n_joints, 3), np.float32) if params.pose is None else np.asarray(params.pose, np.float32)
        if pose.shape != (B, self.n_joints, 3):
            raise ShapeError(f"pose must have shape ({B}, {self.n_joints}, 3) axis-angle, got {pose.shape}")
        trans = np.zeros((B, 3), np.float32) if params.translation is None else np.asarray(params.translation, np.float32)
        if trans.shape != (B, 3):
            raise ShapeError(f"translation must have shape ({B}, 3), got {trans.shape}")
        for name, arr in (("pose", pose), ("translation", trans)):
            if not np.all(np.isfinite(arr)):
                raise InputError(f"{name} contains NaN or inf")
        return HeadParams(shape, expr, pose, trans)

    # ------------------------------------------------------------------ decoders
    def decode_shape(self, shape) -> np.ndarray:
        """(B, S) shape codes -> (B, Vd, 3) offsets of the deformable vertices from the template."""
        s = self._code(shape, "shape", self.shape_dim, None)
        return decode_offsets(s, self.shape_layers, self.shape_basis, self.shape_mean,
                              skip=self.shape_skip).reshape(len(s), -1, 3)

    def decode_expression(self, expression, shape) -> np.ndarray:
        """(B, E) expression codes and (B, S) shape codes -> (B, Vd, 3) disarticulated expression offsets."""
        s = self._code(shape, "shape", self.shape_dim, None)
        e = self._code(expression, "expression", self.expression_dim, len(s))
        cond = s if self.conditioned else None
        return decode_offsets(e, self.expr_layers, self.expr_basis, cond=cond, anchored=True,
                              skip=self.expr_skip).reshape(len(s), -1, 3)

    def encode_shape(self, vertices) -> np.ndarray:
        """Shape codes (B, S) of neutral heads: vertices (B, V, 3) whole-head or (B, Vd, 3) deformable, metres."""
        v = np.asarray(vertices, np.float32)
        if v.ndim == 3 and v.shape[1] == self.n_vertices:
            v = v[:, self.deformable]
        if v.ndim != 3 or v.shape[1:] != (len(self.deformable), 3):
            raise ShapeError(f"vertices must be (B, {self.n_vertices}, 3) or (B, {len(self.deformable)}, 3), got {v.shape}")
        x = (v - self.rest_deformable).reshape(len(v), -1)
        c = (x - self.shape_mean) @ self.shape_basis.T
        return encode_code(c / self.shape_pca_std, self.shape_enc, self.shape_enc_skip)

    def encode_expression(self, offsets, shape) -> np.ndarray:
        """Expression codes (B, E) of disarticulated offsets (B, Vd, 3) of identities with shape codes (B, S)."""
        o = np.asarray(offsets, np.float32)
        if o.ndim != 3 or o.shape[1:] != (len(self.deformable), 3):
            raise ShapeError(f"offsets must be (B, {len(self.deformable)}, 3), got {o.shape}")
        s = self._code(shape, "shape", self.shape_dim, len(o))
        c = (o.reshape(len(o), -1) - self.expr_mean) @ self.expr_basis.T
        x = c / self.expr_pca_std
        return encode_code(np.concatenate([x, s], -1) if self.conditioned else x, self.expr_enc, self.expr_enc_skip)

    def joints(self, neutral_deformable) -> np.ndarray:
        """Rest joints (B, J, 3) of neutral deformable vertices (B, Vd, 3) (see :meth:`_joints_and_placement`)."""
        return self._joints_and_placement(np.asarray(neutral_deformable, np.float32))[0]

    # ------------------------------------------------------------------ forward
    def rest(self, params: HeadParams, *, checked: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Unposed whole-head vertices (B, V, 3) with the expression, and the rest joints (B, J, 3)."""
        p = params if checked else self.check_params(params)
        neutral = self.rest_deformable + self.decode_shape(p.shape)
        deform = neutral
        if np.any(p.expression):
            deform = neutral + self.decode_expression(p.expression, p.shape)
        joints, pl = self._joints_and_placement(neutral)
        full = self.placement.assemble(deform, pl, joints).astype(np.float32, copy=False)
        return full, joints

    def _joints_and_placement(self, neutral: np.ndarray):
        """Rest joints (B, J, 3) and rigid-part placement of neutral deformable vertices (B, Vd, 3).

        Skeleton, eye and lid joints come from the joint regressor; the mouth is placed on the
        mouth socket and pushed back / shrunk where a tooth would go through the lips
        (:meth:`RigidPlacement.fix_mouth_fast`, as the training data's placement), and the teeth and
        tongue joints follow that placement, so the mouth parts always sit inside the mouth.
        """
        joints = self.regressor(np.asarray(neutral, np.float32))
        skin = neutral[:, : self.n_skin]
        pl = self.placement.fix_mouth_fast(skin, self.placement.fit(skin))
        joints = joints.copy()
        joints[:, self.placement.mouth_joints] = self.placement.mouth_joints_of(pl)
        return joints, pl

    def forward(self, params: HeadParams) -> HeadOutput:
        """Decode and pose: see the module docstring. Returns a :class:`HeadOutput` of float32 arrays."""
        p = self.check_params(params)
        rest, joints = self.rest(p, checked=True)
        if np.any(p.pose) or np.any(p.translation):
            verts, pj = skin_vertices(rest, joints, self.parents, p.pose, self.weights, p.translation)
        else:
            verts, pj = rest, joints
        t = self.template
        return HeadOutput(verts, pj, t.landmark_points(verts, "478").astype(np.float32),
                          t.landmark_points(verts, "68").astype(np.float32), rest, joints)

    __call__ = forward

    def __repr__(self) -> str:
        return (f"HeadModel({self.path.name}, shape={self.shape_dim}, expression={self.expression_dim}, "
                f"vertices={self.n_vertices}, joints={self.n_joints})")

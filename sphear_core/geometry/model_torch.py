"""The geometry model G in torch: differentiable, for fitting; the twin of :class:`sphear_core.geometry.model.HeadModel`.

``TorchHeadModel(path).forward(HeadParams(shape, expression, pose, translation)) -> HeadOutput``
with tensors, the same maths and checks as the NumPy model (see its module docstring). The model
data are buffers; each call takes device and dtype from ``params.shape`` (buffers are moved/cast
to match, a no-op when they already do). Importing this module imports torch.
"""

from __future__ import annotations

import logging

import numpy as np
import torch

from sphear_core.errors import InputError, ShapeError
from sphear_core.geometry.model import (
    CLAMP_SIGMA,
    MAX_SIGMA,
    HeadModel,
    HeadOutput,
    HeadParams,
    out_of_range_warning,
)
from sphear_core.geometry.regressor import EYE_CLEARANCE

__all__ = ["TorchHeadModel", "mlp", "decode_offsets"]

log = logging.getLogger(__name__)


def mlp(x: torch.Tensor, layers) -> torch.Tensor:
    """Linear-SiLU-...-Linear; layers: list of (W (out, in), b (out,)) tensors."""
    for i, (W, b) in enumerate(layers):
        x = torch.nn.functional.linear(x, W, b)
        if i < len(layers) - 1:
            x = torch.nn.functional.silu(x)
    return x


def decode_offsets(code, layers, basis, mean=None, cond=None, anchored: bool = False, skip=None):
    """Torch twin of :func:`sphear_core.geometry.model.decode_offsets`: (B, L) -> (B, D)."""
    x = code if cond is None else torch.cat([code, cond], -1)
    c = mlp(x, layers)
    if skip is not None:
        c = c + code @ skip[0].T + skip[1]
    if anchored:
        z = torch.zeros_like(code)
        c = c - mlp(z if cond is None else torch.cat([z, cond], -1), layers)
        if skip is not None:
            c = c - skip[1]
        return c @ basis
    return c @ basis + (0.0 if mean is None else mean)


class TorchHeadModel(torch.nn.Module):
    """G in torch. ``path``/``template`` as for HeadModel, or ``numpy_model`` to share one already loaded."""

    def __init__(self, path=None, template=None, *, out_of_range: str = "clamp", numpy_model: HeadModel | None = None):
        super().__init__()
        hm = numpy_model if numpy_model is not None else HeadModel(path, template, out_of_range=out_of_range)
        self.numpy_model = hm
        self.out_of_range = out_of_range if numpy_model is None else hm.out_of_range
        self.shape_dim, self.expression_dim = hm.shape_dim, hm.expression_dim
        self.n_joints, self.n_vertices, self.n_skin = hm.n_joints, hm.n_vertices, hm.n_skin
        self.conditioned = hm.conditioned
        self.parents = [int(p) for p in hm.parents]
        t = hm.template
        self.template = t
        f32 = torch.float32

        def buf(name, arr, dtype=f32):
            self.register_buffer(name, torch.as_tensor(np.array(arr), dtype=dtype), persistent=False)

        self._layer_names = {}
        for key, layers in (("shape", hm.shape_layers), ("expr", hm.expr_layers), ("shape_enc", hm.shape_enc),
                            ("expr_enc", hm.expr_enc)):
            names = []
            for i, (W, b) in enumerate(layers):
                buf(f"{key}_W{i}", W)
                buf(f"{key}_b{i}", b)
                names.append((f"{key}_W{i}", f"{key}_b{i}"))
            self._layer_names[key] = names
        self._skips = {}
        for key, sk in (("shape_skip", hm.shape_skip), ("expr_skip", hm.expr_skip), ("shape_enc_skip", hm.shape_enc_skip),
                        ("expr_enc_skip", hm.expr_enc_skip)):
            if sk is not None:
                buf(f"{key}_W", sk[0])
                if sk[1] is not None:
                    buf(f"{key}_b", sk[1])
                self._skips[key] = sk[1] is not None
        buf("shape_basis", hm.shape_basis)
        buf("expr_basis", hm.expr_basis)
        buf("shape_mean", hm.shape_mean)
        buf("expr_mean", hm.expr_mean)
        buf("shape_pca_std", hm.shape_pca_std)
        buf("expr_pca_std", hm.expr_pca_std)
        buf("rest_deformable", hm.rest_deformable)
        buf("rest", t.vertices.astype(np.float32))
        buf("weights", hm.weights)
        buf("reg_index", hm.regressor.index, torch.long)
        buf("reg_weight", hm.regressor.weight)
        buf("deformable", hm.deformable, torch.long)
        buf("faces", t.faces.astype(np.int64), torch.long)
        f478, b478 = t.landmarks478
        f68, b68 = t.landmarks68
        buf("lm478_face", f478, torch.long)
        buf("lm478_bary", b478)
        buf("lm68_face", f68, torch.long)
        buf("lm68_bary", b68)
        pl = hm.placement
        self.radius = pl.radius
        for k in range(2):
            buf(f"eye_anchor{k}", pl.eye_anchor[k], torch.long)
            buf(f"eye_clear{k}", pl.eye_clear[k], torch.long)
            buf(f"eye_parts{k}", pl.eye_parts[k], torch.long)
        buf("eye_c0", pl.eye_c0)
        buf("mouth_anchor", pl.mouth_anchor, torch.long)
        self.mouth_refs = []
        for g, (ids, jref) in enumerate(pl.mouth_groups):
            buf(f"mouth_ids{g}", ids, torch.long)
            self.mouth_refs.append(int(jref))
        buf("joint_rest", t.joint_positions.astype(np.float32))
        jn = list(t.joint_names)
        self.eye_joint = [jn.index("eye_left"), jn.index("eye_right")]

    # ------------------------------------------------------------------ helpers
    def _b(self, name: str, like: torch.Tensor) -> torch.Tensor:
        t = getattr(self, name)
        if t.is_floating_point():
            return t.to(device=like.device, dtype=like.dtype)
        return t.to(device=like.device)

    def _skip(self, key: str, like: torch.Tensor):
        if key not in self._skips:
            return None
        return (self._b(f"{key}_W", like), self._b(f"{key}_b", like) if self._skips[key] else None)

    def _layers(self, key: str, like: torch.Tensor):
        return [(self._b(w, like), self._b(b, like)) for w, b in self._layer_names[key]]

    def _code(self, x, name: str, dim: int, batch: int | None, like: torch.Tensor | None):
        if x is None:
            if like is None or batch is None:
                raise InputError(f"{name} is required")
            return torch.zeros((batch, dim), dtype=like.dtype, device=like.device)
        if not isinstance(x, torch.Tensor):
            x = torch.as_tensor(np.asarray(x, np.float32), device=None if like is None else like.device)
        if not x.is_floating_point():
            x = x.float()
        if like is not None:
            x = x.to(device=like.device, dtype=like.dtype)
        if x.ndim != 2 or x.shape[1] != dim or (batch is not None and x.shape[0] != batch):
            raise ShapeError(f"{name} must have shape ({batch if batch is not None else 'B'}, {dim}) (batch-first), "
                             f"got {tuple(x.shape)}")
        if not bool(torch.isfinite(x).all()):
            raise InputError(f"{name} contains NaN or inf")
        if self.out_of_range != "ignore":
            big = x.detach().abs() > MAX_SIGMA
            if bool(big.any()):
                msg = f"{name} has {int(big.sum())} entries beyond +-{MAX_SIGMA:g} sigma; codes are ~N(0, 1)"
                if self.out_of_range == "raise":
                    raise InputError(msg)
                limit = CLAMP_SIGMA.get(name, MAX_SIGMA)
                out_of_range_warning(self, name, msg, limit)
                x = x.clamp(-limit, limit)
        return x

    def check_params(self, params: HeadParams) -> HeadParams:
        if not isinstance(params, HeadParams):
            raise InputError(f"expected HeadParams, got {type(params).__name__}")
        shape = self._code(params.shape, "shape", self.shape_dim, None, None)
        B = shape.shape[0]
        if B == 0:
            raise ShapeError("shape must have at least one row")
        expr = self._code(params.expression, "expression", self.expression_dim, B, shape)

        def other(x, name, want):
            if x is None:
                return torch.zeros(want, dtype=shape.dtype, device=shape.device)
            x = x if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x, np.float32))
            x = x.to(device=shape.device, dtype=shape.dtype)
            if tuple(x.shape) != want:
                raise ShapeError(f"{name} must have shape {want}, got {tuple(x.shape)}")
            if not bool(torch.isfinite(x).all()):
                raise InputError(f"{name} contains NaN or inf")
            return x

        pose = other(params.pose, "pose", (B, self.n_joints, 3))
        trans = other(params.translation, "translation", (B, 3))
        return HeadParams(shape, expr, pose, trans)

    # ------------------------------------------------------------------ decoders
    def decode_shape(self, shape: torch.Tensor) -> torch.Tensor:
        """(B, S) -> (B, Vd, 3) offsets from the template's deformable vertices."""
        s = self._code(shape, "shape", self.shape_dim, None, None)
        out = decode_offsets(s, self._layers("shape", s), self._b("shape_basis", s), self._b("shape_mean", s),
                             skip=self._skip("shape_skip", s))
        return out.reshape(s.shape[0], -1, 3)

    def decode_expression(self, expression: torch.Tensor, shape: torch.Tensor) -> torch.Tensor:
        """(B, E), (B, S) -> (B, Vd, 3) disarticulated expression offsets."""
        s = self._code(shape, "shape", self.shape_dim, None, None)
        e = self._code(expression, "expression", self.expression_dim, s.shape[0], s)
        out = decode_offsets(e, self._layers("expr", s), self._b("expr_basis", s), cond=s if self.conditioned else None,
                             anchored=True, skip=self._skip("expr_skip", s))
        return out.reshape(s.shape[0], -1, 3)

    def encode_shape(self, vertices: torch.Tensor) -> torch.Tensor:
        """(B, V, 3) or (B, Vd, 3) neutral vertices -> (B, S) codes."""
        v = vertices
        if v.ndim == 3 and v.shape[1] == self.n_vertices:
            v = v[:, self._b("deformable", v)]
        x = (v - self._b("rest_deformable", v)).reshape(v.shape[0], -1)
        c = (x - self._b("shape_mean", v)) @ self._b("shape_basis", v).T
        cw = c / self._b("shape_pca_std", v)
        out = mlp(cw, self._layers("shape_enc", v))
        sk = self._skip("shape_enc_skip", v)
        return out if sk is None else out + cw @ sk[0].T

    def joints(self, neutral: torch.Tensor) -> torch.Tensor:
        """(B, Vd, 3) neutral deformable vertices -> (B, J, 3)."""
        idx = self._b("reg_index", neutral)
        return torch.einsum("jk,bjkd->bjd", self._b("reg_weight", neutral), neutral[:, idx])

    def placement(self, skin: torch.Tensor):
        """Eye centres/scales and mouth similarity from neutral skin (B, Vs, 3), as RigidPlacement.fit."""
        B = skin.shape[0]
        c0 = self._b("eye_c0", skin)
        rest = self._b("rest", skin)
        scales = []
        for k in range(2):
            anc = self._b(f"eye_anchor{k}", skin)
            P = rest[anc] - c0[k]
            Q = skin[:, anc] - c0[k]
            Pm = P - P.mean(0)
            Qm = Q - Q.mean(1, keepdim=True)
            s = (Pm * Qm).sum((1, 2)) / (Pm ** 2).sum()
            c = c0[k] + Q.mean(1) - s[:, None] * P.mean(0)
            d = (skin[:, self._b(f"eye_clear{k}", skin)] - c[:, None]).norm(dim=2).min(1).values
            scales.append(torch.minimum(s, (d - EYE_CLEARANCE) / self.radius))
        eye_scale = torch.stack(scales, 1)
        anc = self._b("mouth_anchor", skin)
        a = rest[anc]
        b = skin[:, anc]
        ma, mb = a.mean(0), b.mean(1)
        A = a - ma
        Bc = b - mb[:, None]
        C = torch.einsum("bni,nj->bij", Bc, A)
        U, S, Vh = torch.linalg.svd(C)
        d = torch.sign(torch.linalg.det(U @ Vh))
        D = torch.ones((B, 3), dtype=skin.dtype, device=skin.device)
        D = torch.cat([D[:, :2], d[:, None]], 1)
        R = U @ torch.diag_embed(D) @ Vh
        s = (S * D).sum(1) / (A ** 2).sum()
        return eye_scale, s, R

    def _fixed_mouth(self, neutral: torch.Tensor, joints: torch.Tensor, ms: torch.Tensor, mR: torch.Tensor):
        """Teeth/tongue joints and mouth scale after the NumPy model's mouth fix (push back / shrink).

        The mouth similarity ``(s, R, t)`` is differentiable here; the fix is a piecewise
        correction of ``s`` and ``t`` found by the NumPy twin on the detached skin and added as a
        constant (its gradient is not propagated), so both models give the same mesh.
        """
        hm = self.numpy_model
        pla = hm.placement
        skin = neutral[:, : self.n_skin].detach().double().cpu().numpy()
        pl0 = pla.fit(skin)
        pl1 = pla.fix_mouth_fast(skin, pl0)
        anc = self._b("mouth_anchor", neutral)
        rest = self._b("rest", neutral)
        ma = rest[anc].mean(0)
        mb = neutral[:, anc].mean(1)
        t = mb - ms[:, None] * torch.einsum("bij,j->bi", mR, ma)
        like = dict(dtype=neutral.dtype, device=neutral.device)
        ratio = torch.as_tensor(pl1.mouth_scale / pl0.mouth_scale, **like)
        dt = torch.as_tensor(pl1.mouth_translation - pl0.mouth_translation, **like)
        ms2 = ms * ratio
        # shrinking about the teeth centre moves t too: t1 = c + f (t0 - c) is what NumPy did, i.e. t0 + dt
        t2 = t + dt
        j0 = self._b("joint_rest", neutral)[pla.mouth_joints]
        joints = joints.clone()
        joints[:, pla.mouth_joints] = ms2[:, None, None] * torch.einsum("bij,nj->bni", mR, j0) + t2[:, None]
        return joints, ms2

    def rest_vertices(self, params: HeadParams, *, checked: bool = False):
        """(B, V, 3) unposed vertices with the expression and (B, J, 3) rest joints."""
        p = params if checked else self.check_params(params)
        s = p.shape
        neutral = self._b("rest_deformable", s) + self.decode_shape(s)
        deform = neutral + self.decode_expression(p.expression, s)
        joints = self.joints(neutral)
        eye_scale, ms, mR = self.placement(neutral[:, : self.n_skin])
        joints, ms = self._fixed_mouth(neutral, joints, ms, mR)
        B = s.shape[0]
        rest = self._b("rest", s)
        full = rest.expand(B, -1, -1).clone()
        full[:, self._b("deformable", s)] = deform
        c0 = self._b("eye_c0", s)
        for k in range(2):
            ids = self._b(f"eye_parts{k}", s)
            full[:, ids] = eye_scale[:, k, None, None] * (rest[ids] - c0[k]) + joints[:, self.eye_joint[k], None]
        j0 = self._b("joint_rest", s)
        for g, jref in enumerate(self.mouth_refs):
            ids = self._b(f"mouth_ids{g}", s)
            rel = rest[ids] - j0[jref]
            full[:, ids] = ms[:, None, None] * torch.einsum("bij,nj->bni", mR, rel) + joints[:, jref, None]
        return full, joints

    def forward(self, params: HeadParams) -> HeadOutput:
        from sphear_core.geometry import lbs_torch

        p = self.check_params(params)
        rest, joints = self.rest_vertices(p, checked=True)
        w = self._b("weights", rest)
        verts, pj, _ = lbs_torch.lbs(rest, joints, self.parents, p.pose, w, p.translation, validate=False)
        faces = self._b("faces", rest)
        l478 = lbs_torch.vertices_to_landmarks(verts, faces, self._b("lm478_face", rest), self._b("lm478_bary", rest),
                                               validate=False)
        l68 = lbs_torch.vertices_to_landmarks(verts, faces, self._b("lm68_face", rest), self._b("lm68_bary", rest),
                                              validate=False)
        return HeadOutput(verts, pj, l478, l68, rest, joints)

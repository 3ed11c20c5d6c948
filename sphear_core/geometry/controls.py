"""Semantic controls of G: ARKit expression presets, shape attribute directions, and ``sample_head``.

**Expression presets.** Each ICT-FaceKit shape at full weight is applied to the mean identity,
disarticulated like the training data (jaw and eyeball rotations go to the pose), and stored as
its coefficients in the expression decoder's output basis plus that pose. A mix
``{name: weight}`` adds the coefficients and poses linearly (the shapes are blendshapes, so this
is the mix's true offset field) and runs the expression encoder on the result, with the mean
shape as condition; the code then decodes on any identity, which adapts it. ARKit names follow
Apple's (``eyeBlinkLeft``, ``jawOpen``, ...); left is the subject's left (+x). ``browInnerUp`` and
``cheekPuff`` are ICT's left + right halves. ``tongueOut`` is not available (ICT has no tongue shape).

**Attribute directions.** On the MakeHuman identities (whose macros are known), a linear
regression of the shape code on the attributes ``beta_s ~ c + D f`` gives a direction per
attribute (a slider moves ``beta_s`` along it), and the reverse regression ``f ~ G beta_s + h``
predicts attributes from a code. ``f`` holds age as MakeHuman's anchor position (1, 11, 25, 90
years at 0, 1/3, 2/3, 1, linear in between), gender, muscle, weight, and the african and asian
proportions (caucasian = 1 - both).

**Sampling.** :func:`sample_head` draws codes from the N(0, I) prior. Attribute constraints are
met by the smallest change of the drawn code that makes the predicted attributes equal the
targets, ``beta += G^T (G G^T)^-1 (f* - G beta - h)``, which is exactly a draw from the prior
conditioned on ``G beta + h = f*``. Sample ``i`` depends only on the generator's state and ``i``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from sphear_core.errors import InputError

__all__ = [
    "ARKIT_NAMES", "PRESET_NAMES", "ExpressionControl", "expression_presets", "mix_expressions", "expression_preset",
    "ATTRIBUTES", "attribute_direction", "predict_attributes", "set_attributes", "sample_head", "render_heads",
    "fit_attribute_directions", "build_presets", "age_to_feature", "feature_to_age",
]

log = logging.getLogger(__name__)

#: Apple ARKit's 52 blendshape names.
ARKIT_NAMES = (
    "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight", "cheekPuff",
    "cheekSquintLeft", "cheekSquintRight", "eyeBlinkLeft", "eyeBlinkRight", "eyeLookDownLeft", "eyeLookDownRight",
    "eyeLookInLeft", "eyeLookInRight", "eyeLookOutLeft", "eyeLookOutRight", "eyeLookUpLeft", "eyeLookUpRight",
    "eyeSquintLeft", "eyeSquintRight", "eyeWideLeft", "eyeWideRight", "jawForward", "jawLeft", "jawOpen", "jawRight",
    "mouthClose", "mouthDimpleLeft", "mouthDimpleRight", "mouthFrownLeft", "mouthFrownRight", "mouthFunnel",
    "mouthLeft", "mouthLowerDownLeft", "mouthLowerDownRight", "mouthPressLeft", "mouthPressRight", "mouthPucker",
    "mouthRight", "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper", "mouthSmileLeft",
    "mouthSmileRight", "mouthStretchLeft", "mouthStretchRight", "mouthUpperUpLeft", "mouthUpperUpRight",
    "noseSneerLeft", "noseSneerRight", "tongueOut",
)
#: Extra ICT shapes offered as presets besides ARKit's.
EXTRA_PRESETS = ("cheekRaiserLeft", "cheekRaiserRight")
#: Presets in a model file: the ARKit names ICT covers, then the extras.
PRESET_NAMES = tuple(n for n in ARKIT_NAMES if n != "tongueOut") + EXTRA_PRESETS

ATTRIBUTES = ("age", "gender", "muscle", "weight", "african", "asian", "caucasian")
_FEATURES = ("age", "gender", "muscle", "weight", "african", "asian")
_AGE_KNOTS = np.array([1.0, 11.0, 25.0, 90.0])
_AGE_U = np.array([0.0, 1.0 / 3.0, 2.0 / 3.0, 1.0])


def age_to_feature(years):
    """Age in years -> MakeHuman anchor position in [0, 1] (piecewise linear through 1/11/25/90 years)."""
    return np.interp(years, _AGE_KNOTS, _AGE_U)


def feature_to_age(u):
    return np.interp(u, _AGE_U, _AGE_KNOTS)


def ict_components(name: str) -> tuple[str, ...]:
    """The ICT shapes that make an ARKit / extra preset name."""
    from sphear_core.geometry.data import EXPRESSION_SAMPLED

    if name in EXPRESSION_SAMPLED:
        return (name,)
    if name in ("browInnerUp", "cheekPuff"):
        return (f"{name}_L", f"{name}_R")
    for suffix, s in (("Left", "_L"), ("Right", "_R")):
        if name.endswith(suffix):
            return (name[: -len(suffix)] + s,)
    return (name,)


@dataclass(frozen=True)
class ExpressionControl:
    """An expression as G takes it: ``code`` (E,) beta_e and the articulation ``pose`` (J, 3) it implies (jaw, eyes)."""

    code: np.ndarray
    pose: np.ndarray

    def apply(self, params, index: int | None = None):
        """A copy of HeadParams with this expression; its pose is composed onto the params' pose."""
        from sphear_core.geometry.model import HeadParams
        from sphear_core.geometry.rotations import axis_angle_to_matrix, matrix_to_axis_angle

        shape = np.asarray(params.shape)
        B = len(shape)
        expr = np.broadcast_to(self.code, (B, len(self.code))).astype(np.float32).copy()
        base = np.zeros((B,) + self.pose.shape, np.float32) if params.pose is None else np.asarray(params.pose, np.float32)
        pose = matrix_to_axis_angle(axis_angle_to_matrix(self.pose[None]) @ axis_angle_to_matrix(base)).astype(np.float32)
        return HeadParams(shape, expr, pose, params.translation)


def expression_presets(model) -> tuple[str, ...]:
    """Names of the presets in a model file."""
    return tuple(model.header.get("presets", {}).get("names", ()))


def mix_expressions(model, weights: dict) -> ExpressionControl:
    """Mix presets: ``{"jawOpen": 0.5, "eyeBlinkLeft": 1.0}`` -> ExpressionControl (see the module docstring)."""
    names = expression_presets(model)
    if not names:
        raise InputError(f"{model.path}: model file has no expression presets")
    a = model.arrays
    coef = np.zeros(a["presets/coefficients"].shape[1], np.float64)
    pose = np.zeros(a["presets/pose"].shape[1:], np.float64)
    for n, w in weights.items():
        if n not in names:
            hint = " (ICT has no tongue shape)" if n == "tongueOut" else ""
            raise InputError(f"unknown expression preset {n!r}{hint}; presets are {names}")
        if not np.isfinite(w):
            raise InputError(f"weight of {n!r} is not finite")
        i = names.index(n)
        coef += float(w) * a["presets/coefficients"][i]
        pose += float(w) * a["presets/pose"][i]
    if not np.any(coef):
        return ExpressionControl(np.zeros(model.expression_dim, np.float32), pose.astype(np.float32))
    coef = coef - model.expr_mean.astype(np.float64) @ model.expr_basis.T.astype(np.float64)
    x = (coef / model.expr_pca_std)[None].astype(np.float32)
    from sphear_core.geometry.model import encode_code

    cond = np.zeros((1, model.shape_dim), np.float32)
    code = encode_code(np.concatenate([x, cond], -1) if model.conditioned else x, model.expr_enc,
                       model.expr_enc_skip)[0]
    return ExpressionControl(code.astype(np.float32), pose.astype(np.float32))


def expression_preset(model, name: str, weight: float = 1.0) -> ExpressionControl:
    return mix_expressions(model, {name: weight})


# --------------------------------------------------------------------------------------------
# attributes


def fit_attribute_directions(beta: np.ndarray, attributes: np.ndarray, names, ridge: float = 1e-3):
    """Regressions between shape codes (N, S) and attribute labels (N, A) (rows with all labels known).

    Returns (arrays, meta) for the model file; empty directions when fewer than 20 labelled rows.
    """
    names = list(names)
    S = beta.shape[1]
    need = [n for n in _FEATURES if n in names]
    ok = np.ones(len(beta), bool)
    for n in need:
        ok &= np.isfinite(attributes[:, names.index(n)])
    if "mh_fraction" in names:
        ok &= attributes[:, names.index("mh_fraction")] == 1.0
    if len(need) < len(_FEATURES) or ok.sum() < 20:
        log.warning("attribute directions: %d labelled identities, need >= 20 with %s", int(ok.sum()), _FEATURES)
        return {}, {"features": [], "n_labelled": int(ok.sum())}
    F = np.stack([attributes[ok, names.index(n)] for n in _FEATURES], 1).astype(np.float64)
    F[:, 0] = age_to_feature(F[:, 0])
    Bt = beta[ok].astype(np.float64)
    Fm, Bm = F.mean(0), Bt.mean(0)
    Fc, Bc = F - Fm, Bt - Bm
    # forward: beta ~ Bm + (f - Fm) @ Dt   (D: (S, F))
    Dt = np.linalg.solve(Fc.T @ Fc + ridge * len(F) * np.eye(F.shape[1]), Fc.T @ Bc)
    # reverse: f ~ Fm + (beta - Bm) @ Gt  (G: (F, S))
    Gt = np.linalg.solve(Bc.T @ Bc + ridge * len(F) * np.eye(S), Bc.T @ Fc)
    pred = Fm + (Bc @ Gt)
    r2 = 1.0 - ((pred - F) ** 2).sum(0) / np.maximum((Fc ** 2).sum(0), 1e-12)
    arrays = {"attributes/directions": Dt.astype(np.float32), "attributes/predictor": Gt.T.astype(np.float32),
              "attributes/feature_mean": Fm.astype(np.float32), "attributes/code_mean": Bm.astype(np.float32)}
    meta = {"features": list(_FEATURES), "n_labelled": int(ok.sum()), "r2_train": [float(x) for x in r2],
            "age_feature": "MakeHuman anchor position: 1, 11, 25, 90 years -> 0, 1/3, 2/3, 1"}
    return arrays, meta


def _features(model) -> list[str]:
    f = model.header.get("attributes", {}).get("features", [])
    if not f:
        raise InputError(f"{model.path}: model file has no attribute directions (no labelled training identities)")
    return list(f)


def attribute_direction(model, name: str) -> np.ndarray:
    """(S,) change of beta_s per unit of an attribute (age: per MakeHuman anchor span, i.e. 1 -> 11 years is 1/3).

    ``caucasian`` is the direction that raises it at the expense of the other two equally.
    """
    feats = _features(model)
    D = np.asarray(model.arrays["attributes/directions"], np.float64)
    if name == "caucasian":
        return (-0.5 * (D[feats.index("african")] + D[feats.index("asian")])).astype(np.float32)
    if name not in feats:
        raise InputError(f"unknown attribute {name!r}; attributes are {ATTRIBUTES}")
    return D[feats.index(name)].astype(np.float32)


def predict_attributes(model, shape) -> dict[str, np.ndarray]:
    """Attributes predicted from shape codes (B, S): {name: (B,)} with age in years (1-90), the other
    macros in [0, 1] and the three ethnic proportions summing to 1 (clipped: the regression is linear)."""
    feats = _features(model)
    s = np.atleast_2d(np.asarray(shape, np.float64))
    G = np.asarray(model.arrays["attributes/predictor"], np.float64)
    f = np.asarray(model.arrays["attributes/feature_mean"], np.float64) + (
        s - np.asarray(model.arrays["attributes/code_mean"], np.float64)) @ G.T
    out = {n: f[:, i] for i, n in enumerate(feats)}
    out["age"] = feature_to_age(np.clip(out["age"], 0.0, 1.0))
    for k in ("gender", "muscle", "weight"):
        out[k] = np.clip(out[k], 0.0, 1.0)
    # proportions: clipped to [0, 1] and renormalised, so extreme codes still give a valid mix
    mix = np.clip(np.stack([out["african"], out["asian"], 1.0 - out["african"] - out["asian"]]), 0.0, 1.0)
    mix = mix / np.maximum(mix.sum(0, keepdims=True), 1e-9)
    out["african"], out["asian"], out["caucasian"] = mix[0], mix[1], mix[2]
    return out


def _targets_to_features(feats, targets: dict) -> dict[int, float]:
    t = dict(targets)
    out = {}
    if any(k in t for k in ("african", "asian", "caucasian")):
        mix = np.array([float(t.pop(k, np.nan)) for k in ("african", "asian", "caucasian")])
        if np.isnan(mix).all():
            raise InputError("ethnic mix given without values")
        known = ~np.isnan(mix)
        if not known.all():  # the rest share what is left equally
            mix[~known] = max(0.0, 1.0 - mix[known].sum()) / (~known).sum()
        if (mix < 0).any() or mix.sum() <= 0:
            raise InputError(f"ethnic proportions must be non-negative, got {mix}")
        mix = mix / mix.sum()
        out[feats.index("african")] = float(mix[0])
        out[feats.index("asian")] = float(mix[1])
    for k, v in t.items():
        if k not in feats:
            raise InputError(f"unknown attribute {k!r}; attributes are {ATTRIBUTES}")
        v = float(v)
        if k == "age":
            if not 1.0 <= v <= 90.0:
                raise InputError(f"age must be in [1, 90] years, got {v}")
            v = float(age_to_feature(v))
        elif not 0.0 <= v <= 1.0:
            raise InputError(f"{k} must be in [0, 1], got {v}")
        out[feats.index(k)] = v
    return out


def set_attributes(model, shape, targets: dict) -> np.ndarray:
    """Move shape codes (B, S) minimally so the predicted attributes hit ``targets`` ({"age": 60, ...})."""
    feats = _features(model)
    idx = _targets_to_features(feats, targets)
    s = np.atleast_2d(np.asarray(shape, np.float64))
    if not idx:
        return s.astype(np.float32)
    rows = sorted(idx)
    G = np.asarray(model.arrays["attributes/predictor"], np.float64)[rows]
    h = np.asarray(model.arrays["attributes/feature_mean"], np.float64)[rows] - G @ np.asarray(
        model.arrays["attributes/code_mean"], np.float64)
    f = np.array([idx[r] for r in rows])
    resid = f[None] - (s @ G.T + h)
    return (s + resid @ np.linalg.solve(G @ G.T, G)).astype(np.float32)


# --------------------------------------------------------------------------------------------
# sampling

SPEC_VERSION = 1


def sample_head(rng: np.random.Generator, spec: dict | None = None, *, model=None):
    """Draw HeadParams from the prior of G, with optional attribute constraints (deterministic under ``rng``).

    spec (a plain, versioned dict; every key optional)::

        {"version": 1, "n": 16, "shape_scale": 1.0,
         "attributes": {"age": 30 | [20, 40], "gender": 1.0, "weight": [0.3, 0.7], "african": 0.5, ...},
         "expression": "neutral" | "random" | {"jawOpen": 0.5, ...}, "expression_scale": 1.0,
         "pose": "rest" | "random"}

    A ``[lo, hi]`` attribute target is drawn uniformly per head. ``"random"`` expressions draw
    beta_e from the prior (scaled by ``expression_scale``); ``"random"`` pose turns neck, head and
    eyes a little. Each head ``i`` uses its own child generator ``rng.spawn(n)[i]``.
    """
    from sphear_core.geometry.model import HeadModel, HeadParams

    spec = dict(spec or {})
    version = spec.pop("version", SPEC_VERSION)
    if version != SPEC_VERSION:
        raise InputError(f"sample spec version {version!r} is not supported (this SPHEAR reads {SPEC_VERSION})")
    known = {"n", "shape_scale", "attributes", "expression", "expression_scale", "pose"}
    unknown = set(spec) - known
    if unknown:
        raise InputError(f"unknown sample spec keys {sorted(unknown)}; known: {sorted(known)}")
    if not isinstance(rng, np.random.Generator):
        raise InputError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    model = model if model is not None else HeadModel()
    n = int(spec.get("n", 1))
    if n < 1:
        raise InputError(f"n must be >= 1, got {n}")
    scale = float(spec.get("shape_scale", 1.0))
    escale = float(spec.get("expression_scale", 1.0))
    expr = spec.get("expression", "neutral")
    pose_kind = spec.get("pose", "rest")
    if pose_kind not in ("rest", "random"):
        raise InputError(f"pose must be 'rest' or 'random', got {pose_kind!r}")
    attrs = spec.get("attributes") or {}
    S, E, J = model.shape_dim, model.expression_dim, model.n_joints
    shape = np.zeros((n, S))
    expression = np.zeros((n, E))
    pose = np.zeros((n, J, 3))
    children = rng.spawn(n)
    fixed = None
    if isinstance(expr, dict):
        fixed = mix_expressions(model, expr)
    elif expr not in ("neutral", "random"):
        raise InputError(f"expression must be 'neutral', 'random' or a {{preset: weight}} dict, got {expr!r}")
    jn = list(model.joint_names)
    for i, g in enumerate(children):
        shape[i] = g.standard_normal(S) * scale
        if attrs:
            t = {}
            for k, v in attrs.items():
                if isinstance(v, (list, tuple)):
                    if len(v) != 2 or v[0] > v[1]:
                        raise InputError(f"attribute range for {k!r} must be [lo, hi], got {v}")
                    t[k] = float(g.uniform(v[0], v[1]))
                else:
                    t[k] = v
            shape[i] = set_attributes(model, shape[i][None], t)[0]
        if expr == "random":
            expression[i] = g.standard_normal(E) * escale
        elif fixed is not None:
            expression[i] = fixed.code
            pose[i] = fixed.pose
        if pose_kind == "random":
            for name, sd in (("neck", 0.08), ("head", 0.1), ("eye_left", 0.0), ("jaw", 0.0)):
                if sd:
                    pose[i, jn.index(name)] += g.normal(0.0, sd, 3) * [1.0, 1.0, 0.4]
            gaze = g.normal(0.0, 0.15, 2)
            for eye in ("eye_left", "eye_right"):
                pose[i, jn.index(eye)] += [gaze[0], gaze[1], 0.0]
    return HeadParams(shape.astype(np.float32), expression.astype(np.float32), pose.astype(np.float32),
                      np.zeros((n, 3), np.float32))


def render_heads(model, vertices: np.ndarray, *, size: int = 256, n_cols: int = 8, yaw_deg: float = 20.0) -> np.ndarray:
    """A uint8 contact sheet of heads (B, V, 3), parts coloured, three-quarter view."""
    from sphear_core.render import contact_sheet, look_at, shade
    from sphear_core.template.sheet import part_vertex_colors

    t = model.template
    keep = ~np.isin(t.face_part, [t.part_id("cornea_left"), t.part_id("cornea_right")])
    F = t.faces[keep]
    col = part_vertex_colors(t)
    a = np.radians(yaw_deg)
    ims = []
    for V in np.asarray(vertices):
        c = np.array([0.0, float(V[: t.n_skin_vertices, 1].mean()) + 0.01, 0.0])
        cam = look_at(c + 0.78 * np.array([np.sin(a), 0.05, np.cos(a)]), c, fov_deg=28, width=size, height=size)
        ims.append(shade(V, F, cam, vertex_colors=col, supersample=2))
    sheet = contact_sheet(ims, n_cols=min(n_cols, len(ims)))
    return (np.clip(sheet, 0, 1) * 255).astype(np.uint8)


# --------------------------------------------------------------------------------------------
# building presets (training time)


def preset_targets(template, names=PRESET_NAMES, shared=None, neutral_offsets: np.ndarray | None = None):
    """Disarticulated offsets (P, Vd, 3) and poses (P, J, 3) of each preset at weight 1 on a neutral identity.

    neutral_offsets: (Vd, 3) the identity's deformable offsets from the template (default: the template).
    """
    from sphear_core.geometry.data import EXPRESSION_SAMPLED, ExpressionTransfer, IdentityBuilder, SourceMap
    from sphear_core.template.sources import load_ict

    ict = load_ict(shared)
    builder = IdentityBuilder(template)
    off0 = np.zeros((len(builder.deformable), 3)) if neutral_offsets is None else np.asarray(neutral_offsets, np.float64)
    ident = builder.build(off0[None, : template.n_skin_vertices])
    from sphear_core.geometry.data import local_jacobians

    rest = template.vertices[: template.n_skin_vertices].astype(np.float64)
    jac = local_jacobians(rest, rest[None] + ident["offsets"][:, : template.n_skin_vertices],
                          template.faces[template.skin_faces])[0]
    xfer = ExpressionTransfer(template, ict, SourceMap.from_template_ict(template), builder=builder)
    W = np.zeros((len(names), len(EXPRESSION_SAMPLED)))
    for i, n in enumerate(names):
        for c in ict_components(n):
            W[i, EXPRESSION_SAMPLED.index(c)] = 1.0
    neutral = builder.rest_deformable + ident["offsets"][0]
    off, pose = xfer.transfer(neutral, ident["joints"][0], W, jac)
    return off, pose


def build_presets(model_path, template, *, expr_vae=None, expr_codes=None, expr_weights=None, expr_pose=None,
                  weight_names=None, shared=None):
    """Preset arrays for the model file (coefficients (P, Pe) in the expression basis, poses (P, J, 3)).

    The identity is the mean head (beta_s = 0) of the model at ``model_path``. Raises InputError when
    ICT-FaceKit (../shared/data) is not available.
    """
    from sphear_core.geometry.model import HeadModel

    try:
        hm = HeadModel(model_path, template=template)
        mean_off = hm.decode_shape(np.zeros((1, hm.shape_dim), np.float32))[0]
        off, pose = preset_targets(template, shared=shared, neutral_offsets=mean_off)
    except (OSError, InputError) as exc:
        raise InputError(f"cannot build presets: {exc}") from None
    basis = hm.expr_basis.astype(np.float64)
    coef = off.reshape(len(off), -1) @ basis.T  # without the mean, so that mixes add linearly
    # how well the encoder + decoder reproduce each preset on the mean head (mm)
    cond = np.zeros((len(off), hm.shape_dim), np.float32)
    codes = hm.encode_expression(off.astype(np.float32), cond)
    rec = hm.decode_expression(codes, cond)
    err = np.linalg.norm(rec - off, axis=2)
    meta = {"names": list(PRESET_NAMES), "arkit": [n for n in ARKIT_NAMES if n != "tongueOut"],
            "missing": ["tongueOut"], "identity": "mean head (beta_s = 0)",
            "mean_error_mm": float(err.mean() * 1e3), "max_error_mm": float(err.max() * 1e3),
            "per_preset_mean_error_mm": {n: float(e * 1e3) for n, e in zip(PRESET_NAMES, err.mean(1), strict=True)}}
    return {"presets/coefficients": coef.astype(np.float32), "presets/pose": pose.astype(np.float32),
            "presets/codes": codes.astype(np.float32)}, meta

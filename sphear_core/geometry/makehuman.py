"""MakeHuman hm08 identities: macro (ethnic, gender, age, muscle, weight) and detail target blending.

This works on MakeHuman's own topology (the head region of hm08, see
:func:`sphear_core.template.sources.load_makehuman`); :mod:`sphear_core.geometry.data` carries the
results onto the template through a correspondence map.

The macro blend follows MakeHuman's ``MacroModifier`` semantics:

- ``macrodetails/{ethnic}-{gender}-{age}`` has weight ``p_ethnic * w_gender * w_age``;
- ``macrodetails/universal-{gender}-{age}-{muscle}-{weight}`` has weight
  ``w_gender * w_age * w_muscle * w_weight`` (the average-muscle/average-weight corner is the
  base and has no target).

Gender is 0 (female) .. 1 (male): ``w_female = 1 - g``, ``w_male = g``. Age is in years and is
interpolated piecewise linearly between MakeHuman's anchors baby/child/young/old at
1/11/25/90 years. Muscle and weight are 0..1 sliders with 0.5 = average: below 0.5 they blend
min and average, above 0.5 average and max. Height and proportion macros are not used: in the
head region they mostly translate and scale the head as a whole, which is not identity shape.

Detail targets come in modifiers: an ``-decr``/``-incr`` (``-in``/``-out``, ``-down``/``-up``,
``-backward``/``-forward``, ``-concave``/``-convex``, ``-compress``/``-uncompress``, ``-l``/``-r``)
pair is one signed slider in [-1, 1]; a lone target (``head-oval``, ``ear-shape-round``, ...) is a
slider in [0, 1]. Whole-head translations and MakeHuman's own expression units are excluded.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field

import numpy as np

from sphear_core.errors import InputError
from sphear_core.template.landmark_fit import similarity

__all__ = [
    "AGE_ANCHORS",
    "MacroParams",
    "age_weights",
    "macro_target_weights",
    "DetailModifier",
    "detail_modifiers",
    "MakeHumanBlender",
    "MakeHumanIdentity",
    "sample_macro",
    "makehuman_landmarks",
    "crude_template_map",
    "makehuman_alignment",
    "head_alignment_vertices",
    "rigid_align",
]

#: MakeHuman's age anchors in years: baby, child, young, old.
AGE_ANCHORS = (("baby", 1.0), ("child", 11.0), ("young", 25.0), ("old", 90.0))
ETHNICS = ("african", "asian", "caucasian")
log = logging.getLogger(__name__)
_PAIRS = (("decr", "incr"), ("in", "out"), ("down", "up"), ("backward", "forward"),
          ("concave", "convex"), ("compress", "uncompress"), ("r", "l"))
_EXCLUDED_PREFIXES = ("macrodetails/", "expression/", "head/head-trans-")
EXPRESSION_PREFIX = "expression/units/"


@dataclass(frozen=True)
class MacroParams:
    """MakeHuman macro sliders of one identity.

    gender: 0 female .. 1 male. age: years in [1, 90]. muscle, weight: 0..1, 0.5 = average.
    african, asian, caucasian: ethnic proportions, non-negative, summing to 1.
    """

    gender: float = 0.5
    age: float = 25.0
    muscle: float = 0.5
    weight: float = 0.5
    african: float = 1.0 / 3.0
    asian: float = 1.0 / 3.0
    caucasian: float = 1.0 / 3.0

    def __post_init__(self) -> None:
        for name in ("gender", "muscle", "weight", "african", "asian", "caucasian"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0.0 or v > 1.0:
                raise InputError(f"MacroParams.{name} must be in [0, 1], got {v!r}")
        if not np.isfinite(self.age) or not AGE_ANCHORS[0][1] <= self.age <= AGE_ANCHORS[-1][1]:
            raise InputError(f"MacroParams.age must be in [1, 90] years, got {self.age!r}")
        s = self.african + self.asian + self.caucasian
        if abs(s - 1.0) > 1e-4:
            raise InputError(f"ethnic proportions must sum to 1, got {self.african} + {self.asian} + "
                             f"{self.caucasian} = {s}")

    def as_dict(self) -> dict:
        return asdict(self)


def age_weights(age_years: float) -> dict[str, float]:
    """Weights of the baby/child/young/old anchors for an age in years (piecewise linear, sum 1)."""
    a = float(age_years)
    if not np.isfinite(a) or a < AGE_ANCHORS[0][1] or a > AGE_ANCHORS[-1][1]:
        raise InputError(f"age must be in [1, 90] years, got {age_years!r}")
    out = {name: 0.0 for name, _ in AGE_ANCHORS}
    for (n0, y0), (n1, y1) in zip(AGE_ANCHORS[:-1], AGE_ANCHORS[1:], strict=True):
        if y0 <= a <= y1:
            t = (a - y0) / (y1 - y0)
            out[n0], out[n1] = 1.0 - t, t
            break
    return out


def _three_way(v: float, low: str, mid: str, high: str) -> dict[str, float]:
    if v < 0.5:
        return {low: 1.0 - 2.0 * v, mid: 2.0 * v, high: 0.0}
    return {low: 0.0, mid: 2.0 - 2.0 * v, high: 2.0 * v - 1.0}


def macro_target_weights(p: MacroParams) -> dict[str, float]:
    """Weight of every ``macrodetails/`` ethnic and universal target for ``p`` (zero weights omitted)."""
    gw = {"female": 1.0 - p.gender, "male": p.gender}
    aw = age_weights(p.age)
    mw = _three_way(p.muscle, "minmuscle", "averagemuscle", "maxmuscle")
    ww = _three_way(p.weight, "minweight", "averageweight", "maxweight")
    eth = {"african": p.african, "asian": p.asian, "caucasian": p.caucasian}
    out: dict[str, float] = {}
    for e, pe in eth.items():
        for g, wg in gw.items():
            for a, wa in aw.items():
                w = pe * wg * wa
                if w > 0:
                    out[f"macrodetails/{e}-{g}-{a}"] = w
    for g, wg in gw.items():
        for a, wa in aw.items():
            for m, wm in mw.items():
                for wt, wwt in ww.items():
                    if m == "averagemuscle" and wt == "averageweight":
                        continue  # the base shape
                    w = wg * wa * wm * wwt
                    if w > 0:
                        out[f"macrodetails/universal-{g}-{a}-{m}-{wt}"] = w
    return out


@dataclass(frozen=True)
class DetailModifier:
    """A detail slider: ``minus`` target for negative values (None for a one-sided slider), ``plus`` for positive."""

    name: str
    minus: str | None
    plus: str


def detail_modifiers(target_names) -> list[DetailModifier]:
    """Group the non-macro targets into sliders (see the module docstring)."""
    names = [n for n in target_names if not n.startswith(_EXCLUDED_PREFIXES)]
    have = set(names)
    used: set[str] = set()
    mods: list[DetailModifier] = []
    for n in names:
        if n in used:
            continue
        stem, _, suf = n.rpartition("-")
        paired = False
        for neg, pos in _PAIRS:
            if suf in (neg, pos):
                other = f"{stem}-{pos if suf == neg else neg}"
                if other in have and other not in used:
                    minus, plus = (n, other) if suf == neg else (other, n)
                    mods.append(DetailModifier(stem, minus, plus))
                    used.update((n, other))
                    paired = True
                break
        if not paired and n not in used:
            mods.append(DetailModifier(n, None, n))
            used.add(n)
    return mods


@dataclass(frozen=True)
class MakeHumanIdentity:
    """One sampled MakeHuman identity: its macro sliders and detail slider values."""

    macro: MacroParams
    details: dict = field(default_factory=dict)  # modifier name -> value


def sample_macro(rng: np.random.Generator, *, child_fraction: float = 0.12) -> MacroParams:
    """Draw macro sliders: ethnic mix from a Dirichlet(0.6) (mostly near one group, some mixes),
    uniform gender, ages mostly adult (``child_fraction`` of the draws in 1..18 years),
    muscle and weight from Beta(2, 2)."""
    eth = rng.dirichlet([0.6, 0.6, 0.6])
    eth = eth / eth.sum()
    if rng.random() < child_fraction:
        age = float(rng.uniform(1.0, 18.0))
    else:
        age = float(np.clip(rng.triangular(18.0, 30.0, 90.0), 18.0, 90.0))
    return MacroParams(gender=float(rng.random()), age=age, muscle=float(rng.beta(2, 2)),
                       weight=float(rng.beta(2, 2)), african=float(eth[0]), asian=float(eth[1]),
                       caucasian=float(1.0 - eth[0] - eth[1]) if eth[2] > 0 else 0.0)


class MakeHumanBlender:
    """Blends MakeHuman targets into vertices on MakeHuman's topology (NumPy + scipy.sparse).

    Built once from a :class:`~sphear_core.template.sources.MakeHumanHead`; ``vertices`` is then a
    sparse matrix-vector product.
    """

    def __init__(self, mh) -> None:
        from scipy.sparse import csr_matrix

        self.mh = mh
        self.n_vertices = len(mh.vertices)
        self.target_names = tuple(mh.target_names)
        self._index = {n: i for i, n in enumerate(self.target_names)}
        counts = np.diff(mh.target_offsets)
        rows = np.repeat(np.arange(len(counts)), counts)
        cols = (mh.target_vertex[:, None] * 3 + np.arange(3)).reshape(-1)
        self._targets = csr_matrix((mh.target_delta.reshape(-1), (np.repeat(rows, 3), cols)),
                                   shape=(len(counts), 3 * self.n_vertices))
        self.modifiers = detail_modifiers(self.target_names)
        self.base = np.asarray(mh.vertices, np.float64)

    def target_weight_vector(self, weights: dict) -> np.ndarray:
        """(T,) weights from a {target name: weight} dict; unknown names raise InputError."""
        w = np.zeros(len(self.target_names))
        for n, v in weights.items():
            i = self._index.get(n)
            if i is None:
                raise InputError(f"MakeHuman has no target {n!r}")
            w[i] += float(v)
        return w

    def identity_weights(self, ident: MakeHumanIdentity) -> dict[str, float]:
        """Target weights of an identity: macro weights plus its detail sliders."""
        w = dict(macro_target_weights(ident.macro))
        mods = {m.name: m for m in self.modifiers}
        for name, v in ident.details.items():
            m = mods.get(name)
            if m is None:
                raise InputError(f"unknown MakeHuman detail modifier {name!r}")
            if v >= 0:
                w[m.plus] = w.get(m.plus, 0.0) + float(v)
            elif m.minus is not None:
                w[m.minus] = w.get(m.minus, 0.0) - float(v)
            else:
                raise InputError(f"modifier {name!r} is one-sided; value must be >= 0, got {v}")
        return w

    def vertices(self, weights) -> np.ndarray:
        """Blend targets: ``weights`` (T,) or (B, T) array, or a {name: weight} dict -> (V, 3) or (B, V, 3) metres."""
        if isinstance(weights, dict):
            weights = self.target_weight_vector(weights)
        w = np.asarray(weights, np.float64)
        single = w.ndim == 1
        w2 = np.atleast_2d(w)
        if w2.shape[1] != len(self.target_names):
            raise InputError(f"weights must have {len(self.target_names)} entries, got {w2.shape[1]}")
        delta = (self._targets.T @ w2.T).T.reshape(len(w2), self.n_vertices, 3)
        out = self.base[None] + delta
        return out[0] if single else out

    def identity_vertices(self, ident: MakeHumanIdentity) -> np.ndarray:
        return self.vertices(self.identity_weights(ident))

    @property
    def expression_units(self) -> tuple[str, ...]:
        """MakeHuman's facial expression units (``mouth-open``, ``eyebrows-left-up``, ...): those it
        has for every ethnic group (``expression/units/<group>/<unit>``)."""
        per = [{n[len(EXPRESSION_PREFIX) + len(e) + 1:] for n in self.target_names
                if n.startswith(f"{EXPRESSION_PREFIX}{e}/")} for e in ETHNICS]
        return tuple(sorted(set.intersection(*per)))

    def expression_weights(self, macro: MacroParams, units: dict) -> dict[str, float]:
        """Target weights of expression ``units`` {unit: weight} on an identity with ``macro``: each
        unit's per-group targets blended by the identity's ethnic proportions, as MakeHuman does."""
        known = set(self.expression_units)
        w: dict[str, float] = {}
        for unit, v in units.items():
            if unit not in known:
                raise InputError(f"MakeHuman has no expression unit {unit!r}")
            for e in ETHNICS:
                p = float(getattr(macro, e))
                if p > 0:
                    n = f"{EXPRESSION_PREFIX}{e}/{unit}"
                    w[n] = w.get(n, 0.0) + p * float(v)
        return w

    def default_vertices(self) -> np.ndarray:
        """The default MakeHuman character (all macros at their defaults, no details), (V, 3)."""
        return self.identity_vertices(MakeHumanIdentity(MacroParams()))

    def sample_identity(self, rng: np.random.Generator, *, n_details: tuple[int, int] = (3, 12),
                        detail_scale: float = 0.6, asym_scale: float = 0.3,
                        child_fraction: float = 0.12) -> MakeHumanIdentity:
        """Macro sliders from :func:`sample_macro` plus a sparse random set of detail sliders.

        Each chosen two-sided slider gets a value uniform in ``[-detail_scale, detail_scale]``
        (asymmetry sliders ``asym_scale``), a one-sided one ``[0, detail_scale]``.
        """
        macro = sample_macro(rng, child_fraction=child_fraction)
        k = int(rng.integers(n_details[0], n_details[1] + 1))
        pick = rng.choice(len(self.modifiers), size=min(k, len(self.modifiers)), replace=False)
        details = {}
        for i in np.sort(pick):
            m = self.modifiers[int(i)]
            s = asym_scale if m.name.startswith("asym/") else detail_scale
            details[m.name] = float(rng.uniform(-s, s)) if m.minus is not None else float(rng.uniform(0, s))
        return MakeHumanIdentity(macro, details)


def makehuman_landmarks(mh) -> dict[str, np.ndarray]:
    """Anchor points on the MakeHuman head (metres, MakeHuman frame) for a rough alignment.

    eye_left / eye_right: centroids of the eye helpers; teeth_upper / teeth_lower: of the teeth
    helpers; nose_tip: the body vertex of largest z near the symmetry plane.
    """
    groups = {n: i for i, n in enumerate(mh.group_names)}

    def centroid(g):
        v = np.unique(mh.triangles[mh.triangle_group == groups[g]])
        return mh.vertices[v].mean(0)

    body = np.unique(mh.triangles[mh.triangle_group == groups["body"]])
    bv = mh.vertices[body]
    eyes_y = 0.5 * (centroid("helper-l-eye")[1] + centroid("helper-r-eye")[1])
    near = (np.abs(bv[:, 0]) < 0.01) & (bv[:, 1] < eyes_y) & (bv[:, 1] > eyes_y - 0.08)
    nose = bv[near][np.argmax(bv[near][:, 2])]
    return {
        "eye_left": centroid("helper-l-eye"), "eye_right": centroid("helper-r-eye"),
        "teeth_upper": centroid("helper-upper-teeth"), "teeth_lower": centroid("helper-lower-teeth"),
        "nose_tip": nose,
    }


def head_alignment_vertices(mh) -> np.ndarray:
    """Skin vertices of the cranium and face (above the mouth), used to take out MakeHuman's whole-body
    motion: the macro targets also change body height and posture, which moves the head as a whole."""
    groups = {n: i for i, n in enumerate(mh.group_names)}
    body = np.unique(mh.triangles[mh.triangle_group == groups["body"]])
    lm = makehuman_landmarks(mh)
    return body[mh.vertices[body, 1] > lm["teeth_upper"][1]]


def rigid_align(vertices: np.ndarray, reference: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Move ``vertices`` (V, 3) rigidly (rotation + translation, no scale) so ``vertices[idx]`` best fit ``reference[idx]``."""
    a = np.asarray(vertices, np.float64)
    b = np.asarray(reference, np.float64)
    ma, mb = a[idx].mean(0), b[idx].mean(0)
    U, _, Vt = np.linalg.svd((b[idx] - mb).T @ (a[idx] - ma))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    R = U @ D @ Vt
    return (a - ma) @ R.T + mb


def makehuman_alignment(template, mh) -> np.ndarray:
    """(4, 4) similarity MakeHuman -> template frame from MakeHuman's eye, teeth and nose anchors
    to the template's eye joints, teeth joints and nose tip."""
    from sphear_core.registration.baselines import Similarity

    return Similarity(*_anchor_similarity(template, mh)).matrix()


def _anchor_similarity(template, mh):
    lm = makehuman_landmarks(mh)
    jn = list(template.joint_names)
    skin = template.vertices[: template.n_skin_vertices].astype(np.float64)
    nose_t = skin[np.argmax(np.where(np.abs(skin[:, 0]) < 0.01, skin[:, 2], -np.inf))]
    src = np.stack([lm["eye_left"], lm["eye_right"], lm["teeth_upper"], lm["teeth_lower"], lm["nose_tip"]])
    dst = np.stack([template.joint_positions[jn.index("eye_left")], template.joint_positions[jn.index("eye_right")],
                    template.joint_positions[jn.index("teeth_upper")],
                    template.joint_positions[jn.index("teeth_lower")], nose_t])
    return similarity(src, dst)  # dst ~ s R src + t


def crude_template_map(template, mh, *, iterations: int = 12, stiffness=(30.0, 1.0)):
    """The older landmark + NR-ICP template -> MakeHuman map (``sphear data geometry --mh-map nricp``;
    the default data use the spherical registration's map, :mod:`sphear_core.registration.source_maps`).

    1. A similarity from MakeHuman's eye/teeth/nose anchors to the template's eye joints, teeth
       joints and nose tip brings MakeHuman into the template frame.
    2. A few non-rigid ICP iterations pull the template's outer skin (face, lips, ears, scalp,
       neck) onto MakeHuman's skin: closest points (normal-compatible, distance-gated) balanced
       against a uniform-Laplacian smoothness term whose weight decays from ``stiffness[0]`` to
       ``stiffness[1]``.
    3. The deformed outer skin is projected onto MakeHuman's skin, giving (triangle, bary).

    The mouth and eye sockets and the neck cap stay unmapped (-1): MakeHuman's head has no
    matching sockets, and :class:`sphear_core.geometry.data.MapTransfer` fills them smoothly.
    Returns a :class:`~sphear_core.geometry.data.SourceMap` whose ``alignment`` is the similarity
    MakeHuman -> template.
    """
    from sphear_core.geometry.data import SourceMap
    from sphear_core.ops.proximity import ExactSurfaceProjector as SurfaceProjector
    from sphear_core.ops.topology import vertex_normals
    from sphear_core.registration.baselines import Similarity
    from sphear_core.template.parts import OUTER_SKIN_PARTS

    s, R, t = _anchor_similarity(template, mh)
    align = Similarity(s, R, t).matrix()
    skin = template.vertices[: template.n_skin_vertices].astype(np.float64)

    groups = {n: i for i, n in enumerate(mh.group_names)}
    body_tris = np.nonzero(mh.triangle_group == groups["body"])[0]
    mv = (s * (R @ np.asarray(mh.vertices, np.float64).T)).T + t
    proj = SurfaceProjector(mv, mh.triangles[body_tris])

    outer = template.part_vertices(*OUTER_SKIN_PARTS)
    outer = outer[outer < template.n_skin_vertices]
    faces = template.faces[template.skin_faces]
    from sphear_core.registration.nricp import nricp_deform

    x = nricp_deform(template, proj, skin.copy(), outer, iterations=iterations, stiffness=stiffness)
    nrm = vertex_normals(x, faces)
    _, f, bary, dist = proj.project(x[outer], nrm[outer], min_cos=0.0)
    log.info("crude MakeHuman map: similarity scale %.3f; deformed outer skin to MakeHuman skin: mean %.2f mm, "
             "95%% %.2f mm, max %.2f mm; %d of %d skin vertices mapped", s, dist.mean() * 1e3,
             np.percentile(dist, 95) * 1e3, dist.max() * 1e3, len(outer), template.n_skin_vertices)
    tri = np.full(template.n_vertices, -1, np.int64)
    bar = np.zeros((template.n_vertices, 3))
    tri[outer] = body_tris[f]
    bar[outer] = bary
    return SourceMap(triangle=tri, bary=bar, source_name="makehuman_hm08", alignment=align)

"""Synthetic registration targets with known ground-truth correspondence.

A target is an ICT-FaceKit head (a random identity, optionally with an expression) as a scanner
sees it — the outer skin with the neck, eye and mouth openings closed, no sockets — re-tessellated
isotropically to an unrelated topology. The template was built on ICT's surface, so every template skin vertex has an exact
(ICT triangle, barycentric) address; evaluating that address on the deformed ICT mesh gives the
ground-truth position of the vertex on the target. Variants add scanner-like noise or cut holes
(under the chin, at the ears). :func:`make_mh_target` makes MakeHuman targets, whose ground truth
is a template -> hm08 map instead (not exact).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sphear_core.ops.topology import compact, vertex_normals


@dataclass(frozen=True)
class Target:
    name: str
    vertices: np.ndarray  # (Vs, 3) scan, metres
    faces: np.ndarray  # (Fs, 3)
    gt_vertices: np.ndarray  # (V_template, 3) where each template vertex belongs; NaN where unknown
    gt_valid: np.ndarray  # (V_template,) bool
    info: dict = field(default_factory=dict)
    # further ground truths {name: (gt_vertices, gt_valid)} where the correspondence is not exact
    # (MakeHuman: the older NR-ICP map beside the committed one), to compare methods under each
    other_gt: dict = field(default_factory=dict)


def ict_head(ict, identity: np.ndarray | None = None, expression: dict | None = None) -> np.ndarray:
    """ICT vertices (V_ict, 3) for identity weights (100,) and expression weights {name: w}."""
    V = ict.vertices.copy()
    if identity is not None:
        V += np.tensordot(np.asarray(identity, np.float32), ict.identity_delta, axes=1)
    names = list(ict.expression_names)
    for n, w in (expression or {}).items():
        V += w * ict.expression_delta[names.index(n)]
    return V


def _sparse_mix(rng: np.random.Generator, names: list, k: int, cap_half: str) -> dict:
    """k of ``names`` with weights drawn in [0.3, 1], ``cap_half`` capped at 0.5."""
    pick = rng.choice(len(names), size=k, replace=False)
    out = {}
    for i in pick:
        w = float(rng.uniform(0.3, 1.0))
        out[names[i]] = min(w, 0.5) if names[i] == cap_half else w
    return out


def random_expression(rng: np.random.Generator, ict, k: int = 3) -> dict:
    """A sparse random ARKit mix: k shapes with weights in [0.3, 1] (jawOpen capped at 0.5)."""
    return _sparse_mix(rng, [n for n in ict.expression_names if not n.startswith("Pupil")], k, "jawOpen")


def random_mh_expression(rng: np.random.Generator, units, k: int = 3) -> dict:
    """A sparse random mix of MakeHuman expression ``units``: k with weights in [0.3, 1] (mouth-open
    capped at 0.5, like ICT's jawOpen; the neck's platysma left out: it moves the neck, not the face)."""
    return _sparse_mix(rng, [u for u in units if u != "neck-platysma"], k, "mouth-open")


def retessellate(V: np.ndarray, F: np.ndarray, edge: float, open_V: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Isotropic remesh of (V, F) at ``edge`` metres; remeshes ``open_V`` (same faces) and maps back if given."""
    import gpytoolbox as gp

    from sphear_core.ops.proximity import ExactSurfaceProjector as SurfaceProjector

    P = V if open_V is None else open_V
    U, G = gp.remesh_botsch(np.asarray(P, np.float64), np.asarray(F, np.int32), 8, float(edge), True)
    U = np.asarray(U)
    G = np.asarray(G, np.int64)
    if open_V is not None:
        _, f, b, _ = SurfaceProjector(P, F).project(U, vertex_normals(U, G), min_cos=0.3)
        U = np.einsum("vk,vkd->vd", b, np.asarray(V, np.float64)[F[f]])
    return U, G


def cut_holes(V: np.ndarray, F: np.ndarray, centres: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Remove faces whose centroid lies within ``radius`` of any of ``centres`` (K, 3)."""
    c = V[F].mean(1)
    d = np.linalg.norm(c[:, None] - np.asarray(centres)[None], axis=2).min(1)
    used, keep = compact(F[d > radius], len(V))
    return V[used], keep


HOLE_RADIUS = 0.018  # the holes variant's holes (m)
CHIN_HOLE_OFFSET = np.array([0.0, -0.012, -0.03])  # from the chin's lowest point to the hole under it
HOLES_INFO = "under the chin, both ears (18 mm radius)"


def make_target(ict, template, rng: np.random.Generator, *, name: str, expression: bool = False,
                variant: str = "clean", edge: float = 2.0e-3, noise_m: float = 0.2e-3) -> Target:
    """One benchmark target (see module docstring). ``variant`` is clean, noise or holes."""
    w = rng.standard_normal(ict.identity_delta.shape[0]).astype(np.float32)
    expr = random_expression(rng, ict) if expression else {}
    V_ict = ict_head(ict, w, expr)
    # scan-like: the outer skin only (a scanner sees closed eyes and lips, not the sockets),
    # with the neck, eye and mouth openings closed
    from sphear_core.registration.source_maps import ict_scan

    U, G = retessellate(*ict_scan(ict, V_ict), edge)
    info = {"identity_weights": w.tolist(), "expression": expr, "variant": variant, "edge_m": edge}
    if variant == "noise":
        U = U + rng.normal(0.0, noise_m, U.shape)
        info["noise_m"] = noise_m
    elif variant == "holes":
        lm = V_ict[ict.landmarks68_vertex]
        ears = [np.array([s * 0.075, 0.03, 0.0]) for s in (-1, 1)]
        U, G = cut_holes(U, G, np.stack([lm[8] + CHIN_HOLE_OFFSET, *ears]), HOLE_RADIUS)
        info["holes"] = HOLES_INFO
    elif variant != "clean":
        raise ValueError(f"unknown variant {variant!r}")
    tri = template.arrays["ict_source_triangle"]
    bary = template.arrays["ict_source_bary"].astype(np.float64)
    valid = tri >= 0
    gt = np.full((template.n_vertices, 3), np.nan)
    gt[valid] = np.einsum("vk,vkd->vd", bary[valid], V_ict[ict.triangles[tri[valid]]])
    return Target(name, U.astype(np.float64), G, gt, valid, info)


def mh_head(blender, rng: np.random.Generator, expression: bool = False):
    """(V (V_hm08, 3), identity, expression {unit: w}): the hm08 mesh of a random MakeHuman head, the first
    draws :func:`make_mh_target` takes from ``rng`` (the identity, then with ``expression`` the
    expression), so the same generator state gives a target's head in hm08's own topology."""
    ident = blender.sample_identity(rng)
    weights = blender.identity_weights(ident)
    expr = random_mh_expression(rng, blender.expression_units) if expression else {}
    for n, v in blender.expression_weights(ident.macro, expr).items():
        weights[n] = weights.get(n, 0.0) + v
    return blender.vertices(weights), ident, expr


def make_mh_target(mh, template, source_map, rng: np.random.Generator, *, name: str, variant: str = "clean",
                   edge: float = 2.0e-3, noise_m: float = 0.2e-3, blender=None, other_maps=None,
                   expression: bool = False) -> Target:
    """One MakeHuman benchmark target: a random macro/detail mix of hm08 (the G dataset's sampler),
    with ``expression`` a sparse random mix of MakeHuman's expression units on it
    (:func:`random_mh_expression`, drawn after the identity),
    its head cut at the template's neck plane with the openings closed (``source_maps.mh_scan``),
    re-tessellated at ``edge`` like the ICT targets; ``variant`` clean, noise or holes (cut like
    the ICT targets': under the chin, placed from the ground truth of the template's chin
    landmark, and at both ears, centred on the ground truth of the template's ears).

    MakeHuman has no exact template correspondence: the ground truth is ``source_map`` (a template ->
    hm08 :class:`~sphear_core.geometry.data.SourceMap`) evaluated on the mixed mesh, which keeps hm08's
    topology. Template vertices the map leaves unmapped have no ground truth. Any error of the map
    itself is counted as registration error, so compare methods under more than one map:
    ``other_maps`` {name: SourceMap} give further ground truths (``Target.other_gt``).
    """
    from dataclasses import replace

    from sphear_core.geometry.makehuman import MakeHumanBlender
    from sphear_core.registration.source_maps import map_points, mh_scan

    if variant not in ("clean", "noise", "holes"):
        raise ValueError(f"MakeHuman targets come clean, with noise or with holes, not {variant!r}")
    blender = blender or MakeHumanBlender(mh)
    V_mh, ident, expr = mh_head(blender, rng, expression)
    Vc, Fc = mh_scan(replace(mh, vertices=V_mh.astype(np.float32)), template)
    U, G = retessellate(Vc, Fc, edge)
    info = {"source": "makehuman_hm08", "macro": vars(ident.macro), "details": ident.details, "expression": expr,
            "variant": variant,
            "edge_m": edge, "ground_truth": source_map.source_name}
    if variant == "noise":
        U = U + rng.normal(0.0, noise_m, U.shape)
        info["noise_m"] = noise_m
    gt = map_points(source_map.triangle, source_map.bary, V_mh, mh.triangles)
    if variant == "holes":
        chin = template.landmark_points(gt, "478")[152]  # FaceMesh's lowest chin point
        vp = template.vertex_part[: len(gt)]
        ears = [np.nanmean(gt[(vp == template.part_id(p)) & source_map.mapped], axis=0)
                for p in ("ear_left", "ear_right")]
        centres = np.stack([chin + CHIN_HOLE_OFFSET, *ears])
        if not np.isfinite(centres).all():
            raise ValueError(f"{name}: the map leaves the chin landmark or an ear unmapped; cannot place the holes")
        U, G = cut_holes(U, G, centres, HOLE_RADIUS)
        info["holes"] = HOLES_INFO
    other = {k: (map_points(m.triangle, m.bary, V_mh, mh.triangles), m.mapped.copy())
             for k, m in (other_maps or {}).items()}
    return Target(name, U.astype(np.float64), G, gt, source_map.mapped.copy(), info, other)

"""Does a scan's colour help the automatic landmarks? FaceMesh on untextured vs painted renders.

The benchmark's ICT targets have no colour, so this paints one: skin, red lips (the template's
lips part), dark brow bands (within 2.5 mm of the segments between each brow's FaceMesh points)
and dark lash lines round the closed eyes. The template is painted, and each target gets the same
paint through its ground-truth correspondence, as a real scan's texture follows its anatomy (and
with identical colouring on both sides, this is a best case for colour). Four settings, each
snapped scan landmark scored against the ground truth of the template landmark it is matched to:

- ``plain``: both sides untextured (what register() does; the template side is FaceMesh's view of
  the untextured template, :mod:`sphear_core.landmarks.template_facemesh`);
- ``scan_painted``: the painted scan against that untextured template side (``register(colors=)``
  with the committed template landmarks);
- ``both_painted``: the painted scan against FaceMesh's view of the painted template;
- ``scan_painted_defined``: the painted scan against the template's defined 478 points.

    python benchmarks/landmark_colors.py --n 5 --variants clean --out DIR

Prints a table (mean error in mm, overall and per landmark group), writes ``landmark_colors.json``
and ``painted_views.png`` (four of a target's 16 painted renders) into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import registration as bench  # noqa: E402

from sphear_core.landmarks.multiview import SKIN_RGB  # noqa: E402

LIPS_RGB = (0.62, 0.30, 0.30)
BROW_RGB = (0.25, 0.18, 0.14)
LASH_RGB = (0.12, 0.09, 0.08)
MOUTH_RGB = (0.30, 0.10, 0.10)
BROW_HALF_WIDTH_M = 2.5e-3
SETTINGS = ("plain", "scan_painted", "both_painted", "scan_painted_defined")
GROUPS = ("face_oval", "left_eyebrow", "right_eyebrow", "left_eye", "right_eye", "nose", "lips")


def _segment_distance(X, P):
    """(N,) distance of points X to the nearest segment between any two of the points P."""
    d = np.full(len(X), np.inf)
    for i in range(len(P)):
        for j in range(i + 1, len(P)):
            a, ab = P[i], P[j] - P[i]
            s = np.clip(((X - a) @ ab) / (ab @ ab), 0.0, 1.0)
            d = np.minimum(d, np.linalg.norm(X - (a + s[:, None] * ab), axis=1))
    return d


def template_paint(template) -> np.ndarray:
    """(V_template, 3) colour of every template vertex: skin, lips, brow bands."""
    from sphear_core.registration.prior import outer_skin

    V = template.vertices.astype(np.float64)
    ids, _ = outer_skin(template)
    c = np.tile(np.asarray(SKIN_RGB, np.float64), (template.n_vertices, 1))
    c[template.part_vertices("lips")] = LIPS_RGB
    P = template.landmark_points(V, "478")
    for g in ("left_eyebrow", "right_eyebrow"):
        c[ids[_segment_distance(V[ids], P[template.landmark_groups[g]]) < BROW_HALF_WIDTH_M]] = BROW_RGB
    return c


def painted_surface(template, paint, vertices):
    """The registration's template surface (``prior.template_surface``: outer skin, openings closed
    by fans) on template vertex positions ``vertices``, with a colour per vertex: the paint, the eye
    closures a darkened skin ringed by a lash line, the mouth's closure dark red. Returns (V, F, colours)."""
    from sphear_core.registration.prior import template_surface

    V, F, _, ids = template_surface(template, vertices)
    col = np.vstack([paint[ids], np.tile(np.asarray(SKIN_RGB), (len(V) - len(ids), 1))])
    lips = np.isin(ids, template.part_vertices("lips"))
    lm = template.landmark_points(np.asarray(vertices, np.float64), "478")
    eyes = [lm[template.landmark_groups[g]].mean(0) for g in ("left_eye", "right_eye")]
    for k in range(len(ids), len(V)):
        ring = np.unique(F[(F == k).any(1)])
        ring = ring[ring != k]
        if lips[ring].mean() > 0.5:
            col[k] = MOUTH_RGB
        elif min(np.linalg.norm(V[k] - e) for e in eyes) < 0.015:
            col[k] = 0.8 * np.asarray(SKIN_RGB)
            col[ring] = LASH_RGB
    return V, F, col


def target_paint(template, paint, tgt) -> np.ndarray:
    """(V_target, 3) colours of a target: the painted template surface placed on the target by its
    ground truth (template vertices without one stay at rest, far from the target), closest point."""
    from sphear_core.ops.proximity import ExactSurfaceProjector

    placed = np.where(np.isfinite(tgt.gt_vertices), tgt.gt_vertices, template.vertices.astype(np.float64))
    V, F, col = painted_surface(template, paint, placed)
    _, f, bary, _ = ExactSurfaceProjector(V, F).project(tgt.vertices)
    return np.einsum("vk,vkd->vd", bary, col[F[f]])


def _detect(V, F, colors=None) -> np.ndarray:
    from sphear_core.landmarks.multiview import default_views, detect_landmarks_multiview

    mv = detect_landmarks_multiview(V, F, default_views(V), vertex_colors=colors)
    return np.where(mv.valid[:, None], mv.points3d.astype(np.float64), np.nan)


def template_side(template, paint=None):
    """FaceMesh's view of the (painted) template, snapped onto it, reliable points only."""
    from sphear_core.landmarks.template_facemesh import compute_template_facemesh_landmarks

    col = None if paint is None else painted_surface(template, paint, template.vertices)[2]
    return compute_template_facemesh_landmarks(template, vertex_colors=col).reliable(template)


def errors(template, tgt, P, lm) -> np.ndarray:
    """(468,) mm error of scan landmarks P against the ground truth of template landmarks lm (NaN: unused)."""
    gt = bench.gt_landmarks(template, tgt, lm.face, lm.bary)
    e = np.linalg.norm(P - gt, axis=1)[:468] * 1e3
    e[~lm.valid[:468]] = np.nan
    return e


def main(argv=None) -> int:
    from sphear_core.landmarks.template_facemesh import SurfaceLandmarks
    from sphear_core.ops.proximity import snap_to_surface

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=5, help="targets per variant and kind (neutral, expression)")
    ap.add_argument("--start", type=int, default=0)
    ap.add_argument("--variants", nargs="+", default=["clean"], choices=("clean", "noise", "holes"))
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    template, ict = bench.load_template(), bench.load_ict()
    paint = template_paint(template)
    t0 = time.time()
    plain_side = template_side(template)
    painted_side = template_side(template, paint)
    face, bary = template.landmarks478
    defined = SurfaceLandmarks(np.asarray(face), np.asarray(bary, np.float64), np.ones(478, bool))
    print(f"template sides: {time.time() - t0:.0f} s", flush=True)
    rows, per = [], {s: [] for s in SETTINGS}
    for variant in args.variants:
        for expression in (False, True):
            for idx in range(args.start, args.start + args.n):
                name = f"{variant}_{'expr' if expression else 'neutral'}_{idx:02d}"
                rng = np.random.default_rng(bench._seed(idx, variant, expression))
                tgt = bench.make_target(ict, template, rng, name=name, expression=expression, variant=variant)
                col = target_paint(template, paint, tgt)
                snap = {}
                for painted in (False, True):
                    P = _detect(tgt.vertices, tgt.faces, col if painted else None)
                    snap[painted] = snap_to_surface(P, tgt.vertices, tgt.faces)[0]
                e = {"plain": errors(template, tgt, snap[False], plain_side),
                     "scan_painted": errors(template, tgt, snap[True], plain_side),
                     "both_painted": errors(template, tgt, snap[True], painted_side),
                     "scan_painted_defined": errors(template, tgt, snap[True], defined)}
                row = {"name": name}
                for s in SETTINGS:
                    per[s].append(e[s])
                    row[s] = float(np.nanmean(e[s]))
                rows.append(row)
                print(f"  {name}: " + "  ".join(f"{s} {row[s]:.2f}" for s in SETTINGS) + " mm", flush=True)
                if len(rows) == 1:
                    _write_views(out / "painted_views.png", tgt, col)
    groups = {g: [i for i in template.landmark_groups[g] if i < 468] for g in GROUPS}
    summary = {}
    for s in SETTINGS:
        E = np.stack(per[s])
        summary[s] = {"mean_mm": float(np.nanmean(E)), "per_target_mean_mm": [r[s] for r in rows],
                      **{f"{g}_mm": float(np.nanmean(E[:, ids])) for g, ids in groups.items()}}
    header = f"{'setting':22s} {'mean':>6s} " + " ".join(f"{g:>13s}" for g in GROUPS)
    lines = [f"automatic landmark error against ground truth, mm ({len(rows)} targets)", header]
    for s in SETTINGS:
        lines.append(f"{s:22s} {summary[s]['mean_mm']:6.2f} " + " ".join(f"{summary[s][g + '_mm']:13.2f}" for g in GROUPS))
    print("\n".join(lines))
    (out / "landmark_colors.txt").write_text("\n".join(lines) + "\n")
    (out / "landmark_colors.json").write_text(json.dumps({"summary": summary, "targets": rows,
                                                          "seconds": time.time() - t0}, indent=1))
    return 0


def _write_views(path, tgt, col):
    from sphear_core.io.png import write_png
    from sphear_core.landmarks.multiview import default_views, render_views

    ims = render_views(tgt.vertices, tgt.faces, default_views(tgt.vertices)[:4], vertex_colors=col)
    write_png(path, np.concatenate(ims, 1))


if __name__ == "__main__":
    raise SystemExit(main())

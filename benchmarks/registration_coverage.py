"""The ICP refinement's coverage term, on and off, from a registration benchmark's saved SR results.

For each target of a ``benchmarks/registration.py`` cache (``DIR/targets/<name>_sr.npy``), the SR
result is refined by ``refine_nricp`` with and without the coverage term (everything else as the
benchmark's ``sr_refine``), projected, and scored: face correspondence error, scan->template
against the registered skin (the benchmark's ``s2t_skin_mean``), and the scan vertices of the
face region (within 2 mm of its ground truth, as the benchmark's scan->template) left more than
1 mm from the registered skin. Prints a table, writes JSON, and a PNG of the whole scan of
``--picture`` coloured by its distance to the registered skin, without (top) and with (bottom) the
term (the shoulders stay red: the template does not model them).

    python benchmarks/registration_coverage.py --cache DIR --targets mh_clean_neutral_00 mh_noise_neutral_00
    python benchmarks/registration_coverage.py --cache DIR --targets ... --points 0 4096 16384 65536

``--points`` compares the term's scan point counts (register()'s default COVER_POINTS; 0 leaves
the term out) and times the ICP of each; with several targets the medians follow the table.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

import registration as bench  # noqa: E402  (benchmarks/registration.py: targets and metrics)

from sphear_core.ops.proximity import ExactSurfaceProjector  # noqa: E402
from sphear_core.registration.pipeline import COVER_POINTS, project_registration  # noqa: E402

VMAX_MM = 2.0  # colour scale of the picture: blue 0 -> red >= 2 mm; grey below 0.25 mm


def _parse(name: str) -> tuple[str, bool, int]:
    variant, state, idx = name.rsplit("_", 2)
    if variant not in bench.VARIANTS or state not in ("neutral", "expr") or not idx.isdigit():
        raise SystemExit(f"{name}: not a benchmark target name (<variant>_<neutral|expr>_<index>)")
    return variant, state == "expr", int(idx)


def _label(points: int) -> str:
    return "without" if points == 0 else "with" if points == COVER_POINTS else f"with_{points}"


def refine_both(template, ict, cache: Path, name: str, points=(0, COVER_POINTS)) -> dict:
    """{n: (registered vertices, metrics, per-scan-vertex distance mm, refine seconds)} for each
    coverage-term point count n in ``points`` (0: the term left out), and the target."""
    variant, expression, idx = _parse(name)
    path = cache / "targets" / f"{name}_sr.npy"
    if not path.is_file():
        raise SystemExit(f"{path}: no saved SR result (run benchmarks/registration.py with --out {cache} first)")
    tgt = bench._target(template, ict, idx, variant, expression, name)
    R0 = np.load(path).astype(np.float64)
    skin_F = template.faces[template.skin_faces]
    out = {"target": tgt, "face": bench.near_face_region(template, tgt, tgt.vertices)}
    for n in points:  # as the benchmark's sr_refine, with the term on n scan points (0: without it)
        t0 = time.perf_counter()
        R_ref = bench.refine_sr(template, R0, tgt, cover=n > 0, cover_points=n or None)
        seconds = time.perf_counter() - t0
        R, _ = project_registration(template, R_ref, tgt.vertices, tgt.faces)
        m = bench.evaluate(template, R, tgt, None, None)
        d = ExactSurfaceProjector(R, skin_F).project(tgt.vertices)[3] * 1e3
        out[n] = (R, m, d, seconds)
    return out


def picture(tgt, dists: dict, face: np.ndarray, path: Path, labels=("without", "with")) -> None:
    from PIL import Image, ImageDraw

    from sphear_core.render.camera import look_at
    from sphear_core.render.shade import shade

    c = tgt.vertices.mean(0)
    rows = []
    for cover in (False, True):
        d = dists[cover]
        x = np.clip(d / VMAX_MM, 0, 1)
        col = np.stack([x, 0.8 - 0.6 * np.abs(2 * x - 1), 1 - x], 1) * 0.9 + 0.05
        col[d < 0.25] = 0.8
        tiles = []
        for eye in ([0.25, -0.35, 0.45], [-0.25, -0.35, 0.45]):  # from below, both sides: the jaw line
            cam = look_at(c + np.array(eye), c + np.array([0.0, -0.05, 0.03]), fov_deg=30, width=400, height=400)
            tiles.append((np.clip(np.asarray(shade(tgt.vertices, tgt.faces, cam, vertex_colors=col)), 0, 1)
                          * 255).astype(np.uint8))
        im = Image.fromarray(np.concatenate(tiles, 1))
        n = int((d[face] > 1).sum())
        ImageDraw.Draw(im).text((8, 8), f"{tgt.name}, {labels[int(cover)]} the coverage term: "
                                f"{n} face-region scan vertices > 1 mm off", fill=(0, 0, 0))
        ImageDraw.Draw(im).text((8, 22), f"grey < 0.25 mm, blue 0 -> red >= {VMAX_MM:g} mm", fill=(0, 0, 0))
        rows.append(np.asarray(im))
    Image.fromarray(np.concatenate(rows, 0)).save(path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cache", required=True, help="a registration benchmark's --out folder")
    ap.add_argument("--targets", nargs="+", required=True)
    ap.add_argument("--points", nargs="+", type=int, default=[0, COVER_POINTS],
                    help="coverage-term scan point counts to compare (0: without the term)")
    ap.add_argument("--picture", default=None, help="target to draw (default: the first); fewest vs most points")
    ap.add_argument("--out", default=None, help="JSON and PNG folder (default: --cache)")
    args = ap.parse_args(argv)
    cache = Path(args.cache)
    out = Path(args.out or cache)
    out.mkdir(parents=True, exist_ok=True)
    template = bench.load_template()
    ict = bench.load_ict() if any(not t.startswith("mh_") for t in args.targets) else None
    rows = {}
    points = sorted(set(args.points))
    print(f"{'target':22s} {'points':>7s} {'corr face':>10s} {'s2t skin':>9s} {'> 1 mm':>7s} {'of':>7s} {'ICP s':>6s}")
    for name in args.targets:
        res = refine_both(template, ict, cache, name, points)
        rows[name] = {}
        for n in points:
            _, m, d, seconds = res[n]
            face = res["face"]
            r = {"cover_points": n, "corr_face_mean_mm": m["corr_face_mean"], "s2t_skin_mean_mm": m["s2t_skin_mean"],
                 "face_scan_vertices_over_1mm": int((d[face] > 1).sum()), "face_scan_vertices": int(face.sum()),
                 "refine_seconds": seconds}
            rows[name][_label(n)] = r
            print(f"{name:22s} {n:7d} {r['corr_face_mean_mm']:10.3f} {r['s2t_skin_mean_mm']:9.3f} "
                  f"{r['face_scan_vertices_over_1mm']:7d} {r['face_scan_vertices']:7d} {seconds:6.1f}", flush=True)
        if name == (args.picture or args.targets[0]):
            picture(res["target"], {False: res[points[0]][2], True: res[points[-1]][2]}, res["face"],
                    out / f"coverage_{name}.png",
                    tuple("without" if n == 0 else f"with {n} points for" for n in (points[0], points[-1])))
    if len(args.targets) > 1:
        print("medians over the targets:")
        for n in points:
            rs = [rows[t][_label(n)] for t in args.targets]
            print(f"{'':22s} {n:7d} " + " ".join(f"{np.median([r[k] for r in rs]):{w}.3f}" for k, w in (
                ("corr_face_mean_mm", 10), ("s2t_skin_mean_mm", 9))) +
                  f" {np.median([r['face_scan_vertices_over_1mm'] for r in rs]):7.0f} {'':7s} "
                  f"{np.median([r['refine_seconds'] for r in rs]):6.1f}")
    (out / "registration_coverage.json").write_text(json.dumps(rows, indent=1))
    print(f"wrote {out / 'registration_coverage.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Automatic landmarks as detected and after the learned correction (sphear_core.landmarks.correction).

Each registration benchmark target (none of them a training head of the committed model: those are
the benchmark's seeds from index 50 on) is rendered and detected once; the committed model corrects
the landmarks (``LandmarkCorrection.apply``: into the template's frame, predicted, back, snapped onto
the scan). Both are scored against the ground truth of the template's FaceMesh points (as
``landmark_colors.py`` and ``registration.py`` do). The MakeHuman targets are another source than
the model's ICT-FaceKit training heads.

    python benchmarks/landmark_correction.py --variants clean noise holes mh_clean mh_noise mh_holes --out DIR

Prints a table (mean error in mm per target, per landmark group, per variant), writes
``landmark_correction.json`` and ``landmark_correction.png`` (per target, as detected against
corrected) into ``--out``; resumes from the JSON.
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
from landmark_colors import errors  # noqa: E402
from landmark_tilt import bar_plot  # noqa: E402


def main(argv=None) -> int:
    from sphear_core.landmarks.correction import load_correction
    from sphear_core.landmarks.template_facemesh import template_facemesh_landmarks
    from sphear_core.registration.pipeline import scan_landmarks_auto

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=5, help="targets per variant and kind")
    ap.add_argument("--variants", nargs="+", default=["clean", "noise", "holes", "mh_clean", "mh_noise", "mh_holes"],
                    choices=bench.VARIANTS)
    ap.add_argument("--kinds", default="both", choices=("both", "neutral", "expr"),
                    help="the ICT variants' kinds (the MakeHuman ones: neutral, as in the registration table)")
    ap.add_argument("--model", default=None, help="a correction model file (default: the committed one)")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    res_path = out / "landmark_correction.json"
    res = json.loads(res_path.read_text())["targets"] if res_path.exists() else {}
    template, ict = bench.load_template(), bench.load_ict()
    lm = template_facemesh_landmarks(template).reliable(template)
    model = load_correction(template, args.model)
    if model is None:
        raise SystemExit("no landmark correction model for this template")
    kinds = {"both": (False, True), "neutral": (False,), "expr": (True,)}[args.kinds]
    names = []
    t0 = time.time()
    for variant in args.variants:
        for i in range(args.n):
            for expression in (kinds if not variant.startswith("mh_") else (False,)):
                name = f"{variant}_{'expr' if expression else 'neutral'}_{i:02d}"
                names.append(name)
                if name in res:
                    continue
                tgt = bench._target(template, ict, i, variant, expression, name)
                t1 = time.time()
                P, _ = scan_landmarks_auto(tgt.vertices, tgt.faces, seed=bench._seed(i, variant, expression),
                                           correction=None)
                t2 = time.time()
                Pc, rep = model.apply(P, tgt.vertices, tgt.faces)
                e0, e1 = errors(template, tgt, P, lm), errors(template, tgt, Pc, lm)
                res[name] = {"detected_mm": float(np.nanmean(e0)), "corrected_mm": float(np.nanmean(e1)),
                             "detected_per_point_mm": np.nan_to_num(e0, nan=-1).round(3).tolist(),
                             "corrected_per_point_mm": np.nan_to_num(e1, nan=-1).round(3).tolist(),
                             "correction": rep, "detect_s": round(t2 - t1, 1), "correct_s": round(time.time() - t2, 2)}
                print(f"  {name}: {res[name]['detected_mm']:.2f} -> {res[name]['corrected_mm']:.2f} mm", flush=True)
                res_path.write_text(json.dumps({"targets": res}, indent=1))
    rows = [(k, res[k]) for k in names]
    lines = [f"automatic landmark error against ground truth, mm ({len(rows)} targets; model: {model.info['n_train']} "
             f"ICT-FaceKit heads, ridge {model.info['ridge']:g})",
             f"{'target':22s} {'detected':>9s} {'corrected':>10s}  points moved (kept as detected), mean shift mm"]
    for k, v in rows:
        c = v["correction"]
        lines.append(f"{k:22s} {v['detected_mm']:9.2f} {v['corrected_mm']:10.2f}  {c.get('points', 0)} "
                     f"({c.get('kept_as_detected', 0)}), {c.get('shift_mm_mean', 0):.2f}")
    summary = {}
    for group, sel in (("ICT-FaceKit", lambda k: not k.startswith("mh_")), ("MakeHuman", lambda k: k.startswith("mh_")),
                       ("all", lambda k: True)):
        sub = [v for k, v in rows if sel(k)]
        if sub:
            d, c = np.mean([v["detected_mm"] for v in sub]), np.mean([v["corrected_mm"] for v in sub])
            lower = sum(v["corrected_mm"] < v["detected_mm"] for v in sub)
            summary[group] = {"detected_mm": float(d), "corrected_mm": float(c), "lower_on": lower, "n": len(sub)}
            lines.append(f"{'mean, ' + group:22s} {d:9.2f} {c:10.2f}  corrected lower on {lower} of {len(sub)}")
    for group in ("ICT-FaceKit", "MakeHuman"):
        sub = [v for k, v in rows if k.startswith("mh_") == (group == "MakeHuman")]
        if not sub:
            continue
        by = {}
        for g, ids in template.landmark_groups.items():
            ids = [i for i in ids if i < 468]
            if not ids:
                continue
            val = []
            for m in ("detected", "corrected"):
                E = np.array([v[f"{m}_per_point_mm"] for v in sub])[:, ids]
                val.append(float(np.mean(E[E >= 0])) if (E >= 0).any() else float("nan"))
            by[g] = val
        summary[group]["by_group_mm"] = by
        lines.append(f"{group} by landmark group, detected -> corrected (mm): "
                     + ", ".join(f"{g} {a:.2f} -> {b:.2f}" for g, (a, b) in by.items()))
    print("\n".join(lines))
    (out / "landmark_correction.txt").write_text("\n".join(lines) + "\n")
    res_path.write_text(json.dumps({"targets": res, "summary": summary, "model": model.info,
                                    "this_run_seconds": round(time.time() - t0, 1)}, indent=1))
    _plot(out / "landmark_correction.png", rows)
    return 0


def _plot(path, rows):
    bar_plot(path, [k for k, _ in rows], [([v["detected_mm"] for _, v in rows], "tab:red", "as detected"),
                                          ([v["corrected_mm"] for _, v in rows], "tab:blue", "corrected")],
             inch_per_group=0.25, title="automatic landmarks against the ground truth of the template's FaceMesh points")

if __name__ == "__main__":
    raise SystemExit(main())

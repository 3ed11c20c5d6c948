"""Automatic landmarks of tilted scans: rendered as given, and rendered again upright.

The 16 landmark views expect a head in SPHEAR's axes (+Y up, face toward +Z). A real scan is
often tilted between the axes (a scanner's frame, a head held pitched). Each benchmark target is
turned by a few fixed tilts, and its landmarks are found three ways:

- ``upright``: the target as it is (the benchmark's setting);
- ``given``: the tilted target rendered as it comes (``scan_landmarks_auto(orientation="given")``);
- ``auto``: ``scan_landmarks_auto``'s default, which reads the face's tilt from the similarity
  onto the template's FaceMesh points and renders a face tilted more than ``UPRIGHT_MIN_DEG``
  again upright.

Each snapped landmark is scored against the ground truth of the template landmark it is matched
to (as ``landmark_colors.py`` does), after turning it back into the upright target's axes. The
landmarks are as detected (``correction=None``): the learned correction
(``sphear_core.landmarks.correction``, applied by ``register`` since stop 23) comes after the
orientation handling this measures, and the committed results predate it.

    python benchmarks/landmark_tilt.py --targets clean_neutral_00 mh_clean_expr_03 noise_expr_02 --out DIR

Prints a table (mean error in mm per target and tilt), writes ``landmark_tilt.json`` and
``landmark_tilt.png`` (error per tilt, as given against auto) into ``--out``; resumes from the JSON.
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


def _rot(axis: str, deg: float) -> np.ndarray:
    """The rotation by ``deg`` degrees about one axis ("x", "y" or "z")."""
    from sphear_core.geometry.rotations import euler_to_matrix

    return euler_to_matrix(np.radians(deg) * (np.arange(3) == "xyz".index(axis)))


# x_scan = R @ x_upright; pitch is about X, yaw about Y, roll about Z
TILTS = {
    "pitch 20": _rot("x", 20),
    "roll 25, yaw 15": _rot("z", 25) @ _rot("y", 15),
    "pitch -35, roll 20": _rot("x", -35) @ _rot("z", 20),
    "roll 50": _rot("z", 50),
    "pitch 45, yaw 30": _rot("x", 45) @ _rot("y", 30),
}


def main(argv=None) -> int:
    from sphear_core.landmarks.template_facemesh import reliable_points, template_facemesh_landmarks
    from sphear_core.registration.pipeline import scan_landmarks_auto

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--targets", nargs="+", default=["clean_neutral_00", "mh_clean_expr_03", "noise_expr_02"],
                    help="benchmark target names, <variant>_<neutral|expr>_<index> (registration.py's)")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    res_path = out / "landmark_tilt.json"
    res = json.loads(res_path.read_text())["targets"] if res_path.exists() else {}
    template, ict = bench.load_template(), bench.load_ict()
    lm = template_facemesh_landmarks(template).reliable(template)
    T = reliable_points(template)
    t0 = time.time()
    for name in args.targets:
        variant, kind, idx = name.rsplit("_", 2)
        tgt = None
        for tilt, R in TILTS.items():
            key = f"{name} | {tilt}"
            if key in res:
                continue
            if tgt is None:
                tgt = bench._target(template, ict, int(idx), variant, kind == "expr", name)
                P0, _ = scan_landmarks_auto(tgt.vertices, tgt.faces, template_points=T, correction=None)
                e0 = float(np.nanmean(errors(template, tgt, P0, lm)))
            Vs = np.asarray(tgt.vertices, np.float64) @ R.T
            t1 = time.time()
            Pg, _ = scan_landmarks_auto(Vs, tgt.faces, template_points=T, orientation="given", correction=None)
            t2 = time.time()
            Pa, info = scan_landmarks_auto(Vs, tgt.faces, template_points=T, correction=None)
            row = {"upright_mm": e0, "given_mm": float(np.nanmean(errors(template, tgt, Pg @ R, lm))),
                   "auto_mm": float(np.nanmean(errors(template, tgt, Pa @ R, lm))),
                   "given_points": int(np.isfinite(Pg).all(1)[:468].sum()),
                   "auto_points": int(np.isfinite(Pa).all(1)[:468].sum()),
                   "face_tilt_deg": info.get("face_tilt_deg"), "orientation": info["orientation"],
                   "given_s": round(t2 - t1, 1), "auto_s": round(time.time() - t2, 1)}
            res[key] = row
            print(f"  {key}: tilt {row['face_tilt_deg']} deg, upright {e0:.2f}, given {row['given_mm']:.2f}, "
                  f"auto {row['auto_mm']:.2f} mm ({row['auto_s']:.0f} s)", flush=True)
            res_path.write_text(json.dumps({"targets": res}, indent=1))
    order = {f"{t} | {tilt}": (i, j) for i, t in enumerate(args.targets) for j, tilt in enumerate(TILTS)}
    rows = sorted(((k, v) for k, v in res.items() if k in order), key=lambda kv: order[kv[0]])
    lines = [f"automatic landmark error against ground truth on tilted targets, mm ({len(rows)} cases)",
             f"{'target | tilt':40s} {'tilt':>5s} {'upright':>8s} {'given':>7s} {'auto':>7s}  auto rendered upright"]
    for k, v in rows:
        lines.append(f"{k:40s} {v['face_tilt_deg']:5.1f} {v['upright_mm']:8.2f} {v['given_mm']:7.2f} {v['auto_mm']:7.2f}  "
                     f"{'yes' if 'views rendered upright (' in v['orientation'] else 'no'}")
    def means(cases):
        return {m: float(np.mean([v[f"{m}_mm"] for v in cases])) for m in ("upright", "given", "auto")}

    for j, tilt in enumerate(TILTS):  # the mean over the targets, per tilt
        sub = [v for k, v in rows if order[k][1] == j]
        if sub:
            t = means(sub)
            lines.append(f"{'mean, ' + tilt + f' ({len(sub)})':40s} {'':5s} {t['upright']:8.2f} {t['given']:7.2f} "
                         f"{t['auto']:7.2f}")
    mean = means([v for _, v in rows])
    lines.append(f"{'mean':40s} {'':5s} {mean['upright']:8.2f} {mean['given']:7.2f} {mean['auto']:7.2f}  "
                 f"auto lower than given on {sum(v['auto_mm'] < v['given_mm'] - 1e-9 for _, v in rows)} of {len(rows)}")
    print("\n".join(lines))
    (out / "landmark_tilt.txt").write_text("\n".join(lines) + "\n")
    res_path.write_text(json.dumps({"targets": res, "summary": mean, "this_run_seconds": round(time.time() - t0, 1),
                                    "cases_seconds": round(sum(v["given_s"] + v["auto_s"] for _, v in rows), 1)}, indent=1))
    _plot(out / "landmark_tilt.png", rows)
    return 0


def _plot(path, rows):
    """Error per case: the upright target, the tilted one as given, and auto (bars side by side)."""
    names = {"upright": "target upright", "given": "tilted, as given", "auto": "tilted, auto"}
    series = [([v[f"{m}_mm"] for _, v in rows], c, names[m]) for m, c in (("upright", "0.6"), ("given", "tab:red"),
                                                                          ("auto", "tab:blue"))]
    bar_plot(path, [k.replace(" | ", "\n") for k, _ in rows], series, inch_per_group=0.32)


def bar_plot(path, labels, series, *, inch_per_group: float, title: str | None = None,
             ylabel: str = "mean landmark error (mm)"):
    """Grouped bars, one group per label, one bar per (values, colour, legend) in ``series``; a PNG at ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(max(9.0, inch_per_group * len(labels)), 4.5), dpi=110)
    x = np.arange(len(labels))
    w = 0.8 / len(series)
    for k, (values, colour, label) in enumerate(series):
        ax.bar(x + (k - (len(series) - 1) / 2) * w, values, w, color=colour, label=label)
    ax.set_xticks(x, labels, fontsize=6, rotation=90)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)

if __name__ == "__main__":
    raise SystemExit(main())

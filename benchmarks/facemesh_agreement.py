"""FaceMesh agreement: MediaPipe FaceMesh on generated images against their exact 2D landmarks.

    python benchmarks/facemesh_agreement.py [--n 200] [--res 256] [--engine cycles] [--samples 16]
        [--data DIR] [--out benchmarks/results/facemesh_agreement.json]

The external check that images and labels agree. It renders ``--n`` samples with
``generators/make_dataset.py`` (the default config, but with the camera orbiting the full
``[-90, 90]`` degrees of yaw so every yaw bin fills), runs MediaPipe 0.10.21's legacy
``solutions.face_mesh.FaceMesh(static_image_mode=True, refine_landmarks=True)`` on each RGB
(``sphear_core.landmarks.FaceMeshDetector``) and compares its 478 points with the labels'
``landmarks["478"]["image_px"]`` (the same index order: FaceMesh semantics).

Reported per bin of |head yaw relative to the camera| (the label's ``head_pose.yaw_deg``):
- detection rate: images where FaceMesh finds a face;
- NME: mean point-to-point error over the 478 points / the inter-ocular distance (outer eye
  corners, FaceMesh 33 and 263, from the labels), median and mean over detected images;
- NME_box: the same error / sqrt(area of the labels' landmark box), which does not blow up when
  the eyes line up in profile;
- the mean signed offset (detected - label) in pixels, which exposes a half-pixel, flip or camera
  convention error as a bias common to all points.
Targets (issue 6) for |yaw| <= 45 deg: detection >= 95 %, NME <= 5 %.

Also writes a PNG of the worst cases (``--png``): the 8 undetected or highest-NME images at
|yaw| <= 45 first (a red frame: no face found), then the 4 worst beyond; labels green, FaceMesh
red, a yellow line from each label to the detection of the same index. ``--data DIR`` keeps the
rendered dataset (default: a temporary folder); rerunning with it skips finished samples.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
SCRIPT = REPO / "generators" / "make_dataset.py"
BINS = ((0, 15), (15, 30), (30, 45), (45, 60), (60, 75), (75, 180))
OUTER_EYE = (33, 263)  # FaceMesh outer eye corners (subject's right, left)
CONFIG = """# facemesh_agreement.py: the default config with the camera over the full frontal half circle
[camera]
yaw_deg = [-90, 90]
"""


def generate(data: Path, n: int, res: int, engine: str, samples: int, seed: int) -> float:
    """Render samples 0..n-1 into ``data`` (resumable: finished ones are skipped); returns seconds."""
    data.mkdir(parents=True, exist_ok=True)
    cfg = data.parent / f"{data.name}.toml"
    cfg.write_text(CONFIG)
    cmd = [sys.executable, str(SCRIPT), "--count", str(n), "--out", str(data), "--seed", str(seed),
           "--resolution", str(res), "--engine", engine, "--samples", str(samples), "--config", str(cfg),
           "--device", "cpu"]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, stdout=subprocess.PIPE, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"make_dataset failed ({r.returncode}):\n{r.stdout[-3000:]}")
    print(r.stdout.strip(), file=sys.stderr)
    return time.perf_counter() - t0


def detect_all(data: Path, indices) -> list[dict]:
    """Per image: yaw, detection, the label and FaceMesh points."""
    from generators import outputs as O
    from sphear_core.io.png import read_png
    from sphear_core.landmarks import FaceMeshDetector

    rows = []
    with FaceMeshDetector() as det:
        for i in indices:
            p = O.sample_paths(data, i)
            d = json.loads(p["labels"].read_text())
            img = read_png(p["rgb"])[..., :3]
            pts, _ = det.detect(np.ascontiguousarray(img))
            gt = np.asarray(d["landmarks"]["478"]["image_px"], np.float64)
            rows.append({"index": int(i), "yaw_deg": float(d["head_pose"]["yaw_deg"]),
                         "pitch_deg": float(d["head_pose"]["pitch_deg"]), "roll_deg": float(d["head_pose"]["roll_deg"]),
                         "background": d["render"]["background"], "expression_mode": d["draw"]["expression_mode"],
                         "visible_fraction": float(np.mean(d["landmarks"]["478"]["visible"])),
                         "gt": gt, "pred": pts, "detected": pts is not None})
    return rows


def errors(row: dict, groups: dict) -> None:
    """Adds NME (inter-ocular), NME_box, mean offset and per-group NME to a detected row."""
    gt, pred = row["gt"], row["pred"]
    e = np.linalg.norm(pred - gt, axis=1)
    iod = float(np.linalg.norm(gt[OUTER_EYE[0]] - gt[OUTER_EYE[1]]))
    lo, hi = gt.min(0), gt.max(0)
    box = float(np.sqrt(np.prod(hi - lo)))
    row.update(iod_px=iod, nme=float(e.mean() / iod), nme_box=float(e.mean() / box),
               mean_err_px=float(e.mean()), offset_px=(pred - gt).mean(0).tolist(),
               group_nme={g: float(e[idx].mean() / iod) for g, idx in groups.items()})


def summarize(rows: list[dict], lo: float, hi: float) -> dict:
    sel = [r for r in rows if lo <= abs(r["yaw_deg"]) < hi]
    det = [r for r in sel if r["detected"]]
    out = {"yaw_bin_deg": [lo, hi], "n": len(sel), "detected": len(det),
           "detection_rate": len(det) / len(sel) if sel else None}
    if det:
        nme = np.array([r["nme"] for r in det])
        out.update(nme_median=float(np.median(nme)), nme_mean=float(nme.mean()),
                   nme_box_median=float(np.median([r["nme_box"] for r in det])),
                   mean_err_px_median=float(np.median([r["mean_err_px"] for r in det])),
                   offset_px_mean=np.mean([r["offset_px"] for r in det], 0).tolist(),
                   frac_nme_below_5pct=float(np.mean(nme <= 0.05)))
    return out


def failure_sheet(data: Path, rows: list[dict], path: Path, k_front: int = 8, k_side: int = 4, scale: int = 2) -> list[int]:
    """PNG of the worst images (see the module docstring); returns their indices in sheet order."""
    from generators import outputs as O
    from sphear_core.io.png import read_png, write_png
    from sphear_core.render import contact_sheet, draw_lines, draw_points

    def badness(r):
        return np.inf if not r["detected"] else r["nme"]

    front = sorted([r for r in rows if abs(r["yaw_deg"]) <= 45], key=badness, reverse=True)[:k_front]
    side = sorted([r for r in rows if abs(r["yaw_deg"]) > 45], key=badness, reverse=True)[:k_side]
    tiles, order = [], []
    for r in front + side:
        img = read_png(O.sample_paths(data, r["index"])["rgb"])[..., :3].astype(np.float32) / 255.0
        img = np.repeat(np.repeat(img, scale, 0), scale, 1)
        gt = r["gt"] * scale
        if r["detected"]:
            pred = r["pred"] * scale
            img = draw_lines(img, gt, pred, color=(1.0, 1.0, 0.0), thickness=0.6)
            img = draw_points(img, pred, (0.95, 0.1, 0.1), radius=0.9)
        img = draw_points(img, gt, (0.1, 0.9, 0.2), radius=0.9)
        if not r["detected"]:  # a red frame: FaceMesh found no face
            img[:4], img[-4:], img[:, :4], img[:, -4:] = (1, 0, 0), (1, 0, 0), (1, 0, 0), (1, 0, 0)
        tiles.append(img)
        order.append(r["index"])
    if tiles:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_png(path, contact_sheet(tiles, n_cols=4, pad=6, pad_value=1.0))
    return order


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200, help="images (default 200)")
    ap.add_argument("--res", type=int, default=256, help="image size (default 256)")
    ap.add_argument("--engine", choices=("cycles", "eevee"), default="cycles")
    ap.add_argument("--samples", type=int, default=16, help="render samples (default 16, denoised)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data", type=Path, default=None, help="dataset folder to render into / reuse (default: temporary)")
    ap.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "facemesh_agreement.json")
    ap.add_argument("--png", type=Path, default=REPO / "benchmarks" / "results" / "facemesh_failures.png")
    args = ap.parse_args(argv)

    from sphear_core.template.template import default_template

    groups = {k: np.asarray(v) for k, v in default_template().landmark_groups.items()}
    tmp = None
    data = args.data
    if data is None:
        tmp = tempfile.TemporaryDirectory(prefix="sphear-facemesh-")
        data = Path(tmp.name) / "data"
    gen_s = generate(data, args.n, args.res, args.engine, args.samples, args.seed)
    t0 = time.perf_counter()
    rows = detect_all(data, range(args.n))
    det_s = time.perf_counter() - t0
    for r in rows:
        if r["detected"]:
            errors(r, groups)
    bins = [summarize(rows, lo, hi) for lo, hi in BINS]
    front = summarize(rows, 0, 45.0000001)
    det_front = [r for r in rows if r["detected"] and abs(r["yaw_deg"]) <= 45]
    front["group_nme_median"] = {g: float(np.median([r["group_nme"][g] for r in det_front])) for g in groups} if det_front else {}
    order = failure_sheet(data, rows, args.png)
    manifest = json.loads((data / "manifest.json").read_text())
    report = {
        "benchmark": "facemesh_agreement", "date": time.strftime("%Y-%m-%d %H:%M:%S"), "host": platform.node(),
        "cpu_count": os.cpu_count(), "n": args.n, "resolution": args.res, "engine": args.engine,
        "samples": args.samples, "seed": args.seed, "camera_yaw_deg": [-90, 90],
        "geometry_model": manifest["models"]["geometry"].get("installed"),
        "detector": "mediapipe.solutions.face_mesh.FaceMesh(static_image_mode=True, refine_landmarks=True, "
                    "max_num_faces=1, min_detection_confidence=0.5)",
        "nme": "mean over the 478 points of |FaceMesh - label| / |label[33] - label[263]| (outer eye corners)",
        "targets_abs_yaw_le_45": {"detection_rate": 0.95, "nme": 0.05},
        "abs_yaw_le_45": front, "bins": bins,
        "render_s": gen_s, "detect_s": det_s,
        "worst_png": str(args.png), "worst_png_indices": order,
        "per_image": [{k: v for k, v in r.items() if k not in ("gt", "pred")} for r in rows],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")

    def pct(x):
        return "   -  " if x is None else f"{100 * x:5.1f}%"

    print(f"\nFaceMesh agreement: {args.n} images, {args.res} px, {args.engine} {args.samples} spp, "
          f"geometry model {'on' if report['geometry_model'] else 'off'} ({os.cpu_count()} cores)")
    print(f"{'|yaw| deg':<11}{'n':>5}{'detected':>10}{'NME med':>9}{'NME mean':>10}{'NME_box':>9}{'<=5%':>7}  offset px (x, y)")
    for b in bins + [dict(front, yaw_bin_deg=["0", "45"])]:
        lo, hi = b["yaw_bin_deg"]
        name = f"{lo}-{hi}" if hi != 180 else f">{lo}"
        off = b.get("offset_px_mean")
        print(f"{name:<11}{b['n']:>5}{pct(b['detection_rate']):>10}{pct(b.get('nme_median')):>9}"
              f"{pct(b.get('nme_mean')):>10}{pct(b.get('nme_box_median')):>9}{pct(b.get('frac_nme_below_5pct')):>7}  "
              + (f"({off[0]:+.2f}, {off[1]:+.2f})" if off else ""))
    ok = (front["detection_rate"] or 0) >= 0.95 and (front.get("nme_median") or 1) <= 0.05
    print(f"targets at |yaw| <= 45: detection >= 95 %, NME <= 5 %: {'met' if ok else 'NOT met'}")
    if front.get("group_nme_median"):
        print("median NME by region (|yaw| <= 45): " + ", ".join(f"{g} {100 * v:.1f}%" for g, v in front["group_nme_median"].items()))
    print(f"wrote {args.out} and {args.png} (worst first: {order})")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())

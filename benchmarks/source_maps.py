"""Quality of the template -> source maps that carry G's training data onto the template.

    python benchmarks/source_maps.py --maps DIR [--out benchmarks/results/source_maps]

DIR holds what ``python -m sphear_core.registration.source_maps --out DIR`` wrote: the spherical
registration (SR) maps ``ict_map.npz`` and ``makehuman_map.npz`` and their registrations (with
the scan's automatic landmarks). Each SR map is compared with the other map of the same source:

* ICT-FaceKit: the template's exact map (the template was built on ICT's surface), so the
  difference is the SR map's correspondence error.
* MakeHuman hm08: the landmark + NR-ICP stand-in (``geometry.makehuman.crude_template_map``);
  there is no ground truth, so both are also measured against the FaceMesh landmarks detected on
  the MakeHuman head: the template's detector-consistent landmarks, carried through each map,
  against the detected ones, on the landmarks both maps cover. (SR trained on those landmarks,
  so this favours SR; on ICT the exact map itself is 1.8 mm from them, the detector's own
  inconsistency. The fold count and the checker render do not favour either.)
* Folded faces: template faces the map turns over or collapses
  (``registration.source_maps.folded_faces``); the SR maps have theirs unmapped already.

Prints a table, writes ``source_maps.json`` and ``source_maps.png``: each map's template checker
(template UVs) drawn on the source's surface, front and three-quarter views, with the detected
landmarks (green) and the mapped template landmarks (red).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sphear_core.geometry.data import SourceMap  # noqa: E402
from sphear_core.io.png import write_png  # noqa: E402
from sphear_core.landmarks.template_facemesh import template_facemesh_landmarks  # noqa: E402
from sphear_core.registration.source_maps import folded_faces, map_points  # noqa: E402
from sphear_core.render.camera import look_at  # noqa: E402
from sphear_core.render.shade import contact_sheet, draw_points, shade  # noqa: E402
from sphear_core.template.sources import load_ict, load_makehuman  # noqa: E402
from sphear_core.template.template import default_template  # noqa: E402

FACE_PARTS = ("face", "lips", "ear_left", "ear_right")


def checker(n: int = 24, size: int = 768) -> np.ndarray:
    i = (np.arange(size) * n // size)
    c = (i[:, None] + i[None, :]) % 2
    tex = np.where(c[..., None] == 1, np.array([0.95, 0.85, 0.70]), np.array([0.35, 0.45, 0.75]))
    return tex.astype(np.float32)


def render_map(tpl, P, detected, mapped_lm, frame, size=384):
    """Front and 3/4 renders of the template checker on the mapped positions ``P`` (source coords)."""
    faces = tpl.faces[tpl.skin_faces]
    keep = np.isfinite(P[faces]).all(axis=(1, 2))
    F = faces[keep]
    fuv = tpl.face_uv[tpl.skin_faces][keep]
    center, radius, up, fwd = frame
    tex = checker()
    views = []
    for yaw in (0.0, 35.0):
        a = np.radians(yaw)
        side = np.cross(up, fwd)
        d = np.cos(a) * fwd + np.sin(a) * side
        cam = look_at(center + d * radius * 3.2, center, up, fov_deg=30.0, width=size, height=size)
        img = shade(np.nan_to_num(P), F, cam, uv=tpl.uv, face_uv=fuv, texture=tex, supersample=2,
                    cull_backfaces=False)
        for pts, col in ((detected, (0.0, 0.8, 0.0)), (mapped_lm, (0.9, 0.0, 0.0))):
            ok = np.isfinite(pts).all(1)
            px, _ = cam.project(pts[ok])
            img = draw_points(img, px, color=col, radius=1.5)
        views.append(img)
    return views


def source_frame(tpl, align):
    """Camera frame on the source: the template's up/forward carried by the inverse alignment."""
    A = align[:3, :3]
    Ainv = np.linalg.inv(A)
    up = Ainv @ np.array([0.0, 1.0, 0.0])
    fwd = Ainv @ np.array([0.0, 0.0, 1.0])
    up, fwd = up / np.linalg.norm(up), fwd / np.linalg.norm(fwd)
    skin = tpl.vertices[: tpl.n_skin_vertices].astype(np.float64)
    face = skin[tpl.part_vertices("face")]
    c_t = face.mean(0)
    center = Ainv @ (c_t - align[:3, 3])
    radius = float(np.linalg.norm(face - c_t, axis=1).max() / np.linalg.norm(A[0]))
    return center, radius, up, fwd


def stats(e: np.ndarray) -> dict:
    e = e[np.isfinite(e)]
    if not len(e):
        return {"mean": float("nan"), "median": float("nan"), "p95": float("nan"), "n": 0}
    return {"mean": float(e.mean()), "median": float(np.median(e)), "p95": float(np.percentile(e, 95)), "n": int(len(e))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--maps", required=True, help="folder written by sphear_core.registration.source_maps")
    ap.add_argument("--shared", default=None)
    ap.add_argument("--out", default="benchmarks/results/source_maps")
    a = ap.parse_args(argv)
    t0 = time.time()
    maps_dir, out = Path(a.maps), Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    tpl = default_template()
    ns = tpl.n_skin_vertices
    face_ids = tpl.part_vertices(*FACE_PARTS)
    face_ids = face_ids[face_ids < ns]
    lm_t = template_facemesh_landmarks(tpl).reliable(tpl)
    result, rows, tiles = {}, [], []
    for name in ("ict", "makehuman"):
        path = maps_dir / f"{name}_map.npz"
        if not path.is_file():
            print(f"{path}: missing, {name} skipped")  # noqa: T201
            continue
        if name == "ict":
            src = load_ict(a.shared)
            V, T = np.asarray(src.vertices, np.float64), src.triangles
            ref_label, ref = "exact", SourceMap.from_template_ict(tpl)
        else:
            from sphear_core.geometry.makehuman import crude_template_map

            src = load_makehuman(a.shared)
            V, T = np.asarray(src.vertices, np.float64), src.triangles
            ref_label, ref = "NR-ICP stand-in", crude_template_map(tpl, src)
        sr = SourceMap.load(path, tpl.hash)
        det_path = maps_dir / f"{name}_registration" / "landmarks.npy"
        if det_path.is_file():
            detected = np.load(det_path, allow_pickle=False).astype(np.float64)
        else:  # e.g. the committed maps folder (sphear_core/assets/geometry/maps): no registration kept
            print(f"{det_path}: missing, no landmark comparison for {name}")  # noqa: T201
            detected = np.full((478, 3), np.nan)
        P_sr, P_ref = (map_points(m.triangle[:ns], m.bary[:ns], V, T) for m in (sr, ref))
        diff = np.linalg.norm(P_sr - P_ref, axis=1) * 1e3
        entry = {"compared_with": ref_label, "sr_vs_reference_mm": stats(diff),
                 "sr_vs_reference_face_mm": stats(diff[face_ids]),
                 "mapped": {"SR": int(sr.mapped[:ns].sum()), ref_label: int(ref.mapped[:ns].sum())}}
        frame = source_frame(tpl, ref.alignment)  # the exact ICT map's is the identity
        rest = tpl.vertices[:ns].astype(np.float64)
        faces = tpl.faces[tpl.skin_faces]
        mlm = {label: lm_t.points(P, tpl.faces) for label, P in (("SR", P_sr), (ref_label, P_ref))}
        common = np.isfinite(detected[:468]).all(1) & np.isfinite(mlm["SR"][:468]).all(1) & \
            np.isfinite(mlm[ref_label][:468]).all(1)  # the same landmarks for both maps
        for label, P, smap in (("SR", P_sr, sr), (ref_label, P_ref, ref)):
            e = np.linalg.norm(mlm[label][:468] - detected[:468], axis=1)[common] * 1e3
            entry[f"landmarks_{label}_mm"] = stats(e)
            folds = int(folded_faces(P, rest, faces, smap.alignment).sum())
            entry[f"folded_faces_{label}"] = folds
            rows.append((name, label, int(smap.mapped[:ns].sum()), folds, entry[f"landmarks_{label}_mm"]["mean"],
                         entry[f"landmarks_{label}_mm"]["median"],
                         entry["sr_vs_reference_mm"]["mean"] if label == "SR" else float("nan"),
                         entry["sr_vs_reference_face_mm"]["mean"] if label == "SR" else float("nan")))
            tiles += render_map(tpl, P, detected, mlm[label], frame)
        q = maps_dir / f"{name}_map_quality.json"
        if q.is_file():
            entry["registration"] = json.loads(q.read_text())
        result[name] = entry
    lines = [f"{'source':<10} {'map':<16} {'mapped':>6} {'folds':>5} {'lmk mean':>8} {'lmk med':>8} {'SR-ref':>8} "
             f"{'SR-ref face':>11}  (mm)"]
    for r in rows:
        lines.append(f"{r[0]:<10} {r[1]:<16} {r[2]:6d} {r[3]:5d} {r[4]:8.2f} {r[5]:8.2f} {r[6]:8.2f} {r[7]:11.2f}")
    table = "\n".join(lines)
    print(table)  # noqa: T201
    (out / "source_maps.txt").write_text(table + "\n")
    result["seconds"] = round(time.time() - t0, 1)
    (out / "source_maps.json").write_text(json.dumps(result, indent=1))
    if tiles:
        write_png(out / "source_maps.png", contact_sheet(tiles, n_cols=4))
    print(f"wrote {out}/source_maps.json, .txt, .png ({result['seconds']} s)")  # noqa: T201
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Registration benchmark: spherical registration vs landmark Procrustes, NR-ICP and DT-style NR-ICP.

Targets are ICT-FaceKit identities (neutral, and with random sparse ARKit expressions), capped,
re-tessellated at 2 mm to an unrelated topology, in three variants: clean, scanner-like noise
(sigma 0.2 mm) and holes (under the chin and at both ears). Ground-truth correspondence of every
template skin vertex is known exactly (the template was built on ICT's surface). MakeHuman targets
(``mh_clean``, ``mh_noise``, ``mh_holes``: random macro/detail mixes of hm08, neutral or with a
sparse random mix of MakeHuman's expression units (``--kinds``; stop 15 and before: neutral
only), cut and re-tessellated the same way, the holes placed from the ground truth of the
template's chin and ears) have no exact correspondence: their ground truth is the committed template -> hm08 map
(built by this registration, refined by the Laplacian-prior ICP, so it favours SR and priors like that one), and
every method is also scored against the older NR-ICP map (``corr_face_mean_vs_nricp_map``, which favours NR-ICP),
and against a map of its own, free of any other method's choices (since stop 33, :func:`own_map_scores`: each
method also registers hm08's base mesh, and MakeHuman's modifiers carry that result onto every target).
The registered skin's folded or collapsed faces (``folded_faces``, the table's "folds") need no ground truth.
All methods get the same automatic landmarks (16 views, FaceMesh, triangulation, surface refinement).

    python benchmarks/registration.py --n 5 --variants clean noise holes --steps 2000 --threads 1 --out DIR &
    python benchmarks/registration.py --n 5 --variants clean noise holes --steps 2000 --threads 1 --out DIR
    python benchmarks/registration.py --n 5 --variants mh_clean mh_noise mh_holes --kinds neutral --steps 2000 --threads 1 --out DIR
    python benchmarks/registration.py --n 6 --variants mh_clean --kinds expr --steps 2000 --threads 1 --out DIR2

Per-target results are cached as JSON (the benchmark resumes, and several processes may share
one ``--out`` to use more cores: each claims a target with a lock file). The script prints a
table like the paper's Tab. 2, writes ``registration.json`` and per-vertex error heat-map PNGs.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sphear_core.cli import add_refine_landmark_arguments, refine_landmark_options  # noqa: E402
from sphear_core.landmarks.multiview import LANDMARK_LIGHTS  # noqa: E402
from sphear_core.ops.proximity import ExactSurfaceProjector as SurfaceProjector  # noqa: E402
from sphear_core.registration import baselines  # noqa: E402
from sphear_core.registration.nricp import PRIORS  # noqa: E402
from sphear_core.registration.pipeline import (  # noqa: E402
    ADAPTIVE_SAMPLING,
    LR_WARMUP_MAX,
    POINT_WEIGHTS_SOURCE,
    REFINE_LANDMARK_GROUPS,
    REFINE_LANDMARK_ROBUST,
    REFINE_LANDMARK_WEIGHT,
    REFINE_PRIOR,
    W_DEF,
)
from sphear_core.registration.synthetic import make_mh_target, make_target  # noqa: E402
from sphear_core.template.sources import load_ict  # noqa: E402
from sphear_core.template.template import load_template  # noqa: E402

FACE_PARTS = ("face", "lips", "ear_left", "ear_right")
# ICT-FaceKit targets (exact ground truth), then MakeHuman mixes (ground truth through a map)
VARIANTS = ("clean", "noise", "holes", "mh_clean", "mh_noise", "mh_holes", "mh_base")  # appended: a variant's seeds
# are its index. mh_base is no variant of targets: hm08's base mesh itself, registered by every method once a run has
# MakeHuman targets, so that each method's result there gives it a map of its own (own_map_scores)
MH_BASE = "mh_base"
METHODS = ("sr", "sr_proj", "sr_refine", "procrustes", "nricp", "dt", "gt_refine")
LABELS = {"sr": "SR (ours)", "sr_proj": "SR + projection", "sr_refine": "SR + ICP refine", "procrustes": "Procrustes",
          "nricp": "NR-ICP (amberg)", "dt": "DT-style (sumner)", "gt_refine": "ICP from the truth"}
# sr_proj is the SR result of the same run snapped onto the scan (register(project="scan")); sr_refine
# is it refined by non-rigid ICP first (register()'s default). Both are derived from a saved
# SR result, so they cost seconds, not a second registration
# gt_refine (an oracle, asked for by name only) is register()'s ICP started from the ground truth instead of
# the SR result, with the same landmarks: how far the ICP's own minimum lies from the truth, which a better SR
# result would not take SR + ICP refine much below (docs/registration.md, *Stop 30*)
DERIVED = ("sr_proj", "sr_refine", "gt_refine")
ORACLES = ("gt_refine",)
ICP_METHODS = ("sr_refine", "gt_refine")  # derived through register()'s ICP, with its landmark groups recorded
DEFAULT_METHODS = tuple(m for m in METHODS if m not in ORACLES)


def _correspondence(template, R, gt_vertices, gt_valid):
    """(per-vertex error mm (NaN without ground truth), face mask, outer-skin mask)."""
    n = len(R)
    vp = template.vertex_part[:n]
    valid = gt_valid[:n]
    face = valid & np.isin(vp, [template.part_id(p) for p in FACE_PARTS])
    outer = valid & np.isin(vp, [template.part_id(p) for p in FACE_PARTS + ("scalp", "neck")])
    return np.linalg.norm(R - gt_vertices[:n], axis=1) * 1e3, face, outer


def face_region_mask(template) -> np.ndarray:
    """(F_skin,) bool: the template skin's faces in the scored face region (FACE_PARTS)."""
    return np.isin(template.face_part[template.skin_faces], [template.part_id(p) for p in FACE_PARTS])


def face_region_faces(template) -> np.ndarray:
    """The template skin's faces in the scored face region (FACE_PARTS)."""
    return template.faces[template.skin_faces][face_region_mask(template)]


def near_face_region(template, tgt, points) -> np.ndarray:
    """(N,) bool: the scan points within 2 mm of the face region's ground truth on the target."""
    n = template.n_skin_vertices
    return SurfaceProjector(np.nan_to_num(tgt.gt_vertices[:n]), face_region_faces(template)).project(points)[3] < 2e-3


def folded_skin_faces(template, R) -> np.ndarray:
    """(F_skin,) bool: the template skin's faces that the registration ``R`` (template vertices in scan
    coordinates) folds over or collapses (:func:`~sphear_core.registration.source_maps.folded_faces`), in the
    frame of a similarity of its outer skin onto the template's. Needs no ground truth."""
    from sphear_core.registration.prior import outer_skin
    from sphear_core.registration.source_maps import folded_faces

    n = template.n_skin_vertices
    rest = template.vertices[:n].astype(np.float64)
    X = np.asarray(R, np.float64)[:n]
    ids, _ = outer_skin(template)
    sim = baselines.landmark_procrustes(X[ids], rest[ids])
    return folded_faces(X, rest, template.faces[template.skin_faces], sim.matrix())


def evaluate(template, R, tgt, lm_scan_gt, P_scan) -> dict:
    """Correspondence error on the face region and all outer skin, surface distances, landmark error (mm),
    the skin's folded or collapsed faces (all, and those of the face region); for targets with further ground
    truths (MakeHuman) also the correspondence error under each."""
    err, face, outer = _correspondence(template, R, tgt.gt_vertices, tgt.gt_valid)
    skin_F = template.faces[template.skin_faces]
    folded = folded_skin_faces(template, R)
    in_face = face_region_mask(template)
    d_t2s = SurfaceProjector(tgt.vertices, tgt.faces).project(R[face])[3] * 1e3
    rng = np.random.default_rng(0)
    sample = tgt.vertices[rng.choice(len(tgt.vertices), size=min(20000, len(tgt.vertices)), replace=False)]
    # scan->template on the part of the scan the face region covers
    face_F = face_region_faces(template)
    near_face = near_face_region(template, tgt, sample)
    d_s2t = SurfaceProjector(R, face_F).project(sample[near_face])[3] * 1e3
    # the same scan points against the whole registered outer skin: near the face region's border a
    # point's closest registered surface may lie just outside that region, which the distance to
    # the face region alone counts as a surface error (it is a correspondence error)
    d_s2t_skin = SurfaceProjector(R, skin_F).project(sample[near_face])[3] * 1e3
    lm_err = (np.full(468, np.nan) if P_scan is None  # filled in by the caller
              else np.linalg.norm(P_scan[:468] - lm_scan_gt[:468], axis=1) * 1e3)
    found = np.isfinite(lm_err).any()
    other = {}
    for k, gt in tgt.other_gt.items():
        e, f, _ = _correspondence(template, R, *gt)
        other[f"corr_face_mean_vs_{k}"] = float(e[f].mean())
    return {
        "corr_face_mean": float(err[face].mean()), "corr_face_median": float(np.median(err[face])),
        "corr_outer_mean": float(err[outer].mean()), "corr_outer_median": float(np.median(err[outer])),
        "t2s_mean": float(d_t2s.mean()), "s2t_mean": float(d_s2t.mean()),
        "s2t_skin_mean": float(d_s2t_skin.mean()), "s2t_skin_median": float(np.median(d_s2t_skin)),
        "landmark_mean": float(np.nanmean(lm_err)) if found else float("nan"),
        "landmark_median": float(np.nanmedian(lm_err)) if found else float("nan"),
        "landmark_per_point_mm": np.nan_to_num(lm_err, nan=-1.0).astype(np.float32).tolist(),
        "per_vertex_error_mm": err.astype(np.float32).tolist(),
        "folded_faces": int(folded.sum()), "folded_faces_face": int((folded & in_face).sum()),
        **other,
    }


def gt_landmarks(template, tgt, face=None, bary=None):
    """Ground-truth positions on the target of template landmarks (face, bary) (default: the
    template's defined 478), through the ground-truth correspondence."""
    if face is None:
        face, bary = template.landmarks478
    tri = tgt.gt_vertices[template.faces[face]]  # NaN where a corner has no ground truth
    return np.einsum("lk,lkd->ld", bary, tri)


def _claim(lock: Path) -> bool:
    """Claim a target for this process (several benchmark processes can share one cache); a lock
    left by a process that no longer runs is taken over."""
    try:
        fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        try:
            pid = int(lock.read_text() or 0)
            os.kill(pid, 0)
            return False  # another live process is on it
        except (ValueError, ProcessLookupError, FileNotFoundError):
            lock.unlink(missing_ok=True)
            return _claim(lock)
        except PermissionError:
            return False
    os.write(fd, str(os.getpid()).encode())
    os.close(fd)
    return True


def run_target(template, ict, idx, variant, expression, args, cache: Path) -> dict | None:
    """One target's results (cached as JSON); None when another process is computing it."""
    name = f"{variant}_{'expr' if expression else 'neutral'}_{idx:02d}"
    out = cache / f"{name}.json"
    done = json.loads(out.read_text()) if out.is_file() else None
    if done is not None and done["landmarks"].get("dropped_groups", []) != list(args.drop_landmarks):
        raise SystemExit(f"{out}: cached with landmark groups {done['landmarks'].get('dropped_groups', [])} left "
                         f"out, not {list(args.drop_landmarks)}; use another --out")
    asked = _icp_groups(args)
    for icp in ICP_METHODS:
        cached_icp = (done or {}).get("methods", {}).get(icp)
        made = (cached_icp or {}).get("refine_landmarks") or {}
        if icp in args.methods and "groups" in made and (
                any(not _same_numbers(made[k], asked[k]) for k in ("groups", "robust_m"))
                or made.get("point_weights") != asked["point_weights"]):  # None before stop 36
            raise SystemExit(f"{out}: its {LABELS[icp]} was made with the ICP landmark groups {made['groups']}, "
                             f"robust {made['robust_m']} (m), point weights {made.get('point_weights')}, not "
                             f"{asked['groups']}, robust {asked['robust_m']}, point weights {asked['point_weights']}; "
                             f"use another --out (a copy of this one without its {icp} results recomputes them, or "
                             f"pass --no-refine-landmark-reliability for one made before stop 36)")
        if icp in args.methods and cached_icp is not None and _made_prior(cached_icp) != args.refine_prior:
            raise SystemExit(f"{out}: its {LABELS[icp]} was made with the ICP prior {_made_prior(cached_icp)}, not "
                             f"{args.refine_prior}; pass --refine-prior {_made_prior(cached_icp)}, or use another --out "
                             f"(a copy of this one without its {icp} results recomputes them)")
    # a finished target without a derived method gets it from its saved SR result (targets from
    # before the SR vertices were saved have none and keep their methods)
    add = [m for m in DERIVED if done is not None and m in args.methods and m not in done["methods"]
           and (cache / f"{name}_sr.npy").is_file()]
    # a finished target without a requested method of its own (e.g. its SR result was removed to
    # rerun SR with other settings) gets that method computed; the others are kept
    missing = [] if done is None else [m for m in args.methods if m not in DERIVED and m not in done["methods"]]
    if done is not None and not add and not missing or args.collect_only:
        return done
    cached = done["landmarks"].get("correction") if done is not None else None  # absent: from before stop 23
    corrected = cached is not None and cached.get("why") != "not asked for"
    if done is not None and args.landmarks == "auto" and corrected == args.no_landmark_correction:
        raise SystemExit(f"{out}: cached with the landmarks {'corrected' if corrected else 'as detected'}; use "
                         f"another --out (or {'drop' if corrected else 'pass'} --no-landmark-correction)")
    lock = cache / f"{name}.lock"
    if not _claim(lock):
        print(f"  {name}: being computed by another process, skipped here", flush=True)
        return None
    try:
        if add and not missing:
            tgt = _target(template, ict, idx, variant, expression, name)
            R = np.load(cache / f"{name}_sr.npy").astype(np.float64)
            marks = None
            if set(ICP_METHODS) & set(add) and args.refine_landmark_weight > 0:
                saved = cache / f"{name}_landmarks.npy"
                if saved.is_file():
                    P = np.load(saved)
                else:  # cached before the landmarks were saved: found again (the same seed, the same points)
                    P, _, face, bary = _scan_landmarks(template, tgt, args, _seed(idx, variant, expression))
                    err = np.linalg.norm(P[:468] - gt_landmarks(template, tgt, face, bary)[:468], axis=1) * 1e3
                    was = np.asarray(done["methods"]["sr"]["landmark_per_point_mm"], np.float64)
                    same = np.allclose(np.nan_to_num(err, nan=-1.0), was, atol=1e-3)
                    print(f"  {name}: landmarks found again, {'the same' if same else 'NOT the same'} as the SR "
                          f"run's (mean error {np.nanmean(err):.3f} against {np.mean(was[was >= 0]):.3f} mm)", flush=True)
                    np.save(saved, P)
                marks = _icp_landmarks(template, args, P, done["landmarks"])
            for m in add:
                done["methods"][m] = _derived(m, template, R, tgt, done["methods"]["sr"], marks,
                                              args.refine_landmark_weight,
                                              _icp_record(template, args, done["landmarks"]), args.refine_prior,
                                              save=cache / f"{name}_{m}.npy")
                print(f"  {name} {m:10s} corr(face) {done['methods'][m]['corr_face_mean']:.3f} mm", flush=True)
            _write_json(out, done)
            return done
        return _run_target(template, ict, idx, variant, expression, args, name, out, done)
    finally:
        lock.unlink(missing_ok=True)


def steps_run(results) -> str:
    """The SR steps the targets ``results`` were registered with, as each records it ("2000", "2000, 10000"),
    and how many do not say (targets run before stop 30 recorded none)."""
    steps = [r["methods"]["sr"].get("steps") for r in results if "sr" in r.get("methods", {})]
    known = sorted({int(k) for k in steps if k is not None})
    unknown = sum(k is None for k in steps)
    text = ", ".join(map(str, known)) if known else "not recorded"
    return text + (f" ({unknown} of {len(steps)} targets do not say)" if known and unknown else "")


def _same_numbers(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(np.isclose(a[k], b[k]) for k in a)


def _seed(idx: int, variant: str, expression: bool) -> int:
    return 1000 * (1 + list(VARIANTS).index(variant)) + 100 * int(expression) + idx


_MH: dict = {}


def _makehuman(template):
    """(Loaded once per process) hm08, its target blender, the committed template -> hm08 map (the ground truth of the
    MakeHuman targets) and the older NR-ICP map (a second ground truth, see make_mh_target)."""
    from sphear_core.geometry.cli import DEFAULT_MH_MAP
    from sphear_core.geometry.data import SourceMap
    from sphear_core.geometry.makehuman import MakeHumanBlender, crude_template_map
    from sphear_core.template.sources import load_makehuman

    if template.hash not in _MH:
        mh = load_makehuman()
        _MH[template.hash] = (mh, MakeHumanBlender(mh), SourceMap.load(DEFAULT_MH_MAP, template.hash),
                              crude_template_map(template, mh))
    return _MH[template.hash]


def _target(template, ict, idx, variant, expression, name):
    rng = np.random.default_rng(_seed(idx, variant, expression))
    if variant == MH_BASE:
        return mh_base_target(template, name)
    if variant.startswith("mh_"):
        mh, blender, sr_map, nricp_map = _makehuman(template)
        return make_mh_target(mh, template, sr_map, rng, name=name, variant=variant[3:], blender=blender,
                              other_maps={"nricp_map": nricp_map}, expression=expression)
    return make_target(ict, template, rng, name=name, expression=expression, variant=variant)


def mh_base_target(template, name: str = f"{MH_BASE}_neutral_00"):
    """hm08's base mesh as a clean MakeHuman target (cut, closed, re-tessellated at 2 mm as the others; its ground
    truth the committed map on hm08 itself)."""
    from sphear_core.registration.source_maps import map_points, mh_scan
    from sphear_core.registration.synthetic import Target, retessellate

    mh, _, sr_map, _ = _makehuman(template)
    U, G = retessellate(*mh_scan(mh, template), 2.0e-3)
    gt = map_points(sr_map.triangle, sr_map.bary, mh.vertices.astype(np.float64), mh.triangles)
    return Target(name, U, G, gt, sr_map.mapped.copy(), {"source": "makehuman_hm08", "base": True,
                                                          "variant": "clean", "edge_m": 2.0e-3})


def own_map_scores(template, results, cache: Path, methods) -> tuple[dict, dict]:
    """MakeHuman correspondence error without the committed template -> hm08 map: ``({variant: {method: {target:
    face mean mm}}}, {method: (V_skin,) per-vertex error mm, mean over the targets, NaN where the committed map has
    no vertex})``.

    The committed map, which gives the MakeHuman targets their ground truth, is itself a registration (SR and a
    Laplacian-prior ICP, ``source_maps.build_maps``), so its own prior's choices count as every other method's
    error. Here each method is scored against itself instead: its result on hm08's base mesh (the ``mh_base``
    target), at its closest points on hm08, is a map of its own, and MakeHuman's modifiers, which keep hm08's
    topology, carry it exactly onto each target's head (``synthetic.mh_head``). A method that places the template
    on every head the way MakeHuman's modifiers move hm08 scores 0, whatever it does on the base. The face
    vertices the committed map covers are scored, as in the main table. Needs the methods' saved vertices
    (``{target}_{method}.npy``; the derived methods' since stop 33)."""
    from sphear_core.registration.source_maps import map_points
    from sphear_core.registration.synthetic import mh_head

    mh, blender, sr_map, _ = _makehuman(template)
    body = np.flatnonzero(mh.triangle_group == mh.group_names.index("body"))
    proj = SurfaceProjector(mh.vertices.astype(np.float64), mh.triangles[body])
    n = template.n_skin_vertices
    maps = {}
    for method in methods:
        f = cache / f"{MH_BASE}_neutral_00_{method}.npy"
        if method not in ORACLES and f.is_file():
            _, tri, bary, _ = proj.project(np.load(f).astype(np.float64)[:n])
            maps[method] = (body[tri], bary)
    if not maps:
        return {}, {}
    keep = sr_map.mapped[:n] & np.isin(template.vertex_part[:n], [template.part_id(p) for p in FACE_PARTS])
    scores: dict = {}
    sums = {m: np.zeros(n) for m in maps}
    for r in results:
        if not r["variant"].startswith("mh_") or r["variant"] == MH_BASE:
            continue
        idx = int(r["name"].rsplit("_", 1)[1])
        V = None
        for method, (tri, bary) in maps.items():
            f = cache / f"{r['name']}_{method}.npy"
            if not f.is_file():
                continue
            if V is None:  # the target's head in hm08's topology, drawn as make_mh_target drew it
                V = mh_head(blender, np.random.default_rng(_seed(idx, r["variant"], r["expression"])),
                            r["expression"])[0].astype(np.float64)
            err = np.linalg.norm(np.load(f).astype(np.float64)[:n] - map_points(tri, bary, V, mh.triangles), axis=1)
            scores.setdefault(r["variant"], {}).setdefault(method, {})[r["name"]] = float(err[keep].mean() * 1e3)
            sums[method] += err * 1e3
    counts = {m: sum(len(v.get(m, {})) for v in scores.values()) for m in maps}
    # painted wherever the committed map has a vertex (the crown and neck too), scored on the face
    per_vertex = {m: np.where(sr_map.mapped[:n], sums[m] / counts[m], np.nan) for m in maps if counts[m]}
    return scores, per_vertex


def refine_sr(template, R_sr, tgt, *, cover: bool = True, cover_points: int | None = None, landmarks=None,
              landmark_weight: float | None = None, prior: str = REFINE_PRIOR) -> np.ndarray:
    """The SR result refined by register()'s non-rigid ICP (``cover``: its coverage term), in the
    template frame of the SR result's Procrustes fit to the template instead of register's
    landmark similarity (``cover_points``: the term's scan points, default register()'s;
    ``landmarks``, ``landmark_weight``: its landmark term, as refine_nricp takes them, weight
    default register()'s; ``prior``: its smoothness prior). Returns the template vertices, not yet projected
    onto the scan."""
    from sphear_core.registration.baselines import landmark_procrustes
    from sphear_core.registration.pipeline import REFINE_ITERATIONS, REFINE_LANDMARK_WEIGHT, refine_nricp
    from sphear_core.registration.prior import outer_skin

    R = np.array(R_sr, np.float64)
    ids, _ = outer_skin(template)
    sim = landmark_procrustes(R[ids], template.vertices.astype(np.float64)[ids])
    R[: template.n_skin_vertices] = refine_nricp(template, ids, R, tgt.vertices, tgt.faces, sim,
                                                 iterations=REFINE_ITERATIONS, cover=cover, cover_points=cover_points,
                                                 landmarks=landmarks, landmark_weight=REFINE_LANDMARK_WEIGHT
                                                 if landmark_weight is None else landmark_weight, prior=prior)
    return R


def icp_start(method: str, R_sr: np.ndarray, tgt) -> np.ndarray:
    """Where a derived method's ICP starts: the SR result (sr_refine), or for gt_refine the ground
    truth of every template vertex that has one and the SR result elsewhere."""
    R = np.array(R_sr, np.float64)
    if method == "gt_refine":
        n = min(len(R), len(tgt.gt_vertices))
        ok = np.asarray(tgt.gt_valid[:n], bool) & np.isfinite(tgt.gt_vertices[:n]).all(1)
        R[:n][ok] = np.asarray(tgt.gt_vertices, np.float64)[:n][ok]
    return R


def _derived(method: str, template, R_sr, tgt, sr_metrics: dict, landmarks=None,
             landmark_weight: float | None = None, groups: dict | None = None, prior: str = REFINE_PRIOR,
             save: Path | None = None) -> dict:
    """Metrics of the SR result projected onto the scan, as register(project="scan") does it
    (sr_proj), or refined by non-rigid ICP (:func:`refine_sr`, with the landmark pairs ``landmarks``
    at ``landmark_weight``, made from the landmark ``groups`` (:func:`_icp_record`: what was asked for and
    whether the pairs were weighed), which are recorded with the result, as is its smoothness ``prior``) and
    then projected, as register() does it by default (sr_refine); gt_refine is the same ICP started from the
    ground truth (:func:`icp_start`). ``save``: where the result's vertices go (float32 .npy), as every other
    method's do, for re-evaluation (own_map_scores)."""
    from sphear_core.registration.pipeline import project_registration

    t0 = time.time()
    R_sr = np.asarray(R_sr, np.float64)
    weight = REFINE_LANDMARK_WEIGHT if landmark_weight is None else landmark_weight
    if method in ICP_METHODS:
        R_sr = refine_sr(template, icp_start(method, R_sr, tgt), tgt, landmarks=landmarks, landmark_weight=weight,
                         prior=prior)
    R, rep = project_registration(template, R_sr, tgt.vertices, tgt.faces)
    if save is not None:
        np.save(save, np.asarray(R, np.float32))
    m = evaluate(template, R, tgt, None, None)
    for k in ("landmark_mean", "landmark_median", "landmark_per_point_mm"):
        m[k] = sr_metrics[k]  # the same landmarks
    m["seconds"] = sr_metrics["seconds"] + time.time() - t0
    m["projection"] = rep.to_dict()
    if method in ICP_METHODS:  # what its ICP's landmark term was (a cached result keeps the one it was made with)
        m["refine_landmarks"] = None if landmarks is None else {"pairs": len(landmarks[0]), "weight": weight}
        if landmarks is not None and groups is not None:
            m["refine_landmarks"].update(groups)
        m["refine_prior"] = prior
    return m


def _made_prior(made: dict) -> str:
    """The smoothness prior a cached ICP result was made with (``made``: its metrics); results from before it
    was recorded (stop 31) were made with stop 24-30's default, the deformation prior."""
    return made.get("refine_prior", "deformation")


def _sr_options(args) -> dict:
    """SR training options the command line sets (left out: register()'s defaults)."""
    opts = {"adaptive_sampling": args.adaptive, "lr_warmup": args.lr_warmup, "w_lmks": args.w_lmks}
    return {k: v for k, v in opts.items() if v is not None}


def _write_json(path: Path, obj) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}")
    tmp.write_text(json.dumps(obj))
    os.replace(tmp, path)


def _template_side(args) -> str:
    """The template side of the landmarks (register's template_landmarks) the benchmark's arguments give."""
    return "facemesh" if args.landmarks == "auto" and args.template_landmarks == "facemesh" else "defined"


def _template_landmarks(template, args):
    """The template side's landmarks when it is FaceMesh's view of the template (its reliable points,
    as register() uses them, unless ``--all-template-landmarks``); None when it is the defined points."""
    if _template_side(args) == "defined":
        return None
    from sphear_core.landmarks.template_facemesh import template_facemesh_landmarks

    lm = template_facemesh_landmarks(template)
    return lm if args.all_template_landmarks else lm.reliable(template)


def _scan_landmarks(template, tgt, args, seed: int):
    """(P (478, 3), info, face, bary): the scan landmarks every method gets (NaN where not used) and
    the template points (faces, barycentric) they pair with."""
    from sphear_core.registration.pipeline import scan_landmarks_auto

    face, bary = template.landmarks478
    if args.landmarks == "gt":
        # oracle: the template's defined landmarks through the ground-truth correspondence
        return gt_landmarks(template, tgt, face, bary), {"source": "ground truth"}, face, bary
    P, lm_info = scan_landmarks_auto(tgt.vertices, tgt.faces, refine=args.refine, refine_steps=args.refine_steps,
                                     seed=seed, correction=None if args.no_landmark_correction else _correction(template))
    lm = _template_landmarks(template, args)
    if lm is None:
        return P, lm_info, face, bary
    return np.where(lm.valid[:, None], P, np.nan), lm_info, lm.face, lm.bary  # the same landmarks for every method


def _icp_landmarks(template, args, P, lm_info: dict):
    """The ICP's landmark pairs as register() makes them (pipeline.refine_landmark_pairs, the template
    side that of the other methods, the groups and robust scales of ``--refine-landmark-groups`` and
    ``--refine-landmark-robust``, each pair also weighed by how well the landmark correction places its
    landmark when it corrected them (``lm_info``), unless ``--no-refine-landmark-reliability``), or None when
    ``--refine-landmark-weight 0`` leaves the term out."""
    from sphear_core.registration.pipeline import refine_landmark_pairs

    if args.refine_landmark_weight <= 0:
        return None
    g = _icp_groups(args)
    return refine_landmark_pairs(template, P, _template_landmarks(template, args), groups=g["groups"],
                                 robust=g["robust_m"], point_weights=_point_weights(template, args, lm_info))


def _point_weights(template, args, lm_info: dict):
    """(478,) the weights of a target's ICP landmark pairs (pipeline.icp_point_weights), or None where
    ``--no-refine-landmark-reliability`` leaves them out or the target's landmarks (``lm_info``) were not corrected."""
    from sphear_core.registration.pipeline import icp_point_weights

    return icp_point_weights(_correction(template), lm_info) if _icp_groups(args)["point_weights"] else None


def _icp_record(template, args, lm_info: dict) -> dict:
    """What a target's ICP result records of its landmark term: :func:`_icp_groups` (what the command line
    asked for, checked against a cache) and ``point_weights_used``, whether its pairs were weighed (a target
    whose landmarks the correction did not apply to has none, whatever was asked)."""
    return {**_icp_groups(args), "point_weights_used": _point_weights(template, args, lm_info) is not None}


_CORRECTION: dict = {}


def _correction(template):
    """(Loaded once per process) the committed landmark correction for ``template``, None without one: the
    automatic landmarks' (``_scan_landmarks``) and the ICP's point weights (``_icp_landmarks``)."""
    from sphear_core.landmarks.correction import load_correction

    if template.hash not in _CORRECTION:
        _CORRECTION[template.hash] = load_correction(template)
    return _CORRECTION[template.hash]


def _icp_groups(args) -> dict:
    """The ICP's landmark ``groups`` {name: relative weight} and robust scales ``robust_m`` {name: m} the
    command line asks for, and ``point_weights``: what weighs each corrected automatic landmark's pair
    (:data:`POINT_WEIGHTS_SOURCE`; :func:`_icp_landmarks` applies it where a target's landmarks were
    corrected), None for the group weights alone."""
    given = refine_landmark_options(args)  # None where not given: register()'s defaults
    groups, robust = given["refine_landmark_groups"], given["refine_landmark_robust"]
    return {"groups": dict(REFINE_LANDMARK_GROUPS if groups is None else groups),
            "robust_m": dict(REFINE_LANDMARK_ROBUST if robust is None else robust),
            "point_weights": POINT_WEIGHTS_SOURCE if args.landmarks == "auto" and not args.no_landmark_correction
            and not args.no_refine_landmark_reliability else None}


def _run_target(template, ict, idx, variant, expression, args, name: str, out: Path, done: dict | None = None) -> dict:
    """Compute a target's methods (those not already in ``done``, a cached result being completed)."""
    from sphear_core.registration.pipeline import register

    seed = _seed(idx, variant, expression)
    tgt = _target(template, ict, idx, variant, expression, name)
    t0 = time.time()
    P, lm_info, face, bary = _scan_landmarks(template, tgt, args, seed)
    np.save(out.with_name(f"{name}_landmarks.npy"), P)  # for derived methods added later
    t_lm = time.time() - t0
    lm_info["lights"] = LANDMARK_LIGHTS
    if args.drop_landmarks:  # left out for every method (an ablation of the landmark groups)
        drop = sorted({i for g in args.drop_landmarks for i in template.landmark_groups[g]})
        P = P.copy()
        P[drop] = np.nan
        lm_info["dropped_groups"] = list(args.drop_landmarks)
    # the ground truth of the landmarks the template side uses (defined, or as FaceMesh sees them)
    lm_gt = gt_landmarks(template, tgt, face, bary)
    result = {"name": name, "variant": variant, "expression": expression, "info": tgt.info,
              "landmarks": {**lm_info, "seconds": t_lm, "template_side": args.template_landmarks
                            if args.landmarks == "auto" else "defined"}, "methods": {}}
    tV = template.vertices.astype(np.float64)
    n_skin = int(template.faces[template.skin_faces].max()) + 1
    skin_F = template.faces[template.skin_faces]
    ok = np.isfinite(P).all(1)
    ok[468:] = False
    Pm = np.where(ok[:, None], P, np.nan)
    if done is not None:
        result["methods"] = dict(done["methods"])
    R_sr = None  # this run's SR result, when it computes one
    for method in args.methods:
        if method in DERIVED or method in result["methods"]:
            continue  # derived from sr below, or already computed
        t0 = time.time()
        if method == "sr":
            reg = register(tgt.vertices, tgt.faces, landmarks=P, steps=args.steps, seed=seed, project="none",
                           refine_iterations=0,
                           prior=None if args.no_prior else "default", w_def=args.w_def, **_sr_options(args),
                           template_landmarks=_template_side(args))
            R = reg.vertices
        elif method == "procrustes":
            R = baselines.procrustes_only(tV[:n_skin], skin_F, face[:468], bary[:468], Pm[:468])
        else:
            R = baselines.nricp("amberg" if method == "nricp" else "sumner", tV[:n_skin], skin_F, tgt.vertices,
                                tgt.faces, face[:468], bary[:468], Pm[:468])
        dt = time.time() - t0
        m = evaluate(template, R, tgt, lm_gt, P)
        np.save(out.with_name(f"{name}_{method}.npy"), np.asarray(R, np.float32))  # for re-evaluation
        m["seconds"] = dt
        if method == "sr":
            m["steps"] = args.steps  # what the table reports, also when it is collected later
        result["methods"][method] = m
        print(f"  {name} {method:10s} corr(face) {m['corr_face_mean']:.3f} mm  s2t {m['s2t_mean']:.3f} mm  "
              f"{dt:.0f} s", flush=True)
        if method == "sr":
            R_sr = R
    # the derived methods asked for: all of them from a new SR result; those missing from a cached one's saved
    # vertices, this target being completed for another method (until stop 32 they were left out then, and the
    # target written as finished without them)
    derive = [d for d in DERIVED if d in args.methods and (R_sr is not None or d not in result["methods"])]
    if derive and R_sr is None and "sr" in result["methods"] and out.with_name(f"{name}_sr.npy").is_file():
        R_sr = np.load(out.with_name(f"{name}_sr.npy")).astype(np.float64)
    if derive and R_sr is not None:
        marks = _icp_landmarks(template, args, P, result["landmarks"])
        for d in derive:
            result["methods"][d] = _derived(d, template, R_sr, tgt, result["methods"]["sr"], marks,
                                            args.refine_landmark_weight,
                                            _icp_record(template, args, result["landmarks"]), args.refine_prior,
                                            save=out.with_name(f"{name}_{d}.npy"))
            print(f"  {name} {d:10s} corr(face) {result['methods'][d]['corr_face_mean']:.3f} mm", flush=True)
    _write_json(out, result)
    return result


OLD_LIGHTS = "renderer default: upper-left key, right fill"
VMAX_MM = 10.0  # colour scale of the heat-maps: blue 0 mm -> green -> red >= 10 mm


def heatmap(template, results, method: str, path: Path, vmax: float | None = None):
    """Mean per-vertex correspondence error of ``method`` over all targets, painted on the template
    (blue 0 mm, green at half ``vmax``, red >= ``vmax`` mm, default :data:`VMAX_MM`; grey where there
    is no ground truth)."""
    errs = np.stack([np.array(r["methods"][method]["per_vertex_error_mm"], np.float64)
                     for r in results if method in r["methods"]])
    errs[errs < 0] = np.nan  # vertices without ground truth (sockets, neck cap, holes)
    with warnings.catch_warnings():  # vertices without ground truth in every target: NaN, no warning
        warnings.simplefilter("ignore", RuntimeWarning)
        e = np.nanmean(errs, axis=0)
    return paint_errors(template, e, path, vmax)


def label_bar(row: np.ndarray, vmax: float) -> np.ndarray:
    """The colour bar's scale, drawn on ``row`` (H >= 17): 0 at its left end, ``vmax`` / 2 mid-way, ">= vmax mm"
    at its right end."""
    from sphear_core.render import draw_text, text_width

    def mm(v):
        return f"{v:.3f}".rstrip("0").rstrip(".")

    W = row.shape[1]
    labels = ((0.0, "0"), (0.5, mm(vmax / 2)), (1.0, f">={mm(vmax)} mm"))
    for at, text in labels:
        w = text_width(text, 3)
        row = draw_text(row, text, int(np.clip(at * W - w / 2, 2, W - w - 2)), 2, scale=3)
    return row


def paint_errors(template, e: np.ndarray, path: Path, vmax: float | None = None) -> float:
    """Paint per-vertex errors ``e`` (mm, NaN = grey) on the template skin, front, 45 and 90 degrees, with the
    colour bar (blue 0, green at half ``vmax``, red >= ``vmax``) and its scale in mm below it; returns their mean."""
    from sphear_core.io.png import write_png
    from sphear_core.render import contact_sheet, look_at, shade

    n = len(e)
    F = template.faces[template.skin_faces]
    V = template.vertices[:n].astype(np.float64)
    vmax = VMAX_MM if vmax is None else float(vmax)
    t = np.clip(np.nan_to_num(e) / vmax, 0, 1)
    def ramp(t):  # blue 0, green 0.5, red 1
        return np.stack([np.clip(1.5 * t, 0, 1), np.clip(1.5 - np.abs(3 * t - 1.5), 0, 1), np.clip(1.5 - 1.5 * t, 0, 1)], 1)

    col = ramp(t)
    col[~np.isfinite(e)] = 0.6  # grey: no ground truth
    ims = []
    for yaw in (0.0, 45.0, 90.0):
        a = np.radians(yaw)
        cam = look_at(0.7 * np.array([np.sin(a), 0.05, np.cos(a)]), np.zeros(3), fov_deg=26, width=360, height=360)
        ims.append(shade(V, F, cam, vertex_colors=col, supersample=2))
    sheet = contact_sheet(ims, n_cols=3)
    white = 255 if sheet.dtype == np.uint8 else 1
    bar = np.full((44,) + sheet.shape[1:], white, sheet.dtype)  # the colour bar, then its scale under it
    bar[4:20, :, :3] = ramp(np.linspace(0, 1, bar.shape[1])) * white
    bar[24:] = label_bar(bar[24:], vmax)
    img = np.concatenate([sheet, bar], 0)
    write_png(path, img)
    return float(np.nanmean(e))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=5, help="targets per variant and expression state (neutral/expr)")
    ap.add_argument("--variants", nargs="+", default=["clean", "noise", "holes"],
                    choices=[v for v in VARIANTS if v != MH_BASE],
                    help="ICT-FaceKit clean / noise / holes; MakeHuman mh_clean / mh_noise / mh_holes")
    ap.add_argument("--kinds", default="both", choices=("both", "neutral", "expr"),
                    help="neutral targets, targets with a random expression, or both (default)")
    ap.add_argument("--start", type=int, default=0, help="first target index (targets start .. start + n - 1)")
    ap.add_argument("--methods", nargs="+", default=list(DEFAULT_METHODS), choices=METHODS,
                    help="default: all but the oracle gt_refine (register()'s ICP started from the ground truth, "
                         "derived from sr like sr_refine)")
    ap.add_argument("--steps", type=int, default=3000, help="spherical registration steps")
    ap.add_argument("--landmarks", default="auto", choices=("auto", "gt"),
                    help="auto: 16 views + FaceMesh for every method; gt: oracle landmarks (registration alone)")
    ap.add_argument("--refine", default="snap", choices=("snap", "embedding", "none"),
                    help="how auto landmarks go onto the scan surface (embedding = paper eq. 7)")
    ap.add_argument("--no-landmark-correction", action="store_true",
                    help="auto landmarks as detected (default: register()'s, corrected by the committed model, "
                         "sphear_core.landmarks.correction; stop 22 and before: as detected)")
    ap.add_argument("--template-landmarks", default="facemesh", choices=("facemesh", "defined"),
                    help="template side of the auto landmarks (facemesh: detector-consistent)")
    ap.add_argument("--all-template-landmarks", action="store_true",
                    help="keep the FaceMesh template points that are > 10 mm from their definition")
    ap.add_argument("--refine-steps", type=int, default=1000, help="A.1 embedding steps for --refine embedding")
    ap.add_argument("--w-def", type=float, default=W_DEF,
                    help=f"SR deformation-smoothness weight (train.py; default register()'s, {W_DEF}; 0 = paper)")
    ap.add_argument("--refine-landmark-weight", type=float, default=REFINE_LANDMARK_WEIGHT,
                    help="the ICP's landmark term (sr_refine; default register()'s, "
                         f"{REFINE_LANDMARK_WEIGHT}; 0 leaves it out)")
    add_refine_landmark_arguments(ap)  # register()'s defaults
    ap.add_argument("--refine-prior", default=REFINE_PRIOR, choices=PRIORS,
                    help=f"the ICP's smoothness prior (sr_refine, gt_refine; default register()'s, {REFINE_PRIOR})")
    ap.add_argument("--no-prior", action="store_true", help="train from scratch (the paper's setting)")
    ap.add_argument("--adaptive", type=float, default=None,
                    help=f"SR error-driven sampling fraction (default: register()'s, {ADAPTIVE_SAMPLING}; 0 = paper)")
    ap.add_argument("--lr-warmup", type=int, default=None,
                    help=f"SR learning-rate warm-up steps (default: register()'s, min({LR_WARMUP_MAX}, steps/4); 0 = paper)")
    ap.add_argument("--w-lmks", type=float, default=None,
                    help="SR landmark weight (default: register()'s, TrainConfig.w_lmks = 1; the paper's)")
    ap.add_argument("--drop-landmarks", nargs="+", default=[], metavar="GROUP",
                    help="leave these template landmark groups (e.g. face_oval) out for every method; use a "
                         "cache of its own, since cached targets keep the landmarks they were computed with")
    ap.add_argument("--heatmap-vmax", type=float, default=VMAX_MM,
                    help=f"error (mm) the heat-maps paint red (default {VMAX_MM}; blue is 0)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--collect-only", action="store_true",
                    help="compute nothing: table, JSON and heat-maps from the targets already finished")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "registration"))
    args = ap.parse_args(argv)
    if not args.heatmap_vmax > 0:
        ap.error(f"--heatmap-vmax must be > 0 mm, got {args.heatmap_vmax}")
    if set(DERIVED) & set(args.methods) and "sr" not in args.methods and not args.collect_only:
        ap.error("sr_proj, sr_refine and gt_refine are derived from sr: pass it too")
    if args.all_template_landmarks and "sr" in args.methods and not args.collect_only:
        ap.error("--all-template-landmarks applies to the baselines only (register() always leaves out the "
                 "unreliable template points); pass --methods without sr, or --collect-only")
    import torch

    torch.set_num_threads(args.threads)
    out = Path(args.out)
    cache = out / "targets"
    cache.mkdir(parents=True, exist_ok=True)
    template, ict = load_template(), load_ict()
    bad = sorted(set(args.drop_landmarks) - set(template.landmark_groups))
    if bad:
        ap.error(f"unknown landmark groups {bad}; the template has {sorted(template.landmark_groups)}")
    results = []
    mh_asked = any(v.startswith("mh_") for v in args.variants)
    if mh_asked:  # each method's own map (own_map_scores); another process may be computing it (None)
        run_target(template, ict, 0, MH_BASE, False, args, cache)
    # index-major order: a run stopped early (or several processes sharing the cache) leaves every
    # variant with about the same number of finished targets
    for i in range(args.start, args.start + args.n):
        for variant in args.variants:
            for expression in (False, True) if args.kinds == "both" else (args.kinds == "expr",):
                r = run_target(template, ict, i, variant, expression, args, cache)
                if r is not None and r["methods"]:  # (none yet: a cached target whose methods were removed)
                    results.append(r)
    n_wanted = args.n * len(args.variants) * (2 if args.kinds == "both" else 1)
    print(f"{len(results)} of {n_wanted} targets finished")
    if not results:
        return 1
    # table like Tab. 2: method x (neutral, expression), per variant
    rows = []
    sr_steps = steps_run(results)
    print(f"\nmean per-vertex correspondence error on the face (mm, mean +- std over targets); SR steps {sr_steps}")
    hdr = (f"{'variant':8s} {'method':20s} {'neutral':>16s} {'expressions':>16s} {'s2t':>7s} {'s2t skin':>9s} {'t2s':>7s} "
           f"{'lmk':>7s} {'folds':>6s} {'sec':>7s}")
    print(hdr)
    summary = {}
    for variant in args.variants:
        for method in args.methods:
            cells = {}
            for expr in (False, True):
                rs = [r["methods"][method] for r in results if r["variant"] == variant and r["expression"] == expr
                      and method in r["methods"]]
                if rs:
                    v = np.array([x["corr_face_mean"] for x in rs])
                    cells[expr] = (v.mean(), v.std(), len(v))
            allr = [r["methods"][method] for r in results if r["variant"] == variant and method in r["methods"]]
            if not allr:
                continue
            s2t = np.mean([x["s2t_mean"] for x in allr])
            t2s = np.mean([x["t2s_mean"] for x in allr])
            # targets from before the whole-skin distance was recorded have none
            skin = [x["s2t_skin_mean"] for x in allr if "s2t_skin_mean" in x]
            s2t_skin = float(np.mean(skin)) if skin else float("nan")
            # and from before stop 32 no folds
            folds = [x["folded_faces"] for x in allr if "folded_faces" in x]
            fold_cell = f"{np.mean(folds):6.1f}" if folds else f"{'-':>6s}"
            lmk = np.mean([x["landmark_mean"] for x in allr])
            sec = np.median([x["seconds"] for x in allr])
            fmt = lambda c: f"{c[0]:.3f} +- {c[1]:.3f}" if c else "-"  # noqa: E731
            print(f"{variant:8s} {LABELS[method]:20s} {fmt(cells.get(False)):>16s} {fmt(cells.get(True)):>16s} "
                  f"{s2t:7.3f} {s2t_skin:9.3f} {t2s:7.3f} {lmk:7.2f} {fold_cell} {sec:7.0f}")
            summary[f"{variant}/{method}"] = {
                "neutral_mean_mm": cells.get(False, (np.nan,))[0], "expression_mean_mm": cells.get(True, (np.nan,))[0],
                "neutral_std_mm": cells.get(False, (0, np.nan))[1], "expression_std_mm": cells.get(True, (0, np.nan))[1],
                "n_targets": len(allr),
                "corr_face_median_mm": float(np.median([x["corr_face_median"] for x in allr])),
                "s2t_mean_mm": s2t, "s2t_skin_mean_mm": s2t_skin, "s2t_skin_n_targets": len(skin),
                "t2s_mean_mm": t2s, "landmark_mean_mm": lmk, "median_seconds": sec,
                "folded_faces_mean": float(np.mean(folds)) if folds else float("nan"), "folded_faces_n_targets": len(folds),
            }
            rows.append(summary[f"{variant}/{method}"])
    for variant in args.variants:
        for ours in ("sr",) + DERIVED:
            # on the targets that have both (a derived method may be missing on older targets)
            both = [r for r in results if r["variant"] == variant and ours in r["methods"] and "nricp" in r["methods"]]
            ratio = {}
            for key, expr in (("neutral_mean_mm", False), ("expression_mean_mm", True)):
                rs = [r for r in both if r["expression"] == expr]
                if rs:
                    ratio[key] = float(np.mean([r["methods"][ours]["corr_face_mean"] for r in rs])
                                       / np.mean([r["methods"]["nricp"]["corr_face_mean"] for r in rs]))
            if len(ratio) == (1 if variant.startswith("mh_") else 2):
                ratio["n_targets"] = len(both)
                summary[f"{variant}/{ours}_over_nricp"] = ratio
                print(f"{variant}: {LABELS[ours]} / NR-ICP face correspondence on the {len(both)} targets with both: "
                      + ", ".join(f"{k.split('_')[0]} {v:.2f}" for k, v in ratio.items() if k != "n_targets")
                      + (" (an oracle: the truth was its start)" if ours in ORACLES else " (target <= 0.33)"))
    # MakeHuman: the same registrations against the second ground truth (the older NR-ICP map)
    for variant in [v for v in args.variants if v.startswith("mh_")]:
        cells = {}
        for method in args.methods:
            v = [r["methods"][method]["corr_face_mean_vs_nricp_map"] for r in results
                 if r["variant"] == variant and method in r["methods"]]
            if v:
                cells[method] = float(np.mean(v))
        if cells:
            summary[f"{variant}/vs_nricp_map"] = cells
            print(f"{variant}, ground truth = the older NR-ICP map instead (face correspondence, mm): "
                  + "; ".join(f"{LABELS[m]} {c:.2f}" for m, c in cells.items()))
    # MakeHuman: each method against its own map (its result on hm08's base, carried by MakeHuman's modifiers)
    own, own_per_vertex = own_map_scores(template, results, cache, args.methods) if mh_asked else ({}, {})
    for method in ("sr", "sr_refine", "nricp"):  # where MakeHuman's modifiers and each method's own map part
        if method in own_per_vertex:
            summary[f"heatmap_mh_own_map_{method}_mean_mm"] = paint_errors(
                template, own_per_vertex[method], out / f"heatmap_mh_own_map_{method}.png", args.heatmap_vmax)
    if mh_asked and not own:
        print(f"MakeHuman, each method against its own map: {MH_BASE} is not finished (another process, or rerun)")
    for variant, per in own.items():
        common = set.intersection(*(set(v) for v in per.values()))
        cells = {m: float(np.mean([per[m][t] for t in common])) for m in per} if common else {}
        summary[f"{variant}/vs_own_map"] = {"n_targets": len(common), "face_mean_mm": cells, "per_target": per}
        ratio = (f"; {LABELS['sr_refine']} / NR-ICP {cells['sr_refine'] / cells['nricp']:.2f}"
                 if {"sr_refine", "nricp"} <= cells.keys() else "")
        print(f"{variant}, each method against its own map (its result on hm08's base mesh carried onto the "
              f"{len(common)} targets with all by MakeHuman's modifiers; no committed map; face, mm): "
              + "; ".join(f"{LABELS[m]} {c:.2f}" for m, c in cells.items()) + ratio)
    # the targets that have every method (sr_proj is missing on targets run before it existed)
    paired = [r for r in results if all(m in r["methods"] for m in args.methods)]
    if paired and len(paired) < len(results):
        print(f"\nthe {len(paired)} targets with every method (mm: face correspondence / scan->template "
              f"whole skin / template->scan):")
        for variant in args.variants:
            rs = [r for r in paired if r["variant"] == variant]
            if not rs:
                continue
            cells = {}
            for method in args.methods:
                ms = [r["methods"][method] for r in rs]
                cells[method] = {k: float(np.mean([x[k] for x in ms]))
                                 for k in ("corr_face_mean", "s2t_skin_mean", "t2s_mean")}
            summary[f"{variant}/paired"] = {"n_targets": len(rs), **cells}
            print(f"  {variant} ({len(rs)}): " + "; ".join(
                f"{LABELS[m]} {c['corr_face_mean']:.2f} / {c['s2t_skin_mean']:.3f} / {c['t2s_mean']:.3f}"
                for m, c in cells.items()))
    # the ICP results whose landmark pairs were asked to be weighed but were not (landmarks the correction did
    # not apply to), and those that do not say (cached before stop 38)
    for method in ICP_METHODS:
        made = {r["name"]: (r["methods"][method].get("refine_landmarks") or {}) for r in results
                if method in r["methods"]}
        asked = {k: v for k, v in made.items() if v.get("point_weights")}
        if asked:
            unweighed = sorted(k for k, v in asked.items() if v.get("point_weights_used") is False)
            unsaid = sum("point_weights_used" not in v for v in asked.values())
            summary[f"{method}/point_weights"] = {"asked": len(asked), "not_used": unweighed, "not_recorded": unsaid}
            print(f"{LABELS[method]}: point weights asked for on {len(asked)} targets, not used on "
                  f"{len(unweighed)}{' (' + ', '.join(unweighed) + ': landmarks not corrected)' if unweighed else ''}"
                  f"{f', not recorded on {unsaid} (cached before it was)' if unsaid else ''}")
    # heat-maps and landmark errors per source: ICT-FaceKit (exact ground truth), MakeHuman (a map's)
    for prefix, group in (("", [r for r in results if not r["variant"].startswith("mh_")]),
                          ("mh_", [r for r in results if r["variant"].startswith("mh_")])):
        for method in ("sr", "sr_refine", "nricp", "gt_refine"):
            if method in args.methods and any(method in r["methods"] for r in group):
                hm = heatmap(template, group, method, out / f"heatmap_{prefix}{method}.png", args.heatmap_vmax)
                if method != "nricp":
                    summary[f"heatmap_{prefix}{method}_mean_mm"] = hm
        if not group:
            continue
        if args.landmarks == "gt":  # every method had the ground truth's landmarks: there is no error to report
            print(f"{'MakeHuman ' if prefix else ''}landmarks: the ground truth's (--landmarks gt)")
            continue
        # per-landmark error of the automatic landmarks (the same for every method), by FaceMesh group
        per = np.array([r["methods"][next(iter(r["methods"]))]["landmark_per_point_mm"] for r in group])
        per = np.where(per < 0, np.nan, per)
        with warnings.catch_warnings():  # a point without ground truth on every target: NaN
            warnings.simplefilter("ignore", RuntimeWarning)
            groups = {k: float(np.nanmean(per[:, [i for i in v if i < 468]]))
                      for k, v in template.landmark_groups.items() if any(i < 468 for i in v)}
        summary[f"{prefix}auto_landmark_error_mm"] = {"mean": float(np.nanmean(per)),
                                                     "median": float(np.nanmedian(per)), "groups": groups}
        print("%sautomatic landmark error vs ground truth (mm): mean %.2f, median %.2f; by group: %s" % (
            "MakeHuman " if prefix else "", np.nanmean(per), np.nanmedian(per),
            ", ".join(f"{k} {v:.2f}" for k, v in groups.items())))
    meta = {"steps": args.steps, "sr_steps_run": sr_steps, "refine": args.refine, "landmarks": args.landmarks,
            "template_landmarks": args.template_landmarks, "w_def": args.w_def,
            "refine_landmarks": {**_icp_groups(args), "weight": args.refine_landmark_weight},
            "refine_prior": args.refine_prior,
            "template_landmark_max_offset_mm": None if args.all_template_landmarks else 10.0,
            "refine_steps": args.refine_steps, "prior": not args.no_prior,
            "dropped_landmark_groups": args.drop_landmarks, "first_target": args.start,
            "sr_options": _sr_options(args) or "register() defaults",
            # the detector renders' lighting, per target (those from before it was recorded had the
            # renderer's default upper-left key and right fill)
            "landmark_lights": dict(Counter(r["landmarks"].get("lights", OLD_LIGHTS) for r in results)),
            # the learned landmark correction, per target (targets from before stop 23 were not corrected)
            "landmark_correction": dict(Counter("applied" if r["landmarks"].get("correction", {}).get("applied")
                                                else "not applied" for r in results)),
            "heatmap_vmax_mm": args.heatmap_vmax,
            "threads": args.threads, "n_per_cell": args.n, "cpu_count": os.cpu_count()}
    (out / "registration.json").write_text(json.dumps({"meta": meta, "summary": summary}, indent=1, default=float))
    print(f"wrote {out / 'registration.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

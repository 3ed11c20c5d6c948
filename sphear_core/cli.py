"""The ``sphear`` command line.

    sphear info                       installed model components, versions and dims
    sphear template-sheet --out F     render the template contact sheet (PNG)
    sphear template-check             validate the template (topology, UVs, rig, landmarks)
    sphear template-landmarks         rebuild the template's FaceMesh-consistent landmarks
    sphear landmark-correction --work D   rebuild the learned correction of the automatic landmarks
    sphear register --scan S --out D  register the template to a scan (or a folder of scans)
    sphear data geometry --out D      make G's training set from ICT-FaceKit and MakeHuman (resumable)
    sphear train geometry --data D --out M   train G (resumable from checkpoints)
    sphear sample --n 16 --out D      sample heads from G: OBJ/PLY/GLB meshes and a contact sheet
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import logging
import sys
from pathlib import Path

import sphear_core


def _has(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def cmd_info(args) -> int:
    from sphear_core.template.template import load_template

    t = load_template(args.template)
    rows = [("sphear", sphear_core.__version__, "")]
    rows.append(("template", f"format {t.meta.get('format_version', 1)}",
                 f"{t.n_vertices} vertices ({t.n_skin_vertices} skin), {len(t.faces)} faces, {t.n_joints} joints, "
                 f"478+68 landmarks, hash {t.hash[:12]}"))
    for name, path, what in _model_components():
        rows.append((name, "installed" if path else "not installed", what))
    for mod, label in (("torch", "torch (training, registration, fitting)"), ("mediapipe", "mediapipe (FaceMesh)"),
                       ("bpy", "bpy (Blender)")):
        if _has(mod):
            import importlib.metadata as md

            try:
                ver = md.version({"bpy": "bpy", "torch": "torch", "mediapipe": "mediapipe"}[mod])
            except md.PackageNotFoundError:
                ver = "?"
            rows.append((label, ver, ""))
        else:
            rows.append((label, "not installed", ""))
    if args.json:
        print(json.dumps([{"component": a, "version": b, "dims": c} for a, b, c in rows], indent=1))
    else:
        w = max(len(r[0]) for r in rows)
        for a, b, c in rows:
            print(f"{a:<{w}}  {b:<16} {c}")
    return 0


def _model_components():
    """(name, path or None, description) for each model component the package may ship."""
    assets = Path(sphear_core.__file__).resolve().parent / "assets"
    out = []
    for name, rel, what in (("geometry G", "geometry/geometry.npz", "shape/expression decoders"),
                            ("appearance T", "appearance/appearance.npz", "albedo/normal generators"),
                            ("hair H", "hair/hair.npz", "strand generator"),
                            ("landmark correction", "registration/landmark_correction.npz",
                             "learned correction of the automatic landmarks")):
        p = assets / rel
        if p.is_file():
            from sphear_core.io.modelfile import read_header

            h = read_header(p)
            what = ", ".join(f"{k}={v}" for k, v in h.get("dims", {}).items()) or what
            out.append((name, p, what))
        else:
            out.append((name, None, what))
    return out


def cmd_template_sheet(args) -> int:
    from sphear_core.io.png import write_png
    from sphear_core.template.sheet import template_contact_sheet
    from sphear_core.template.template import load_template

    t = load_template(args.template)
    out = write_png(args.out, template_contact_sheet(t, size=args.size))
    print(f"wrote {out}")
    return 0


def cmd_template_check(args) -> int:
    from sphear_core.template.report import template_report
    from sphear_core.template.template import load_template

    rep = template_report(load_template(args.template), landmarks=not args.no_landmarks, shared=args.shared)
    print(json.dumps(rep, indent=1))
    return 0 if rep.get("ok", False) else 1


def cmd_template_landmarks(args) -> int:
    from sphear_core.landmarks.template_facemesh import (
        ASSET,
        compute_template_facemesh_landmarks,
        save_template_facemesh_landmarks,
    )
    from sphear_core.template.template import load_template

    tpl = load_template(args.template)
    lm = compute_template_facemesh_landmarks(tpl)
    out = save_template_facemesh_landmarks(args.out or ASSET, tpl, lm)
    print(f"wrote {out}: {int(lm.valid.sum())} of {len(lm.valid)} landmarks for template {tpl.hash[:12]}")
    return 0


def cmd_landmark_correction(args) -> int:
    from sphear_core.landmarks.correction import (
        ASSET,
        TRAIN_COUNTS,
        build_correction,
        fit_training_scans,
        load_correction,
        original_scans,
        save_correction,
    )
    from sphear_core.template.template import load_template

    tpl = load_template(args.template)
    if args.from_model:
        old = load_correction(tpl, args.from_model)
        P, G = original_scans(old)  # without the mirror images a model fitted with them holds
        info = {k: old.info[k] for k in ("heads", "first_index", "source") if k in old.info}
        model = fit_training_scans(tpl, P, G, mirror=not args.no_mirror,
                                   info={**info, "refitted_from": Path(args.from_model).name})
    else:  # argparse requires one of --work and --from-model, never both
        model = build_correction(tpl, args.work, counts={v: getattr(args, v) for v in TRAIN_COUNTS},
                                 mirror=not args.no_mirror, progress=print)
    out = save_correction(args.out or ASSET, tpl, model)
    cv = model.info["cross_validation_mm"]
    mirrored = " and their mirror images" if model.info["mirrored"] else ""
    print(f"wrote {out}: {len(model.points)} points, {model.info['scans']} heads{mirrored}; held-out landmark "
          f"error {cv['as detected']:.3f} mm as detected, {cv[str(model.info['ridge'])]:.3f} mm corrected")
    return 0


def cmd_register(args) -> int:
    from tqdm import tqdm

    from sphear_core.registration.pipeline import SCAN_SUFFIXES, register_file, register_folder
    from sphear_core.template.template import load_template

    template = None if args.template in (None, "default") else load_template(args.template)
    scan = Path(args.scan)
    kw = dict(template=template, landmarks=args.landmarks, steps=args.steps, seed=args.seed, device=args.device,
              refine_landmarks="none" if args.no_refine else args.refine,
              template_landmarks=args.template_landmarks, project=args.project, orientation=args.orientation,
              units=args.units,
              refine_iterations=args.refine_iterations, refine_prior=args.refine_prior,
              refine_landmark_weight=args.refine_landmark_weight, use_colors=args.colors,
              **refine_landmark_options(args),
              landmark_correction=not args.no_landmark_correction)
    if args.adaptive is not None:
        kw["adaptive_sampling"] = args.adaptive
    if args.lr_warmup is not None:
        kw["lr_warmup"] = args.lr_warmup
    if args.paper:
        # the paper's registration: auto landmarks refined through the scan's embedding (eq. 7) against the
        # template's defined points, training from random weights with its loss and sampling, R as it is
        kw.update(prior=None, w_def=0.0, adaptive_sampling=0.0, lr_warmup=0, refine_iterations=0, project="none",
                  refine_landmarks="embedding", template_landmarks="defined", landmark_correction=False)
    if scan.is_dir():
        n = sum(1 for p in scan.iterdir() if p.suffix.lower() in SCAN_SUFFIXES)
        print(f"registering {n} scans from {scan} into {args.out} (finished ones are skipped)")
        for row in register_folder(scan, args.out, **kw):
            print(f"  {row['scan']}: {row['status']}")
        return 0
    bar = tqdm(total=args.steps, desc=f"register {scan.name}", unit="step")

    def progress(step, steps, losses):
        bar.n = step
        bar.set_postfix({k: f"{v:.3g}" for k, v in list(losses.items())[:3]})
        bar.refresh()

    reg = register_file(scan, args.out, progress_callback=progress,
                        stage_callback=lambda text: bar.set_description_str(f"register {scan.name}: {text}"), **kw)
    bar.close()
    m = reg.metrics
    print(f"wrote {args.out}: template->scan {m['template_to_scan_mm']['mean']:.3f} mm, "
          f"scan->template {m['scan_to_template_mm']['mean']:.3f} mm (median {m['scan_to_template_mm']['median']:.3f}; "
          f"to the whole written mesh {m['scan_to_written_mesh_mm']['mean']:.3f}), {m['seconds']:.0f} s")
    for note in reg.report.notes:
        print(f"  note: {note}")
    return 0


def _group_weight(text: str) -> tuple[str, float]:
    """``GROUP:NUMBER`` from the command line, as (group, number)."""
    name, sep, value = text.partition(":")
    try:
        number = float(value)
    except ValueError:
        number = None
    if not sep or not name or number is None:
        raise argparse.ArgumentTypeError(f"expected GROUP:NUMBER (e.g. lips:1), got {text!r}")
    return name, number


def add_refine_landmark_arguments(p: argparse.ArgumentParser) -> None:
    """``--refine-landmark-groups`` and ``--refine-landmark-robust``, the ICP's landmark groups and robust
    scales, as ``sphear register`` and ``benchmarks/registration.py`` take them (read by
    :func:`refine_landmark_options`)."""
    from sphear_core.registration.pipeline import REFINE_LANDMARK_GROUPS, REFINE_LANDMARK_ROBUST

    p.add_argument("--refine-landmark-groups", nargs="+", type=_group_weight, default=None, metavar="GROUP:WEIGHT",
                   help="the ICP's landmark groups and their weights relative to --refine-landmark-weight (default "
                        + " ".join(f"{g}:{w:g}" for g, w in REFINE_LANDMARK_GROUPS.items()) + "; others: the rest of "
                        "the face mesh)")
    p.add_argument("--refine-landmark-robust", nargs="*", type=_group_weight, default=None, metavar="GROUP:MM",
                   help="the groups whose ICP landmarks are down-weighted the farther they stay off, and the distance "
                        "in mm at which that halves their weight (default: "
                        + (" ".join(f"{g}:{s * 1e3:g}" for g, s in REFINE_LANDMARK_ROBUST.items()) or "none")
                        + "; given with no groups: none)")
    p.add_argument("--no-refine-landmark-reliability", action="store_true",
                   help="weigh every corrected automatic landmark in the ICP as its group does, not also by how well "
                        "the landmark correction places it on held-out heads")


def refine_landmark_options(args) -> dict:
    """register()'s ``refine_landmark_groups`` ({group: weight}), ``refine_landmark_robust``
    ({group: scale in m}, from the command line's mm) and ``refine_landmark_reliability`` from
    :func:`add_refine_landmark_arguments`' options; None where not given (register()'s defaults)."""
    groups, robust = args.refine_landmark_groups, args.refine_landmark_robust
    return {"refine_landmark_groups": None if groups is None else dict(groups),
            "refine_landmark_robust": None if robust is None else {g: mm * 1e-3 for g, mm in robust},
            "refine_landmark_reliability": not args.no_refine_landmark_reliability}


def _forward(fn_name: str):
    """A sub-command whose options live in :mod:`sphear_core.geometry.cli` (it parses the rest of the line)."""

    def run(args) -> int:
        from sphear_core.geometry import cli as geometry_cli

        rest = list(args.rest)
        return getattr(geometry_cli, fn_name)(rest[1:] if rest[:1] == ["--"] else rest)

    return run


def build_parser() -> argparse.ArgumentParser:
    # register()'s defaults, for the help (a light import: numpy, no torch)
    from sphear_core.registration.nricp import PRIORS
    from sphear_core.registration.pipeline import (
        ADAPTIVE_SAMPLING,
        LR_WARMUP_MAX,
        REFINE_ITERATIONS,
        REFINE_LANDMARK_GROUPS,
        REFINE_LANDMARK_WEIGHT,
        REFINE_PRIOR,
    )

    ap = argparse.ArgumentParser(prog="sphear", description="SPHEAR: a complete statistical 3D head model")
    ap.add_argument("-v", "--verbose", action="store_true", help="log progress")
    ap.add_argument("--version", action="version", version=f"sphear {sphear_core.__version__}")
    from sphear_core.landmarks.correction import TRAIN_COUNTS

    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("info", help="print the installed model components, versions and dims")
    p.add_argument("--template", default=None, help="template file (default: embedded)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_info)
    p = sub.add_parser("template-sheet", help="render the template contact sheet (PNG)")
    p.add_argument("--out", required=True, help="output PNG path")
    p.add_argument("--size", type=int, default=512, help="pixels per view (default 512)")
    p.add_argument("--template", default=None)
    p.set_defaults(func=cmd_template_sheet)
    p = sub.add_parser("template-check", help="validate the template and print a JSON report")
    p.add_argument("--template", default=None)
    p.add_argument("--shared", default=None, help="../shared/data, for the 68-landmark check against ICT")
    p.add_argument("--no-landmarks", action="store_true", help="skip the FaceMesh render-and-detect check")
    p.set_defaults(func=cmd_template_check)
    p = sub.add_parser("template-landmarks", help="(re)build the template's FaceMesh-consistent landmarks "
                       "(the template side of automatic registration)")
    p.add_argument("--template", default=None)
    p.add_argument("--out", default=None, help="default: the committed asset")
    p.set_defaults(func=cmd_template_landmarks)
    p = sub.add_parser("landmark-correction", help="(re)build the learned correction of the automatic landmarks "
                       "from random ICT-FaceKit heads (about 20 s per head)")
    p.add_argument("--template", default=None)
    for variant, n in TRAIN_COUNTS.items():
        p.add_argument(f"--{variant}", type=int, default=n, help=f"{variant} heads per kind (neutral, expression); "
                       f"default {n}")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--work", default=None, help="folder for the training heads' landmarks (resumable)")
    src.add_argument("--from-model", default=None, help="refit from the training scans a model file holds "
                   "(landmark_correction.original_scans: those of a model fitted with mirror images without them) "
                   "instead of rendering them")
    p.add_argument("--no-mirror", action="store_true",
                   help="train on the heads as they are only, not also on their mirror images")
    p.add_argument("--out", default=None, help="default: the committed asset")
    p.set_defaults(func=cmd_landmark_correction)
    p = sub.add_parser("register", help="register the template to a scan (or a folder of scans, resumable)")
    p.add_argument("--scan", required=True, help="scan file (.obj .ply .glb .gltf .stl) or a folder of them")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--template", default="default", help="template file, or 'default'")
    p.add_argument("--landmarks", default="auto", help="'auto' (render + FaceMesh + triangulate) or a (478, 3) .npy")
    p.add_argument("--steps", type=int, default=10000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--refine", default="snap", choices=("snap", "embedding", "none"),
                   help="how auto landmarks go onto the scan: closest point (default), the paper's eq. 7 "
                        "refinement through the scan's sphere embedding, or the plain triangulation")
    p.add_argument("--no-refine", action="store_true", help="same as --refine none")
    p.add_argument("--colors", action="store_true",
                   help="show the scan's vertex colours or texture in the automatic landmarks' renders (off by "
                        "default: the template side is found on untextured renders, and colour on the scan side "
                        "alone raised the landmark error on the benchmark; see docs/registration.md)")
    p.add_argument("--units", default="auto", choices=("auto", "m", "dm", "cm", "mm", "in"),
                   help="the scan's units (default auto: m, dm, cm or mm from its size; inches are never guessed)")
    p.add_argument("--orientation", default="auto", choices=("auto", "given"),
                   help="auto (default): when the automatic landmarks' views (+Y up, face toward +Z) find no face, "
                        "try the other 23 axis-aligned orientations (a Z-up scan, ...), and render a face tilted more than 15 "
                        "degrees again upright; given: render the scan as it is")
    p.add_argument("--template-landmarks", default="auto", choices=("auto", "facemesh", "defined"),
                   help="template side of the landmark loss: FaceMesh's view of the template (cancels the "
                        "detector's offsets), the defined 478 points, or auto (facemesh for auto landmarks)")
    p.add_argument("--project", default="scan", choices=("scan", "none"),
                   help="snap the result onto the scan where it is within 2 mm (default), or keep the "
                        "embedding's surface as it is")
    p.add_argument("--refine-iterations", type=int, default=REFINE_ITERATIONS,
                   help=f"rounds of (point-to-plane) non-rigid ICP from the registration before the projection (default "
                        f"{REFINE_ITERATIONS}; not in the paper: takes out the embedding's local folds and blur; 0 "
                        "with --project none gives the paper's R = g(f(V_t, c_t), c_s))")
    p.add_argument("--refine-prior", choices=PRIORS, default=REFINE_PRIOR,
                   help=f"the non-rigid ICP's smoothness prior (default {REFINE_PRIOR}): rigid: alike deformation "
                        "gradients of neighbouring triangles, each pulled to its nearest rotation; deformation: the same, "
                        "each pulled to the identity; laplacian: the template's uniform-Laplacian coordinates")
    p.add_argument("--refine-landmark-weight", type=float, default=REFINE_LANDMARK_WEIGHT,
                   help=f"weight of the non-rigid ICP's pull of the template's landmarks to the scan's (default "
                        f"{REFINE_LANDMARK_WEIGHT}, times each group's: "
                        + ", ".join(f"{g} {w:g}" for g, w in REFINE_LANDMARK_GROUPS.items())
                        + "; a skin vertex's pull to the scan is 1; 0 leaves the term out)")
    add_refine_landmark_arguments(p)
    p.add_argument("--adaptive", type=float, default=None,
                   help=f"fraction of each step's surface samples drawn where the error is (default "
                        f"{ADAPTIVE_SAMPLING}; not in the paper, 0 = its plain area-uniform sampling)")
    p.add_argument("--lr-warmup", type=int, default=None,
                   help=f"linear learning-rate warm-up steps (default min({LR_WARMUP_MAX}, steps/4); not in the "
                        "paper, 0 = none)")
    p.add_argument("--no-landmark-correction", action="store_true",
                   help="keep the automatic landmarks as detected (default: corrected by the committed model of what "
                        "FaceMesh reads wrong about a face's shape; not in the paper, see docs/registration.md)")
    p.add_argument("--paper", action="store_true",
                   help="the paper's registration exactly: auto landmarks refined through the scan's embedding "
                        "(eq. 7) and matched to the template's defined points, random initial weights (no template "
                        "prior), its loss (no deformation term), plain sampling, no warm-up, no ICP refinement, no "
                        "projection; overrides the options above")
    p.set_defaults(func=cmd_register)
    for name, target, fn, text in (("data", "geometry", "make_data_main", "make a model's training data"),
                                   ("train", "geometry", "train_geometry_main", "train a model component"),
                                   ("sample", None, "sample_main", "sample random heads from G (meshes + contact sheet)")):
        p = sub.add_parser(name, help=text + (f" ('{name} {target} --help' for its options)" if target else
                                               " ('sample --help' for its options)"), add_help=False)
        if target:
            p.add_argument("what", choices=[target], help=f"which component ({target})")
        p.add_argument("rest", nargs=argparse.REMAINDER, help="options of the sub-command")
        p.set_defaults(func=_forward(fn))
    return ap


_FORWARDED = (("sample",), ("train", "geometry"), ("data", "geometry"))


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    for words in _FORWARDED:  # their options (and --help) belong to sphear_core.geometry.cli
        if tuple(argv[: len(words)]) == words:
            argv = [words[0]] + ([words[1]] if len(words) > 1 else []) + ["--"] + argv[len(words):]
            break
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(message)s")
    from sphear_core.errors import SphearError

    try:
        return int(args.func(args) or 0)
    except SphearError as exc:
        print(f"sphear: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())

"""The ``sphear`` command line.

    sphear info                       installed model components, versions and dims
    sphear template-sheet --out F     render the template contact sheet (PNG)
    sphear template-check             validate the template (topology, UVs, rig, landmarks)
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
                            ("hair H", "hair/hair.npz", "strand generator")):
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


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="sphear", description="SPHEAR: a complete statistical 3D head model")
    ap.add_argument("-v", "--verbose", action="store_true", help="log progress")
    ap.add_argument("--version", action="version", version=f"sphear {sphear_core.__version__}")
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
    return ap


def main(argv=None) -> int:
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

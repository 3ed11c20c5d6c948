"""Stage and build the SPHEAR extension zip with Blender's own extension tool.

    python -m blender_addon.build --out DIR [--manifest PATH] [--blender-ext PATH]

Stages ``blender_addon`` (minus build-time files) as the extension package, copies
``sphear_core`` (sources, ``py.typed`` and the model files under ``assets/``) into
``_vendor/``, puts the repository's ``blender_manifest.toml`` at the root, then runs the
tool's ``validate`` and ``build`` (``bl_pkg/cli/blender_ext.py``, shipped with the bpy wheel
and with Blender) with Blender's list of valid tags, and validates the zip it wrote.
The zip needs only NumPy at run time, which Blender bundles.
"""

from __future__ import annotations

import argparse
import glob
import importlib.util
import logging
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

log = logging.getLogger(__name__)

ADDON_DIR = Path(__file__).resolve().parent
REPO = ADDON_DIR.parent
CORE_DIR = REPO / "sphear_core"
MANIFEST = REPO / "blender_manifest.toml"
# build-time only: not part of the installed extension
ADDON_EXCLUDE = {"build.py", "render.py"}
IGNORE = shutil.ignore_patterns("__pycache__", "*.pyc", "*.pyo", ".*", "*.tmp")


class BuildError(RuntimeError):
    """The extension tool refused the package (its message says why) or could not be found."""


def find_blender_ext() -> Path:
    """``blender_ext.py`` from the bpy wheel (or $SPHEAR_BLENDER_EXT), without importing bpy."""
    env = os.environ.get("SPHEAR_BLENDER_EXT")
    if env:
        return Path(env)
    spec = importlib.util.find_spec("bpy")
    roots = list(spec.submodule_search_locations or []) if spec else []
    if spec and spec.origin:
        roots.append(os.path.dirname(spec.origin))
    for root in roots:
        hits = sorted(glob.glob(os.path.join(root, "*", "scripts", "addons_core", "bl_pkg", "cli", "blender_ext.py")))
        if hits:
            return Path(hits[-1])
    raise BuildError("Blender's extension tool (bl_pkg/cli/blender_ext.py) not found: install the bpy wheel "
                     "or set SPHEAR_BLENDER_EXT")


def valid_tags_file(blender_ext: Path) -> Path | None:
    """Blender's own tag list (``_bpy_internal/extensions/tags.py``), as ``blender -c extension`` uses."""
    scripts = blender_ext.parents[3]
    tags = scripts / "modules" / "_bpy_internal" / "extensions" / "tags.py"
    return tags if tags.is_file() else None


def stage(dest: Path, manifest: Path = MANIFEST) -> Path:
    """Write the extension's source tree to ``dest`` (created; must not exist)."""
    dest.mkdir(parents=True)
    for item in sorted(ADDON_DIR.iterdir()):
        if item.name in ADDON_EXCLUDE or item.name.startswith((".", "__pycache__")):
            continue
        if item.is_dir():
            shutil.copytree(item, dest / item.name, ignore=IGNORE)
        elif item.suffix == ".py":
            shutil.copy2(item, dest / item.name)
    shutil.copy2(manifest, dest / "blender_manifest.toml")
    shutil.copytree(CORE_DIR, dest / "_vendor" / "sphear_core", ignore=IGNORE)
    return dest


def _run(tool: Path, *args: str) -> str:
    cmd = [sys.executable, str(tool), *args]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    text = (out.stdout + out.stderr).strip()
    if out.returncode != 0:
        raise BuildError(f"{' '.join(args[:1])} failed:\n{text}")
    return text


def build(out_dir, *, manifest: Path = MANIFEST, blender_ext: Path | None = None,
          keep_stage: bool = False) -> Path:
    """Stage, validate and build the extension into ``out_dir``; return the zip's path."""
    tool = Path(blender_ext) if blender_ext else find_blender_ext()
    if not tool.is_file():
        raise BuildError(f"{tool}: extension tool not found")
    tags = valid_tags_file(tool)
    tag_args = ["--valid-tags", str(tags)] if tags else []
    out_dir = Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="sphear-ext-"))
    try:
        src = stage(tmp / "sphear", Path(manifest))
        _run(tool, "validate", *tag_args, str(src))
        before = set(out_dir.glob("*.zip"))
        text = _run(tool, "build", *tag_args, "--source-dir", str(src), "--output-dir", str(out_dir))
        made = sorted(set(out_dir.glob("*.zip")) - before) or sorted(out_dir.glob("sphear-*.zip"))
        zips = [p for p in made if p.name in text] or made
        if not zips:
            raise BuildError(f"build reported success but wrote no zip into {out_dir}:\n{text}")
        _run(tool, "validate", *tag_args, str(zips[-1]))
        return zips[-1]
    finally:
        if keep_stage:
            log.info("staged tree kept at %s", tmp)
        else:
            shutil.rmtree(tmp, ignore_errors=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m blender_addon.build", description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="folder for the zip")
    ap.add_argument("--manifest", default=str(MANIFEST), help="manifest to package (default: the repository's)")
    ap.add_argument("--blender-ext", default=None, help="path to blender_ext.py (default: from the bpy wheel)")
    ap.add_argument("--keep-stage", action="store_true", help="keep the staged source tree")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        path = build(args.out, manifest=Path(args.manifest), blender_ext=args.blender_ext, keep_stage=args.keep_stage)
    except BuildError as exc:
        sys.stderr.write(f"{exc}\n")
        return 1
    sys.stdout.write(f"{path}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

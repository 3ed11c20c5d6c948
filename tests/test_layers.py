"""Layer rules: sphear_core imports without bpy (and without torch), and the CLI works."""

from __future__ import annotations

import subprocess
import sys

CODE = """
import sys
sys.modules['bpy'] = None
sys.modules['mathutils'] = None
import sphear_core, sphear_core.template.template, sphear_core.io.modelfile, sphear_core.geometry
import sphear_core.render, sphear_core.ops, sphear_core.cli
from sphear_core.template.template import load_template
t = load_template()
assert 'torch' not in sys.modules, 'sphear_core must not import torch eagerly'
print(t.n_vertices)
"""


def test_core_imports_without_bpy_or_torch():
    out = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert int(out.stdout.strip()) > 10000


def test_sphear_info_lists_components():
    out = subprocess.run([sys.executable, "-m", "sphear_core.cli", "info"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "template" in out.stdout and "15 joints" in out.stdout and "geometry" in out.stdout
    assert "landmark correction" in out.stdout and "n_train=" in out.stdout


def test_template_sheet_writes_a_png(tmp_path):
    from sphear_core.cli import main
    from sphear_core.io.png import read_png

    p = tmp_path / "sheet.png"
    assert main(["template-sheet", "--out", str(p), "--size", "160"]) == 0
    img = read_png(p)
    assert img.shape[1] > 600 and img.shape[2] == 3
    assert img.std() > 20  # not blank


def test_library_never_prints():
    import ast
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "sphear_core"
    allowed = {"cli.py", "build.py", "source_maps.py"}  # command-line entry points
    offenders = []
    for f in root.rglob("*.py"):
        if f.name in allowed:
            continue
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "print":
                offenders.append(f"{f.relative_to(root)}:{node.lineno}")
    assert not offenders, offenders


def test_no_global_random_state():
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    pat = re.compile(r"np\.random\.(seed|rand|randn|randint|random|normal|uniform|choice|shuffle)\(|torch\.manual_seed\(|random\.seed\(")
    offenders = []
    for d in ("sphear_core", "blender_addon", "generators"):
        for f in (root / d).rglob("*.py"):
            for i, line in enumerate(f.read_text().splitlines(), 1):
                if pat.search(line):
                    offenders.append(f"{f.relative_to(root)}:{i}")
    assert not offenders, offenders

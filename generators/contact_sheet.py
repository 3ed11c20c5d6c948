"""Contact sheet of a generated dataset: per sample the render with its landmarks, the
segmentation, the dense template-coordinate map and the normals (NumPy only).

    python generators/contact_sheet.py --data DIR --out sheet.png [--indices 0 1 2 ...] [--count 16] [--tile 160] [--cols 2]

Each sample is a row of four maps: the RGB with the 478 landmarks (green visible, red
self-occluded) and the 68 iBUG points (yellow); the segmentation in the class colours
(``generators.labels.CLASS_COLORS``); the dense template coordinates (x, y, z mapped to R, G, B
over the template's bounding box); the camera-space normals (x right, y up, z toward the viewer
mapped to R, G, B).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

_REPO = Path(__file__).resolve().parents[1]
if str(_REPO) not in sys.path:
    sys.path.insert(0, str(_REPO))

from generators import outputs as O  # noqa: E402
from generators.exr import read_exr  # noqa: E402
from generators.labels import CLASS_COLORS  # noqa: E402
from sphear_core.io.png import read_png, write_png  # noqa: E402
from sphear_core.render import contact_sheet, draw_points  # noqa: E402


def _resize(img: np.ndarray, size: int) -> np.ndarray:
    """Nearest-neighbour resize of (H, W, C) to (size, size, C) (class maps: no blended colours)."""
    H, W = img.shape[:2]
    ys = ((np.arange(size) + 0.5) * H / size).astype(int)
    xs = ((np.arange(size) + 0.5) * W / size).astype(int)
    return img[ys][:, xs]


def _box_weights(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) area weights: output pixel o averages input [o n_in / n_out, (o + 1) n_in / n_out)."""
    edges = np.arange(n_out + 1) * n_in / n_out
    lo, hi = edges[:-1, None], edges[1:, None]
    x = np.arange(n_in)[None]
    overlap = np.clip(np.minimum(hi, x + 1) - np.maximum(lo, x), 0, None)
    return overlap / overlap.sum(1, keepdims=True)


def _resize_area(img: np.ndarray, size: int) -> np.ndarray:
    """Area-averaging resize of (H, W, C) float to (size, size, C) (photos and smooth maps)."""
    H, W = img.shape[:2]
    rows = np.tensordot(_box_weights(H, size), img.astype(np.float64), axes=(1, 0))  # (size, W, C)
    return np.tensordot(_box_weights(W, size), rows, axes=(1, 1)).transpose(1, 0, 2)


def sample_block(out: Path, index: int, tile: int, bounds=None) -> np.ndarray:
    """(tile, 4 tile, 3) float image of one sample (see the module docstring)."""
    p = O.sample_paths(out, index)
    d = json.loads(p["labels"].read_text())
    rgb = read_png(p["rgb"]).astype(np.float32) / 255.0
    if rgb.shape[2] == 4:  # transparent background: composite over grey
        rgb = rgb[..., :3] * rgb[..., 3:] + 0.5 * (1 - rgb[..., 3:])
    W = rgb.shape[1]
    s = tile / W
    big = _resize_area(rgb, tile)
    lm = d["landmarks"]["478"]
    px = np.asarray(lm["image_px"]) * s
    vis = np.asarray(lm["visible"], bool)
    big = draw_points(big, px[~vis], (0.9, 0.1, 0.1), radius=0.6)
    big = draw_points(big, px[vis], (0.1, 0.9, 0.2), radius=0.6)
    p68 = np.asarray(d["landmarks"]["68"]["image_px"]) * s
    big = draw_points(big, p68, (1.0, 0.9, 0.0), radius=1.2)
    seg = read_png(p["segmentation"])[..., 0]
    seg_rgb = _resize(CLASS_COLORS[seg], tile)
    c = read_exr(p["coords"])
    xyz = np.stack([c["R"], c["G"], c["B"]], -1)
    lo, hi = bounds if bounds is not None else (np.array([-0.13, -0.2, -0.1]), np.array([0.13, 0.15, 0.14]))
    dense = np.where(c["A"][..., None] > 0, np.clip((xyz - lo) / (hi - lo), 0, 1), 0.0)
    n = read_exr(p["normals"])
    nrm = np.stack([n["R"], -n["G"], -n["B"]], -1)  # x right, y up, z toward the viewer
    nrm = np.where(np.linalg.norm(nrm, axis=-1, keepdims=True) > 0, 0.5 * nrm + 0.5, 0.0)
    gap = np.ones((tile, max(1, tile // 40), 3), np.float32)
    return np.concatenate([big, gap, seg_rgb, gap, _resize_area(dense, tile), gap, _resize_area(nrm, tile)], 1).astype(np.float32)


def make_sheet(out: Path, indices, tile: int = 160, n_cols: int = 2) -> np.ndarray:
    from sphear_core.template.template import default_template

    v = default_template().vertices
    bounds = (v.min(0), v.max(0))
    blocks = [sample_block(out, i, tile, bounds) for i in indices]
    return contact_sheet(blocks, n_cols=n_cols, pad=6, pad_value=1.0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, type=Path, help="dataset folder")
    ap.add_argument("--out", required=True, type=Path, help="PNG to write")
    ap.add_argument("--indices", type=int, nargs="*", default=None, help="samples to show (default: the first --count)")
    ap.add_argument("--count", type=int, default=16)
    ap.add_argument("--tile", type=int, default=160, help="pixels per map")
    ap.add_argument("--cols", type=int, default=2, help="samples per row of the sheet")
    args = ap.parse_args(argv)
    idx = args.indices if args.indices else O.complete_indices(args.data)[:args.count]
    if not idx:
        ap.error(f"no complete samples in {args.data}")
    write_png(args.out, make_sheet(args.data, idx, args.tile, args.cols))
    print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())

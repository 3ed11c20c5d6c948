"""The dataset on disk: layout, atomic writes, resume checks, the manifest and the COCO export.

Layout (``i`` = sample index, six digits; ``g = i // 1000``, three digits)::

    DIR/manifest.json               versions, config, conventions, class table (written first)
    DIR/g/i_rgb.png                 the render (RGBA when the background is transparent)
    DIR/g/i_seg.png                 8-bit class ids (see manifest["classes"])
    DIR/g/i_depth.exr               Z: camera-frame depth in metres, 0 = background
    DIR/g/i_normal.exr              R, G, B: unit normal in OpenCV camera axes, 0 = background
    DIR/g/i_coords.exr              R, G, B: template-space rest position (m); A: 1 covered, 0 background
    DIR/g/i.json                    labels: landmarks, camera, head pose, gaze, codes, draws (written last)
    DIR/shards/shard-<k>-of-<n>.json  per-run summary (timings, device) of each shard
    DIR/coco_keypoints.json         with --format coco

Every file is written to a temporary name in the same folder and renamed into place, and a
sample's JSON is written after all its other files, so a sample is complete exactly when its
JSON exists: a killed run leaves at most temporaries (``.<name>.tmp-<host>-<pid>``), which the
next run removes when it regenerates that sample.
"""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

import numpy as np

FORMAT = "sphear-synthetic-faces"
FORMAT_VERSION = 1
KINDS = {"rgb": "_rgb.png", "segmentation": "_seg.png", "depth": "_depth.exr", "normals": "_normal.exr",
         "coords": "_coords.exr"}


class DatasetError(RuntimeError):
    """An output folder that holds another dataset, or an export that cannot be made."""


def stem(index: int) -> str:
    return f"{int(index):06d}"


def group_dir(out: Path, index: int) -> Path:
    return Path(out) / f"{int(index) // 1000:03d}"


def sample_paths(out: Path, index: int) -> dict[str, Path]:
    """{kind: path} of every file of sample ``index`` (plus "labels", the JSON)."""
    g, s = group_dir(out, index), stem(index)
    paths = {k: g / f"{s}{suffix}" for k, suffix in KINDS.items()}
    paths["labels"] = g / f"{s}.json"
    return paths


def relative(out: Path, path: Path) -> str:
    return Path(path).relative_to(out).as_posix()


def tmp_name(path: Path) -> Path:
    """A temporary name beside ``path`` that is unique to this host and process."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp-{socket.gethostname()}-{os.getpid()}")


def atomic_write_bytes(path: Path, data: bytes) -> Path:
    path = Path(path)
    tmp = tmp_name(path)
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def atomic_write_json(path: Path, obj) -> Path:
    return atomic_write_bytes(path, (json.dumps(obj, indent=1, sort_keys=True, allow_nan=False) + "\n").encode())


def clean_temps(out: Path, index: int) -> int:
    """Remove leftover temporaries of sample ``index`` (from a killed run); returns how many."""
    g, s = group_dir(out, index), stem(index)
    if not g.is_dir():
        return 0
    n = 0
    for p in g.glob(f".{s}*.tmp-*"):
        try:
            p.unlink()
            n += 1
        except FileNotFoundError:
            pass
    return n


def is_complete(out: Path, index: int) -> bool:
    """Whether sample ``index`` is finished: its JSON parses and every file it lists exists."""
    p = sample_paths(out, index)["labels"]
    try:
        d = json.loads(p.read_text())
    except (FileNotFoundError, ValueError, OSError):
        return False
    files = d.get("files", {})
    return bool(files) and all((Path(out) / f).is_file() for f in files.values())


def complete_indices(out: Path) -> list[int]:
    """Indices of all complete samples in ``out`` (any shard), sorted."""
    found = []
    for g in sorted(Path(out).glob("[0-9][0-9][0-9]*")):
        if not g.is_dir():
            continue
        for p in g.glob("[0-9]*.json"):
            try:
                i = int(p.stem)
            except ValueError:
                continue
            if is_complete(out, i):
                found.append(i)
    return sorted(found)


# ---------------------------------------------------------------------------- manifest
def check_manifest(out: Path, manifest: dict) -> dict | None:
    """The manifest in ``out`` (None if there is none yet) after checking it is for ``manifest``'s dataset.

    Raises DatasetError when ``out`` holds a dataset with another ``dataset_key`` (other seed,
    config, template, model or HDRIs): resuming into it would mix two datasets.
    """
    path = Path(out) / "manifest.json"
    if not path.is_file():
        return None
    try:
        old = json.loads(path.read_text())
    except ValueError as exc:
        raise DatasetError(f"{path}: unreadable manifest ({exc}); remove it or use another --out") from None
    if old.get("dataset_key") != manifest["dataset_key"]:
        diff = [k for k in ("seed", "config_sha256", "template_hash", "geometry", "hdris")
                if old.get(k) != manifest.get(k)]
        raise DatasetError(f"{out} holds another dataset (differs in {diff or 'format'}); "
                           "use a new --out or the same seed and config to resume")
    return old


def ensure_manifest(out: Path, manifest: dict) -> dict:
    """Write ``out/manifest.json`` or check that the one there is for the same dataset.

    Raises DatasetError when ``out`` holds a dataset with another ``dataset_key`` (other seed,
    config, template, model or HDRIs): resuming into it would mix two datasets.
    """
    old = check_manifest(out, manifest)
    if old is not None:
        return old
    atomic_write_json(Path(out) / "manifest.json", manifest)
    return manifest


# ---------------------------------------------------------------------------- COCO
def coco_keypoints(out: Path, indices=None) -> dict:
    """COCO-keypoints dict for the complete samples of ``out`` (all of them by default).

    Two categories: 1 "face68" (iBUG-68) and 2 "face478" (FaceMesh-semantic); each image has one
    annotation per category. Keypoint visibility: 2 visible, 1 self-occluded but in the image,
    0 outside the image (x = y = 0). Coordinates are continuous pixels with (0, 0) at the image's
    top-left corner, i.e. the centre of pixel (i, j) is (i + 0.5, j + 0.5), COCO's convention.
    ``bbox`` is the box of the in-image landmarks, ``area`` the number of face pixels (skin,
    lips, eyes, brows, lashes, mouth) in the segmentation.
    """
    idx = complete_indices(out) if indices is None else sorted(indices)
    images, anns = [], []
    cats = [{"id": 1, "name": "face68", "supercategory": "face", "keypoints": [f"ibug_{k}" for k in range(68)],
             "skeleton": []},
            {"id": 2, "name": "face478", "supercategory": "face", "keypoints": [f"facemesh_{k}" for k in range(478)],
             "skeleton": []}]
    aid = 1
    for i in idx:
        d = json.loads(sample_paths(out, i)["labels"].read_text())
        W, H = d["image"]["width"], d["image"]["height"]
        images.append({"id": int(i), "file_name": d["files"]["rgb"], "width": W, "height": H,
                       "segmentation_file": d["files"]["segmentation"]})
        area = float(d.get("face_pixels", 0))
        for cat, which in ((1, "68"), (2, "478")):
            lm = d["landmarks"][which]
            px = np.asarray(lm["image_px"], np.float64)
            vis = np.asarray(lm["visible"], bool)
            inside = np.asarray(lm["in_image"], bool)
            v = np.where(inside, np.where(vis, 2, 1), 0)
            xy = np.where(inside[:, None], px, 0.0)
            kp = np.concatenate([xy, v[:, None]], 1).ravel().tolist()
            if inside.any():
                lo, hi = px[inside].min(0), px[inside].max(0)
                lo, hi = np.clip(lo, 0, [W, H]), np.clip(hi, 0, [W, H])
                bbox = [float(lo[0]), float(lo[1]), float(hi[0] - lo[0]), float(hi[1] - lo[1])]
            else:
                bbox = [0.0, 0.0, 0.0, 0.0]
            anns.append({"id": aid, "image_id": int(i), "category_id": cat, "keypoints": kp,
                         "num_keypoints": int((v > 0).sum()), "bbox": bbox, "area": area, "iscrowd": 0})
            aid += 1
    return {"info": {"description": "SPHEAR synthetic faces", "format": FORMAT, "format_version": FORMAT_VERSION},
            "licenses": [], "images": images, "annotations": anns, "categories": cats}


def write_coco(out: Path, indices=None) -> Path:
    path = Path(out) / "coco_keypoints.json"
    data = coco_keypoints(out, indices)
    atomic_write_bytes(path, json.dumps(data, separators=(",", ":")).encode())
    return path

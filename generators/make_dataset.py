"""Render a labelled synthetic face dataset from the SPHEAR model (headless; deterministic, resumable, sharded).

    blender -b -P generators/make_dataset.py -- --count 1000 --out data/ [options]
    python generators/make_dataset.py --count 1000 --out data/ [options]      # with the bpy module

Sample ``i`` depends only on ``(--seed, i)``: any index range, shard or rerun gives the same
sample. Finished samples are skipped, so rerunning the same command after a crash or kill
completes the dataset. See docs/generator.md for the output layout and label formats.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import platform
import socket
import subprocess
import sys
import time
from pathlib import Path

_REPO = Path(__file__).resolve().parents[1]
if str(_REPO) not in sys.path:  # run as a script (python or blender -P): make the repo importable
    sys.path.insert(0, str(_REPO))

log = logging.getLogger("sphear.generator")


def _argv(argv=None) -> list[str]:
    """Arguments after ``--`` when present (Blender's own arguments come before it)."""
    args = list(sys.argv[1:] if argv is None else argv)
    if argv is None and "--" in sys.argv:
        args = sys.argv[sys.argv.index("--") + 1:]
    elif "--" in args and argv is not None and args and args[0] == "--":
        args = args[1:]
    return args


def _shard(text: str) -> tuple[int, int]:
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--shard must look like i/N (e.g. 0/4), got {text!r}") from None
    if n < 1 or not 0 <= i < n:
        raise argparse.ArgumentTypeError(f"--shard i/N needs 0 <= i < N, got {text!r}")
    return i, n


def _positive(text: str) -> int:
    v = int(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return v


def _nonneg(text: str) -> int:
    v = int(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return v


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="make_dataset.py",
        description="Render a labelled synthetic face dataset from the SPHEAR head model. Runs as "
                    "'blender -b -P generators/make_dataset.py -- OPTIONS' or 'python generators/make_dataset.py OPTIONS'.",
        epilog="Indices: the run covers start .. start+count-1; --shard i/N keeps those with index % N == i. "
               "Rerunning the same command skips finished samples. Options left out take their value from the "
               "config; the sampling distributions live there too (generators/default.toml documents every key). "
               "Output layout and label formats: docs/generator.md.")
    ap.add_argument("--count", type=_nonneg, help="number of sample indices in the run (required unless --export-only)")
    ap.add_argument("--out", required=True, type=Path, help="output folder (created; resumed if it holds this dataset)")
    ap.add_argument("--seed", type=_nonneg, default=0, help="dataset seed (default 0); sample i depends only on (seed, i)")
    ap.add_argument("--start", type=_nonneg, default=0, help="first sample index (default 0)")
    ap.add_argument("--shard", type=_shard, default=(0, 1), metavar="i/N",
                    help="render only indices with index %% N == i (default 0/1; SLURM array / Kubernetes indexed job)")
    ap.add_argument("--config", type=Path, default=None, help="TOML config merged over generators/default.toml")
    ap.add_argument("--resolution", type=_positive, default=None, help="image width = height in pixels (config render.resolution)")
    ap.add_argument("--engine", choices=("cycles", "eevee"), default=None, help="render engine (config render.engine)")
    ap.add_argument("--samples", type=_positive, default=None, help="Cycles samples / EEVEE TAA samples (config render.samples)")
    ap.add_argument("--denoise", dest="denoise", action="store_true", default=None, help="Cycles denoising on (config render.denoise)")
    ap.add_argument("--no-denoise", dest="denoise", action="store_false", help="Cycles denoising off")
    ap.add_argument("--device", choices=("auto", "cpu", "gpu"), default=None,
                    help="Cycles device: auto uses a GPU (OptiX/CUDA/HIP/oneAPI/Metal) when one is found (config render.device)")
    ap.add_argument("--threads", type=_nonneg, default=0, help="render threads (default 0 = all cores)")
    ap.add_argument("--hdri-dir", action="append", default=[], type=str,
                    help="extra folder of .exr/.hdr environment maps (repeatable; adds to config lighting.hdri_dirs)")
    ap.add_argument("--model", default="", help="geometry model file (default: the installed one, else template only)")
    ap.add_argument("--format", choices=("native", "coco"), default="native",
                    help="native (default): the files below; coco: also DIR/coco_keypoints.json over all finished samples")
    ap.add_argument("--export-only", action="store_true", help="render nothing; only write the --format export of DIR")
    ap.add_argument("--rebuild-scene", action="store_true",
                    help="rebuild the Blender scene for every sample (slow; the benchmark's baseline)")
    ap.add_argument("--progress-jsonl", action="store_true",
                    help="print one JSON line per sample on stdout (what generators/launch_ray.py reads)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--fail-fast", action="store_true", help="stop at the first failed sample (default: log it, go on, exit 1)")
    ap.add_argument("--verbose", action="store_true", help="debug logging and Blender's own render output")
    return ap


def parse_args(argv=None) -> argparse.Namespace:
    ap = build_parser()
    args = ap.parse_args(_argv(argv))
    if args.count is None and not args.export_only:
        ap.error("--count is required (unless --export-only)")
    return args


# ---------------------------------------------------------------------------- indices, versions
def indices_for(start: int, count: int, shard: tuple[int, int]) -> list[int]:
    """The sample indices of a run: ``start .. start + count - 1`` with ``index % N == i``."""
    i, n = shard
    return [k for k in range(start, start + count) if k % n == i]


def render_order(indices, seed: int, n_hdris: int) -> list[int]:
    """``indices`` grouped by the HDRI each sample draws (then by index).

    Changing the world image is the one expensive scene change (see generators/blender_scene.py),
    so a run makes it at most once per HDRI. The order changes no sample: each depends only on
    ``(seed, index)``.
    """
    from generators.sampling import hdri_choice

    return sorted(indices, key=lambda i: (hdri_choice(seed, i, n_hdris), i))


def _git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(_REPO), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
        return out.stdout.strip() or None if out.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def versions() -> dict:
    import numpy as np

    import sphear_core

    v = {"sphear": getattr(sphear_core, "__version__", None), "python": platform.python_version(),
         "numpy": np.__version__, "git_commit": _git_commit()}
    try:
        import bpy

        v["blender"] = bpy.app.version_string
    except ImportError:
        v["blender"] = None
    return v


def _file_sha256(path: Path) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def model_state(source) -> dict:
    """What of M = {G, T, H} this run uses; recorded in the manifest and part of the dataset key."""
    from blender_addon import model_adapter

    if source.has_geometry:
        path = Path(source.path) if source.path else model_adapter.default_geometry_file()
        geometry = {"installed": True, "file": str(path), "sha256": _file_sha256(path),
                    "shape_dim": source.shape_dim, "expression_dim": source.expression_dim,
                    "presets": list(source.preset_names)}
    else:
        geometry = {"installed": False, "note": "geometry model not installed: every sample is the template's rest "
                                                "identity with a neutral expression (pose, look, camera and light vary)"}
    return {
        "geometry": geometry,
        "appearance": {"installed": False,
                       "note": "appearance model T not installed: no albedo or normal maps; each sample draws a flat "
                               "skin tint and roughness, painted eyebrows (colour, opacity) over the template's "
                               "eyebrow region, an iris colour and a teeth shade (config [appearance])"},
        "hair": {"installed": False, "note": "hair model H not installed: no hair in any sample (class 'hair' never "
                                             "occurs); eyebrows are painted, not strands"},
    }


def build_manifest(cfg: dict, seed: int, template, source, hdris, render_info: dict | None = None) -> dict:
    import hashlib

    from generators import labels as L
    from generators import outputs as O
    from generators.config import config_hash

    models = model_state(source)
    key_src = {"format_version": O.FORMAT_VERSION, "seed": seed, "config": cfg, "template": template.hash,
               "geometry": models["geometry"].get("sha256"), "hdris": [Path(h).name for h in hdris]}
    key = hashlib.sha256(json.dumps(key_src, sort_keys=True).encode()).hexdigest()
    groups = {"478": template.landmark_groups, "68": dict(template.meta.get("landmarks68_groups", {}))}
    return {
        "format": O.FORMAT, "format_version": O.FORMAT_VERSION, "dataset_key": key, "seed": seed,
        "config": cfg, "config_sha256": config_hash(cfg), "template_hash": template.hash,
        "geometry": models["geometry"].get("sha256"), "models": models,
        "hdris": [Path(h).name for h in hdris], "versions": versions(),
        "classes": [{"id": i, "name": n, "color": L.CLASS_COLORS[i].tolist()} for i, n in L.CLASSES],
        "part_classes": {p: c or "transparent (labels see through it)" for p, c in L.PART_CLASS.items()},
        "landmark_groups": groups,
        "files": {k: f"GGG/IIIIII{s}" for k, s in O.KINDS.items()} | {"labels": "GGG/IIIIII.json"},
        "conventions": {
            "world": "SPHEAR head space: metres, right-handed, +Y up, the face toward +Z, +X the subject's left",
            "camera": "OpenCV: x right, y down, z forward; X_cam = R X_world + t; pixel = (K X_cam)[:2] / z",
            "pixels": "pixel (i, j) covers [i, i+1) x [j, j+1); its centre is (i + 0.5, j + 0.5); row 0 is the top",
            "depth": "camera-frame z in metres (not ray length), 0 = background",
            "normals": "unit outward surface normal in OpenCV camera axes, 0 = background",
            "coords": "template-space rest position (metres) of the surface point seen, A = 1 where covered",
            "visibility": "landmark not occluded by the opaque head (exact ray cast; cornea and eyelashes do not occlude)",
            "labels_vs_render": "labels sample pixel centres of the exact model geometry; the render is antialiased",
        },
        "render": render_info or {},
    }


# ---------------------------------------------------------------------------- one sample
def _overrides(args) -> dict:
    r = {}
    for key in ("resolution", "engine", "samples", "denoise", "device"):
        v = getattr(args, key)
        if v is not None:
            r[key] = v
    return {"render": r} if r else {}


class Run:
    """Everything one invocation needs; :meth:`sample` makes one complete sample."""

    def __init__(self, args: argparse.Namespace):
        from blender_addon import model_adapter
        from generators.blender_scene import RenderSettings, list_hdris
        from generators.config import load_config
        from generators.labels import LabelMaker
        from sphear_core.template.template import default_template

        self.args = args
        self.out = Path(args.out)
        self.cfg = load_config(args.config, _overrides(args))
        if args.hdri_dir:
            self.cfg["lighting"]["hdri_dirs"] = list(self.cfg["lighting"]["hdri_dirs"]) + list(args.hdri_dir)
        self.template = default_template()
        self.source = model_adapter.get_source(args.model)
        self.hdris = list_hdris(self.cfg)
        self.labeler = LabelMaker(self.template)
        r = self.cfg["render"]
        self.settings = RenderSettings(
            engine=r["engine"], resolution=r["resolution"], samples=r["samples"], denoise=r["denoise"],
            device=r["device"], threads=args.threads, transparent=self.cfg["background"]["transparent"],
            view_transform=r["view_transform"], eevee_shadows=r["eevee_shadows"],
            eevee_probe_resolution=r["eevee_probe_resolution"], world_map_resolution=r["world_map_resolution"],
            denoise_prefilter=r["denoise_prefilter"], denoise_quality=r["denoise_quality"], quiet=not args.verbose)
        self.scene = None
        self.sample_times: list[dict] = []
        self.times: dict[str, float] = {"sampling": 0.0, "scene_update": 0.0, "render": 0.0, "labels": 0.0,
                                        "writing": 0.0, "scene_build": 0.0}

    def manifest(self) -> dict:
        return build_manifest(self.cfg, self.args.seed, self.template, self.source, self.hdris,
                              self.scene.info if self.scene else None)

    def ensure_scene(self):
        from generators.blender_scene import SceneRuntime

        if self.scene is None:
            t0 = time.perf_counter()
            self.scene = SceneRuntime(self.template, self.settings)
            self.times["scene_build"] += time.perf_counter() - t0
        return self.scene

    def sample(self, index: int) -> dict:
        """Render and label sample ``index``; returns its per-stage timings (seconds)."""
        from generators import exr
        from generators import outputs as O
        from generators.blender_scene import composite_background, light_specs
        from generators.labels import face_frame, gaze, head_pose, make_camera, pose_head
        from generators.sampling import draw_sample
        from sphear_core.io.png import encode_png

        t = {}
        t0 = time.perf_counter()
        tpl = self.template
        draw = draw_sample(self.cfg, self.args.seed, index, self.source, self.hdris)
        rest = self.source.rest(draw.shape, draw.expression)
        posed = pose_head(tpl, rest.vertices, rest.joints, draw.pose, draw.preset_pose)
        centre, face_h = face_frame(tpl, posed, rest.vertices)
        res = self.settings.resolution
        camera, cam_info = make_camera(draw.camera, centre, face_h, res, res)
        lights = light_specs(draw, centre)
        t1 = time.perf_counter()
        t["sampling"] = t1 - t0
        scene = self.ensure_scene()
        if self.args.rebuild_scene and self.sample_times:  # the first sample uses the scene just built
            tb = time.perf_counter()
            scene.rebuild()
            t["scene_build"] = time.perf_counter() - tb
        t1 = time.perf_counter()
        scene.update(draw, rest.vertices, rest.joints, posed.rotations, camera, lights)
        t2 = time.perf_counter()
        t["scene_update"] = t2 - t1
        paths = O.sample_paths(self.out, index)
        paths["labels"].parent.mkdir(parents=True, exist_ok=True)
        O.clean_temps(self.out, index)
        rgb = scene.render(O.tmp_name(paths["rgb"].with_suffix(".tga")))  # (H, W, 3|4) uint8; the TGA is removed
        t3 = time.perf_counter()
        t["render"] = t3 - t2
        lab = self.labeler(posed, camera)
        hp = head_pose(tpl, posed, camera)
        gz = gaze(tpl, posed, camera)
        t4 = time.perf_counter()
        t["labels"] = t4 - t3
        O.atomic_write_bytes(paths["segmentation"], encode_png(lab.segmentation))
        units = {"sphear_content": "", "sphear_units": "metres"}
        exr.write_exr(paths["depth"], {"Z": lab.depth},
                      attributes=units | {"sphear_content": "camera-frame depth z (OpenCV), 0 = background"})
        exr.write_exr(paths["normals"], {"R": lab.normals[..., 0], "G": lab.normals[..., 1], "B": lab.normals[..., 2]},
                      attributes=units | {"sphear_content": "unit normal in OpenCV camera axes (R=x, G=y, B=z)"})
        exr.write_exr(paths["coords"], {"R": lab.coords[..., 0], "G": lab.coords[..., 1], "B": lab.coords[..., 2],
                                        "A": lab.covered.astype("float32")},
                      attributes=units | {"sphear_content": "template-space rest position (R=x, G=y, B=z), A = covered"})
        if draw.background == "color":  # rendered with a transparent film: the plain colour goes behind it
            rgb = composite_background(rgb, draw.background_color)
        O.atomic_write_bytes(paths["rgb"], encode_png(rgb))
        record = self.record(index, draw, camera, cam_info, lab, hp, gz, paths, posed)
        O.atomic_write_json(paths["labels"], record)
        t["writing"] = time.perf_counter() - t4
        for k, v in t.items():
            self.times[k] += v
        self.sample_times.append({"index": int(index), **t})
        return t

    def record(self, index, draw, camera, cam_info, lab, hp, gz, paths, posed) -> dict:
        import numpy as np

        from blender_addon.bridge.scene import blender_camera_params
        from generators import outputs as O
        from generators.labels import CLASS_ID

        bp = blender_camera_params(camera.K, camera.R, camera.t, camera.width, camera.height)
        face_classes = [CLASS_ID[n] for n in ("skin", "lips", "sclera", "iris", "eyebrows", "eyelashes",
                                               "teeth", "tongue", "mouth_interior")]
        lms = {}
        for which, d in lab.landmarks.items():
            lms[which] = {"image_px": d["image_px"].tolist(), "camera_m": d["camera_m"].tolist(),
                          "visible": d["visible"].tolist(), "in_image": d["in_image"].tolist()}
        r = self.cfg["render"]
        return {
            "format": O.FORMAT, "format_version": O.FORMAT_VERSION, "index": int(index), "seed": int(self.args.seed),
            "files": {k: O.relative(self.out, p) for k, p in paths.items() if k != "labels"},
            "image": {"width": camera.width, "height": camera.height},
            "camera": {"K": camera.K.tolist(), "R": camera.R.tolist(), "t": camera.t.tolist(),
                       "width": camera.width, "height": camera.height, "center_world_m": camera.center.tolist(),
                       "convention": "OpenCV (x right, y down, z forward), world = SPHEAR head space",
                       "blender": {"matrix_world": bp["matrix_world"].tolist(), "lens_mm": bp["lens"],
                                   "sensor_width_mm": bp["sensor_width"], "sensor_fit": bp["sensor_fit"],
                                   "shift_x": bp["shift_x"], "shift_y": bp["shift_y"]},
                       **cam_info},
            "landmarks": lms,
            "head_pose": hp,
            "gaze": gz,
            "face_pixels": int(np.isin(lab.segmentation, face_classes).sum()),
            "class_pixels": {str(k): int(v) for k, v in zip(*np.unique(lab.segmentation, return_counts=True), strict=True)},
            "draw": draw.to_json(),
            "joint_rotations": {n: [float(x) for x in posed.rotations[j]] for j, n in enumerate(self.template.joint_names)},
            "identity_attributes": predicted_attributes(self.source, draw.shape),
            "models": {"geometry": "G" if self.source.has_geometry else "template only (geometry model not installed)",
                       "appearance": "flat skin tint, painted brows, iris and teeth colours (appearance model not installed)",
                       "hair": "none (hair model not installed)"},
            "render": {"engine": r["engine"], "samples": r["samples"], "denoise": r["denoise"] if r["engine"] == "cycles" else False,
                       "resolution": r["resolution"], "cycles_seed": draw.render_seed,
                       "background": draw.background, "exposure_ev": math.log2(draw.hdri_strength),
                       "hdri": Path(draw.hdri).name, "hdri_rotation_deg": draw.hdri_rotation_deg},
        }


def predicted_attributes(source, shape) -> dict | None:
    """G's attribute prediction for a shape code ({name: value}, age in years), None without G or directions."""
    if not source.has_geometry:
        return None
    import numpy as np

    try:
        from sphear_core.geometry import controls

        pred = controls.predict_attributes(source.geometry.model, shape[None])
    except Exception:  # a model without attribute directions
        return None
    return {k: float(np.asarray(v).reshape(-1)[0]) for k, v in pred.items()}


# ---------------------------------------------------------------------------- progress
class Progress:
    """A tqdm bar on a terminal; else (a log file, or Blender's own Python without tqdm) a line
    with the count, rate and ETA every ``LINE_EVERY_S`` seconds."""

    LINE_EVERY_S = 10.0

    def __init__(self, total: int, initial: int, enabled: bool, jsonl: bool):
        self.total, self.done, self.jsonl = total, initial, jsonl
        self.initial = initial
        self.t0 = time.perf_counter()
        self.last = self.t0
        self.bar = None
        self.enabled = enabled
        if enabled and sys.stderr.isatty():
            try:
                from tqdm import tqdm

                self.bar = tqdm(total=total, initial=initial, unit="img", dynamic_ncols=True, file=sys.stderr,
                                desc="sphear")
            except ImportError:
                self.bar = None

    def step(self, index: int, ok: bool, seconds: float) -> None:
        self.done += 1
        if self.jsonl:
            sys.stdout.write(json.dumps({"event": "sample", "index": index, "ok": ok, "seconds": round(seconds, 4)}) + "\n")
            sys.stdout.flush()
        if self.bar is not None:
            self.bar.update(1)
        elif self.enabled and (time.perf_counter() - self.last > self.LINE_EVERY_S or self.done == self.total):
            el = time.perf_counter() - self.t0
            n = max(self.done - self.initial, 1)
            eta = el / n * (self.total - self.done)
            sys.stderr.write(f"sphear: {self.done}/{self.total} samples, {el:.0f} s elapsed, {el / n:.2f} s/sample, "
                             f"ETA {eta:.0f} s\n")
            sys.stderr.flush()
            self.last = time.perf_counter()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _fault_injection(run_out: Path, shard: tuple[int, int], n_done: int) -> None:
    """SPHEAR_GEN_FAULT_AFTER=k: kill this process after k samples, once per shard (tests the launcher's retry)."""
    k = os.environ.get("SPHEAR_GEN_FAULT_AFTER")
    if not k or n_done < int(k):
        return
    marker = run_out / f".fault-injected-shard-{shard[0]}-of-{shard[1]}"
    if marker.exists():
        return
    marker.write_text("1")
    os._exit(17)


# ---------------------------------------------------------------------------- main
def main(argv=None) -> int:
    args = parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    from generators import outputs as O

    if args.export_only:
        if args.format == "coco":
            p = O.write_coco(Path(args.out))
            print(f"wrote {p} ({len(O.complete_indices(Path(args.out)))} samples)", file=sys.stderr)
        return 0
    summary, _ = generate(args)
    print_summary(summary, sys.stderr if args.progress_jsonl else sys.stdout)
    return 1 if summary["failed"] else 0


def generate(args: argparse.Namespace) -> tuple[dict, Run]:
    """Make every missing sample of the run ``args`` describes; returns (summary, the Run)."""
    from generators import outputs as O

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    run = Run(args)
    indices = indices_for(args.start, args.count, args.shard)
    O.check_manifest(out, run.manifest())  # refuse another dataset's folder before doing anything
    todo = render_order([i for i in indices if not O.is_complete(out, i)], args.seed, len(run.hdris))
    if todo:
        run.ensure_scene()  # a scene that cannot be built is fatal, not a per-sample failure
    O.ensure_manifest(out, run.manifest())  # the first run writes it, with its render settings
    skipped = len(indices) - len(todo)
    if args.progress_jsonl:
        sys.stdout.write(json.dumps({"event": "start", "total": len(indices), "todo": len(todo), "skipped": skipped}) + "\n")
        sys.stdout.flush()
    failures = []
    t_start = time.perf_counter()
    bar = Progress(len(indices), skipped, enabled=not args.no_progress, jsonl=args.progress_jsonl)
    n_done = 0
    try:
        for i in todo:
            ts = time.perf_counter()
            try:
                run.sample(i)
                ok = True
            except Exception as exc:  # a bad sample must not end a long run; report it and exit 1
                if args.fail_fast:
                    raise
                log.error("sample %d failed: %s: %s", i, type(exc).__name__, exc, exc_info=args.verbose)
                failures.append({"index": i, "error": f"{type(exc).__name__}: {exc}"})
                ok = False
            n_done += ok
            bar.step(i, ok, time.perf_counter() - ts)
            _fault_injection(out, args.shard, n_done)
    finally:
        bar.close()
    wall = time.perf_counter() - t_start
    summary = summarize(run, args, indices, skipped, n_done, failures, wall)
    sdir = out / "shards"
    sdir.mkdir(exist_ok=True)
    O.atomic_write_json(sdir / f"shard-{args.shard[0]}-of-{args.shard[1]}.json", summary)
    if args.format == "coco":
        O.write_coco(out)
    return summary, run


def summarize(run, args, indices, skipped, n_done, failures, wall) -> dict:
    t = dict(run.times)
    engine = t["render"]
    inside = engine + t["scene_build"]
    total = sum(t.values())
    return {
        "host": socket.gethostname(), "pid": os.getpid(), "shard": list(args.shard), "start": args.start,
        "count": args.count, "indices": len(indices), "skipped": skipped, "rendered": n_done, "failed": failures,
        "wall_s": wall, "seconds": t,
        "per_sample_s": {k: v / max(n_done, 1) for k, v in t.items()},
        "outside_render_fraction": (total - inside) / total if total > 0 else None,
        "images_per_hour": 3600.0 * n_done / wall if wall > 0 and n_done else 0.0,
        "render": run.scene.info if run.scene is not None else None,
        "rebuild_scene": bool(args.rebuild_scene),
        "samples": run.sample_times,
    }


def print_summary(s: dict, stream) -> None:
    per = s["per_sample_s"]
    lines = [
        f"SPHEAR dataset: {s['rendered']} rendered, {s['skipped']} already done, {len(s['failed'])} failed "
        f"(of {s['indices']} indices, shard {s['shard'][0]}/{s['shard'][1]})",
        f"  wall {s['wall_s']:.1f} s, {s['images_per_hour']:.0f} images/hour",
    ]
    if s["rendered"]:
        lines.append("  per sample: " + ", ".join(f"{k} {v:.3f} s" for k, v in per.items()))
        if s["outside_render_fraction"] is not None:
            lines.append(f"  time outside the render engine: {100 * s['outside_render_fraction']:.1f} %")
    for f in s["failed"][:10]:
        lines.append(f"  failed: sample {f['index']}: {f['error']}")
    stream.write("\n".join(lines) + "\n")
    stream.flush()


if __name__ == "__main__":
    # under blender -b -P, sys.exit ends Blender with our status (Blender alone would exit 0)
    sys.exit(main())

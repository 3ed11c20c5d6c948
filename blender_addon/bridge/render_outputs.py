"""Render settings and still output: engine (Cycles CPU/GPU or EEVEE), samples, denoising, seeds,
colour management, and writing the rendered image.

Per-pixel labels (segmentation, depth, normals, template coordinates) are not render passes:
the generator computes them exactly from the model with the same camera (see
``generators/labels.py``), so nothing here depends on how an engine names or packs its passes.
"""

from __future__ import annotations

import struct
import sys
from pathlib import Path

import numpy as np

from sphear_core._quiet import muted_fd
from sphear_core.errors import InputError

GPU_BACKENDS = ("OPTIX", "CUDA", "HIP", "ONEAPI", "METAL")


def engine_id(name: str) -> str:
    """Blender's identifier for ``cycles`` / ``eevee`` (EEVEE is BLENDER_EEVEE_NEXT in 4.2-4.4)."""
    import bpy

    if name == "cycles":
        return "CYCLES"
    if name != "eevee":
        raise InputError(f"engine must be 'cycles' or 'eevee', got {name!r}")
    items = {e.identifier for e in bpy.types.RenderSettings.bl_rna.properties["engine"].enum_items}
    return "BLENDER_EEVEE_NEXT" if "BLENDER_EEVEE_NEXT" in items else "BLENDER_EEVEE"


def enable_gpu() -> str | None:
    """Switch Cycles to the first GPU backend with a device; returns its name, or None (CPU)."""
    import bpy

    addon = bpy.context.preferences.addons.get("cycles")
    if addon is None:
        return None
    prefs = addon.preferences
    for backend in GPU_BACKENDS:
        try:
            prefs.compute_device_type = backend
        except TypeError:  # backend not compiled into this build
            continue
        prefs.get_devices()
        gpus = [d for d in prefs.devices if d.type == backend]
        if gpus:
            for d in prefs.devices:
                d.use = d.type == backend
            return f"{backend}: " + ", ".join(d.name for d in gpus)
    prefs.compute_device_type = "NONE"
    return None


def configure(scene, *, engine: str, width: int, height: int, samples: int, denoise: bool = True,
              device: str = "auto", threads: int = 0, transparent: bool = False, view_transform: str = "AgX",
              eevee_shadows: bool = True, eevee_probe_resolution: str = "256", world_map_resolution: int = 256,
              denoise_prefilter: str = "fast", denoise_quality: str = "high") -> dict:
    """Set up the render once; returns what was chosen (engine id, device, threads).

    Cycles keeps its data between renders (persistent data), so per-sample renders only
    re-sync what changed. A changed world (a new HDRI or rotation every sample) makes Cycles rebuild
    the world's importance map by evaluating the world shader on a ``world_map_resolution``-square
    grid (``MANUAL`` sampling at ``world_map_resolution``; the generator changes the world only
    when the HDRI changes, see ``bridge/scene.py``). OpenImageDenoise's ``ACCURATE`` prefilter
    denoises the albedo and normal passes with two extra network runs, which costs more than the
    beauty denoise itself at these sizes; the albedo and normal of plain materials are already
    clean, so ``fast`` is the default. ``threads`` 0 means all cores.
    """
    import bpy

    r = scene.render
    r.engine = engine_id(engine)
    r.resolution_x, r.resolution_y, r.resolution_percentage = int(width), int(height), 100
    r.pixel_aspect_x = r.pixel_aspect_y = 1.0
    r.film_transparent = bool(transparent)
    r.threads_mode = "FIXED" if threads else "AUTO"
    if threads:
        r.threads = int(threads)
    r.use_persistent_data = True
    r.use_file_extension = False
    r.use_compositing = False
    r.use_sequencer = False
    # no metadata (date, render time, file name, host...) in the images: same sample, same bytes
    for prop in r.bl_rna.properties:
        if prop.identifier.startswith("use_stamp") and prop.type == "BOOLEAN" and not prop.is_readonly:
            setattr(r, prop.identifier, False)
    try:
        scene.view_settings.view_transform = view_transform
    except TypeError as exc:  # a dynamic enum: the message lists what this build's OCIO config offers
        raise InputError(f"view transform {view_transform!r} is not available: {exc}") from None
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    info = {"engine": r.engine, "blender": bpy.app.version_string, "threads": int(r.threads)}
    if engine == "cycles":
        c = scene.cycles
        gpu = None
        if device in ("auto", "gpu"):
            gpu = enable_gpu()
            if gpu is None and device == "gpu":
                raise InputError("--device gpu: Cycles found no GPU (tried " + ", ".join(GPU_BACKENDS) + ")")
        c.device = "GPU" if gpu else "CPU"
        c.samples = int(samples)
        c.use_adaptive_sampling = True
        c.use_denoising = bool(denoise)
        if denoise:
            c.denoiser = "OPENIMAGEDENOISE"
            c.denoising_input_passes = "RGB_ALBEDO_NORMAL"
            c.denoising_prefilter = denoise_prefilter.upper()
            c.denoising_quality = denoise_quality.upper()
        c.use_animated_seed = False
        if scene.world is not None:
            scene.world.cycles.sampling_method = "MANUAL"
            scene.world.cycles.sample_map_resolution = int(world_map_resolution)
        info.update(device=gpu or "CPU", samples=int(samples), denoise=bool(denoise),
                    denoiser=c.denoiser if denoise else None, world_map_resolution=int(world_map_resolution))
        if denoise:
            info.update(denoise_prefilter=c.denoising_prefilter, denoise_quality=c.denoising_quality)
    else:
        e = scene.eevee
        e.taa_render_samples = int(samples)
        e.use_shadows = bool(eevee_shadows)
        if scene.world is not None and hasattr(scene.world, "probe_resolution"):
            scene.world.probe_resolution = str(eevee_probe_resolution)
        info.update(device="GPU (OpenGL/EGL)", samples=int(samples), denoise=False,
                    shadows=bool(eevee_shadows), probe_resolution=str(eevee_probe_resolution))
    return info


def set_transparent(scene, transparent: bool) -> None:
    """Film transparency of the next render: the background seen by the camera becomes alpha 0
    (the environment still lights the scene)."""
    scene.render.film_transparent = bool(transparent)


def set_seed(scene, seed: int) -> None:
    """The Cycles sampling seed of the next render (EEVEE is deterministic without one)."""
    if scene.render.engine == "CYCLES":
        scene.cycles.seed = int(seed) % (2**31 - 1)


def _quiet_stdout(enabled: bool):
    """Send fd 1 to /dev/null while rendering (Blender prints a line per tile and one per saved file)."""
    return muted_fd(1, sys.stdout, enabled, flush_on_exit=False)


def decode_tga(data: bytes) -> np.ndarray:
    """(H, W, 3|4) uint8 RGB(A), top row first, of an uncompressed true-colour TGA (what Blender's
    ``TARGA_RAW`` writes: BGR(A), straight alpha)."""
    if len(data) < 18 or data[2] != 2 or data[1] != 0:
        raise InputError("not an uncompressed true-colour TGA")
    id_len = data[0]
    w, h, bpp, desc = struct.unpack("<HHBB", data[12:18])
    if bpp not in (24, 32):
        raise InputError(f"TGA with {bpp} bits per pixel; expected 24 or 32")
    c = bpp // 8
    n = w * h * c
    if len(data) < 18 + id_len + n:
        raise InputError(f"truncated TGA: {len(data)} bytes for {w}x{h}x{c}")
    px = np.frombuffer(data, np.uint8, count=n, offset=18 + id_len).reshape(h, w, c)
    if not desc & 0x20:  # bottom-left origin
        px = px[::-1]
    return np.ascontiguousarray(px[..., [2, 1, 0, 3][:c]])


def render_still(scene, path, *, rgba: bool = False, quiet: bool = True) -> np.ndarray:
    """Render the scene's camera view; returns the 8-bit display-referred image (H, W, 3|4) uint8.

    Blender writes an uncompressed TGA to ``path`` (a temporary name: the caller encodes the
    PNG it keeps, so the file holds no render time, host or date, and decoding needs no PNG
    unfiltering) and the file is removed after reading.
    """
    import bpy

    path = Path(path)
    s = scene.render.image_settings
    s.file_format = "TARGA_RAW"
    s.color_mode = "RGBA" if rgba else "RGB"
    scene.render.filepath = str(path)
    with _quiet_stdout(quiet):
        bpy.ops.render.render(write_still=True, scene=scene.name)
    if not path.is_file():
        raise RuntimeError(f"Blender did not write {path}")
    try:
        return decode_tga(path.read_bytes())
    finally:
        path.unlink()

"""Images from NumPy pixels, packed into the .blend so textures travel with the file and exports."""

from __future__ import annotations

import numpy as np

from sphear_core.errors import ShapeError

from . import arrays


def _rgba(pixels: np.ndarray) -> np.ndarray:
    p = np.asarray(pixels, np.float32)
    if p.ndim != 3 or p.shape[2] not in (3, 4):
        raise ShapeError(f"pixels must have shape (H, W, 3|4), got {p.shape}")
    arrays.check_finite(p, "pixels")
    if p.shape[2] == 3:
        p = np.concatenate([p, np.ones(p.shape[:2] + (1,), np.float32)], axis=2)
    # bpy stores rows bottom-up; our arrays are top-down like any image file
    return np.clip(p[::-1], 0.0, 1.0)


def new_packed_image(name: str, pixels: np.ndarray, *, non_color: bool):
    """A packed PNG image from ``pixels (H, W, 3|4)`` in [0, 1] (sRGB values unless ``non_color``)."""
    import bpy

    p = _rgba(pixels)
    h, w = p.shape[:2]
    img = bpy.data.images.new(name, width=w, height=h, alpha=False, float_buffer=False)
    img.colorspace_settings.name = "Non-Color" if non_color else "sRGB"
    img.file_format = "PNG"
    img.pixels.foreach_set(p.ravel())
    img.update()
    img.pack()
    return img


def fill_packed_image(img, pixels: np.ndarray) -> None:
    """Overwrite a packed image's pixels (same size) and re-pack it."""
    p = _rgba(pixels)
    if p.shape[:2] != (img.size[1], img.size[0]):
        raise ShapeError(f"pixels must have shape ({img.size[1]}, {img.size[0]}, 3|4), got {p.shape}")
    img.pixels.foreach_set(p.ravel())
    img.update()
    img.pack()


def get_pixels(img) -> np.ndarray:
    """(H, W, 4) float pixels, top row first."""
    w, h = img.size
    out = np.empty(w * h * 4, np.float32)
    img.pixels.foreach_get(out)
    return out.reshape(h, w, 4)[::-1]

"""Colour images in: files on disk and images embedded in other files (a GLB's texture).

OpenImageIO reads every format it knows (PNG, JPEG, TIFF, EXR, ...) when it is installed, with
PNG alpha left unassociated, as the file stores it; without it, PNGs go through the project's
own reader (:func:`sphear_core.io.png.decode_png`) and other formats are refused, naming the
package that reads them.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from sphear_core.errors import InputError

__all__ = ["read_image", "decode_image"]

_MAGIC = ((b"\x89PNG\r\n\x1a\n", ".png"), (b"\xff\xd8\xff", ".jpg"), (b"II*\x00", ".tif"), (b"MM\x00*", ".tif"),
          (b"v/1\x01", ".exr"), (b"RIFF", ".webp"))


def read_image(path) -> np.ndarray:
    """An 8-bit or float colour image (H, W, C) from ``path``, row 0 at the top; float images are
    clipped to [0, 1]. Raises InputError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such image file")
    return _read(path, path, path.read_bytes)


def decode_image(data: bytes, where: str) -> np.ndarray:
    """Decode encoded image bytes (PNG, JPEG, TIFF, EXR, WebP; the format told by its first bytes)
    the way :func:`read_image` reads a file; errors name ``where``."""
    data = bytes(data)
    suffix = next((s for magic, s in _MAGIC if data.startswith(magic)), None)
    if suffix is None:
        raise InputError(f"{where}: not an image format this reads (first bytes {data[:8]!r})")
    with tempfile.TemporaryDirectory(prefix="sphear-image-") as tmp:
        file = Path(tmp) / f"image{suffix}"
        file.write_bytes(data)
        return _read(file, where, lambda: data)


def _read(file: Path, where, raw) -> np.ndarray:
    try:
        import OpenImageIO as oiio
    except ImportError:
        oiio = None
    if oiio is None:
        if file.suffix.lower() == ".png":
            from sphear_core.io.png import decode_png

            return decode_png(raw(), where)
        raise InputError(f"{where}: reading {file.suffix} images needs OpenImageIO (pip install OpenImageIO)")
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)
    inp = oiio.ImageInput.open(str(file), config)
    if inp is None:
        raise InputError(f"{where}: not a readable image ({oiio.geterror()})")
    try:
        fmt = oiio.UINT8 if inp.spec().format == oiio.UINT8 else oiio.FLOAT
        pixels = inp.read_image(fmt)
    finally:
        inp.close()
    if pixels is None or getattr(pixels, "ndim", 0) != 3:
        raise InputError(f"{where}: could not read the image's pixels ({oiio.geterror()})")
    if pixels.dtype != np.uint8:
        pixels = np.clip(np.nan_to_num(pixels, nan=0.0), 0.0, 1.0).astype(np.float32)
    return pixels


"""Dependency-free PNG writing and reading (8-bit RGB/RGBA/grey), usable inside Blender too."""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path

import numpy as np

from sphear_core.errors import InputError, ShapeError


def _chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)


def encode_png(image: np.ndarray) -> bytes:
    """Encode ``image`` (H, W), (H, W, 3) or (H, W, 4) uint8 (or float in [0, 1]) as PNG bytes."""
    img = np.asarray(image)
    if img.dtype != np.uint8:
        if not np.issubdtype(img.dtype, np.floating):
            raise ShapeError(f"image must be uint8 or float, got {img.dtype}")
        img = (np.clip(np.nan_to_num(img), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    if img.ndim == 2:
        img = img[:, :, None]
    if img.ndim != 3 or img.shape[2] not in (1, 3, 4):
        raise ShapeError(f"image must be (H, W), (H, W, 3) or (H, W, 4), got {np.shape(image)}")
    h, w, c = img.shape
    color_type = {1: 0, 3: 2, 4: 6}[c]
    raw = np.concatenate([np.zeros((h, 1), np.uint8), img.reshape(h, w * c)], axis=1).tobytes()
    header = struct.pack(">IIBBBBB", w, h, 8, color_type, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", header) + _chunk(b"IDAT", zlib.compress(raw, 6)) + _chunk(b"IEND", b"")


def write_png(path, image: np.ndarray) -> Path:
    """Write ``image`` to ``path`` atomically (temp file + rename) and return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(encode_png(image))
    os.replace(tmp, path)
    return path


def read_png(path) -> np.ndarray:
    """Read an 8-bit non-interlaced PNG written by :func:`write_png` (or similar) to (H, W, C) uint8."""
    return decode_png(Path(path).read_bytes(), path)


def decode_png(data: bytes, where="PNG data") -> np.ndarray:
    """Decode 8-bit non-interlaced grey/RGB/RGBA PNG bytes to (H, W, C) uint8; errors name ``where``.

    Rows stored with the Average or Paeth filter are undone pixel by pixel in Python, slow for
    large images: :func:`sphear_core.io.image.read_image` uses OpenImageIO when it is installed."""
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise InputError(f"{where}: not a PNG file")
    pos, idat, w = 8, b"", None
    while pos + 8 <= len(data):
        (n,) = struct.unpack(">I", data[pos:pos + 4])
        tag = data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + n]
        pos += 12 + n
        if tag == b"IHDR":
            if len(body) != 13:
                raise InputError(f"{where}: PNG IHDR chunk is truncated")
            w, h, depth, ctype, _, _, interlace = struct.unpack(">IIBBBBB", body)
            if depth != 8 or interlace or ctype not in (0, 2, 6):
                raise InputError(f"{where}: only 8-bit non-interlaced grey/RGB/RGBA PNGs are supported")
            c = {0: 1, 2: 3, 6: 4}[ctype]
        elif tag == b"IDAT":
            idat += body
    if w is None:
        raise InputError(f"{where}: PNG has no IHDR chunk")
    try:
        raw = np.frombuffer(zlib.decompress(idat), np.uint8)
    except zlib.error as e:
        raise InputError(f"{where}: PNG image data is corrupt ({e})") from None
    if raw.size != h * (1 + w * c):
        raise InputError(f"{where}: PNG image data holds {raw.size} bytes, {w}x{h}x{c} needs {h * (1 + w * c)}")
    raw = raw.reshape(h, 1 + w * c)
    out = np.zeros((h, w, c), np.uint8)
    prev = np.zeros((w, c), np.int32)
    for y in range(h):
        f, line = raw[y, 0], raw[y, 1:].astype(np.int32).reshape(w, c)
        if f == 0:
            cur = line
        elif f == 1:  # Sub: a running sum along the row, per channel
            cur = np.cumsum(line, axis=0) & 255
        elif f == 2:  # Up
            cur = (line + prev) & 255
        elif f in (3, 4):  # Average, Paeth: each pixel needs the one decoded before it
            cur = np.zeros_like(line)
            left = np.zeros(c, np.int32)
            upleft = np.zeros(c, np.int32)
            for x in range(w):
                up = prev[x]
                if f == 3:
                    p = (left + up) // 2
                else:
                    pa, pb, pc = np.abs(up - upleft), np.abs(left - upleft), np.abs(left + up - 2 * upleft)
                    p = np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, up, upleft))
                left = cur[x] = (line[x] + p) & 255
                upleft = up
        else:
            raise InputError(f"{where}: PNG row {y} has unknown filter type {int(f)}")
        out[y] = cur
        prev = cur
    return out

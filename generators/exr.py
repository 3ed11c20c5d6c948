"""Minimal single-part scanline OpenEXR writer and reader for float32 label maps (NumPy + zlib).

The generator writes its depth, normal and template-coordinate maps with this module so the
same code runs under the pip ``bpy`` module and inside Blender's own Python, which ships NumPy
but not the OpenEXR bindings. Files are standard OpenEXR 2 scanline images: FLOAT channels,
ZIP compression (16 scanlines per block; a block that does not shrink is stored raw, as the
format allows), INCREASING_Y line order, data window = display window = the full image.
The tests read them back with the OpenEXR package.

:func:`read_exr` reads what :func:`write_exr` writes (FLOAT or HALF channels, no / ZIPS / ZIP
compression); it is used by the contact sheet and benchmarks, not as a general EXR reader.
"""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path

import numpy as np

MAGIC = 20000630
NO_COMPRESSION, ZIPS_COMPRESSION, ZIP_COMPRESSION = 0, 2, 3
_LINES = {NO_COMPRESSION: 1, ZIPS_COMPRESSION: 1, ZIP_COMPRESSION: 16}
_FLOAT, _HALF = 2, 1


class ExrError(ValueError):
    """A file that is not an EXR this module can read, or arrays it cannot write."""


def _attr(name: str, kind: str, value: bytes) -> bytes:
    return name.encode() + b"\0" + kind.encode() + b"\0" + struct.pack("<i", len(value)) + value


def _predict(raw: np.ndarray) -> np.ndarray:
    """OpenEXR's ZIP pre-filter: split even/odd bytes, then byte deltas (+128)."""
    t = np.concatenate([raw[0::2], raw[1::2]])
    out = t.copy()
    out[1:] = (t[1:].astype(np.int16) - t[:-1].astype(np.int16) + 384).astype(np.uint8)
    return out


def _unpredict(data: np.ndarray) -> np.ndarray:
    # t[0] = d[0]; t[i] = t[i-1] + d[i] - 128 (mod 256)
    t = (np.cumsum(np.r_[int(data[0]), data[1:].astype(np.int64) - 128]) & 255).astype(np.uint8)
    half = (len(t) + 1) // 2
    out = np.empty_like(t)
    out[0::2] = t[:half]
    out[1::2] = t[half:]
    return out


def encode_exr(channels: dict[str, np.ndarray], *, compression: int = ZIP_COMPRESSION, level: int = 4,
               attributes: dict[str, str] | None = None) -> bytes:
    """EXR bytes for ``channels`` {name: (H, W) float array}, all the same size, stored as FLOAT.

    ``attributes`` adds string header attributes (e.g. units). Channels are stored in
    alphabetical order, as the format requires; readers address them by name.
    """
    if not channels:
        raise ExrError("an EXR needs at least one channel")
    if compression not in _LINES:
        raise ExrError(f"compression must be NO (0), ZIPS (2) or ZIP (3), got {compression}")
    names = sorted(channels)
    arrs = [np.ascontiguousarray(channels[n], dtype="<f4") for n in names]
    shape = arrs[0].shape
    for n, a in zip(names, arrs, strict=True):
        if a.ndim != 2 or a.shape != shape or a.size == 0:
            raise ExrError(f"channel {n!r} must be a non-empty (H, W) array like the others {shape}, got {a.shape}")
    H, W = shape
    chlist = b"".join(n.encode() + b"\0" + struct.pack("<iB3xii", _FLOAT, 0, 1, 1) for n in names) + b"\0"
    box = struct.pack("<iiii", 0, 0, W - 1, H - 1)
    header = b"".join([
        _attr("channels", "chlist", chlist),
        _attr("compression", "compression", bytes([compression])),
        _attr("dataWindow", "box2i", box),
        _attr("displayWindow", "box2i", box),
        _attr("lineOrder", "lineOrder", b"\0"),
        _attr("pixelAspectRatio", "float", struct.pack("<f", 1.0)),
        _attr("screenWindowCenter", "v2f", struct.pack("<ff", 0.0, 0.0)),
        _attr("screenWindowWidth", "float", struct.pack("<f", 1.0)),
    ] + [_attr(k, "string", str(v).encode()) for k, v in sorted((attributes or {}).items())]) + b"\0"
    # (H, C, W): scanline-major, channels in order within each line, as EXR stores them
    pixels = np.stack(arrs, axis=1).view(np.uint8).reshape(H, -1)
    lines = _LINES[compression]
    chunks = []
    for y0 in range(0, H, lines):
        raw = pixels[y0:y0 + lines].reshape(-1)
        data = raw.tobytes()
        if compression != NO_COMPRESSION:
            packed = zlib.compress(_predict(raw).tobytes(), level)
            if len(packed) < len(data):
                data = packed
        chunks.append(struct.pack("<ii", y0, len(data)) + data)
    start = 8 + len(header) + 8 * len(chunks)
    offsets, pos = [], start
    for c in chunks:
        offsets.append(pos)
        pos += len(c)
    return (struct.pack("<ii", MAGIC, 2) + header + struct.pack(f"<{len(offsets)}Q", *offsets) + b"".join(chunks))


def write_exr(path, channels: dict[str, np.ndarray], **kwargs) -> Path:
    """Write an EXR atomically (temp file in the same folder, then ``os.replace``)."""
    path = Path(path)
    data = encode_exr(channels, **kwargs)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)
    return path


def read_exr(path) -> dict[str, np.ndarray]:
    """{channel: (H, W) float32} of a single-part scanline EXR (FLOAT/HALF; NO, ZIPS or ZIP compression)."""
    data = Path(path).read_bytes()
    if len(data) < 8 or struct.unpack("<i", data[:4])[0] != MAGIC:
        raise ExrError(f"{path}: not an OpenEXR file")
    version = struct.unpack("<i", data[4:8])[0]
    if version & 0xFF != 2 or version & 0x1E00:
        raise ExrError(f"{path}: only single-part scanline EXRs are supported (version field {version:#x})")
    pos, attrs = 8, {}
    while data[pos] != 0:
        end = data.index(b"\0", pos)
        name = data[pos:end].decode()
        end2 = data.index(b"\0", end + 1)
        kind = data[end + 1:end2].decode()
        (size,) = struct.unpack("<i", data[end2 + 1:end2 + 5])
        attrs[name] = (kind, data[end2 + 5:end2 + 5 + size])
        pos = end2 + 5 + size
    pos += 1
    chl = attrs["channels"][1]
    chans, p = [], 0
    while chl[p] != 0:
        e = chl.index(b"\0", p)
        ptype, _, xs, ys = struct.unpack("<iB3xii", chl[e + 1:e + 17])
        if ptype not in (_FLOAT, _HALF) or xs != 1 or ys != 1:
            raise ExrError(f"{path}: channel {chl[p:e].decode()!r} is not a full-resolution FLOAT/HALF channel")
        chans.append((chl[p:e].decode(), ptype))
        p = e + 17
    comp = attrs["compression"][1][0]
    if comp not in _LINES:
        raise ExrError(f"{path}: compression {comp} is not supported (only NO, ZIPS, ZIP)")
    x0, y0, x1, y1 = struct.unpack("<iiii", attrs["dataWindow"][1])
    W, H = x1 - x0 + 1, y1 - y0 + 1
    lines = _LINES[comp]
    n_chunks = -(-H // lines)
    offsets = struct.unpack(f"<{n_chunks}Q", data[pos:pos + 8 * n_chunks])
    bpp = [4 if t == _FLOAT else 2 for _, t in chans]
    line_bytes = W * sum(bpp)
    rows = np.empty((H, line_bytes), np.uint8)
    for off in offsets:
        y, size = struct.unpack("<ii", data[off:off + 8])
        n = min(lines, y1 + 1 - y)
        block = np.frombuffer(data[off + 8:off + 8 + size], np.uint8)
        if size < n * line_bytes:
            block = _unpredict(np.frombuffer(zlib.decompress(block.tobytes()), np.uint8))
        rows[y - y0:y - y0 + n] = block.reshape(n, line_bytes)
    out, col = {}, 0
    for (name, t), b in zip(chans, bpp, strict=True):
        seg = np.ascontiguousarray(rows[:, col:col + W * b])
        out[name] = seg.view("<f4" if t == _FLOAT else "<f2").reshape(H, W).astype(np.float32)
        col += W * b
    return out

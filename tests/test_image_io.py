"""Reading images: the project's PNG decoder (every row filter), files through OpenImageIO, and
images embedded in other files."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from sphear_core.errors import InputError
from sphear_core.io.image import decode_image, read_image
from sphear_core.io.png import decode_png, encode_png, read_png


def _paeth(a: int, b: int, c: int) -> int:
    p = a + b - c
    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
    return a if pa <= pb and pa <= pc else b if pb <= pc else c


def _png_with_filters(image: np.ndarray, filters: list[int]) -> bytes:
    """PNG bytes whose row y is stored with filter ``filters[y]``, filtered here byte by byte as
    the PNG specification says (independent of the decoder under test)."""
    h, w, c = image.shape
    rows = image.reshape(h, w * c).astype(int)
    out = b""
    for y in range(h):
        line, prev = rows[y], rows[y - 1] if y else np.zeros(w * c, int)
        f = filters[y]
        enc = []
        for x in range(w * c):
            a = line[x - c] if x >= c else 0
            b = prev[x]
            cc = prev[x - c] if x >= c else 0
            pred = [0, a, b, (a + b) // 2, _paeth(a, b, cc)][f] if f <= 4 else 0  # > 4: no such filter
            enc.append((line[x] - pred) % 256)
        out += bytes([f] + enc)

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", w, h, 8, {1: 0, 3: 2, 4: 6}[c], 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(out)) + chunk(b"IEND", b"")


@pytest.mark.parametrize("channels", [1, 3, 4])
def test_decode_png_undoes_every_row_filter(channels):
    rng = np.random.default_rng(channels)
    image = rng.integers(0, 256, (10, 7, channels), dtype=np.uint8)
    data = _png_with_filters(image, [0, 1, 2, 3, 4, 4, 3, 2, 1, 0])
    np.testing.assert_array_equal(decode_png(data), image)


def test_png_round_trip_and_bad_pngs_are_named(tmp_path):
    image = np.random.default_rng(0).integers(0, 256, (5, 9, 3), dtype=np.uint8)
    (tmp_path / "a.png").write_bytes(encode_png(image))
    np.testing.assert_array_equal(read_png(tmp_path / "a.png"), image)
    good = _png_with_filters(image, [1] * 5)
    cases = [(b"GIF89a", "skin.png: not a PNG"),
             (good[:40], "skin.png: PNG image data is corrupt"),  # cut inside the IDAT chunk
             (good.replace(b"IHDR", b"IHDX"), "skin.png: PNG has no IHDR"),
             # 4 rows of pixels under a header that says 5 (the first big-endian 4 is IHDR's height)
             (_png_with_filters(image[:4], [1] * 4).replace(struct.pack(">I", 4), struct.pack(">I", 5), 1),
              "skin.png: PNG image data holds 112 bytes, 9x5x3 needs 140"),
             (_png_with_filters(image, [7, 0, 0, 0, 0]), "skin.png: PNG row 0 has unknown filter type 7")]
    for data, message in cases:
        with pytest.raises(InputError, match=message):
            decode_png(data, "skin.png")


def test_read_image_reads_other_formats_and_names_bad_files(tmp_path):
    oiio = pytest.importorskip("OpenImageIO")
    image = np.zeros((8, 12, 3), np.uint8)
    image[:4] = (250, 10, 10)  # red on top, black below
    out = oiio.ImageOutput.create(str(tmp_path / "skin.tif"))
    assert out.open(str(tmp_path / "skin.tif"), oiio.ImageSpec(12, 8, 3, oiio.UINT8))
    out.write_image(image)
    out.close()
    np.testing.assert_array_equal(read_image(tmp_path / "skin.tif"), image)
    # the same bytes, embedded elsewhere
    np.testing.assert_array_equal(decode_image((tmp_path / "skin.tif").read_bytes(), "x"), image)
    (tmp_path / "broken.jpg").write_bytes(b"not a jpeg")
    with pytest.raises(InputError, match="broken.jpg"):
        read_image(tmp_path / "broken.jpg")
    with pytest.raises(InputError, match="no such image"):
        read_image(tmp_path / "missing.png")
    with pytest.raises(InputError, match="head.glb: embedded texture: not an image format"):
        decode_image(b"GIF89a....", "head.glb: embedded texture")
    with pytest.raises(InputError, match="head.glb: embedded texture: not a readable image"):
        decode_image(b"\xff\xd8\xff broken jpeg", "head.glb: embedded texture")


def test_rgba_pngs_keep_their_stored_colour(tmp_path):
    """OpenImageIO would premultiply a PNG's colour by its alpha; the texture must come back as
    stored, the same as the project's own reader gives."""
    pytest.importorskip("OpenImageIO")
    image = np.random.default_rng(1).integers(0, 256, (6, 5, 4), dtype=np.uint8)
    image[..., 3] = 40
    data = _png_with_filters(image, [4] * 6)
    (tmp_path / "a.png").write_bytes(data)
    np.testing.assert_array_equal(read_image(tmp_path / "a.png"), image)
    np.testing.assert_array_equal(decode_image(data, "a.png"), image)


def test_without_openimageio_pngs_still_read(tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "OpenImageIO", None)  # import fails
    image = np.random.default_rng(2).integers(0, 256, (4, 4, 3), dtype=np.uint8)
    (tmp_path / "a.png").write_bytes(_png_with_filters(image, [3, 4, 1, 2]))
    np.testing.assert_array_equal(read_image(tmp_path / "a.png"), image)
    (tmp_path / "a.tif").write_bytes(b"II*\x00")
    with pytest.raises(InputError, match="needs OpenImageIO"):
        read_image(tmp_path / "a.tif")

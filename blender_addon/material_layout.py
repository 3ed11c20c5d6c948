"""Which template parts share a material slot, and how each slot addresses its UV tiles (NumPy only).

The template's UVs are UDIM tiles (u in [tile, tile + 1]): 1001 face chart, 1002 rest of the
skin, 1003 eyes, 1004 mouth, 1005 lashes. glTF has no UDIMs and USD viewers handle them
unevenly, so the mesh carries two UV maps:

- ``UVMap`` (the active render map, what exporters write as TEXCOORD_0 / primvars:st): each
  slot's tiles remapped into [0, 1]. Single-tile slots just drop the tile offset; the skin
  spans tiles 1001-1002 and is squeezed to u / 2, so the skin images are 2:1 atlases with
  tile 1001 on the left half and 1002 on the right.
- ``UDIM``: the template's UVs untouched, for painting with tiled images and for texture
  models that work on the template layout.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from sphear_core.errors import InputError
from sphear_core.template.parts import LASH_PARTS, SKIN_PARTS

#: (slot, template parts) in material-slot order
SLOTS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("skin", SKIN_PARTS),
    ("sclera", ("sclera_left", "sclera_right")),
    ("iris", ("iris_left", "iris_right")),
    ("cornea", ("cornea_left", "cornea_right")),
    ("teeth", ("teeth_upper", "teeth_lower")),
    ("gums", ("gums_upper", "gums_lower")),
    ("tongue", ("tongue",)),
    ("lashes", LASH_PARTS),
)
SLOT_NAMES = tuple(s for s, _ in SLOTS)

UV_RENDER = "UVMap"
UV_UDIM = "UDIM"


class SlotTiles(NamedTuple):
    """UDIM tiles of one slot: the first tile index (0 = 1001) and how many tiles wide it is."""

    first: int
    count: int


def face_slots(part_names, face_part) -> np.ndarray:
    """(F,) material slot index of every face. Raises InputError if a part has no slot."""
    part_to_slot = {}
    for k, (_, parts) in enumerate(SLOTS):
        for p in parts:
            part_to_slot[p] = k
    missing = [p for p in part_names if p not in part_to_slot]
    if missing:
        raise InputError(f"template parts {missing} have no material slot")
    lut = np.array([part_to_slot[p] for p in part_names], np.int32)
    return lut[np.asarray(face_part)]


def slot_tiles(uv, face_uv, slots) -> list[SlotTiles]:
    """The tile range each slot's faces cover, from the UVs themselves."""
    out = []
    uv = np.asarray(uv)
    for k in range(len(SLOTS)):
        u = uv[np.asarray(face_uv)[slots == k].ravel(), 0]
        if u.size == 0:
            out.append(SlotTiles(0, 1))
            continue
        first = int(np.floor(u.min() + 1e-6))
        last = max(first + 1, int(np.ceil(u.max() - 1e-6)))
        out.append(SlotTiles(first, last - first))
    return out


def render_uv(uv, face_uv, slots) -> np.ndarray:
    """(F * 3, 2) per-corner render UVs: each slot's tiles mapped into [0, 1] (see module doc)."""
    tiles = slot_tiles(uv, face_uv, slots)
    first = np.array([t.first for t in tiles], np.float32)[slots]
    count = np.array([t.count for t in tiles], np.float32)[slots]
    corner = np.asarray(uv, np.float32)[np.asarray(face_uv)]  # (F, 3, 2)
    corner[..., 0] = (corner[..., 0] - first[:, None]) / count[:, None]
    return corner.reshape(-1, 2)


def udim_uv(uv, face_uv) -> np.ndarray:
    """(F * 3, 2) per-corner template UVs with their UDIM tile offsets."""
    return np.asarray(uv, np.float32)[np.asarray(face_uv)].reshape(-1, 2)

"""Shape keys from vertex offsets: baked expression presets that travel in USD and glTF files."""

from __future__ import annotations

import numpy as np

from sphear_core.errors import ShapeError

from . import arrays

BASIS = "Basis"


def bake_offsets(obj, names, offsets: np.ndarray) -> list[str]:
    """Shape keys ``names`` on ``obj``: the basis (current rest mesh) plus ``offsets (K, V, 3)`` (SPHEAR axes).

    Existing keys with the same names are overwritten; a Basis key is added when missing.
    Returns the key names. Raises ShapeError / InputError before touching the mesh.
    """
    names = list(names)
    off = np.asarray(offsets, np.float32)
    n_v = len(obj.data.vertices)
    if off.shape != (len(names), n_v, 3):
        raise ShapeError(f"offsets must have shape ({len(names)}, {n_v}, 3), got {off.shape}")
    if len(set(names)) != len(names) or BASIS in names:
        raise ShapeError(f"shape key names must be unique and not {BASIS!r}: {names}")
    arrays.check_finite(off, "offsets")
    if obj.data.shape_keys is None:
        obj.shape_key_add(name=BASIS, from_mix=False)
    blocks = obj.data.shape_keys.key_blocks
    base = np.empty(n_v * 3, np.float32)
    obj.data.shape_keys.reference_key.data.foreach_get("co", base)
    base = base.reshape(-1, 3)
    for name, d in zip(names, off, strict=True):
        kb = blocks.get(name) or obj.shape_key_add(name=name, from_mix=False)
        kb.data.foreach_set("co", (base + arrays.to_blender_axes(d)).ravel())
        kb.slider_min, kb.slider_max = 0.0, 1.0
        kb.value = 0.0
    obj.data.update()
    return names


def key_offsets(obj, names) -> np.ndarray:
    """(K, V, 3) SPHEAR-axis offsets of the shape keys ``names`` from the basis."""
    keys = obj.data.shape_keys
    n_v = len(obj.data.vertices)
    base = np.empty(n_v * 3, np.float32)
    keys.reference_key.data.foreach_get("co", base)
    out = np.empty((len(names), n_v, 3), np.float32)
    buf = np.empty(n_v * 3, np.float32)
    for k, name in enumerate(names):
        keys.key_blocks[name].data.foreach_get("co", buf)
        out[k] = arrays.from_blender_axes((buf - base).reshape(-1, 3))
    return out


def key_names(obj) -> list[str]:
    keys = obj.data.shape_keys
    if keys is None:
        return []
    return [kb.name for kb in keys.key_blocks if kb != keys.reference_key]

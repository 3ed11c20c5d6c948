"""Latent codes and preset weights stored on the head object <-> NumPy.

Codes live in CollectionProperties of one float each (``value`` / ``weight``), because
Blender's vector properties stop at 32 entries and the codes are 64-d. ``foreach_set`` does
not fire property updates, so writing codes never re-enters the update callbacks.
"""

from __future__ import annotations

import numpy as np

from . import arrays


def read_values(collection, attr: str = "value") -> np.ndarray:
    """(N,) float32 of ``item.<attr>`` over a collection."""
    out = np.empty(len(collection), np.float32)
    if len(collection):
        collection.foreach_get(attr, out)
    return out


def write_values(collection, values, attr: str = "value") -> None:
    """Resize ``collection`` to ``len(values)`` and write them (finite values only)."""
    vals = arrays.check_finite(np.asarray(values, np.float32).ravel(), attr)
    while len(collection) > len(vals):
        collection.remove(len(collection) - 1)
    while len(collection) < len(vals):
        collection.add()
    if len(vals):
        collection.foreach_set(attr, vals)


def write_named(collection, names, values=None, attr: str = "weight") -> None:
    """Make ``collection`` hold one item per name (``item.name``), with ``values`` or zeros."""
    names = list(names)
    collection.clear()
    for n in names:
        collection.add().name = n
    if names:
        vals = np.zeros(len(names), np.float32) if values is None else np.asarray(values, np.float32)
        collection.foreach_set(attr, arrays.check_finite(vals, attr))


def read_named(collection, attr: str = "weight") -> dict[str, float]:
    vals = read_values(collection, attr)
    return {item.name: float(v) for item, v in zip(collection, vals, strict=True)}

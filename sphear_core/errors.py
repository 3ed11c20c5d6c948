"""Exception types raised at SPHEAR's public boundary.

Every input check raises one of these (never ``assert``), so callers can tell a bad
argument from a bug and the message names the offending shape, value or file.
"""

from __future__ import annotations


class SphearError(Exception):
    """Base class of every error SPHEAR raises on purpose."""


class InputError(SphearError, ValueError):
    """An argument has a bad value: NaN/inf, out of range, or the wrong kind."""


class ShapeError(InputError):
    """An array argument has the wrong shape or dtype."""


class MeshError(InputError):
    """A mesh is unusable: no faces, NaN vertices, non-manifold, too large, ..."""


class ModelFileError(SphearError, OSError):
    """A model file cannot be read: truncated, wrong version, pickled, corrupted."""


class TemplateMismatchError(ModelFileError):
    """A model file was made for a different template topology than the one in use."""


class MissingDependencyError(SphearError, ImportError):
    """An optional dependency (torch, mediapipe, bpy, ...) is needed but not installed."""

"""SPHEAR core: the statistical head model, its template, registration and I/O.

Pure NumPy with optional torch; never imports bpy (a test enforces it).
"""

__version__ = "0.1.0"

from sphear_core.errors import (  # noqa: F401  (re-exported public error types)
    InputError,
    MeshError,
    MissingDependencyError,
    ModelFileError,
    ShapeError,
    SphearError,
    TemplateMismatchError,
)

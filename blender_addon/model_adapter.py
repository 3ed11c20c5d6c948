"""The one place the add-on meets the geometry model G: codes in, rest vertices and joints out.

NumPy only (no bpy), so it is testable anywhere. G is "installed" when
``sphear_core.geometry.model`` imports and its default model file exists (or the head names
a model file). Until then :class:`HeadSource` serves the template's rest shape with zero
shape and expression dimensions, and the UI says "geometry model not installed"; nothing
is faked.

All knowledge of G's API is in :class:`_Geometry`. It follows ``sphear_core/geometry/model.py``
as it stands (``HeadModel(path, template)``, ``rest(HeadParams) -> (vertices, joints)``,
``shape_dim`` / ``expression_dim``) and issue 4's ``sample_head(rng, spec)`` in
``sphear_core.geometry.controls``. How presets and attribute directions are exposed is not
written yet; the lookups for them are marked ``ASSUMED`` and are the only lines that should
need changing when they land.
"""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np

from sphear_core.errors import InputError, ModelFileError, ShapeError, TemplateMismatchError
from sphear_core.template.template import Template, default_template

log = logging.getLogger(__name__)

GEOMETRY_MODULE = "sphear_core.geometry.model"
CONTROLS_MODULE = "sphear_core.geometry.controls"
HAIR_MODULE = "sphear_core.hair.model"
APPEARANCE_MODULE = "sphear_core.appearance.model"

#: Randomizable components, in UI order; ``ALL`` means every installed one.
COMPONENTS = ("SHAPE", "EXPRESSION", "APPEARANCE", "HAIR")


def module_installed(name: str) -> bool:
    """True when ``name`` can be found on the import path (without importing it)."""
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):
        return False


def _import(name: str):
    """The module ``name``, or None when it is missing or fails to import (logged)."""
    if not module_installed(name):
        return None
    try:
        return importlib.import_module(name)
    except Exception as exc:  # a half-installed model must not take the add-on down
        log.warning("%s is present but does not import: %s", name, exc)
        return None


def default_geometry_file() -> Path | None:
    """The embedded geometry model file, or None when G's code or its file is missing."""
    module = _import(GEOMETRY_MODULE)
    if module is None:
        return None
    path = getattr(module, "default_model_path", lambda: getattr(module, "DEFAULT_MODEL", None))()
    return Path(path) if path is not None and Path(path).is_file() else None


def geometry_installed() -> bool:
    return default_geometry_file() is not None


def hair_installed() -> bool:
    return module_installed(HAIR_MODULE)


def appearance_installed() -> bool:
    return module_installed(APPEARANCE_MODULE)


def component_installed(component: str) -> bool:
    """Whether the model behind a Randomize component (SHAPE, EXPRESSION, ...) is installed."""
    if component in ("SHAPE", "EXPRESSION"):
        return geometry_installed()
    if component == "APPEARANCE":
        return appearance_installed()
    if component == "HAIR":
        return hair_installed()
    raise InputError(f"unknown component {component!r}; expected one of {COMPONENTS}")


def not_installed_message(component: str) -> str:
    model = {"SHAPE": "geometry", "EXPRESSION": "geometry", "APPEARANCE": "appearance", "HAIR": "hair"}[component]
    return f"{model} model not installed: cannot randomize {component.lower()}"


@dataclass(frozen=True)
class RestShape:
    """A head before posing. vertices: (V, 3) metres; joints: (J, 3) rest joint positions."""

    vertices: np.ndarray
    joints: np.ndarray


@dataclass(frozen=True)
class Codes:
    """Latent codes of one head. shape: (S,), expression: (E,) (both empty without G)."""

    shape: np.ndarray
    expression: np.ndarray


def _finite_vector(x, name: str, length: int) -> np.ndarray:
    arr = np.asarray(x, np.float32).reshape(-1)
    if arr.shape != (length,):
        raise ShapeError(f"{name} must have shape ({length},), got {np.shape(x)}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name} contains NaN or inf at {np.nonzero(~np.isfinite(arr))[0].tolist()}")
    return arr


class _Geometry:
    """Thin wrapper over a loaded ``HeadModel``; the only code that knows G's API."""

    def __init__(self, model, module, controls=None):
        self.model = model
        self.module = module
        self.controls = controls
        self.shape_dim = int(model.shape_dim)
        self.expression_dim = int(model.expression_dim)
        # Presets: ARKit name -> (code (E,), articulation pose (J, 3)) from the model file, through
        # sphear_core.geometry.controls; attribute directions: name -> (S,) from the same module.
        self.presets: Mapping[str, tuple[np.ndarray, np.ndarray]] = {}
        self.directions: Mapping[str, np.ndarray] = {}
        if controls is not None:
            for name in controls.expression_presets(model):
                ctl = controls.expression_preset(model, name)
                self.presets[name] = (np.asarray(ctl.code, np.float32), np.asarray(ctl.pose, np.float32))
            if model.header.get("attributes", {}).get("features"):
                self.directions = {n: controls.attribute_direction(model, n) for n in controls.ATTRIBUTES}

    def mix(self, weights: Mapping[str, float]) -> tuple[np.ndarray, np.ndarray]:
        """(code (E,), pose (J, 3)) of a preset mix, mixed by the model's own rule (exact for blendshape mixes)."""
        used = {n: float(w) for n, w in weights.items() if w and n in self.presets}
        if not used:
            return np.zeros(self.expression_dim, np.float32), np.zeros((self.model.n_joints, 3), np.float32)
        ctl = self.controls.mix_expressions(self.model, used)
        return np.asarray(ctl.code, np.float32), np.asarray(ctl.pose, np.float32)

    def rest(self, shape: np.ndarray, expression: np.ndarray, n_joints: int, pose=None) -> RestShape:
        """Rest vertices and joints; ``pose`` (J, 3) articulates the mesh (a preset's jaw and eyes), joints stay at rest."""
        pose = np.zeros((n_joints, 3), np.float32) if pose is None else np.asarray(pose, np.float32)
        params = self.module.HeadParams(shape=shape[None], expression=expression[None], pose=pose[None],
                                        translation=np.zeros((1, 3), np.float32))
        if not np.any(pose):
            vertices, joints = self.model.rest(params)
        else:
            out = self.model.forward(params)
            vertices, joints = out.vertices, out.rest_joints
        return RestShape(np.asarray(vertices[0], np.float32), np.asarray(joints[0], np.float32))

    def sample(self, rng: np.random.Generator) -> Codes:
        sample_head = getattr(self.controls, "sample_head", None) or getattr(self.module, "sample_head", None)
        if sample_head is None:  # G's codes are whitened: the prior is N(0, I)
            return Codes(rng.standard_normal(self.shape_dim).astype(np.float32),
                         rng.standard_normal(self.expression_dim).astype(np.float32))
        spec = {"version": 1, "n": 1, "expression": "random"}
        if "model" in inspect.signature(sample_head).parameters:
            params = sample_head(rng, spec, model=self.model)
        else:  # issue 4's two-argument form
            params = sample_head(rng, spec)
        return Codes(np.asarray(params.shape, np.float32).reshape(-1),
                     np.asarray(params.expression, np.float32).reshape(-1))


class HeadSource:
    """What the add-on asks of the model for one head: dims, presets, and rest shapes.

    ``template`` is the rigged template; ``geometry`` a :class:`_Geometry` or None (template only).
    """

    def __init__(self, template: Template, geometry: _Geometry | None = None, path: str = ""):
        self.template = template
        self.geometry = geometry
        self.path = path

    # ------------------------------------------------------------------ what exists
    @property
    def has_geometry(self) -> bool:
        return self.geometry is not None

    @property
    def shape_dim(self) -> int:
        return self.geometry.shape_dim if self.geometry else 0

    @property
    def expression_dim(self) -> int:
        return self.geometry.expression_dim if self.geometry else 0

    @property
    def preset_names(self) -> tuple[str, ...]:
        return tuple(self.geometry.presets) if self.geometry else ()

    @property
    def attribute_names(self) -> tuple[str, ...]:
        return tuple(self.geometry.directions) if self.geometry else ()

    # ------------------------------------------------------------------ codes -> shapes
    def rest(self, shape=(), expression=(), pose=None) -> RestShape:
        """Rest vertices (V, 3) and joints (J, 3) for ``shape (S,)`` and ``expression (E,)``.

        ``pose`` (J, 3) axis-angle, optional: the articulation an expression preset implies (jaw,
        eyes), applied to the mesh; the joints stay at the identity's rest. Raises ShapeError for a
        wrong code length and InputError for NaN/inf.
        """
        s = _finite_vector(shape, "shape code", self.shape_dim)
        e = _finite_vector(expression, "expression code", self.expression_dim)
        if self.geometry is None:
            return RestShape(self.template.vertices, self.template.joint_positions)
        if pose is not None:
            pose = np.asarray(pose, np.float32)
            if pose.shape != (self.template.n_joints, 3) or not np.all(np.isfinite(pose)):
                raise InputError(f"preset pose must be a finite ({self.template.n_joints}, 3) array, got {pose.shape}")
        return self.geometry.rest(s, e, self.template.n_joints, pose)

    def _checked_weights(self, weights: Mapping[str, float]) -> dict:
        for name, w in weights.items():
            if not np.isfinite(w):
                raise InputError(f"preset weight {name!r} is {w}")
        return dict(weights)

    def expression_from_presets(self, weights: Mapping[str, float]) -> np.ndarray:
        """Expression code (E,) of a mix of ARKit presets (``{name: weight}``; unknown names are ignored)."""
        weights = self._checked_weights(weights)
        if self.geometry is None:
            return np.zeros(0, np.float32)
        return self.geometry.mix(weights)[0]

    def preset_pose(self, weights: Mapping[str, float]) -> np.ndarray | None:
        """(J, 3) articulation of a preset mix (jawOpen turns the jaw, eyeLook* the eyes), None without G."""
        weights = self._checked_weights(weights)
        if self.geometry is None:
            return None
        return self.geometry.mix(weights)[1]

    def shape_with_attributes(self, shape, attributes: Mapping[str, float]) -> np.ndarray:
        """Shape code (S,) moved along the learned attribute directions by ``attributes``."""
        s = _finite_vector(shape, "shape code", self.shape_dim).copy()
        if self.geometry is None:
            return s
        for name, a in attributes.items():
            if a and name in self.geometry.directions:
                if not np.isfinite(a):
                    raise InputError(f"attribute {name!r} is {a}")
                s += np.float32(a) * np.asarray(self.geometry.directions[name], np.float32)
        return s

    def preset_offsets(self, shape, names) -> np.ndarray:
        """Per-preset vertex offsets (K, V, 3) from the neutral head of ``shape``, for shape keys."""
        neutral = self.rest(shape, np.zeros(self.expression_dim, np.float32)).vertices
        out = np.empty((len(names), self.template.n_vertices, 3), np.float32)
        for k, name in enumerate(names):
            code, pose = self.geometry.mix({name: 1.0})
            out[k] = self.rest(shape, code, pose).vertices - neutral
        return out

    def sample(self, rng: np.random.Generator) -> Codes:
        """Codes drawn from the prior (empty codes without G)."""
        if self.geometry is None:
            return Codes(np.zeros(0, np.float32), np.zeros(0, np.float32))
        return self.geometry.sample(rng)


def check_model_file(path: str, template: Template) -> dict:
    """Header of the model file at ``path`` after checking it was made for ``template``.

    Raises ModelFileError (missing, corrupted, not a SPHEAR file) or TemplateMismatchError.
    """
    from sphear_core.io.modelfile import load_model_file, read_header

    header = read_header(path)
    if header.get("template_hash") != template.hash:
        # Let the core raise its own TemplateMismatchError (it names the file and both hashes);
        # it checks the hash before reading any array, so this costs one header read.
        load_model_file(path, template_hash=template.hash)
        raise TemplateMismatchError(f"{path}: made for another template than the one in use")
    return header


def _load_geometry(path: str, template: Template) -> _Geometry | None:
    """G for model file ``path`` ("" = the default one), or None when G is not installed."""
    if not path and default_geometry_file() is None:
        return None
    module = _import(GEOMETRY_MODULE)
    if module is None:
        raise ModelFileError(f"{path}: is a geometry model file, but the geometry model code is not installed "
                             f"in this SPHEAR ({GEOMETRY_MODULE} missing)")
    model = module.HeadModel(path or None, template)
    return _Geometry(model, module, _import(CONTROLS_MODULE))


_CACHE: dict[tuple[str, float], HeadSource] = {}


def get_source(path: str = "") -> HeadSource:
    """The head source for model file ``path`` ("" = the embedded default), cached per file version.

    Raises ModelFileError / TemplateMismatchError for a bad file (checked before G loads it).
    Without G, or with G's code but no default model file, ``get_source("")`` is the template.
    """
    template = default_template()
    file = Path(path) if path else default_geometry_file()
    mtime = os.path.getmtime(file) if file is not None and file.exists() else 0.0
    key = (path, mtime)
    if key in _CACHE:
        return _CACHE[key]
    if path:
        header = check_model_file(path, template)
        if header.get("component") != "geometry":
            raise ModelFileError(f"{path}: holds component {header.get('component')!r}, not a geometry model")
    source = HeadSource(template, _load_geometry(path, template), path)
    _CACHE[key] = source
    return source


def clear_cache() -> None:
    _CACHE.clear()

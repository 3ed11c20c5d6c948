"""Spherical-embedding registration (paper §3.1, Supp. A.1/A.2).

Names are resolved lazily, so ``import sphear_core.registration`` (and any torch-free submodule
such as the baselines or ``sampling``'s NumPy half) does not import torch; the first access to a
torch-backed name imports it, or raises MissingDependencyError when torch is not installed.

Public API::

    register(scan_V, scan_F, *, landmarks="auto", steps=10000, prior="default", ...) -> Registration
    register_file(path, out_dir, ...) / register_folder(in_dir, out_dir, ...)   (resumable)
    ScanColors(vertex_colors= | uv=, face_uv=, texture=) / scan_colors(mesh, path)  (register(colors=))
    landmark_procrustes / procrustes_only / nricp("amberg" | "sumner", ...)    (baselines)
    fit_pair(template_V, template_F, scan_V, scan_F, template_lmks, scan_lmks, *, steps, ...) -> PairEmbedding
    fit_single(V, F, *, steps, ...) -> SurfaceEmbedding
    PairEmbedding.register(points_t) / .encode / .decode / .transfer / .to_arrays / .from_arrays / .save / .load
    SurfaceEmbedding.reconstruct / .reconstruction_error_mm / .normal_error_deg / ...
"""

from __future__ import annotations

import importlib

_LAZY = {
    "register": "pipeline",
    "register_file": "pipeline",
    "register_folder": "pipeline",
    "Registration": "pipeline",
    "prepare_scan": "pipeline",
    "ScanColors": "pipeline",
    "scan_colors": "pipeline",
    "landmark_procrustes": "baselines",
    "nricp": "baselines",
    "procrustes_only": "baselines",
    "fit_pair": "train",
    "fit_single": "train",
    "TrainConfig": "train",
    "PairTrainer": "train",
    "SurfaceTrainer": "train",
    "PairEmbedding": "embedding",
    "SurfaceEmbedding": "embedding",
    "SphereEmbedding": "embedding",
    "Normalization": "embedding",
    "surface_normalization": "embedding",
    "truncated_normal_codes": "embedding",
    "ResidualMLP": "siren",
    "Modulator": "siren",
    "Modulation": "siren",
    "w_reg_schedule": "losses",
    "sample_surface": "sampling",
    "sample_sphere": "sampling",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    try:
        mod = importlib.import_module(f"{__name__}.{module}")
    except ImportError as exc:
        if exc.name == "torch" or (exc.name or "").startswith("torch."):
            from sphear_core.errors import MissingDependencyError

            raise MissingDependencyError(
                f"sphear_core.registration.{name} needs torch: pip install 'sphear[torch]'") from exc
        raise
    value = getattr(mod, name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY))

"""Area-weighted surface sampling of triangle meshes and uniform sphere sampling (NumPy and torch).

Every function takes an explicit generator (``np.random.Generator`` for the NumPy versions,
``torch.Generator`` for the torch ones), never the global RNG. The torch versions run on the
device of their inputs; their generator must live on that device.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sphear_core._checks import as_float_array, as_index_array
from sphear_core.errors import InputError, MeshError, ShapeError


@dataclass(frozen=True)
class SurfaceSamples:
    """Samples on a triangle mesh.

    points: (N, 3); face: (N,) int64 face ids; bary: (N, 3) barycentric weights of the face's
    corners, so ``points == (bary[:, :, None] * V[F[face]]).sum(1)``. NumPy or torch arrays.
    """

    points: object
    face: object
    bary: object


def check_mesh(V, F, name: str = "mesh") -> tuple[np.ndarray, np.ndarray]:
    """Return (V float32 (N,3), F int64 (M,3)) or raise ShapeError / MeshError naming ``name``."""
    V = np.asarray(V)
    if V.ndim != 2 or V.shape[1] != 3 or V.shape[0] < 3:
        raise ShapeError(f"{name} vertices must have shape (N>=3, 3), got {V.shape}")
    if not np.all(np.isfinite(V)):
        raise MeshError(f"{name} vertices contain NaN or inf ({int((~np.isfinite(V)).any(1).sum())} vertices)")
    V = as_float_array(V, f"{name} vertices", (None, 3))
    F_arr = np.asarray(F)
    if F_arr.size == 0:
        raise MeshError(f"{name} has no faces")
    F = as_index_array(F_arr, f"{name} faces", (None, 3), upper=V.shape[0])
    if not face_areas(V, F).sum() > 0:
        raise MeshError(f"{name} has zero surface area")
    return V, F


def face_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(M,) triangle areas (float64) of V (N, 3), F (M, 3)."""
    V = np.asarray(V, np.float64)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def vertex_normals(V, F, *, return_used: bool = False):
    """(N, 3) unit area-weighted vertex normals of V (N, 3), F (M, 3) (float64 accumulation).

    With ``return_used`` also returns an (N,) bool mask of vertices that some face uses.
    """
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    fn = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])  # length = 2 * area
    n = np.zeros_like(V)
    for k in range(3):
        np.add.at(n, F[:, k], fn)
    length = np.linalg.norm(n, axis=1)
    used = length > 0
    n[used] /= length[used, None]
    return (n, used) if return_used else n


def _bary_from_uniform(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    su = np.sqrt(u)
    return np.stack([1.0 - su, su * (1.0 - v), su * v], axis=1)


def sample_surface(V, F, n: int, rng: np.random.Generator) -> SurfaceSamples:
    """``n`` points uniform by area on the mesh (V (N, 3), F (M, 3)) with a NumPy generator."""
    if not isinstance(rng, np.random.Generator):
        raise InputError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    if n < 0:
        raise InputError(f"n must be >= 0, got {n}")
    V, F = check_mesh(V, F)
    cdf = np.cumsum(face_areas(V, F))
    face = np.minimum(np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right"), len(F) - 1)
    bary = _bary_from_uniform(rng.random(n), rng.random(n))
    pts = (bary[:, :, None] * V[F[face]].astype(np.float64)).sum(1)
    return SurfaceSamples(points=pts.astype(np.float32), face=face.astype(np.int64), bary=bary.astype(np.float32))


def sample_sphere(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) float32 points uniform on the unit sphere, NumPy generator."""
    if not isinstance(rng, np.random.Generator):
        raise InputError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    x = rng.standard_normal((n, 3))
    return (x / np.linalg.norm(x, axis=1, keepdims=True).clip(1e-12)).astype(np.float32)


# --------------------------------------------------------------------------------------------
# torch versions (import torch lazily: the NumPy half of this module must work without it)
# --------------------------------------------------------------------------------------------
class TorchSurfaceSampler:
    """Repeated area-weighted sampling of one mesh on a torch device.

    V: (N, 3) tensor, F: (M, 3) int64 tensor on the same device (already checked by the caller,
    e.g. with :func:`check_mesh`). The face CDF is built once in float64. :meth:`set_face_weights`
    adds a second CDF, area x a per-face weight, that ``sample(..., weighted=True)`` draws from
    (the error-driven samples of ``TrainConfig.adaptive_sampling``).
    """

    def __init__(self, V, F):
        import torch

        self.V = V
        self.F = F
        tri = V[F].to(torch.float64)  # (M, 3, 3)
        self.area = 0.5 * torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], dim=1).norm(dim=1)
        self.cdf = self._cdf(self.area)
        self.weighted_cdf = None

    @staticmethod
    def _cdf(mass):
        import torch

        cdf = torch.cumsum(mass, 0)
        return cdf / cdf[-1]

    def set_face_weights(self, weight) -> None:
        """Draw ``weighted`` samples with density proportional to ``weight`` (M,) >= 0 per unit area."""
        import torch

        w = torch.as_tensor(weight, device=self.area.device, dtype=torch.float64)
        if w.shape != self.area.shape:
            raise ShapeError(f"face weights must have shape {tuple(self.area.shape)}, got {tuple(w.shape)}")
        if not bool(torch.isfinite(w).all()) or bool((w < 0).any()):
            raise InputError("face weights must be finite and >= 0")
        mass = self.area * w
        self.weighted_cdf = self._cdf(mass) if float(mass.sum()) > 0 else None

    def sample(self, n: int, generator, *, weighted: bool = False) -> SurfaceSamples:
        """``n`` samples drawn with ``generator`` (a torch.Generator on the mesh's device), uniform
        by area, or by area x face weight when ``weighted`` (uniform until weights are set)."""
        import torch

        dev = self.V.device
        cdf = self.weighted_cdf if weighted and self.weighted_cdf is not None else self.cdf
        r = torch.rand((3, n), generator=generator, device=dev, dtype=torch.float64)
        face = torch.searchsorted(cdf, r[0], right=True).clamp_max(self.F.shape[0] - 1)
        su = r[1].sqrt()
        bary = torch.stack([1.0 - su, su * (1.0 - r[2]), su * r[2]], dim=1).to(self.V.dtype)
        pts = (bary.unsqueeze(-1) * self.V[self.F[face]]).sum(1)
        return SurfaceSamples(points=pts, face=face, bary=bary)


def sample_sphere_torch(n: int, generator, *, device=None, dtype=None):
    """(n, 3) points uniform on the unit sphere with a torch.Generator (on ``device``)."""
    import torch

    x = torch.randn((n, 3), generator=generator, device=device, dtype=dtype or torch.float32)
    return x / x.norm(dim=1, keepdim=True).clamp_min(1e-12)

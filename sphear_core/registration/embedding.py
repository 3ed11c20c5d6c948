"""Sphere embeddings: encoder f (surface -> unit sphere) and decoder g (sphere -> surface).

Paper eqs 1-2 (pair, with code modulation) and Supp. A.1 eqs 4-5 (single surface)::

    f(x, c) = Pi(x + S_e(x) (.) S_e^m(c))        g(y, c) = y + S_d(y) (.) S_d^m(c)

``(.)`` is "S modulated by S^m" (see :class:`~sphear_core.registration.siren.Modulator`: by
default the modulator scales the hidden activations, Mehta et al. style). The networks work in
*unit* coordinates: every surface is first mapped by its own :class:`Normalization` (area-weighted
centroid to the origin, RMS radius of the surface to 1), so it straddles the unit sphere and the
zero-residual start ``f = Pi``, ``g = id`` is already a rough embedding. Outputs of the facades
:class:`PairEmbedding` / :class:`SurfaceEmbedding` are mapped back to metres.

Weights are stored without pickle: ``to_arrays() -> dict[str, np.ndarray]`` / ``from_arrays``,
and ``save``/``load`` wrap them in a SPHEAR model file (component ``"registration"``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np
import torch
from torch import nn

from sphear_core._checks import as_float_array, as_index_array
from sphear_core.errors import InputError, MeshError, ModelFileError, ShapeError
from sphear_core.registration.siren import (
    RFF_SIGMA,
    Modulation,
    Modulator,
    ResidualMLP,
    hessian_frobenius_sq,
)

COMPONENT = "registration"
ARRAYS_VERSION = 1
DEFAULT_BATCH = 32768


# ------------------------------------------------------------------------------------------------
# normalisation
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Normalization:
    """Similarity map between metres and the networks' unit coordinates: ``u = (x - centre) / scale``.

    centre: (3,) metres; scale: metres (the surface's area-weighted RMS radius about ``centre``).
    """

    centre: np.ndarray
    scale: float

    def to_unit(self, x):
        """(N, 3) metres -> (N, 3) unit coordinates (numpy or torch, same kind out)."""
        c = self.centre if isinstance(x, np.ndarray) else x.new_tensor(self.centre)
        return (x - c) / self.scale

    def from_unit(self, u):
        """(N, 3) unit coordinates -> (N, 3) metres (numpy or torch, same kind out)."""
        c = self.centre if isinstance(u, np.ndarray) else u.new_tensor(self.centre)
        return u * self.scale + c


def surface_normalization(V: np.ndarray, F: np.ndarray) -> Normalization:
    """Area-weighted centroid and RMS radius of the triangle surface (V (N,3), F (M,3)).

    Uses the exact second moment of each triangle, so the result does not depend on how the
    surface is tessellated (and a subdivided template gets the same normalisation).
    """
    V = np.asarray(V, np.float64)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    total = area.sum()
    if not total > 0:
        raise InputError("surface has zero area; cannot normalise it")
    centroid = (area[:, None] * (a + b + c) / 3.0).sum(0) / total
    a, b, c = a - centroid, b - centroid, c - centroid
    # E|p|^2 over a triangle = (|a|^2+|b|^2+|c|^2 + a.b + b.c + c.a) / 6
    m2 = ((a * a).sum(1) + (b * b).sum(1) + (c * c).sum(1)
          + (a * b).sum(1) + (b * c).sum(1) + (c * a).sum(1)) / 6.0
    rms = math.sqrt((area * m2).sum() / total)
    return Normalization(centre=centroid.astype(np.float32), scale=float(rms))


# ------------------------------------------------------------------------------------------------
# codes
# ------------------------------------------------------------------------------------------------
def truncated_normal_codes(n: int, dim: int = 3, *, generator: torch.Generator, bound: float = 2.0) -> torch.Tensor:
    """(n, dim) float32 codes from a standard normal truncated to [-bound, bound] (inverse CDF)."""
    lo = 0.5 * (1.0 + math.erf(-bound / math.sqrt(2.0)))
    u = lo + (1.0 - 2.0 * lo) * torch.rand((n, dim), generator=generator, dtype=torch.float64)
    return (math.sqrt(2.0) * torch.erfinv(2.0 * u - 1.0)).to(torch.float32)


# ------------------------------------------------------------------------------------------------
# the networks
# ------------------------------------------------------------------------------------------------
def project_to_sphere(v: torch.Tensor, eps: float = 1e-9) -> torch.Tensor:
    """Pi: (N, 3) -> (N, 3) rows scaled to unit length."""
    return v / v.norm(dim=-1, keepdim=True).clamp_min(eps)


class SphereEmbedding(nn.Module):
    """Encoder S_e and decoder S_d (and, when ``modulated``, their modulators S_e^m, S_d^m).

    All inputs and outputs are in unit coordinates, points (..., 3). ``code`` is (code_dim,) for
    one surface; for K surfaces in one batch pass points (K, N, 3) and a modulation from
    ``per_code(encoder_modulation(codes (K, code_dim)))`` to the ``*_with`` methods. The code is
    ignored when not modulated.
    """

    def __init__(self, *, modulated: bool = True, modulation: str = "hidden", arch: str = "siren",
                 hidden: int = 128, n_hidden: int = 5, omega0: float = 30.0, omega0_hidden: float = 30.0,
                 code_dim: int = 3, rff_sigma: float = RFF_SIGMA, last_scale: float = 1e-2,
                 generator: torch.Generator | None = None):
        super().__init__()
        gen = generator if generator is not None else torch.Generator().manual_seed(0)
        net = dict(arch=arch, hidden=hidden, n_hidden=n_hidden, omega0=omega0, omega0_hidden=omega0_hidden,
                   rff_sigma=rff_sigma, last_scale=last_scale)
        self.S_e = ResidualMLP(generator=gen, **net)
        self.S_d = ResidualMLP(generator=gen, **net)
        self.modulated = bool(modulated)
        self.S_e_m = self.S_d_m = None
        if self.modulated:
            mod = dict(mode=modulation, code_dim=code_dim, hidden=hidden, n_hidden=n_hidden)
            self.S_e_m = Modulator(generator=gen, **mod)
            self.S_d_m = Modulator(generator=gen, **mod)
        self._config = dict(modulated=self.modulated, modulation=modulation, arch=arch, hidden=hidden,
                            n_hidden=n_hidden, omega0=float(omega0), omega0_hidden=float(omega0_hidden),
                            code_dim=code_dim, rff_sigma=float(rff_sigma), last_scale=float(last_scale))

    @property
    def config(self) -> dict:
        """Constructor arguments (JSON-serialisable) that rebuild this module's structure."""
        return dict(self._config)

    def _mod(self, modulator: Modulator | None, code: torch.Tensor | None) -> Modulation | None:
        if modulator is None:
            return None
        if code is None:
            raise InputError("this embedding is modulated: pass a code")
        return modulator(code)

    def encoder_modulation(self, code: torch.Tensor | None) -> Modulation | None:
        """S_e^m(c) for code (code_dim,) or (K, code_dim); None when not modulated."""
        return self._mod(self.S_e_m, code)

    def decoder_modulation(self, code: torch.Tensor | None) -> Modulation | None:
        """S_d^m(c) for code (code_dim,) or (K, code_dim); None when not modulated."""
        return self._mod(self.S_d_m, code)

    def encode(self, x: torch.Tensor, code: torch.Tensor | None = None) -> torch.Tensor:
        """f: (..., 3) unit coordinates -> (..., 3) points on the unit sphere."""
        return self.encode_with(x, self.encoder_modulation(code))

    def decode(self, y: torch.Tensor, code: torch.Tensor | None = None) -> torch.Tensor:
        """g: (..., 3) sphere points -> (..., 3) unit coordinates."""
        return self.decode_with(y, self.decoder_modulation(code))

    def encode_with(self, x: torch.Tensor, mod: Modulation | None) -> torch.Tensor:
        """f with a precomputed modulation (see :func:`select_rows`)."""
        return project_to_sphere(x + self.S_e(x, mod))

    def decode_with(self, y: torch.Tensor, mod: Modulation | None) -> torch.Tensor:
        """g with a precomputed modulation."""
        return y + self.S_d(y, mod)

    def decode_derivatives(self, y: torch.Tensor, code: torch.Tensor | None = None, order: int = 2,
                           mod: Modulation | None = None) -> torch.Tensor:
        """Closed-form derivatives of the decoder *residual* S_d(.) (.) S_d^m(c) at y.

        y: (..., 3). Returns (..., 10, 3) (see ``siren`` for the channel layout). g = y + residual, so g's
        Jacobian is I + T[:, 1:4] and g's Hessian equals the residual's: T[:, 4:10]. The
        modulation depends only on c, so it enters as a constant factor. ``mod`` (precomputed)
        overrides ``code``.
        """
        if mod is None:
            mod = self.decoder_modulation(code)
        return self.S_d.forward_derivatives(y, mod, order=order)

    def decoder_hessian_sq(self, y: torch.Tensor, code: torch.Tensor | None = None,
                           mod: Modulation | None = None) -> torch.Tensor:
        """||H_g(y)||_F^2 per point: (..., 3) sphere points -> (...,), differentiable."""
        return hessian_frobenius_sq(self.decode_derivatives(y, code, order=2, mod=mod))


def per_code(mod: Modulation | None) -> Modulation | None:
    """Modulations of K codes, (K, D) vectors, made to broadcast over inputs (K, N, 3): (K, 1, D)."""
    if mod is None:
        return None
    hidden = None if mod.hidden is None else tuple(m.unsqueeze(-2) for m in mod.hidden)
    output = None if mod.output is None else mod.output.unsqueeze(-2)
    return Modulation(hidden=hidden, output=output)


def select_rows(mod: Modulation | None, index: torch.Tensor) -> Modulation | None:
    """Per-row modulation from the modulations of K codes: vectors (K, D) -> (N, D) by ``index`` (N,)."""
    if mod is None:
        return None
    hidden = None if mod.hidden is None else tuple(m[index] for m in mod.hidden)
    output = None if mod.output is None else mod.output[index]
    return Modulation(hidden=hidden, output=output)


# ------------------------------------------------------------------------------------------------
# batched evaluation helpers shared by the facades
# ------------------------------------------------------------------------------------------------
def _module_device_dtype(module: nn.Module):
    p = next(module.parameters())
    return p.device, p.dtype


def _apply(module: SphereEmbedding, fn, points, name: str, batch_size: int):
    """Evaluate ``fn(tensor_chunk) -> tensor`` on (N, 3) ``points``.

    A numpy input is checked, evaluated without autograd in chunks of ``batch_size`` and returned
    as float32 numpy. A torch input is evaluated in one differentiable pass and returned as torch.
    """
    if isinstance(points, torch.Tensor):
        if points.dim() != 2 or points.shape[1] != 3:
            raise ShapeError(f"{name} must have shape (N, 3), got {tuple(points.shape)}")
        if not bool(torch.isfinite(points).all()):
            raise InputError(f"{name} contains NaN or inf")
        device, dtype = _module_device_dtype(module)
        return fn(points.to(device=device, dtype=dtype))  # differentiable cast to the weights' kind
    arr = as_float_array(points, name, (None, 3))
    device, dtype = _module_device_dtype(module)
    out = np.empty(arr.shape, np.float32)
    with torch.no_grad():
        for s in range(0, arr.shape[0], batch_size):
            chunk = torch.as_tensor(arr[s:s + batch_size], device=device, dtype=dtype)
            out[s:s + batch_size] = fn(chunk).to("cpu", torch.float32).numpy()
    return out


def _code_tensor(code: np.ndarray, like: torch.Tensor) -> torch.Tensor:
    return torch.as_tensor(code, device=like.device, dtype=like.dtype)


# ------------------------------------------------------------------------------------------------
# facades
# ------------------------------------------------------------------------------------------------
class PairEmbedding:
    """A trained joint embedding of a template and a scan (paper §3.1).

    Holds the :class:`SphereEmbedding` (``module``), the codes ``code_template``, ``code_scan``
    (3,) and the per-surface normalisations. All point arguments are (N, 3) metres; numpy in ->
    numpy float32 out (batched, no autograd); torch in -> torch out (differentiable).
    """

    SURFACES = ("template", "scan")

    def __init__(self, module: SphereEmbedding, code_template: np.ndarray, code_scan: np.ndarray,
                 norm_template: Normalization, norm_scan: Normalization, *, info: Mapping | None = None):
        if not module.modulated:
            raise InputError("PairEmbedding needs a modulated SphereEmbedding")
        self.module = module
        self.code_template = np.array(code_template, np.float32).reshape(-1)  # own, writable copies
        self.code_scan = np.array(code_scan, np.float32).reshape(-1)
        self.norm_template, self.norm_scan = norm_template, norm_scan
        self.info = dict(info or {})

    def _surface(self, which: str):
        if which == "template":
            return self.code_template, self.norm_template
        if which == "scan":
            return self.code_scan, self.norm_scan
        raise InputError(f"surface must be one of {self.SURFACES}, got {which!r}")

    def encode(self, points, surface: str = "template", *, batch_size: int = DEFAULT_BATCH):
        """f(x, c): (N, 3) metres on ``surface`` -> (N, 3) unit-sphere points."""
        code, norm = self._surface(surface)
        fn = lambda x: self.module.encode(norm.to_unit(x), _code_tensor(code, x))  # noqa: E731
        return _apply(self.module, fn, points, "points", batch_size)

    def decode(self, sphere_points, surface: str = "scan", *, batch_size: int = DEFAULT_BATCH):
        """g(y, c): (N, 3) sphere points -> (N, 3) metres on ``surface``."""
        code, norm = self._surface(surface)
        fn = lambda y: norm.from_unit(self.module.decode(y, _code_tensor(code, y)))  # noqa: E731
        return _apply(self.module, fn, sphere_points, "sphere_points", batch_size)

    def register(self, points_t, *, batch_size: int = DEFAULT_BATCH):
        """R = g(f(x, c_t), c_s): (N, 3) template points (metres) -> (N, 3) on the scan (metres).

        Works for any tessellation of the template surface (no retraining).
        """
        return self.transfer(points_t, "template", "scan", batch_size=batch_size)

    def transfer(self, points, source: str, target: str, *, batch_size: int = DEFAULT_BATCH):
        """g(f(x, c_source), c_target): (N, 3) metres on ``source`` -> (N, 3) metres on ``target``."""
        cs, ns = self._surface(source)
        ct, nt = self._surface(target)

        def fn(x):
            y = self.module.encode(ns.to_unit(x), _code_tensor(cs, x))
            return nt.from_unit(self.module.decode(y, _code_tensor(ct, x)))

        return _apply(self.module, fn, points, "points", batch_size)

    def reconstruct(self, points, surface: str = "scan", *, batch_size: int = DEFAULT_BATCH):
        """g(f(x, c), c): (N, 3) metres -> the self-reconstruction on the same ``surface``."""
        return self.transfer(points, surface, surface, batch_size=batch_size)

    # --- storage ---------------------------------------------------------------------------------
    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays (no objects) that :meth:`from_arrays` turns back into this embedding."""
        arrays = _module_arrays(self.module, kind="pair", info=self.info)
        arrays["code_template"] = self.code_template.copy()
        arrays["code_scan"] = self.code_scan.copy()
        arrays.update(_norm_arrays("template", self.norm_template))
        arrays.update(_norm_arrays("scan", self.norm_scan))
        return arrays

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], *, device="cpu") -> "PairEmbedding":
        module, meta = _module_from_arrays(arrays, kind="pair", device=device)
        return cls(module, _get(arrays, "code_template"), _get(arrays, "code_scan"),
                   _norm_from_arrays(arrays, "template"), _norm_from_arrays(arrays, "scan"),
                   info=meta.get("info"))

    def save(self, path, **header) -> Path:
        """Write a SPHEAR model file (component "registration"); ``header`` goes to save_model_file."""
        return _save(path, self.to_arrays(), self.module, **header)

    @classmethod
    def load(cls, path, *, device="cpu") -> "PairEmbedding":
        return cls.from_arrays(_load(path), device=device)


class SurfaceEmbedding:
    """A trained single-surface embedding (Supp. A.1, eqs 4-5): f(x) = Pi(x + S_e(x)), g(y) = y + S_d(y).

    Point arguments are (N, 3) metres; numpy in -> numpy float32 out, torch in -> torch out.
    """

    def __init__(self, module: SphereEmbedding, norm: Normalization, *, info: Mapping | None = None):
        if module.modulated:
            raise InputError("SurfaceEmbedding needs an unmodulated SphereEmbedding")
        self.module, self.norm = module, norm
        self.info = dict(info or {})

    def encode(self, points, *, batch_size: int = DEFAULT_BATCH):
        """f: (N, 3) metres -> (N, 3) unit-sphere points."""
        return _apply(self.module, lambda x: self.module.encode(self.norm.to_unit(x)), points, "points", batch_size)

    def decode(self, sphere_points, *, batch_size: int = DEFAULT_BATCH):
        """g: (N, 3) sphere points -> (N, 3) metres."""
        return _apply(self.module, lambda y: self.norm.from_unit(self.module.decode(y)), sphere_points,
                      "sphere_points", batch_size)

    def reconstruct(self, points, *, batch_size: int = DEFAULT_BATCH):
        """g(f(x)): (N, 3) metres -> (N, 3) metres (on the learned surface)."""
        fn = lambda x: self.norm.from_unit(self.module.decode(self.module.encode(self.norm.to_unit(x))))  # noqa: E731
        return _apply(self.module, fn, points, "points", batch_size)

    def reconstruction_error_mm(self, V, *, batch_size: int = DEFAULT_BATCH) -> float:
        """Mean over vertices of ||g(f(v)) - v|| in millimetres (A.1's L_rec over all vertices). V: (N, 3) m."""
        V = as_float_array(V, "V", (None, 3))
        R = self.reconstruct(V, batch_size=batch_size)
        return float(np.linalg.norm(R.astype(np.float64) - V, axis=1).mean() * 1000.0)

    def normal_error_deg(self, V, F, *, batch_size: int = DEFAULT_BATCH) -> float:
        """Mean angle (degrees) between the vertex normals of (V, F) and of (g(f(V)), F).

        V: (N, 3) metres, F: (M, 3) triangles. Area-weighted vertex normals; vertices that no
        face uses are skipped.
        """
        from sphear_core.registration.sampling import vertex_normals

        V = as_float_array(V, "V", (None, 3))
        F = as_index_array(F, "F", (None, 3), upper=V.shape[0])
        if F.shape[0] == 0:
            raise MeshError("F has no faces")
        R = self.reconstruct(V, batch_size=batch_size)
        n0, used = vertex_normals(V, F, return_used=True)
        n1 = vertex_normals(R, F)
        cos = np.clip((n0 * n1).sum(1), -1.0, 1.0)[used]
        return float(np.degrees(np.arccos(cos)).mean())

    def to_arrays(self) -> dict[str, np.ndarray]:
        arrays = _module_arrays(self.module, kind="surface", info=self.info)
        arrays.update(_norm_arrays("surface", self.norm))
        return arrays

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], *, device="cpu") -> "SurfaceEmbedding":
        module, meta = _module_from_arrays(arrays, kind="surface", device=device)
        return cls(module, _norm_from_arrays(arrays, "surface"), info=meta.get("info"))

    def save(self, path, **header) -> Path:
        return _save(path, self.to_arrays(), self.module, **header)

    @classmethod
    def load(cls, path, *, device="cpu") -> "SurfaceEmbedding":
        return cls.from_arrays(_load(path), device=device)


# ------------------------------------------------------------------------------------------------
# arrays <-> module
# ------------------------------------------------------------------------------------------------
def _get(arrays: Mapping[str, np.ndarray], name: str) -> np.ndarray:
    try:
        return np.asarray(arrays[name])
    except KeyError:
        raise ModelFileError(f"registration arrays have no {name!r} (have {sorted(arrays)})") from None


def _module_arrays(module: SphereEmbedding, *, kind: str, info: Mapping) -> dict[str, np.ndarray]:
    meta = {"version": ARRAYS_VERSION, "kind": kind, "config": module.config, "info": dict(info)}
    # (1,)-shaped, not 0-d: np.ascontiguousarray (used by the model-file writer) promotes 0-d to 1-d
    arrays = {"meta_json": np.array([json.dumps(meta, sort_keys=True)])}
    for name, t in module.state_dict().items():
        arrays["w." + name] = t.detach().to("cpu").numpy().copy()
    return arrays


def _module_from_arrays(arrays: Mapping[str, np.ndarray], *, kind: str, device) -> tuple[SphereEmbedding, dict]:
    try:
        meta = json.loads(str(_get(arrays, "meta_json").reshape(-1)[0]))
    except json.JSONDecodeError as exc:
        raise ModelFileError(f"registration meta_json is not valid JSON ({exc})") from None
    if meta.get("version") != ARRAYS_VERSION:
        raise ModelFileError(f"registration arrays version {meta.get('version')!r}, expected {ARRAYS_VERSION}")
    if meta.get("kind") != kind:
        raise ModelFileError(f"registration arrays hold a {meta.get('kind')!r} embedding, expected {kind!r}")
    module = SphereEmbedding(**meta["config"])
    state = module.state_dict()
    weights = {k[2:]: v for k, v in arrays.items() if k.startswith("w.")}
    if set(weights) != set(state):
        raise ModelFileError(f"registration weights do not match the network: missing "
                             f"{sorted(set(state) - set(weights))}, unexpected {sorted(set(weights) - set(state))}")
    for k, ref in state.items():
        if tuple(weights[k].shape) != tuple(ref.shape):
            raise ModelFileError(f"registration weight {k!r} has shape {weights[k].shape}, expected {tuple(ref.shape)}")
    module.load_state_dict({k: torch.as_tensor(np.array(v), dtype=state[k].dtype) for k, v in weights.items()})
    module.eval()
    return module.to(device), meta


def _norm_arrays(prefix: str, norm: Normalization) -> dict[str, np.ndarray]:
    return {f"norm_{prefix}_centre": np.asarray(norm.centre, np.float32).copy(),
            f"norm_{prefix}_scale": np.asarray([norm.scale], np.float64)}


def _norm_from_arrays(arrays: Mapping[str, np.ndarray], prefix: str) -> Normalization:
    centre = _get(arrays, f"norm_{prefix}_centre").astype(np.float32).reshape(3)
    scale = float(_get(arrays, f"norm_{prefix}_scale").reshape(-1)[0])
    return Normalization(centre=centre, scale=scale)


def _save(path, arrays: dict, module: SphereEmbedding, **header) -> Path:
    from sphear_core.io.modelfile import save_model_file

    dims = dict(header.pop("dims", {}) or {})
    dims.setdefault("hidden", module.config["hidden"])
    dims.setdefault("n_hidden", module.config["n_hidden"])
    return save_model_file(path, arrays, component=COMPONENT, dims=dims, **header)


def _load(path) -> dict[str, np.ndarray]:
    from sphear_core.io.modelfile import load_model_file

    mf = load_model_file(path, component=COMPONENT)
    return dict(mf.arrays)

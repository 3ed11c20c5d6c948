"""Linear (PCA) models of vertex offsets: the ablation baseline of G and the output basis of its decoders (NumPy).

Fitting works on (N, D) arrays that may be memory-mapped float16 (D = 3 * vertices): small N uses
the exact Gram-matrix eigendecomposition, large N a randomized range finder with power
iterations (Halko et al. 2011), streaming the data in chunks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sphear_core.errors import InputError, ShapeError
from sphear_core.io.modelfile import load_model_file, save_model_file

__all__ = ["PCAModel", "fit_pca", "save_pca_models", "load_pca_models"]


@dataclass(frozen=True)
class PCAModel:
    """A PCA model ``x = mean + c @ components``.

    mean: (D,) float32. components: (K, D) float32, orthonormal rows. variances: (K,) float64 data
    variance along each component. total_variance: the data's total variance (sum over all
    directions), so ``variances.sum() / total_variance`` is the explained fraction.
    """

    mean: np.ndarray
    components: np.ndarray
    variances: np.ndarray
    total_variance: float
    n_samples: int = 0

    @property
    def dim(self) -> int:
        return len(self.components)

    @property
    def n_features(self) -> int:
        return len(self.mean)

    def truncate(self, k: int) -> "PCAModel":
        if not 1 <= k <= self.dim:
            raise InputError(f"cannot truncate a {self.dim}-component PCA to {k}")
        return PCAModel(self.mean, self.components[:k], self.variances[:k], self.total_variance, self.n_samples)

    def encode(self, x: np.ndarray) -> np.ndarray:
        """(N, D) -> (N, K) coefficients (metres, not whitened)."""
        x = np.asarray(x, np.float32)
        if x.ndim != 2 or x.shape[1] != self.n_features:
            raise ShapeError(f"x must be (N, {self.n_features}), got {x.shape}")
        return (x - self.mean) @ self.components.T

    def decode(self, c: np.ndarray) -> np.ndarray:
        """(N, K) coefficients -> (N, D)."""
        c = np.asarray(c, np.float32)
        if c.ndim != 2 or c.shape[1] != self.dim:
            raise ShapeError(f"coefficients must be (N, {self.dim}), got {c.shape}")
        return self.mean + c @ self.components

    def reconstruct(self, x: np.ndarray) -> np.ndarray:
        return self.decode(self.encode(x))

    def arrays(self, prefix: str = "") -> dict:
        return {f"{prefix}mean": self.mean.astype(np.float32), f"{prefix}components": self.components.astype(np.float32),
                f"{prefix}variances": self.variances.astype(np.float64)}

    @classmethod
    def from_arrays(cls, arrays, prefix: str = "", total_variance: float = np.nan, n_samples: int = 0) -> "PCAModel":
        return cls(np.asarray(arrays[f"{prefix}mean"]), np.asarray(arrays[f"{prefix}components"]),
                   np.asarray(arrays[f"{prefix}variances"]), float(total_variance), int(n_samples))


def _chunks(n: int, size: int):
    for s in range(0, n, size):
        yield slice(s, min(n, s + size))


def fit_pca(x, k: int, *, rng: np.random.Generator | None = None, rows: np.ndarray | None = None,
            chunk: int = 1024, oversample: int = 24, power_iterations: int = 3, exact_below: int = 4000) -> PCAModel:
    """Fit a K-component PCA to the rows of ``x`` (N, D) (or to ``x[rows]``), streaming in chunks.

    rng: generator for the randomized projection (needed when the randomized path is taken).
    """
    x = x if hasattr(x, "shape") else np.asarray(x)
    if len(x.shape) != 2:
        raise ShapeError(f"x must be (N, D), got {x.shape}")
    idx = np.arange(x.shape[0]) if rows is None else np.asarray(rows, np.int64)
    n, d = len(idx), x.shape[1]
    if n < 2:
        raise InputError("PCA needs at least two samples")
    k = int(min(k, n - 1, d))

    def block(sl):
        return np.asarray(x[idx[sl]], np.float64)

    mean = np.zeros(d)
    for sl in _chunks(n, chunk):
        mean += block(sl).sum(0)
    mean /= n
    total = 0.0
    for sl in _chunks(n, chunk):
        total += float(((block(sl) - mean) ** 2).sum())
    total /= n - 1

    if n <= exact_below:
        G = np.zeros((n, n))
        blocks = list(_chunks(n, chunk))
        for i, si in enumerate(blocks):
            Xi = block(si) - mean
            for sj in blocks[i:]:
                Xj = Xi if sj == si else block(sj) - mean
                G[si, sj] = Xi @ Xj.T
                G[sj, si] = G[si, sj].T
        evals, evecs = np.linalg.eigh(G)
        order = np.argsort(evals)[::-1][:k]
        evals, evecs = np.maximum(evals[order], 0.0), evecs[:, order]
        comps = np.zeros((k, d))
        for sl in _chunks(n, chunk):
            comps += evecs[sl].T @ (block(sl) - mean)
        comps /= np.sqrt(np.maximum(evals, 1e-300))[:, None]
        variances = evals / (n - 1)
    else:
        if rng is None:
            raise InputError("randomized PCA needs an explicit rng (np.random.Generator)")
        m = k + oversample
        omega = rng.standard_normal((d, m))

        def times(mat):  # (X - mean) @ mat, (n, m)
            out = np.zeros((n, mat.shape[1]))
            mm = mean @ mat
            for sl in _chunks(n, chunk):
                out[sl] = block(sl) @ mat - mm
            return out

        def t_times(mat):  # (X - mean).T @ mat, (d, m)
            out = np.zeros((d, mat.shape[1]))
            s = mat.sum(0)
            for sl in _chunks(n, chunk):
                out += block(sl).T @ mat[sl]
            return out - np.outer(mean, s)

        Q, _ = np.linalg.qr(times(omega))
        for _ in range(power_iterations):
            Z, _ = np.linalg.qr(t_times(Q))
            Q, _ = np.linalg.qr(times(Z))
        Bt = t_times(Q)  # (d, m) = (Q^T (X - mean))^T
        U, S, Vt = np.linalg.svd(Bt.T, full_matrices=False)
        comps = Vt[:k]
        variances = S[:k] ** 2 / (n - 1)
    # a deterministic sign: the largest-magnitude entry of each component is positive
    sign = np.sign(comps[np.arange(len(comps)), np.argmax(np.abs(comps), axis=1)])
    comps = comps * sign[:, None]
    return PCAModel(mean.astype(np.float32), comps.astype(np.float32), variances, total, n)


def save_pca_models(path, shape: PCAModel, expression: PCAModel | None, *, template_hash: str | None,
                    vertex_index: np.ndarray, extra: dict | None = None):
    """Write a shape (+ expression) PCA pair as a ``geometry-pca`` model file."""
    arrays = {"deformable_index": np.asarray(vertex_index, np.int32), **shape.arrays("shape/")}
    dims = {"shape": shape.dim, "vertices": int(len(vertex_index))}
    meta = {"shape_total_variance": shape.total_variance, "shape_n_samples": shape.n_samples}
    if expression is not None:
        arrays.update(expression.arrays("expression/"))
        dims["expression"] = expression.dim
        meta.update({"expression_total_variance": expression.total_variance, "expression_n_samples": expression.n_samples})
    return save_model_file(path, arrays, component="geometry-pca", dims=dims, template_hash=template_hash,
                           extra={"pca": meta, **(extra or {})})


def load_pca_models(path, template_hash: str | None = None) -> tuple[PCAModel, PCAModel | None, np.ndarray]:
    """Read a ``geometry-pca`` file: (shape, expression or None, deformable vertex index)."""
    mf = load_model_file(path, component="geometry-pca", template_hash=template_hash)
    meta = mf.header.get("pca", {})
    shape = PCAModel.from_arrays(mf.arrays, "shape/", meta.get("shape_total_variance", np.nan),
                                 meta.get("shape_n_samples", 0))
    expr = None
    if "expression/mean" in mf.arrays:
        expr = PCAModel.from_arrays(mf.arrays, "expression/", meta.get("expression_total_variance", np.nan),
                                    meta.get("expression_n_samples", 0))
    return shape, expr, np.asarray(mf["deformable_index"], np.int64)

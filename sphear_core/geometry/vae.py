"""The shape and expression VAEs of G (torch) and the training pipeline that turns a dataset folder into a model file.

Architecture (both VAEs). The decoder is an MLP (SiLU, ``hidden`` wide, 3 hidden layers) whose
last linear layer gives the coefficients of a fixed output basis: the top ``P`` principal
components of the training offsets (``P`` = 160 by default, over the skin + eyelash vertices).
Encoder and decoder each have a linear path beside the MLP: the code's first dims *are* the
whitened top principal coefficients, and the MLPs (zero-initialised last layers) learn the
non-linear remainder. Training thus starts from PCA of the latent size and only has to learn
what is non-linear; with a few thousand identities a plain MLP autoencoder overfits badly
(held-out error 3x PCA's in our runs), this one does not.
Training runs in that coefficient space, which is exact for the squared vertex error up to the
constant PCA residual (the basis is orthonormal), so a training step costs an MLP on a P-vector
instead of a 38k-vector. The encoder sees the whitened coefficients.

- Shape VAE: ``beta_s`` in R^64 on neutral shapes (offsets from the template).
- Expression VAE: ``beta_e`` in R^64 on disarticulated expression offsets, **conditioned on the
  shape code** (encoder and decoder both get ``beta_s``): the data adapts each expression to the
  identity (a smaller face makes smaller motions), which an additive model cannot represent.
  Its decoder is anchored, ``offsets(beta_e, beta_s) = D(beta_e, beta_s) - D(0, beta_s)``, so a zero
  expression code is exactly the neutral face of every identity.

After training, each latent space is whitened (the aggregate posterior's mean and covariance,
centred on 0 for the anchored expression space) and the transform is folded into the first
decoder layer and the encoder's mean head, so the public codes are ~N(0, I) by construction.

Checkpoints are SPHEAR model files (no pickle) holding the module and Adam state and the step;
a run resumes from them. Batches of step ``s`` depend only on ``(seed, stage, s)``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from sphear_core.errors import InputError, ModelFileError

log = logging.getLogger(__name__)

__all__ = ["VAEConfig", "CoeffVAE", "TrainConfig", "train_vae", "train_geometry", "export_mlp", "MODEL_COMPONENT",
           "split_identities", "encode_mu", "whitening"]

MODEL_COMPONENT = "geometry"
MODEL_FORMAT = 1


def _torch():
    try:
        import torch
    except ImportError as exc:  # pragma: no cover - torch is an extra
        from sphear_core.errors import MissingDependencyError

        raise MissingDependencyError("training G needs torch (pip install 'sphear[torch]')") from exc
    return torch


@dataclass
class VAEConfig:
    """Sizes of one coefficient-space VAE."""

    in_dim: int
    latent: int = 64
    cond_dim: int = 0
    hidden: int = 512
    enc_layers: int = 2
    dec_layers: int = 3
    anchored: bool = False
    skip: bool = True


def _mlp(torch, sizes: list[int]):
    layers = []
    for i in range(len(sizes) - 1):
        layers.append(torch.nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(torch.nn.SiLU())
    return torch.nn.Sequential(*layers)


def CoeffVAE(cfg: VAEConfig, std):  # noqa: N802 - a factory that returns an nn.Module
    """Build the VAE module: ``encode(cw, cond) -> (mu, logvar)``, ``decode(z, cond) -> coefficients``.

    std: (P,) standard deviation of each basis coefficient; the encoder input and the decoder
    output are in units of it (whitened), the loss is in metres.
    """
    torch = _torch()

    class _VAE(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.cfg = cfg
            h = cfg.hidden
            self.enc = _mlp(torch, [cfg.in_dim + cfg.cond_dim] + [h] * cfg.enc_layers + [2 * cfg.latent])
            self.dec = _mlp(torch, [cfg.latent + cfg.cond_dim] + [h] * cfg.dec_layers + [cfg.in_dim])
            self.register_buffer("std", torch.as_tensor(np.asarray(std), dtype=torch.float32))
            self.n_skip = min(cfg.latent, cfg.in_dim) if cfg.skip else 0

        def encode(self, cw, cond=None):
            x = cw if cond is None or cfg.cond_dim == 0 else torch.cat([cw, cond], -1)
            out = self.enc(x)
            mu = out[..., : cfg.latent]
            if self.n_skip:  # linear path: the first whitened PCA coefficients
                mu = mu + torch.nn.functional.pad(cw[..., : self.n_skip], (0, cfg.latent - self.n_skip))
            return mu, out[..., cfg.latent:].clamp(-12.0, 6.0)

        def _dec(self, z, cond):
            x = z if cond is None or cfg.cond_dim == 0 else torch.cat([z, cond], -1)
            w = self.dec(x)
            if self.n_skip:
                w = w + torch.nn.functional.pad(z[..., : self.n_skip], (0, cfg.in_dim - self.n_skip))
            return w

        def decode(self, z, cond=None):
            """Coefficients in metres, (B, P)."""
            w = self._dec(z, cond)
            if cfg.anchored:
                w = w - self._dec(torch.zeros_like(z), cond)
            return w * self.std

        def forward(self, cw, cond=None, noise=None):
            mu, logvar = self.encode(cw, cond)
            z = mu if noise is None else mu + noise * torch.exp(0.5 * logvar)
            return self.decode(z, cond), mu, logvar

    return _VAE()


# --------------------------------------------------------------------------------------------
# checkpoints (model files, no pickle)


def _save_checkpoint(path: Path, module, opt, step: int, meta: dict, best: dict | None = None) -> None:
    from sphear_core.io.modelfile import save_model_file

    arrays = {f"model/{k}": v.detach().cpu().numpy() for k, v in module.state_dict().items()}
    extra = {"step": int(step), "meta": meta}
    if best is not None and best.get("state") is not None:
        arrays.update({f"best/{k}": v.numpy() for k, v in best["state"].items()})
        extra.update({"best_val": best["val"], "best_step": best["step"]})
    st = opt.state_dict()
    for pid, s in st["state"].items():
        for k, v in s.items():
            a = v.detach().cpu().numpy() if hasattr(v, "detach") else np.asarray(v)
            arrays[f"opt/{pid}/{k}"] = a.reshape(1) if a.ndim == 0 else a  # model files store 0-d as (1,)
    save_model_file(path, arrays, component="geometry-checkpoint", extra=extra)


def _canonical(obj):
    """JSON-safe form with floats to 10 significant digits, so 0.1 * 1e-3 and 1e-4 compare equal."""
    if isinstance(obj, dict):
        return {str(k): _canonical(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_canonical(v) for v in obj]
    if isinstance(obj, float):
        return float(f"{obj:.10g}")
    return obj


def _load_checkpoint(path: Path, module, opt, meta: dict, best: dict | None = None) -> int:
    from sphear_core.io.modelfile import load_model_file

    torch = _torch()
    mf = load_model_file(path, component="geometry-checkpoint")
    if _canonical(mf.header.get("meta")) != _canonical(meta):
        log.warning("%s: checkpoint was written for another configuration; starting over", path)
        return 0
    if best is not None and "best_val" in mf.header:
        best.update(val=float(mf.header["best_val"]), step=int(mf.header["best_step"]),
                    state={k[len("best/"):]: torch.as_tensor(np.array(v)) for k, v in mf.arrays.items()
                           if k.startswith("best/")})
    dev = next(module.parameters()).device
    sd = {k[len("model/"):]: torch.as_tensor(np.array(v), device=dev) for k, v in mf.arrays.items()
          if k.startswith("model/")}
    module.load_state_dict(sd)
    ost = opt.state_dict()
    state = {}
    for k, v in mf.arrays.items():
        if k.startswith("opt/"):
            _, pid, key = k.split("/", 2)
            t = torch.as_tensor(np.array(v))
            state.setdefault(int(pid), {})[key] = t.reshape(()) if key == "step" else t.to(dev)
    ost["state"] = state
    opt.load_state_dict(ost)
    return int(mf.header.get("step", 0))


# --------------------------------------------------------------------------------------------
# one VAE


def train_vae(coeffs: np.ndarray, cfg: VAEConfig, std: np.ndarray, *, cond: np.ndarray | None = None, steps: int,
              batch: int = 256, lr: float = 1e-3, noise_m: float = 1e-4, kl_warmup: float = 0.1,
              weight_decay: float = 1e-5, seed: int = 0, stage: str = "vae", device: str = "cpu",
              checkpoint: Path | None = None, checkpoint_every: int = 2000, resume: bool = True, progress=None,
              eval_coeffs: np.ndarray | None = None, eval_cond: np.ndarray | None = None,
              stop_at: int | None = None, n_vertices: int | None = None, val_coeffs: np.ndarray | None = None,
              val_cond: np.ndarray | None = None, val_every: int = 500):
    """Train one VAE on (N, P) coefficients (metres); returns the trained module (eval mode, on ``device``).

    The loss per sample is ``|c - c_hat|^2 / (2 noise_m^2) + KL`` (the KL weight ramps up over the
    first ``kl_warmup`` of the steps), AdamW with a cosine learning-rate decay over ``steps``.
    ``stop_at`` ends this run early after that step (with a checkpoint); a later call resumes.
    ``n_vertices`` (for the progress report's per-vertex rms) defaults to P / 3.
    With ``val_coeffs`` (a validation set carved from the training data), the weights with the
    lowest validation error (checked every ``val_every`` steps) are the ones returned.
    """
    torch = _torch()
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device {device!r} asked for, but CUDA is not available")
    n = len(coeffs)
    if n < 2:
        raise InputError(f"{stage}: need at least two training samples, got {n}")
    torch_state = torch.random.get_rng_state()  # nn.Linear's default init draws from it; leave it as found
    module = CoeffVAE(cfg, std)
    torch.random.set_rng_state(torch_state)
    # deterministic initialisation: re-draw every parameter from a seeded generator
    init = torch.Generator(device="cpu").manual_seed(int(seed) * 7919 + sum(map(ord, stage)))
    with torch.no_grad():
        for name, p in module.named_parameters():
            if name.endswith("weight"):
                bound = 1.0 / np.sqrt(p.shape[1])
                p.copy_(torch.empty(p.shape).uniform_(-bound, bound, generator=init))
            else:
                p.zero_()
        if cfg.skip:  # start exactly at PCA: the MLPs add nothing yet, posteriors are narrow
            module.enc[-1].weight.zero_()
            module.dec[-1].weight.zero_()
            module.enc[-1].bias[cfg.latent:] = -6.0
    module.to(dev)
    opt = torch.optim.AdamW(module.parameters(), lr=lr, weight_decay=weight_decay)
    meta = {"stage": stage, "cfg": asdict(cfg), "steps": steps, "batch": batch, "lr": lr, "noise_m": noise_m,
            "seed": seed, "n": n, "weight_decay": weight_decay, "n_val": 0 if val_coeffs is None else len(val_coeffs)}
    start = 0
    best = {"val": float("inf"), "step": -1, "state": None}
    if checkpoint is not None and resume and Path(checkpoint).is_file():
        start = _load_checkpoint(Path(checkpoint), module, opt, meta, best)
        if start:
            log.info("%s: resumed at step %d from %s", stage, start, checkpoint)
    C = torch.as_tensor(np.asarray(coeffs, np.float32), device=dev)
    S = torch.as_tensor(np.asarray(std, np.float32), device=dev)
    K = None if cond is None else torch.as_tensor(np.asarray(cond, np.float32), device=dev)
    VC = None if val_coeffs is None else torch.as_tensor(np.asarray(val_coeffs, np.float32), device=dev)
    VK = None if val_cond is None else torch.as_tensor(np.asarray(val_cond, np.float32), device=dev)

    def validate() -> float:
        module.eval()
        with torch.no_grad():
            pred, _, _ = module(VC / S, VK)
            err = float(((pred - VC) ** 2).sum(-1).mean())
        module.train()
        return err

    inv2 = 1.0 / (2.0 * noise_m ** 2)
    n_vertices = n_vertices or max(1, C.shape[1] // 3)
    module.train()
    t0 = time.time()
    rec_avg = kl_avg = None
    end = steps if stop_at is None else min(steps, int(stop_at))
    for step in range(start, end):
        rng = np.random.default_rng([seed, sum(map(ord, stage)), step])
        idx = torch.as_tensor(rng.integers(0, n, size=min(batch, n)), device=dev)
        eps = torch.as_tensor(rng.standard_normal((len(idx), cfg.latent)).astype(np.float32), device=dev)
        for g in opt.param_groups:
            g["lr"] = lr * 0.5 * (1.0 + np.cos(np.pi * step / steps))
        c = C[idx]
        k = None if K is None else K[idx]
        pred, mu, logvar = module(c / S, k, eps)
        rec = ((pred - c) ** 2).sum(-1).mean() * inv2
        kl = 0.5 * (mu ** 2 + logvar.exp() - 1.0 - logvar).sum(-1).mean()
        beta = min(1.0, (step + 1) / max(1.0, kl_warmup * steps))
        loss = rec + beta * kl
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(module.parameters(), 1e3)
        opt.step()
        r, kk = float(rec.detach()), float(kl.detach())
        rec_avg = r if rec_avg is None else 0.98 * rec_avg + 0.02 * r
        kl_avg = kk if kl_avg is None else 0.98 * kl_avg + 0.02 * kk
        last = step + 1 == end
        if VC is not None and ((step + 1) % val_every == 0 or step + 1 == steps):
            v = validate()
            if v < best["val"]:
                best.update(val=v, step=step + 1,
                            state={k: t.detach().cpu().clone() for k, t in module.state_dict().items()})
        if checkpoint is not None and ((step + 1) % checkpoint_every == 0 or last):
            _save_checkpoint(Path(checkpoint), module, opt, step + 1, meta, best)
        if progress is not None and ((step + 1) % 50 == 0 or last):
            # rms per-vertex error implied by the reconstruction term (within the basis), in mm
            rms = np.sqrt(rec_avg / inv2 / max(1, n_vertices)) * 1e3
            progress(stage, step + 1, steps, {"rec": rec_avg, "kl": kl_avg, "vertex_rms_mm": rms})
    if best["state"] is not None and end == steps:
        module.load_state_dict({k: t.to(dev) for k, t in best["state"].items()})
        log.info("%s: keeping the weights of step %d (validation squared error %.3e m^2)", stage, best["step"],
                 best["val"])
    module.eval()
    if eval_coeffs is not None and len(eval_coeffs):
        with torch.no_grad():
            ec = torch.as_tensor(np.asarray(eval_coeffs, np.float32), device=dev)
            ek = None if eval_cond is None else torch.as_tensor(np.asarray(eval_cond, np.float32), device=dev)
            pred, _, _ = module(ec / S, ek)
            err = float(((pred - ec) ** 2).sum(-1).mean())
        log.info("%s: held-out coefficient squared error %.3e m^2 (%.0f s)", stage, err, time.time() - t0)
    return module


def encode_mu(module, coeffs: np.ndarray, std: np.ndarray, cond: np.ndarray | None = None, chunk: int = 4096):
    """Posterior means (N, L) and variances (N, L) of coefficients (N, P)."""
    torch = _torch()
    dev = next(module.parameters()).device
    out, var = [], []
    with torch.no_grad():
        for s in range(0, len(coeffs), chunk):
            c = torch.as_tensor(np.asarray(coeffs[s: s + chunk], np.float32), device=dev)
            k = None if cond is None else torch.as_tensor(np.asarray(cond[s: s + chunk], np.float32), device=dev)
            mu, logvar = module.encode(c / torch.as_tensor(np.asarray(std, np.float32), device=dev), k)
            out.append(mu.cpu().numpy())
            var.append(logvar.exp().cpu().numpy())
    return np.concatenate(out).astype(np.float64), np.concatenate(var).astype(np.float64)


def export_mlp(seq) -> list[tuple[np.ndarray, np.ndarray]]:
    """(W (out, in), b (out,)) float64 of each Linear of an nn.Sequential."""
    import torch

    return [(m.weight.detach().cpu().double().numpy(), m.bias.detach().cpu().double().numpy())
            for m in seq if isinstance(m, torch.nn.Linear)]


def whitening(mu: np.ndarray, var: np.ndarray, centre: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Centre m (L,) and matrix A (L, L) with codes beta = A^-1 (z - m) ~ N(0, I) under the aggregate posterior.

    mu, var: (N, L) posterior means and variances. The aggregate posterior's covariance is
    ``cov(mu) + mean(var)``: dimensions the decoder ignores (posterior = prior) keep unit scale
    instead of being blown up. ``centre`` fixes m (the second moment about it is used); A is the
    symmetric square root.
    """
    m = mu.mean(0) if centre is None else np.asarray(centre, np.float64)
    d = mu - m
    cov = d.T @ d / max(1, len(mu) - (1 if centre is None else 0)) + np.diag(var.mean(0))
    evals, evecs = np.linalg.eigh(cov)
    evals = np.maximum(evals, 1e-8 * max(evals.max(), 1e-30))
    A = (evecs * np.sqrt(evals)) @ evecs.T
    return m, A


def fold_decoder(layers, latent: int, m: np.ndarray, A: np.ndarray):
    """Fold z = m + A beta into the first layer (the first ``latent`` inputs)."""
    (W, b), rest = layers[0], layers[1:]
    Wz = W[:, :latent]
    W2 = W.copy()
    W2[:, :latent] = Wz @ A
    return [(W2, b + Wz @ m)] + list(rest)


def fold_encoder_mu(layers, latent: int, m: np.ndarray, A: np.ndarray):
    """The encoder's mean head, composed with beta = A^-1 (mu - m); the log-variance head is dropped."""
    (W, b) = layers[-1]
    Ai = np.linalg.inv(A)
    return list(layers[:-1]) + [(Ai @ W[:latent], Ai @ (b[:latent] - m))]


def fold_condition(layers, latent: int, m: np.ndarray, A: np.ndarray, offset: int):
    """Fold a condition given as raw posterior means into one given as whitened codes (columns from ``offset``)."""
    (W, b), rest = layers[0], layers[1:]
    Wc = W[:, offset: offset + latent]
    W2 = W.copy()
    W2[:, offset: offset + latent] = Wc @ A
    return [(W2, b + Wc @ m)] + list(rest)


def export_vae(module, std: np.ndarray, m: np.ndarray, A: np.ndarray):
    """NumPy arrays of a trained VAE with the whitening ``z = m + A beta`` folded in.

    Returns ``(decoder layers, (skip W (P, L), skip b (P,)), encoder layers (mean head only),
    encoder skip W (L, P + C))`` such that coefficients (metres) are
    ``mlp([beta, cond]) + beta @ W.T + b`` and codes are ``mlp_enc([cw, cond]) + [cw, cond] @ W_enc.T``.
    """
    cfg = module.cfg
    L, P = cfg.latent, cfg.in_dim
    dec = export_mlp(module.dec)
    dec[-1] = (dec[-1][0] * std[:, None], dec[-1][1] * std)
    dec = fold_decoder(dec, L, m, A)
    Ws = np.zeros((P, L))
    k = module.n_skip
    Ws[np.arange(k), np.arange(k)] = std[:k]
    skip = (Ws @ A, Ws @ m)
    enc = fold_encoder_mu(export_mlp(module.enc), L, m, A)
    E = np.zeros((L, P + cfg.cond_dim))
    E[np.arange(k), np.arange(k)] = 1.0
    return dec, skip, enc, np.linalg.inv(A) @ E


# --------------------------------------------------------------------------------------------
# the whole pipeline


@dataclass
class TrainConfig:
    """What ``sphear train geometry`` trains; see :func:`train_geometry`."""

    shape_dim: int = 64
    expression_dim: int = 64
    shape_basis: int = 160
    expression_basis: int = 160
    hidden: int = 512
    steps_shape: int = 8000
    steps_expression: int = 12000
    epochs_shape: int | None = None
    epochs_expression: int | None = None
    batch: int = 128
    lr: float = 1e-3
    noise_mm_shape: float = 0.1
    noise_mm_expression: float = 0.1
    weight_decay: float = 1e-4
    val_fraction: float = 0.05
    seed: int = 0
    conditioned: bool = True
    float16: bool = True
    pca_dims: tuple = (8, 16, 32, 64)
    presets: bool = True
    extra: dict = field(default_factory=dict)


def split_identities(ds, seed: int, val_fraction: float) -> dict:
    """The dataset's training identities split into fitting and validation ones (and their expression rows).

    The validation identities pick the best weights of each VAE; the dataset's held-out split
    stays untouched for evaluation.
    """
    train_ids = ds.identities(held_out=False)
    vrng = np.random.default_rng([seed, 3])
    is_val = vrng.random(len(train_ids)) < val_fraction if len(train_ids) >= 20 else np.zeros(len(train_ids), bool)
    val_ids, fit_ids = train_ids[is_val], train_ids[~is_val]
    return {"fit_ids": fit_ids, "val_ids": val_ids, "fit_rows": ds.expression_rows(fit_ids),
            "val_rows": ds.expression_rows(val_ids)}


def _steps(epochs, steps, n, batch):
    return int(steps) if epochs is None else max(1, int(np.ceil(epochs * n / batch)))


def _encode_rows(pca, data, rows, chunk=2048):
    out = np.zeros((len(rows), pca.dim), np.float32)
    for s in range(0, len(rows), chunk):
        r = rows[s: s + chunk]
        out[s: s + len(r)] = pca.encode(np.asarray(data[r], np.float32).reshape(len(r), -1))
    return out


def train_geometry(data_dir, out_dir, template, cfg: TrainConfig | None = None, *, device: str = "cpu",
                   resume: bool = True, progress=None) -> dict:
    """Dataset folder -> ``out_dir/geometry.npz`` (plus ``pca_<k>.npz`` baselines, checkpoints, ``train_log.json``).

    Stages (each cached in ``out_dir`` and skipped on resume): PCA bases and coefficients; shape
    VAE; expression VAE; then the joint regressor, whitening, attribute directions, expression
    presets and the model file.
    """
    from sphear_core.geometry.dataset import open_dataset
    from sphear_core.geometry.pca import fit_pca, load_pca_models, save_pca_models

    cfg = cfg or TrainConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ds = open_dataset(data_dir, template.hash)
    from sphear_core.geometry.data import deformable_vertices

    dverts = deformable_vertices(template)
    if ds.n_vertices != len(dverts):
        raise ModelFileError(f"{data_dir}: {ds.n_vertices} vertices per mesh, this template deforms {len(dverts)}")
    train_ids = ds.identities(held_out=False)
    test_ids = ds.identities(held_out=True)
    if len(train_ids) < 2:
        raise InputError(f"{data_dir}: needs at least two training identities, has {len(train_ids)}")
    sp = split_identities(ds, cfg.seed, cfg.val_fraction)
    fit_ids, val_ids, fit_rows, val_rows = sp["fit_ids"], sp["val_ids"], sp["fit_rows"], sp["val_rows"]
    train_rows = ds.expression_rows(train_ids)
    test_rows = ds.expression_rows(test_ids)
    N, M, D = ds.n_identities, len(ds.expr_offsets), ds.n_vertices * 3
    t_start = time.time()
    timings = {}

    # ---- PCA bases
    basis_path = out / "pca_basis.npz"
    neutral = np.asarray(ds.neutral, np.float32).reshape(N, D)
    expr_flat = ds.expr_offsets.reshape(M, D)
    if resume and basis_path.is_file():
        pca_s, pca_e, _ = load_pca_models(basis_path, template.hash)
    else:
        t0 = time.time()
        pca_s = fit_pca(neutral, cfg.shape_basis, rows=train_ids, rng=np.random.default_rng([cfg.seed, 1]))
        pca_e = fit_pca(expr_flat, cfg.expression_basis, rows=train_rows, rng=np.random.default_rng([cfg.seed, 2]))
        save_pca_models(basis_path, pca_s, pca_e, template_hash=template.hash, vertex_index=dverts)
        timings["pca_s"] = time.time() - t0
    if progress:
        progress("pca", 1, 1, None)
    coef_path = out / "coefficients.npz"
    if resume and coef_path.is_file():
        z = np.load(coef_path, allow_pickle=False)
        cs, ce = z["shape"], z["expression"]
    else:
        cs = pca_s.encode(neutral)
        ce = _encode_rows(pca_e, expr_flat, np.arange(M))
        np.savez(coef_path, shape=cs, expression=ce)
    # The anchored expression decoder gives exactly zero offsets at a zero code (the neutral face),
    # so the expression VAE works on the coefficients of the offsets themselves, not of their
    # deviation from the data mean (that would decode a zero code to the mean expression). The
    # mean's part outside the basis is dropped (it is ~2 um here; it is logged).
    mean_coef_e = (pca_e.mean.astype(np.float64) @ pca_e.components.T.astype(np.float64)).astype(np.float32)
    ce = ce + mean_coef_e
    out_of_span = pca_e.mean - mean_coef_e @ pca_e.components
    log.info("expression VAE on uncentred coefficients; mean outside the basis: %.4f mm max",
             float(np.linalg.norm(out_of_span.reshape(-1, 3), axis=1).max()) * 1e3)
    # a floor keeps (numerically) empty components from turning round-off into huge whitened inputs
    std_s = np.sqrt(np.maximum(pca_s.variances, 1e-8 * pca_s.variances[0] + 1e-30)).astype(np.float32)
    std_e = np.sqrt(np.maximum(pca_e.variances, 1e-8 * pca_e.variances[0] + 1e-30)).astype(np.float32)

    # ---- shape VAE
    t0 = time.time()
    vs_cfg = VAEConfig(in_dim=pca_s.dim, latent=cfg.shape_dim, hidden=cfg.hidden)
    steps_s = _steps(cfg.epochs_shape, cfg.steps_shape, len(fit_ids), cfg.batch)
    shape_vae = train_vae(cs[fit_ids], vs_cfg, std_s, steps=steps_s, batch=cfg.batch, lr=cfg.lr,
                          noise_m=cfg.noise_mm_shape * 1e-3, weight_decay=cfg.weight_decay, seed=cfg.seed,
                          stage="shape", device=device, checkpoint=out / "ckpt_shape.npz", resume=resume,
                          progress=progress, eval_coeffs=cs[test_ids], n_vertices=len(dverts),
                          val_coeffs=cs[val_ids] if len(val_ids) else None)
    timings["shape_vae_s"] = time.time() - t0
    mu_s, var_s = encode_mu(shape_vae, cs, std_s)
    m_s, A_s = whitening(mu_s[train_ids], var_s[train_ids])
    beta_s = (mu_s - m_s) @ np.linalg.inv(A_s).T  # (N, 64) whitened shape codes

    # ---- expression VAE, conditioned on the whitened shape code
    t0 = time.time()
    cond_dim = cfg.shape_dim if cfg.conditioned else 0
    ve_cfg = VAEConfig(in_dim=pca_e.dim, latent=cfg.expression_dim, cond_dim=cond_dim, hidden=cfg.hidden, anchored=True)
    ident = np.asarray(ds.expr_identity)
    cond_all = beta_s[ident].astype(np.float32) if cfg.conditioned else None
    steps_e = _steps(cfg.epochs_expression, cfg.steps_expression, len(fit_rows), cfg.batch)
    expr_vae = train_vae(ce[fit_rows], ve_cfg, std_e, cond=None if cond_all is None else cond_all[fit_rows],
                         steps=steps_e, batch=cfg.batch, lr=cfg.lr, noise_m=cfg.noise_mm_expression * 1e-3,
                         weight_decay=cfg.weight_decay, seed=cfg.seed, stage="expression", device=device,
                         checkpoint=out / "ckpt_expression.npz", resume=resume, progress=progress,
                         eval_coeffs=ce[test_rows], eval_cond=None if cond_all is None else cond_all[test_rows],
                         n_vertices=len(dverts), val_coeffs=ce[val_rows] if len(val_rows) else None,
                         val_cond=None if cond_all is None or not len(val_rows) else cond_all[val_rows])
    timings["expression_vae_s"] = time.time() - t0
    mu_e, var_e = encode_mu(expr_vae, ce, std_e, cond_all)
    _, A_e = whitening(mu_e[train_rows], var_e[train_rows], centre=np.zeros(cfg.expression_dim))

    # ---- export the decoders (NumPy, whitening folded in)
    dec_s, skip_s, enc_s, eskip_s = export_vae(shape_vae, std_s, m_s, A_s)
    zero_e = np.zeros(cfg.expression_dim)
    dec_e, skip_e, enc_e, eskip_e = export_vae(expr_vae, std_e, zero_e, A_e)
    beta_e = mu_e @ np.linalg.inv(A_e).T

    # ---- joints
    from sphear_core.geometry.regressor import JointRegressor, RigidPlacement

    placement = RigidPlacement(template)
    rest_d = template.vertices[dverts].astype(np.float64)
    neutral_v = rest_d[None] + np.asarray(ds.neutral, np.float64)
    joints = np.asarray(ds.joints, np.float64)
    missing = ~np.isfinite(joints).all(axis=(1, 2))
    if missing.any():
        from sphear_core.geometry.data import IdentityBuilder

        b = IdentityBuilder(template)
        miss = np.nonzero(missing)[0]
        for s in range(0, len(miss), 32):
            r = miss[s: s + 32]
            joints[r] = b.build(np.asarray(ds.neutral[r][:, : template.n_skin_vertices], np.float64))["joints"]
    reg = JointRegressor.fit(neutral_v[train_ids], joints[train_ids], template, placement)
    jerr = np.linalg.norm(reg(neutral_v[test_ids]) - joints[test_ids], axis=2) if len(test_ids) else np.zeros((0, 15))

    arrays = {
        "deformable_index": dverts.astype(np.int32),
        "shape/mean": pca_s.mean.astype(np.float32),
        "expression/mean": np.zeros_like(pca_e.mean, dtype=np.float32),  # see the uncentred coefficients above
        "shape/pca_std": std_s, "expression/pca_std": std_e,
        "joints/index": reg.index.astype(np.int32), "joints/weight": reg.weight.astype(np.float32),
    }
    for name, layers in (("shape/dec", dec_s), ("shape/enc", enc_s), ("expression/dec", dec_e), ("expression/enc", enc_e)):
        for i, (W, bb) in enumerate(layers):
            arrays[f"{name}/{i}/W"] = W.astype(np.float32)
            arrays[f"{name}/{i}/b"] = bb.astype(np.float32)
    for name, (W, bb) in (("shape/dec_skip", skip_s), ("expression/dec_skip", skip_e)):
        arrays[f"{name}/W"], arrays[f"{name}/b"] = W.astype(np.float32), bb.astype(np.float32)
    arrays["shape/enc_skip/W"] = eskip_s.astype(np.float32)
    arrays["expression/enc_skip/W"] = eskip_e.astype(np.float32)

    # ---- float16 bases, if they keep the decode error under 0.05 mm
    f16_err = {}
    for key, pca in (("shape", pca_s), ("expression", pca_e)):
        basis32 = pca.components.astype(np.float32)
        use16 = cfg.float16
        if use16:
            basis16 = basis32.astype(np.float16)
            coeffs = cs[test_ids if len(test_ids) else train_ids[:64]] if key == "shape" else \
                ce[test_rows[:512] if len(test_rows) else train_rows[:512]]
            diff = coeffs @ (basis16.astype(np.float32) - basis32)
            err = float(np.linalg.norm(diff.reshape(len(diff), -1, 3), axis=2).max()) * 1e3
            f16_err[key] = err
            use16 = err < 0.05
        arrays[f"{key}/basis"] = basis32.astype(np.float16) if use16 else basis32

    # ---- attribute directions and expression presets
    from sphear_core.geometry import controls

    attr_arrays, attr_meta = controls.fit_attribute_directions(beta_s[train_ids], np.asarray(ds.attributes)[train_ids],
                                                               ds.attribute_names)
    arrays.update(attr_arrays)
    header_extra = {
        "model_format": MODEL_FORMAT,
        "attributes": attr_meta,
        "decoder": {"activation": "silu", "shape_layers": len(dec_s), "expression_layers": len(dec_e),
                    "conditioned": bool(cfg.conditioned), "anchored_expression": True,
                    "codes": "whitened: beta ~ N(0, I) over the training data"},
        "float16_error_mm": f16_err,
        "eye_radius_m": float(template.meta["eye_radius_m"]),
        "joint_names": list(template.joint_names),
        "data": {"folder": str(data_dir), "identities": int(N), "expressions": int(M),
                 "train_identities": int(len(train_ids)), "test_identities": int(len(test_ids)),
                 "meta": ds.header.get("meta", {})},
        "train_config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()},
    }
    dims = {"shape": cfg.shape_dim, "expression": cfg.expression_dim, "shape_basis": pca_s.dim,
            "expression_basis": pca_e.dim, "vertices": int(len(dverts)), "joints": int(template.n_joints)}
    attribution = [
        "Trained on data derived from ICT-FaceKit (MIT, Copyright (c) 2020 USC Institute for Creative Technologies)",
        "and MakeHuman hm08 targets (CC0 1.0).",
    ]
    model_path = out / "geometry.npz"
    from sphear_core.io.modelfile import save_model_file

    def write(arrs, extra):
        h = hashlib.sha256()
        for k in sorted(arrs):
            h.update(k.encode())
            h.update(np.ascontiguousarray(arrs[k]).tobytes())
        save_model_file(model_path, arrs, component=MODEL_COMPONENT, dims=dims, template_hash=template.hash,
                        attribution=attribution, extra={**extra, "model_id": h.hexdigest()[:16]})

    write(arrays, header_extra)
    if cfg.presets:
        try:
            preset_arrays, preset_meta = controls.build_presets(model_path, template, expr_vae=expr_vae,
                                                                expr_codes=beta_e[train_rows],
                                                                expr_weights=np.asarray(ds.expr_weights)[train_rows],
                                                                expr_pose=np.asarray(ds.expr_pose)[train_rows],
                                                                weight_names=ds.expression_names)
            arrays.update(preset_arrays)
            header_extra["presets"] = preset_meta
            write(arrays, header_extra)
        except InputError as exc:
            log.warning("expression presets not built: %s", exc)

    # ---- PCA baselines
    for k in cfg.pca_dims:
        if k <= min(pca_s.dim, pca_e.dim):
            save_pca_models(out / f"pca_{k}.npz", pca_s.truncate(k), pca_e.truncate(k), template_hash=template.hash,
                            vertex_index=dverts, extra={"baseline_for": str(model_path)})

    # ---- a quick held-out summary
    from sphear_core.geometry.model import HeadModel

    summary = {"timings_s": timings, "total_s": round(time.time() - t_start, 1),
               "joint_regressor_test_mm": {"mean": float(jerr.mean() * 1e3) if jerr.size else None,
                                           "max": float(jerr.max() * 1e3) if jerr.size else None},
               "float16_error_mm": f16_err, "model_bytes": model_path.stat().st_size}
    if len(test_ids):
        hm = HeadModel(model_path, template=template, out_of_range="ignore")
        gt = neutral[test_ids].reshape(len(test_ids), -1, 3)
        rec = hm.decode_shape(hm.encode_shape(gt + rest_d[None]))
        summary["shape_test_mm"] = float(np.linalg.norm(rec - gt, axis=2).mean() * 1e3)
        p64 = pca_s.truncate(min(cfg.shape_dim, pca_s.dim))
        summary["shape_test_pca_mm"] = float(np.linalg.norm(p64.reconstruct(neutral[test_ids]).reshape(gt.shape) - gt,
                                                            axis=2).mean() * 1e3)
        rows = test_rows[:1000]
        gte = np.asarray(ds.expr_offsets[rows], np.float32)
        bs = beta_s[ident[rows]].astype(np.float32)
        rec_e = hm.decode_expression(hm.encode_expression(gte, bs), bs)
        summary["expression_test_mm"] = float(np.linalg.norm(rec_e - gte, axis=2).mean() * 1e3)
        p64e = pca_e.truncate(min(cfg.expression_dim, pca_e.dim))
        summary["expression_test_pca_mm"] = float(np.linalg.norm(
            p64e.reconstruct(gte.reshape(len(rows), -1)).reshape(gte.shape) - gte, axis=2).mean() * 1e3)
    (out / "train_log.json").write_text(json.dumps({"summary": summary, "config": header_extra["train_config"]},
                                                   indent=1, default=str))
    return {"model_path": model_path, "summary": summary}

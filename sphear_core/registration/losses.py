"""Losses of the sphere embedding (paper §3.1, Supp. A.1) and the w_reg schedule.

All losses are means over points (the paper writes sums; a mean keeps the weights independent of
the sample counts) in the networks' unit coordinates (each surface scaled to RMS radius 1).
"""

from __future__ import annotations

import math

import torch

from sphear_core.errors import InputError, ShapeError

W_REG_START = 1e-1
W_REG_END = 1e-7


def rec_residual(x: torch.Tensor, x_rec: torch.Tensor) -> torch.Tensor:
    """Per-point reconstruction residual ||x - x_rec||_2; L_rec is its mean (the trainers also feed
    it to the error-driven sampler). x, x_rec: (..., 3) -> (...)."""
    if x.shape != x_rec.shape:
        raise ShapeError(f"rec_residual: shapes differ, {tuple(x.shape)} vs {tuple(x_rec.shape)}")
    return (x - x_rec).norm(dim=-1)


def lmks_loss(q_t: torch.Tensor, q_s: torch.Tensor) -> torch.Tensor:
    """L_lmks: mean over landmarks of ||Q^t - Q^s||_2 on the sphere. q_t, q_s: (L, 3) -> scalar."""
    if q_t.shape != q_s.shape:
        raise ShapeError(f"lmks_loss: shapes differ, {tuple(q_t.shape)} vs {tuple(q_s.shape)}")
    return (q_t - q_s).norm(dim=-1).mean()


def reg_loss(hess_sq: torch.Tensor) -> torch.Tensor:
    """L_reg: mean over sphere samples of ||H_g||_F^2. hess_sq: (N,) from decoder_hessian_sq -> scalar."""
    return hess_sq.mean()


def w_reg_schedule(step: int, total_steps: int, start: float = W_REG_START, end: float = W_REG_END) -> float:
    """Weight of L_reg at ``step`` (0-based) of ``total_steps``: log-linear from ``start`` to ``end``.

    w_reg(t) = 10 ** (log10(start) + (log10(end) - log10(start)) * t / (T - 1)), so step 0 uses
    1e-1 and the last step 1e-7 (A.1: "decreases in log space from -1 to -7"). With T == 1 the
    single step uses ``start``.
    """
    if total_steps < 1 or not 0 <= step < total_steps:
        raise InputError(f"need 0 <= step < total_steps, got step {step}, total_steps {total_steps}")
    if start <= 0 or end <= 0:
        raise InputError(f"w_reg start/end must be > 0, got {start}, {end}")
    frac = step / (total_steps - 1) if total_steps > 1 else 0.0
    return 10.0 ** (math.log10(start) + (math.log10(end) - math.log10(start)) * frac)


def lr_schedule(step: int, total_steps: int, lr: float, final_fraction: float = 0.05,
                warmup: int = 0) -> float:
    """Learning rate at ``step``: linear warm-up over ``warmup`` steps, then cosine from ``lr`` to
    ``lr * final_fraction`` at the last step."""
    if warmup and step < warmup:
        return lr * (step + 1) / warmup
    span = max(total_steps - 1 - warmup, 1)
    t = min(max(step - warmup, 0) / span, 1.0)
    return lr * (final_fraction + (1.0 - final_fraction) * 0.5 * (1.0 + math.cos(math.pi * t)))

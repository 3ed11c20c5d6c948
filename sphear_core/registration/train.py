"""Training of sphere embeddings: a template/scan pair (paper §3.1, A.2) or one surface (A.1).

Per step of :class:`PairTrainer` (all in unit coordinates, see ``embedding.Normalization``)::

    X_t, X_s  : n_surface fresh area-uniform samples on template and scan
    L_rec     = mean ||X - g(f(X, c), c)|| over both surfaces  (each decoded with its own code)
    L_lmks    = mean ||f(P_t, c_t) - f(P_s, c_s)||
    L_reg     = mean ||H_g(Y, c)||_F^2 over n_sphere fresh sphere samples Y per code
    loss      = L_rec + w_lmks * L_lmks + w_reg(step) * L_reg  [+ w_def * L_def]

    L_def     = mean ||H_D(Y)||_F^2 with D(y) = g(y, c_s) - g(y, c_t)   (optional, w_def > 0)

L_def is not in the paper. L_reg keeps each surface's parametrisation smooth but says nothing
about how the two relate, so between landmarks the scan's parametrisation may slide along the
surface (the forehead, scalp and neck, where FaceMesh has no points). L_def asks the
template-to-scan displacement field itself to bend little, a thin-plate-like prior that
interpolates the landmarks' displacements; both codes are evaluated at the same sphere samples.
w_def = 0 (the TrainConfig default) is the paper's loss; ``pipeline.register`` uses 1e-4.

The paper writes the template reconstruction as g(f(X_t, c_t), c_s). Decoding template points
with the scan code and asking them to land back on the template contradicts the scan term (the
same g(., c_s) must also reproduce the scan) and Fig. 4, which says g(f(X, c), c) should match X;
so both surfaces use their own code, and c_s is swapped in only at registration time.

Adam with a cosine learning-rate decay (``losses.lr_schedule``) from ``lr`` (3e-4) to 5% of it;
``w_reg`` follows ``losses.w_reg_schedule`` (1e-1 -> 1e-7 log-linearly, the paper's A.1). Codes are
fixed (not trained). Reproducible under ``seed``: network init and codes come from CPU generators
(identical on every device), sampling from a generator on the training device.

Tuning notes (CPU, ICT head closed at the neck, A.1, 3k steps unless noted): lr 1e-4 / 3e-4 /
1e-3 gave 2.11 / 1.44 / 6.08 mm; starting w_reg at 1e-3 instead of 1e-1 gave 1.11 mm (10k
steps: 0.71 mm); omega0 15 / 30 gave 1.57 / 1.44 mm (w_reg from 1e-1), 60 / 30 gave
1.34 / 1.11 mm (w_reg from 1e-3); no L_reg at all was worse (2.84 mm).

Early collapse and ``lr_warmup``: at the full learning rate from step 0, whether the first few
hundred steps collapse (L_reg 1e1 -> 1e10 while L_rec returns to its starting value) depends on
the sample draws. A.1 on the ICT head with 1024 samples: seed 0's draws train smoothly; another
draw of the same distribution collapsed by step 200 (the divergence guard restored the weights
and halved the lr at step 600); with ``lr_warmup=500`` the same draws trained smoothly, and on
seed 0 it ends where no warm-up does (0.301 vs 0.293 mm, 10k steps). ``TrainConfig``'s default
stays 0 (``fit_single``, ``fit_pair``, the A.1 benchmark); ``register()`` warms up by default
(``pipeline.LR_WARMUP_MAX``), as it samples by error (``pipeline.ADAPTIVE_SAMPLING``). ``adaptive_sampling`` (:class:`FaceErrorSampler`):
a quarter of the samples drawn where the error is took the same run from 0.301 to 0.239 mm mean
(p99 2.54 -> 1.64 mm, normals 6.7 -> 5.2 deg; ``benchmarks/registration_a1.py``). For registration, the first-layer omega0 sets how far
a landmark's pull reaches: on a sphere -> ellipsoid pair with 40 landmarks, omega0 5 / 10 / 30
gave 2.0 / 5.0 / 14.6 mm correspondence error after 300 steps (radial projection: 15.4 mm).
"""

from __future__ import annotations

import copy
import logging
import math
import time
from dataclasses import asdict, dataclass, replace
from typing import Callable, Mapping

import numpy as np
import torch

from sphear_core._checks import as_float_array
from sphear_core.errors import InputError, ShapeError
from sphear_core.registration.embedding import (
    PairEmbedding,
    SphereEmbedding,
    SurfaceEmbedding,
    per_code,
    select_rows,
    surface_normalization,
    truncated_normal_codes,
)
from sphear_core.registration.losses import lmks_loss, lr_schedule, rec_residual, reg_loss, w_reg_schedule
from sphear_core.registration.sampling import TorchSurfaceSampler, check_mesh, sample_sphere_torch
from sphear_core.registration.siren import RFF_SIGMA, Modulation, hessian_frobenius_sq

log = logging.getLogger(__name__)

HESSIAN_MODES = ("closed", "autograd", "none")
# divergence guard (see _Trainer.run): window of steps, rise that counts as a collapse, most restarts
GUARD_WINDOW = 100
GUARD_RISE = 1.5
GUARD_MAX_RESTARTS = 3
MIN_LANDMARKS = 3

ProgressCallback = Callable[[int, int, Mapping[str, float]], None]


@dataclass(frozen=True)
class TrainConfig:
    """Hyper-parameters of one embedding fit (see the module docstring for the loss)."""

    steps: int = 10000
    n_surface: int = 512
    n_sphere: int = 256
    lr: float = 3e-4
    lr_final_fraction: float = 0.05
    lr_warmup: int = 0
    w_lmks: float = 1.0
    w_reg_start: float = 1e-1
    w_reg_end: float = 1e-7
    hessian: str = "closed"
    hessian_every: int = 1
    w_reg_min: float = 0.0
    w_def: float = 0.0
    arch: str = "siren"
    modulation: str = "hidden"
    omega0: float = 30.0
    omega0_hidden: float = 30.0
    hidden: int = 128
    n_hidden: int = 5
    rff_sigma: float = RFF_SIGMA
    last_scale: float = 1e-2
    adaptive_sampling: float = 0.0
    adaptive_every: int = 100
    seed: int = 0

    def check(self) -> "TrainConfig":
        for name in ("steps", "n_surface", "n_sphere", "hessian_every", "hidden", "n_hidden", "adaptive_every"):
            if int(getattr(self, name)) < 1:
                raise InputError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.lr > 0:
            raise InputError(f"lr must be > 0, got {self.lr}")
        if self.hessian not in HESSIAN_MODES:
            raise InputError(f"hessian must be one of {HESSIAN_MODES}, got {self.hessian!r}")
        if self.w_lmks < 0:
            raise InputError(f"w_lmks must be >= 0, got {self.w_lmks}")
        if self.w_def < 0:
            raise InputError(f"w_def must be >= 0, got {self.w_def}")
        if not 0.0 <= self.adaptive_sampling < 1.0:
            raise InputError(f"adaptive_sampling must be in [0, 1), got {self.adaptive_sampling}")
        if self.w_def > 0 and self.hessian != "closed":
            raise InputError("w_def needs hessian='closed' (the deformation term uses the closed-form Hessians)")
        return self


def _seeds(seed: int, n: int) -> list[int]:
    """n independent 63-bit seeds derived from ``seed``."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"seed must be a non-negative int, got {seed!r}")
    state = np.random.SeedSequence(int(seed)).generate_state(n, dtype=np.uint64)
    return [int(s) & ((1 << 63) - 1) for s in state]


def _device(device) -> torch.device:
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise InputError(f"bad device {device!r}: {exc}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device {device!r} requested but CUDA is not available")
    return dev


def _build_module(cfg: TrainConfig, *, modulated: bool, init_seed: int) -> SphereEmbedding:
    gen = torch.Generator().manual_seed(init_seed)
    return SphereEmbedding(modulated=modulated, modulation=cfg.modulation, arch=cfg.arch, hidden=cfg.hidden,
                           n_hidden=cfg.n_hidden, omega0=cfg.omega0, omega0_hidden=cfg.omega0_hidden,
                           rff_sigma=cfg.rff_sigma, last_scale=cfg.last_scale, generator=gen)


def autograd_hessian_sq(module: SphereEmbedding, y: torch.Tensor, mod: Modulation | None) -> torch.Tensor:
    """||H_g||_F^2 per point with ``torch.func.vmap(hessian(.))`` (the reference/slow path).

    y: (N, 3); mod: per-row modulation ((N, D) vectors, see ``select_rows``) or None -> (N,).
    """
    from torch.func import hessian, vmap

    hidden = () if mod is None or mod.hidden is None else tuple(mod.hidden)
    output = None if mod is None else mod.output
    has_out = output is not None

    def g1(yy, hid, out):
        m = Modulation(hidden=hid if hid else None, output=out if has_out else None)
        return yy + module.S_d(yy, m)

    out_arg = output if has_out else torch.zeros_like(y)
    H = vmap(hessian(g1, argnums=0), in_dims=(0, 0, 0))(y, hidden, out_arg)  # (N, 3, 3, 3)
    return H.square().sum(dim=(1, 2, 3))


class FaceErrorSampler:
    """Error-driven surface sampling (``TrainConfig.adaptive_sampling``; not in the paper).

    Each step draws ``round(fraction * n)`` of its ``n`` surface samples with density proportional
    to a running estimate of the reconstruction error of the face they fall on, the rest uniform
    by area as in the paper. The estimate is an exponential average (weight ``EMA``) of the
    residuals ||x - g(f(x))|| of the samples drawn on each face, so it costs nothing beyond the
    step itself; the weighted CDF is rebuilt every ``every`` steps. Faces start at weight 1, so
    until the first rebuild every sample is area-uniform. A face's weight is capped at ``MAX_RATIO``
    x the mean estimate, so that the heavy tail of the error (lid and lip creases, nostrils)
    cannot draw most samples into a few faces. (A precaution: the blow-up first seen with this
    sampling was the early-training collapse of the module docstring, which plain sampling shows
    too with other draws.)
    """

    EMA = 0.5
    MAX_RATIO = 4.0

    def __init__(self, sampler: TorchSurfaceSampler, fraction: float, every: int):
        self.sampler, self.fraction, self.every = sampler, float(fraction), int(every)
        self.face_err = torch.ones(sampler.F.shape[0], device=sampler.F.device, dtype=torch.float64)
        self.calibrated = False

    def sample(self, n: int, generator, step: int) -> tuple[torch.Tensor, torch.Tensor, int]:
        """(points (n, 3), faces (n,), number of uniform samples first in the batch)."""
        if step and step % self.every == 0:
            self.sampler.set_face_weights(self.face_err.clamp_max(self.MAX_RATIO * float(self.face_err.mean())))
        n_w = min(int(round(self.fraction * n)), n - 1)  # keep one area-uniform sample: the guard watches those
        a = self.sampler.sample(n - n_w, generator)
        if n_w == 0:
            return a.points, a.face, n
        b = self.sampler.sample(n_w, generator, weighted=True)
        return torch.cat([a.points, b.points]), torch.cat([a.face, b.face]), n - n_w

    def update(self, face: torch.Tensor, residual: torch.Tensor) -> None:
        r = residual.detach().to(torch.float64)
        if not self.calibrated:  # first residuals set the scale of the faces not seen yet
            self.face_err.fill_(float(r.mean()))
            self.calibrated = True
        self.face_err[face] = (1.0 - self.EMA) * self.face_err[face] + self.EMA * r


class _Trainer:
    """Shared optimiser, schedules and Hessian-term plumbing."""

    def __init__(self, module: SphereEmbedding, cfg: TrainConfig, device: torch.device, sample_seed: int):
        self.cfg, self.device = cfg, device
        self.module = module.to(device)
        self.opt = torch.optim.Adam(self.module.parameters(), lr=cfg.lr)
        self.gen = torch.Generator(device=device).manual_seed(sample_seed)
        self.step_index = 0
        self.lr_scale = 1.0
        self.restarts: list[dict] = []
        self._last_rec: torch.Tensor | None = None

    def _reg(self, y: torch.Tensor, codes: torch.Tensor | None, step: int) -> torch.Tensor | None:
        """L_reg at sphere points y (K, M, 3) for K codes (K, 3) (K = 1, codes None: unmodulated)."""
        cfg = self.cfg
        if cfg.hessian == "none" or step % cfg.hessian_every:
            return None
        if cfg.w_reg_min > 0 and w_reg_schedule(step, cfg.steps, cfg.w_reg_start, cfg.w_reg_end) < cfg.w_reg_min:
            return None  # late in the schedule the term no longer matters: skip its cost
        if cfg.hessian == "closed":
            mod = per_code(self.module.decoder_modulation(codes)) if codes is not None else None
            hsq = self.module.decoder_hessian_sq(y, mod=mod)
        else:
            K, M = y.shape[0], y.shape[1]
            mod = None
            if codes is not None:
                index = torch.arange(K, device=y.device).repeat_interleave(M)
                mod = select_rows(self.module.decoder_modulation(codes), index)
            hsq = autograd_hessian_sq(self.module, y.reshape(K * M, 3), mod)
        # evaluated every k-th step only: scale by k so the expected gradient is unchanged
        return reg_loss(hsq) * cfg.hessian_every

    def _finish(self, loss: torch.Tensor, step: int) -> None:
        for group in self.opt.param_groups:
            group["lr"] = self.lr_scale * lr_schedule(step, self.cfg.steps, self.cfg.lr, self.cfg.lr_final_fraction,
                                                      self.cfg.lr_warmup)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()

    def _snapshot(self) -> dict:
        return {"module": {k: v.detach().clone() for k, v in self.module.state_dict().items()},
                "opt": copy.deepcopy(self.opt.state_dict())}

    def _guard(self, window_mean: float, best: list) -> None:
        """Divergence guard, once per window: Siren training at the full learning rate can
        collapse (on the ICT head, A.1 at 20k steps: 0.3 mm -> 21 mm, never recovering). When a
        window's mean L_rec rises above GUARD_RISE x the best window's (or is NaN), the weights and optimiser
        state of the best window come back and the learning rate is halved (recorded in
        ``restarts`` and the result's info). After GUARD_MAX_RESTARTS it only warns, once."""
        finite = math.isfinite(window_mean)
        if finite and (best[0] is None or window_mean < best[0]):
            best[0], best[1] = window_mean, self._snapshot()
            return
        if best[0] is None or finite and not window_mean > GUARD_RISE * best[0] \
                or len(self.restarts) > GUARD_MAX_RESTARTS:
            return
        if len(self.restarts) == GUARD_MAX_RESTARTS:
            self.restarts.append({"step": self.step_index, "rec": window_mean, "best_rec": best[0], "gave_up": True})
            log.warning("embedding training diverged again at step %d (L_rec %.4g, best %.4g) after %d restarts; "
                        "no more restarts: the result may be poor, try a lower lr", self.step_index, window_mean,
                        best[0], GUARD_MAX_RESTARTS)
            return
        self.module.load_state_dict(best[1]["module"])
        self.opt.load_state_dict(best[1]["opt"])
        self.lr_scale *= 0.5
        self.restarts.append({"step": self.step_index, "rec": window_mean, "best_rec": best[0],
                              "lr_scale": self.lr_scale})
        log.warning("embedding training diverged at step %d (L_rec %.4g, best %.4g): restored the best weights, "
                    "learning rate x%.3g", self.step_index, window_mean, best[0], self.lr_scale)

    def run(self, progress_callback: ProgressCallback | None = None, callback_every: int = 100) -> None:
        """Run the remaining steps, calling ``progress_callback(step, total, losses)`` periodically.

        Guarded against divergence (:meth:`_guard`) over windows of GUARD_WINDOW steps.
        """
        t0 = time.perf_counter()
        best: list = [None, None]  # best window mean L_rec, its snapshot
        acc, n_acc = None, 0
        while self.step_index < self.cfg.steps:
            want = progress_callback is not None or log.isEnabledFor(logging.DEBUG)
            last = self.step_index == self.cfg.steps - 1
            report = want and (self.step_index % callback_every == 0 or last)
            losses = self.step(return_losses=report)
            acc = self._last_rec if acc is None else acc + self._last_rec
            n_acc += 1
            if n_acc == GUARD_WINDOW:
                self._guard(float(acc) / n_acc, best)
                acc, n_acc = None, 0
            if report:
                losses["seconds"] = time.perf_counter() - t0
                log.debug("step %d/%d %s", self.step_index, self.cfg.steps, losses)
                if progress_callback is not None:
                    progress_callback(self.step_index, self.cfg.steps, losses)


class PairTrainer(_Trainer):
    """One template/scan pair; build it, call :meth:`step` (or :meth:`run`), then :meth:`result`."""

    def __init__(self, template_V, template_F, scan_V, scan_F, template_lmks, scan_lmks, cfg: TrainConfig,
                 *, device="cpu"):
        cfg = cfg.check()
        tV, tF = check_mesh(template_V, template_F, "template")
        sV, sF = check_mesh(scan_V, scan_F, "scan")
        tL = as_float_array(template_lmks, "template_lmks", (None, 3))
        sL = as_float_array(scan_lmks, "scan_lmks", (None, 3))
        if tL.shape != sL.shape:
            raise ShapeError(f"template_lmks {tL.shape} and scan_lmks {sL.shape} must have the same shape (L, 3)")
        if tL.shape[0] < MIN_LANDMARKS:
            raise InputError(f"need at least {MIN_LANDMARKS} corresponding landmarks, got {tL.shape[0]}")
        dev = _device(device)
        init_seed, code_seed, sample_seed = _seeds(cfg.seed, 3)
        super().__init__(_build_module(cfg, modulated=True, init_seed=init_seed), cfg, dev, sample_seed)
        self.norm_t, self.norm_s = surface_normalization(tV, tF), surface_normalization(sV, sF)
        self.codes = truncated_normal_codes(2, 3, generator=torch.Generator().manual_seed(code_seed)).to(dev)
        f32 = dict(device=dev, dtype=torch.float32)
        self.sampler_t = TorchSurfaceSampler(torch.as_tensor(self.norm_t.to_unit(tV), **f32),
                                             torch.as_tensor(tF, device=dev))
        self.sampler_s = TorchSurfaceSampler(torch.as_tensor(self.norm_s.to_unit(sV), **f32),
                                             torch.as_tensor(sF, device=dev))
        self.P_t = torch.as_tensor(self.norm_t.to_unit(tL), **f32)
        self.P_s = torch.as_tensor(self.norm_s.to_unit(sL), **f32)
        self.adaptive = None if cfg.adaptive_sampling <= 0 else tuple(
            FaceErrorSampler(sm, cfg.adaptive_sampling, cfg.adaptive_every) for sm in (self.sampler_t, self.sampler_s))

    def step(self, return_losses: bool = False) -> dict[str, float] | None:
        """One optimisation step; returns the loss terms as floats when ``return_losses``."""
        cfg, k = self.cfg, self.step_index
        n, L = cfg.n_surface, self.P_t.shape[0]
        if self.adaptive is None:
            X_t = self.sampler_t.sample(n, self.gen).points
            X_s = self.sampler_s.sample(n, self.gen).points
            n_uniform = n
        else:
            (X_t, face_t, n_uniform), (X_s, face_s, _) = (a.sample(n, self.gen, k) for a in self.adaptive)
        # both surfaces in one batch: points (2, N, 3), modulations (2, 1, D)
        mod_e = per_code(self.module.encoder_modulation(self.codes))
        mod_d = per_code(self.module.decoder_modulation(self.codes))
        y = self.module.encode_with(torch.stack([torch.cat([X_t, self.P_t]), torch.cat([X_s, self.P_s])]), mod_e)
        y_surf, q = torch.split(y, [n, L], dim=1)
        X = torch.stack([X_t, X_s])
        residual = rec_residual(X, self.module.decode_with(y_surf, mod_d))  # (2, n)
        if self.adaptive is not None:
            for a, face, r in zip(self.adaptive, (face_t, face_s), residual, strict=True):
                a.update(face, r)
        l_rec = residual.mean()  # L_rec
        self._last_rec = residual[:, :n_uniform].detach().mean()  # the area-uniform part, which the guard watches
        l_lmks = lmks_loss(q[0], q[1])
        w_reg = w_reg_schedule(k, cfg.steps, cfg.w_reg_start, cfg.w_reg_end)
        loss = l_rec + cfg.w_lmks * l_lmks
        l_def = None
        if cfg.w_def > 0 and k % cfg.hessian_every:
            l_reg = None  # both Hessian terms skipped on this step (and scaled up on the others)
        elif cfg.w_def > 0:
            # both codes at the same sphere points: L_reg per code, and the deformation term on the
            # difference of their Hessians, i.e. the Hessian of D(y) = g(y, c_s) - g(y, c_t)
            Y = sample_sphere_torch(cfg.n_sphere, self.gen, device=self.device).expand(2, cfg.n_sphere, 3)
            T = self.module.decode_derivatives(Y, mod=per_code(self.module.decoder_modulation(self.codes)))
            l_reg = reg_loss(hessian_frobenius_sq(T)) * cfg.hessian_every
            l_def = reg_loss(hessian_frobenius_sq(T[1] - T[0])) * cfg.hessian_every
            loss = loss + w_reg * l_reg + cfg.w_def * l_def
        else:
            Y = sample_sphere_torch(2 * cfg.n_sphere, self.gen, device=self.device).reshape(2, cfg.n_sphere, 3)
            l_reg = self._reg(Y, self.codes, k)
            if l_reg is not None:
                loss = loss + w_reg * l_reg
        self._finish(loss, k)
        self.step_index += 1
        if not return_losses:
            return None
        return {"loss": float(loss.detach()), "rec": float(self._last_rec), "lmks": float(l_lmks.detach()),
                "reg": float(l_reg.detach()) / cfg.hessian_every if l_reg is not None else float("nan"),
                "w_reg": w_reg, "def": float(l_def.detach()) / cfg.hessian_every if l_def is not None else float("nan")}

    def result(self) -> PairEmbedding:
        self.module.eval()
        info = {"config": asdict(self.cfg), "steps_done": self.step_index, "restarts": list(self.restarts)}
        return PairEmbedding(self.module, self.codes[0].cpu().numpy(), self.codes[1].cpu().numpy(),
                             self.norm_t, self.norm_s, info=info)


class SurfaceTrainer(_Trainer):
    """One surface (A.1): L_rec + w_reg L_reg, no codes or landmarks."""

    def __init__(self, V, F, cfg: TrainConfig, *, device="cpu"):
        cfg = cfg.check()
        V, F = check_mesh(V, F, "surface")
        dev = _device(device)
        init_seed, _, sample_seed = _seeds(cfg.seed, 3)
        super().__init__(_build_module(cfg, modulated=False, init_seed=init_seed), cfg, dev, sample_seed)
        self.norm = surface_normalization(V, F)
        self.sampler = TorchSurfaceSampler(torch.as_tensor(self.norm.to_unit(V), device=dev, dtype=torch.float32),
                                           torch.as_tensor(F, device=dev))
        self.adaptive = (FaceErrorSampler(self.sampler, cfg.adaptive_sampling, cfg.adaptive_every)
                         if cfg.adaptive_sampling > 0 else None)

    def step(self, return_losses: bool = False) -> dict[str, float] | None:
        cfg, k = self.cfg, self.step_index
        if self.adaptive is None:
            X, n_uniform = self.sampler.sample(cfg.n_surface, self.gen).points, cfg.n_surface
        else:
            X, face, n_uniform = self.adaptive.sample(cfg.n_surface, self.gen, k)
        residual = rec_residual(X, self.module.decode_with(self.module.encode_with(X, None), None))
        if self.adaptive is not None:
            self.adaptive.update(face, residual)
        l_rec = residual.mean()  # L_rec
        self._last_rec = residual[:n_uniform].detach().mean()  # the area-uniform part: comparable to the paper's
        w_reg = w_reg_schedule(k, cfg.steps, cfg.w_reg_start, cfg.w_reg_end)
        Y = sample_sphere_torch(cfg.n_sphere, self.gen, device=self.device).unsqueeze(0)
        l_reg = self._reg(Y, None, k)
        loss = l_rec if l_reg is None else l_rec + w_reg * l_reg
        self._finish(loss, k)
        self.step_index += 1
        if not return_losses:
            return None
        return {"loss": float(loss.detach()), "rec": float(self._last_rec),
                "reg": float(l_reg.detach()) / cfg.hessian_every if l_reg is not None else float("nan"), "w_reg": w_reg}

    def result(self) -> SurfaceEmbedding:
        self.module.eval()
        return SurfaceEmbedding(self.module, self.norm,
                                info={"config": asdict(self.cfg), "steps_done": self.step_index,
                                      "restarts": list(self.restarts)})


def fit_pair(template_V, template_F, scan_V, scan_F, template_lmks, scan_lmks, *, steps: int = 10000,
             n_surface: int = 512, n_sphere: int = 256, lr: float = 3e-4, seed: int = 0, device="cpu",
             arch: str = "siren", progress_callback: ProgressCallback | None = None, callback_every: int = 100,
             **options) -> PairEmbedding:
    """Learn a joint sphere embedding of a template and a scan and return it (paper §3.1).

    template_V (Vt, 3), template_F (Ft, 3), scan_V (Vs, 3), scan_F (Fs, 3): triangle meshes in
    metres; template_lmks, scan_lmks (L, 3): corresponding landmark positions (L >= 3), metres.
    ``options`` are further :class:`TrainConfig` fields (w_lmks, omega0, modulation,
    hessian_every, ...); an unknown name raises InputError.
    ``progress_callback(step, steps, losses)`` is called every ``callback_every`` steps.
    Use ``result.register(V_t)`` for R = g(f(V_t, c_t), c_s).
    """
    cfg = _config(steps=steps, n_surface=n_surface, n_sphere=n_sphere, lr=lr, seed=seed, arch=arch, **options)
    trainer = PairTrainer(template_V, template_F, scan_V, scan_F, template_lmks, scan_lmks, cfg, device=device)
    trainer.run(progress_callback, callback_every)
    return trainer.result()


def fit_single(V, F, *, steps: int = 10000, n_surface: int = 512, n_sphere: int = 256, lr: float = 3e-4,
               seed: int = 0, device="cpu", arch: str = "siren", progress_callback: ProgressCallback | None = None,
               callback_every: int = 100, **options) -> SurfaceEmbedding:
    """Learn the single-surface sphere embedding of Supp. A.1 (eqs 4-6) of a closed genus-0 mesh.

    V (N, 3) metres, F (M, 3) triangles. ``options`` as in :func:`fit_pair` (no landmarks here).
    """
    cfg = _config(steps=steps, n_surface=n_surface, n_sphere=n_sphere, lr=lr, seed=seed, arch=arch, **options)
    trainer = SurfaceTrainer(V, F, cfg, device=device)
    trainer.run(progress_callback, callback_every)
    return trainer.result()


def _config(**kwargs) -> TrainConfig:
    fields = set(TrainConfig.__dataclass_fields__)
    unknown = sorted(set(kwargs) - fields)
    if unknown:
        raise InputError(f"unknown training options {unknown}; known: {sorted(fields)}")
    return replace(TrainConfig(), **kwargs).check()

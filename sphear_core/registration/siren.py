"""Residual MLPs of the sphere embedding (Siren, ReLU, ReLU+RFF) with closed-form 1st/2nd derivatives.

A residual network ``S: R^3 -> R^3`` is ``n_hidden`` activated layers of width ``hidden`` and one
linear output layer. Each hidden activation may be multiplied by a per-layer modulation vector
(see :class:`Modulator`); the output may be multiplied by a 3-vector.

:func:`ResidualMLP.forward_derivatives` propagates the value, the Jacobian (3 input directions)
and the 6 unique second derivatives through the layers in closed form (forward mode), batched over
points, as one ordinary differentiable torch expression. This replaces ``vmap(hessian(.))`` for the
Hessian regulariser (about 5x cheaper per training step; see ``benchmarks/registration_step.py``).

Channel layout of a derivative stack ``T`` of shape ``(..., 10, D)`` (``(..., 4, D)`` for order 1)::

    T[..., 0, :]    value
    T[..., 1+k, :]  d/dx_k                       k = 0, 1, 2
    T[..., 4+p, :]  d2/dx_i dx_j for the pair p  PAIRS = (00, 11, 22, 01, 02, 12)

Inputs may carry any leading batch shape; modulation vectors broadcast against it, so K codes
applied to points (K, N, 3) take modulations (K, 1, D) and run as one batched pass.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

try:
    import torch
    from torch import nn
except ImportError as exc:  # pragma: no cover - exercised only without torch
    from sphear_core.errors import MissingDependencyError

    raise MissingDependencyError("sphear_core.registration needs torch: pip install 'sphear[torch]'") from exc

from sphear_core.errors import InputError, ShapeError

ARCHS = ("siren", "relu", "relu_rff")
# relu_rff's Fourier-feature scale (inputs are normalised to the unit ball). Chosen on the A.1
# surface (ICT re-tessellated at 2 mm, benchmarks/registration_a1.py --rff-sigma): mean
# reconstruction error for sigma 1 / 2 / 4 / 8, 3000 steps: 0.57 / 0.50 / 0.59 / 1.81 mm (ReLU
# alone 0.70); 10k steps: 0.44 / 0.33 / 0.32 / 0.92 mm (ReLU 0.53). 8, the earlier default, was
# not validated and made relu_rff worse than plain ReLU.
RFF_SIGMA = 2.0
MODULATIONS = ("hidden", "output")

#: the 6 unique (i, j) pairs of a symmetric 3x3 Hessian, in channel order
PAIRS: tuple[tuple[int, int], ...] = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
#: weight of each pair in the squared Frobenius norm (off-diagonal entries appear twice)
PAIR_WEIGHTS = (1.0, 1.0, 1.0, 2.0, 2.0, 2.0)


@dataclass(frozen=True)
class Modulation:
    """Code-dependent modulation of a residual network (constant w.r.t. the network's input).

    hidden: one tensor per hidden layer, broadcastable against the activations (..., D), e.g.
    (D,) for one code or (K, 1, D) for K codes applied to inputs (K, N, 3).
    output: (3,) or broadcastable against (..., 3), multiplying the network output.
    """

    hidden: tuple[torch.Tensor, ...] | None = None
    output: torch.Tensor | None = None


def _uniform_(t: torch.Tensor, bound: float, gen: torch.Generator) -> torch.Tensor:
    with torch.no_grad():
        return t.copy_((torch.rand(t.shape, generator=gen, dtype=t.dtype) * 2.0 - 1.0) * bound)


class ResidualMLP(nn.Module):
    """``S(x)``: 3 -> ``n_hidden`` x ``hidden`` -> 3, for ``arch`` in ``ARCHS``.

    siren:    h = sin(omega0 * (W h + b)), Sitzmann et al. init: first layer U(-1/in, 1/in),
              hidden layers U(-sqrt(6/in)/omega0, +sqrt(6/in)/omega0).
    relu:     h = relu(W h + b), Kaiming-uniform init.
    relu_rff: the input is first lifted to random Fourier features [sin(xK), cos(xK)] with a fixed
              K (3, rff_features/2) ~ N(0, rff_sigma), then relu layers.

    The output layer is linear and initialised with weights scaled by ``last_scale`` and zero bias,
    so the residual starts near zero (the embedding starts as the radial projection).
    Parameters are initialised from ``generator`` (a CPU torch.Generator), never the global RNG.
    """

    def __init__(self, *, arch: str = "siren", in_dim: int = 3, hidden: int = 128, n_hidden: int = 5,
                 out_dim: int = 3, omega0: float = 30.0, omega0_hidden: float = 30.0,
                 last_scale: float = 1e-2, rff_features: int = 128, rff_sigma: float = RFF_SIGMA,
                 generator: torch.Generator | None = None):
        super().__init__()
        if arch not in ARCHS:
            raise InputError(f"arch must be one of {ARCHS}, got {arch!r}")
        if n_hidden < 1 or hidden < 1:
            raise InputError(f"need n_hidden >= 1 and hidden >= 1, got {n_hidden}, {hidden}")
        if arch == "relu_rff" and rff_features % 2:
            raise InputError(f"rff_features must be even (sin and cos halves), got {rff_features}")
        gen = generator if generator is not None else torch.Generator().manual_seed(0)
        self.arch = arch
        self.in_dim, self.hidden, self.n_hidden, self.out_dim = in_dim, hidden, n_hidden, out_dim
        self.omega0, self.omega0_hidden = float(omega0), float(omega0_hidden)
        first_in = in_dim
        if arch == "relu_rff":
            K = torch.randn((in_dim, rff_features // 2), generator=gen) * rff_sigma
            self.register_buffer("rff_K", K)
            first_in = rff_features
        self.layers = nn.ModuleList()
        for i in range(n_hidden):
            fan_in = first_in if i == 0 else hidden
            lin = nn.Linear(fan_in, hidden)
            if arch == "siren":
                bound = 1.0 / fan_in if i == 0 else math.sqrt(6.0 / fan_in) / self.omega0_hidden
            else:
                bound = math.sqrt(6.0 / fan_in)  # Kaiming uniform for relu
            _uniform_(lin.weight, bound, gen)
            _uniform_(lin.bias, 1.0 / math.sqrt(fan_in), gen)
            self.layers.append(lin)
        self.out = nn.Linear(hidden, out_dim)
        out_bound = (math.sqrt(6.0 / hidden) / self.omega0_hidden if arch == "siren"
                     else math.sqrt(6.0 / hidden) / 10.0)
        _uniform_(self.out.weight, out_bound * last_scale, gen)
        with torch.no_grad():
            self.out.bias.zero_()

    # --- activation and its first two derivatives, as functions of the pre-activation z ------------
    def _omega(self, i: int) -> float:
        return self.omega0 if i == 0 else self.omega0_hidden

    def _act(self, i: int, z: torch.Tensor, order: int):
        """Return (s, s', s'') for layer ``i`` (s'' only when order == 2; None where not needed)."""
        if self.arch == "siren":
            w = self._omega(i)
            u = w * z
            s = torch.sin(u)
            if order == 0:
                return s, None, None
            c = torch.cos(u)
            return s, w * c, (-(w * w) * s if order == 2 else None)
        s = torch.relu(z)
        if order == 0:
            return s, None, None
        d1 = (z > 0).to(z.dtype)
        return s, d1, (torch.zeros_like(z) if order == 2 else None)

    def _lift(self, x: torch.Tensor, order: int):
        """Input features and their derivative stack (None means the raw input, identity Jacobian)."""
        if self.arch != "relu_rff":
            return x, None
        u = x @ self.rff_K  # (..., F/2)
        s, c = torch.sin(u), torch.cos(u)
        if order == 0:
            return torch.cat([s, c], dim=-1), None
        K = self.rff_K
        chans = [torch.cat([s, c], -1)]
        for k in range(3):
            chans.append(torch.cat([c * K[k], -s * K[k]], -1))
        if order == 2:
            for i, j in PAIRS:
                kk = K[i] * K[j]
                chans.append(torch.cat([-s * kk, -c * kk], -1))
        return None, torch.stack(chans, dim=-2)

    def _check(self, x: torch.Tensor, mod: Modulation | None):
        if x.dim() < 1 or x.shape[-1] != self.in_dim:
            raise ShapeError(f"network input must have shape (..., {self.in_dim}), got {tuple(x.shape)}")
        if mod is None:
            return [None] * self.n_hidden, None
        hidden = mod.hidden if mod.hidden is not None else [None] * self.n_hidden
        if len(hidden) != self.n_hidden:
            raise ShapeError(f"modulation has {len(hidden)} hidden vectors, network has {self.n_hidden} layers")
        return hidden, mod.output

    def forward(self, x: torch.Tensor, mod: Modulation | None = None) -> torch.Tensor:
        """x: (..., 3) -> S(x): (..., 3). Modulation vectors broadcast against (..., D)."""
        hmods, omod = self._check(x, mod)
        h, _ = self._lift(x, 0)
        for i, lin in enumerate(self.layers):
            h, _, _ = self._act(i, lin(h), 0)
            if hmods[i] is not None:
                h = h * hmods[i]
        y = self.out(h)
        return y if omod is None else y * omod

    def forward_derivatives(self, x: torch.Tensor, mod: Modulation | None = None, order: int = 2) -> torch.Tensor:
        """Closed-form forward-mode derivatives of S at x.

        x: (..., 3). Returns T: (..., 10, 3) for order 2 (value, 3 first, 6 second derivatives in
        ``PAIRS`` order) or (..., 4, 3) for order 1: T[..., 1+k, o] = dS_o/dx_k and
        T[..., 4+p, o] = d2S_o/dx_i dx_j with (i, j) = PAIRS[p]. Modulation vectors broadcast
        against (..., D). Differentiable w.r.t. the parameters (ordinary autograd).

        Per layer z = W h + b, a = m * s(z) with m the (x-independent) modulation:
        J_a = m s'(z) (W J_h),  H_a,ij = m (s''(z) (W J_h)_i (W J_h)_j + s'(z) (W H_h)_ij).
        """
        if order not in (1, 2):
            raise InputError(f"order must be 1 or 2, got {order}")
        hmods, omod = self._check(x, mod)
        h0, T = self._lift(x, order)
        for i, lin in enumerate(self.layers):
            m = hmods[i]
            if T is None:
                # first layer on the raw input: Jz_k = W[:, k], Hz = 0
                s, d1, d2 = self._act(i, lin(h0), order)  # (..., D)
                if m is not None:  # the modulation is constant in x: fold it into the factors
                    s, d1 = s * m, d1 * m
                    d2 = d2 * m if d2 is not None else None
                Wt = lin.weight.t()  # (3, D)
                chans = [s] + [d1 * Wt[k] for k in range(3)]
                if order == 2:
                    chans += [d2 * (Wt[a] * Wt[b]) for a, b in PAIRS]
                T = torch.stack(chans, dim=-2)
                continue
            Z = T @ lin.weight.t()  # (..., C, D): value and derivatives of the pre-activation
            # split (not slicing) so the backward is one cat instead of zero-filled scatters
            if order == 2:
                z, J, Hz = torch.split(Z, [1, 3, 6], dim=-2)
            else:
                z, J = torch.split(Z, [1, 3], dim=-2)
            s, d1, d2 = self._act(i, z + lin.bias, order)  # (..., 1, D)
            if m is not None:
                m = m.unsqueeze(-2)
                s, d1 = s * m, d1 * m
                d2 = d2 * m if d2 is not None else None
            parts = [s, d1 * J]
            if order == 2:
                J0, J1, J2 = torch.split(J, 1, dim=-2)
                JJ = torch.cat([J0 * J0, J1 * J1, J2 * J2, J0 * J1, J0 * J2, J1 * J2], dim=-2)  # PAIRS order
                parts.append(torch.addcmul(d1 * Hz, d2, JJ))
            T = torch.cat(parts, dim=-2)
        Y = T @ self.out.weight.t()  # (..., C, 3)
        y0, dY = torch.split(Y, [1, Y.shape[-2] - 1], dim=-2)
        Y = torch.cat([y0 + self.out.bias, dY], dim=-2)
        return Y if omod is None else Y * omod.unsqueeze(-2)

    def config(self) -> dict:
        """Constructor arguments that rebuild this network's structure (weights excluded)."""
        cfg = dict(arch=self.arch, in_dim=self.in_dim, hidden=self.hidden, n_hidden=self.n_hidden,
                   out_dim=self.out_dim, omega0=self.omega0, omega0_hidden=self.omega0_hidden)
        if self.arch == "relu_rff":
            cfg["rff_features"] = int(self.rff_K.shape[1] * 2)
        return cfg


class Modulator(nn.Module):
    """``S^m(c)``: a code ``c`` (code_dim,) -> a :class:`Modulation` of a :class:`ResidualMLP`.

    mode "hidden" (default; after Mehta et al. 2021, "Modulated periodic activations"):
        z_1 = tanh(W_1 c + b_1), z_i = tanh(W_i [z_{i-1}, c] + b_i) for i = 2..n_hidden, and the
        i-th hidden activation of the residual network is multiplied by (1 + z_i). No output
        layer; with 5 layers of 128 this has 68,096 parameters, the paper's "~68k".
        The (1 + .) keeps Siren's activation statistics at init and lets a code switch units off.
    mode "output" (the paper's eqs 1-2 read literally): tanh MLP -> linear 3 outputs multiplying
        the residual elementwise. Two surfaces then differ only by a per-axis scale of one shared
        residual field, which cannot represent two different heads; kept for the ablation.
    """

    def __init__(self, *, mode: str = "hidden", code_dim: int = 3, hidden: int = 128, n_hidden: int = 5,
                 generator: torch.Generator | None = None):
        super().__init__()
        if mode not in MODULATIONS:
            raise InputError(f"modulation must be one of {MODULATIONS}, got {mode!r}")
        gen = generator if generator is not None else torch.Generator().manual_seed(0)
        self.mode, self.code_dim, self.hidden, self.n_hidden = mode, code_dim, hidden, n_hidden
        self.layers = nn.ModuleList()
        for i in range(n_hidden):
            fan_in = code_dim if i == 0 else hidden + (code_dim if mode == "hidden" else 0)
            lin = nn.Linear(fan_in, hidden)
            bound = 1.0 / math.sqrt(fan_in)  # torch's default Linear init, drawn from gen
            _uniform_(lin.weight, bound, gen)
            _uniform_(lin.bias, bound, gen)
            self.layers.append(lin)
        self.out = None
        if mode == "output":
            self.out = nn.Linear(hidden, 3)
            _uniform_(self.out.weight, 1.0 / math.sqrt(hidden), gen)
            _uniform_(self.out.bias, 1.0 / math.sqrt(hidden), gen)

    def forward(self, c: torch.Tensor) -> Modulation:
        """c: (..., code_dim) -> Modulation with (..., D) hidden vectors (or a (..., 3) output)."""
        if c.dim() < 1 or c.shape[-1] != self.code_dim:
            raise ShapeError(f"code must have shape (..., {self.code_dim}), got {tuple(c.shape)}")
        z = torch.tanh(self.layers[0](c))
        outs = [z]
        for lin in self.layers[1:]:
            inp = torch.cat([z, c], dim=-1) if self.mode == "hidden" else z
            z = torch.tanh(lin(inp))
            outs.append(z)
        if self.mode == "hidden":
            return Modulation(hidden=tuple(1.0 + o for o in outs))
        return Modulation(output=self.out(z))

    def config(self) -> dict:
        return dict(mode=self.mode, code_dim=self.code_dim, hidden=self.hidden, n_hidden=self.n_hidden)


def n_parameters(module: nn.Module) -> int:
    """Number of trainable parameters of ``module``."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def hessian_frobenius_sq(T: torch.Tensor) -> torch.Tensor:
    """Squared Frobenius norm of the Hessian per point from a derivative stack.

    T: (..., 10, 3) from :meth:`ResidualMLP.forward_derivatives` -> (...,), summing over the 3
    outputs and all 9 (i, j) entries (off-diagonal pairs counted twice).
    """
    if T.dim() < 2 or T.shape[-2] != 10:
        raise ShapeError(f"derivative stack must have shape (..., 10, out), got {tuple(T.shape)}")
    w = T.new_tensor(PAIR_WEIGHTS).unsqueeze(-1)  # (6, 1)
    return (w * T[..., 4:10, :].square()).sum(dim=(-2, -1))

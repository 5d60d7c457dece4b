"""An ensemble of residual networks as batched matmuls, and what its disagreement says.

``K`` independent MLPs ``d → hidden → out`` share one set of stacked weights ``W_l: (K, out, in)``, so a
forward pass is one ``baddbmm`` per layer for all members. Their disagreement at a state is the filter's
uncertainty there (a deep ensemble: members differ by their initialization, and agree where data pins
them down). For one barrier the learned constraint adds ``w·Δ(x) + Σ(x)·u`` to the nominal one (``w``: the
chain's weight of each corrected order, `chain_weights`), so over the members its spread is bounded by

    s(x) = std_k(w·Δ_k(x)) + Σ_i std_k(Σ_k,i(x))·U_i        (U_i = max |u_i|: the input box or the data's)

which does not depend on ``u``: a margin ``κ·s(x)`` keeps the QP a QP (docs/math.md, "Uncertainty").
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from hocbf.errors import ConfigError

#: the trust level is `TRUST_FACTOR` × this quantile of the training rows' spread (`trust_level`): held-out
#: rows between training runs spread more than the rows the members were fitted on
TRUST_QUANTILE, TRUST_FACTOR = 0.99, 4.0
#: past ``FADE × `` the trust level the learned remainder is off: the nominal constraint with the margin
FADE = 2.0
#: the spread floor, relative to the training rows' median spread (keeps ``|error| / s`` finite)
FLOOR = 0.01


def check_members(members: object) -> int:
    """``members`` as an ensemble size ``>= 1``, or a named `ConfigError`."""
    if isinstance(members, bool) or not isinstance(members, (int, float)) or int(members) != members or members < 1:
        raise ConfigError(f"the ensemble size (TrainConfig.ensemble, MLPResidual members) must be an integer >= 1, "
                          f"got {members!r}")
    return int(members)


class EnsembleNet(nn.Module):
    """``K`` MLPs with ``activation`` between layers ``widths``: ``z: (B, d) → (K, B, widths[-1])``."""

    def __init__(self, members: int, widths: Sequence[int], activation: type[nn.Module], dtype: torch.dtype) -> None:
        super().__init__()
        self.members = check_members(members)
        self.weights, self.biases = nn.ParameterList(), nn.ParameterList()
        for fan_in, fan_out in zip(widths[:-1], widths[1:]):
            bound = 1.0 / math.sqrt(fan_in)  # nn.Linear's default initialization, per member
            self.weights.append(nn.Parameter(torch.empty(members, fan_out, fan_in, dtype=dtype).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(members, 1, fan_out, dtype=dtype).uniform_(-bound, bound)))
        self.act = activation()

    def forward(self, z: Tensor) -> Tensor:
        """``(K, B, out)`` for ``z: (B, d)``."""
        h = z.expand(self.members, *z.shape)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            h = torch.baddbmm(b, h, w.transpose(1, 2))
            if i < last:
                h = self.act(h)
        return h


def spread(delta: Tensor, sigma: Tensor, weights: Tensor, u_bound: Tensor) -> Tensor:
    """``s(x) = std_k(w·Δ_k) + Σ_i std_k(Σ_k,i)·U_i``: ``(B,)`` from ``delta: (K, B, d)``, ``sigma: (K, B, m)``."""
    sd = (delta * weights.to(delta)).sum(-1).std(0, correction=1)
    ss = sigma.std(0, correction=1)
    return sd + (ss * u_bound.to(sigma)).sum(-1)


def trust_weight(s: Tensor, level: Tensor) -> Tensor:
    """The trust ``λ(x) = clip((FADE − s/level)/(FADE − 1), 0, 1)``: 1 up to ``level``, 0 from ``FADE·level``: ``(B,)``."""
    if float(level) <= 0:
        return torch.ones_like(s)
    return ((FADE - s / level.to(s)) / (FADE - 1.0)).clamp(0.0, 1.0)


def capped(s: Tensor, level: Tensor) -> Tensor:
    """The spread the margin uses: ``min(s, FADE·level)`` (past it the model is off; the margin stays the
    widest one the data calibrated): ``(B,)``."""
    if float(level) <= 0:
        return s
    return torch.minimum(s, FADE * level.to(s))


def chain_weights(cbf: object, corrected: Sequence[int]) -> Tensor:
    """How much the constraint's ``b`` moves per unit of each corrected order's remainder: ``(len(corrected),)``.

    Exact for linear class-K functions (the exponential CBF: ``k_j`` for ``h^(j)``, 1 for ``h^(r)``); for
    others the slope at the boundary ``ψ = 0`` over a unit step. A vector barrier gets ones.
    """
    from hocbf.jet import Jet

    r, m = cbf.relative_degree, cbf.system.control_dim
    if getattr(cbf, "q", None) is not None:
        return torch.ones(len(corrected), dtype=torch.float64)
    f64 = torch.float64
    zero = Jet(torch.zeros(1, r, dtype=f64), torch.zeros(1, dtype=f64), torch.zeros(1, m, dtype=f64))
    b0 = cbf.row_from_jet(zero)[1]
    out = []
    for j in corrected:  # Δ_{j+1}: h^(j+1) is values[:, j+1] below the top, the drift at the top
        delta = torch.zeros(1, r, dtype=f64)
        delta[0, j] = 1.0
        out.append(float(b0 - cbf.row_from_jet(zero.corrected(delta, None))[1]))
    return torch.tensor(out, dtype=f64)

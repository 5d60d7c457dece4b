"""`ResidualModel`: a learned remainder of the barrier's derivatives (paper section III).

``h^(m) = ĥ^(m) + Δ_m`` for ``m < r`` and ``h^(r) = ĥ^(r) + Δ_r + Σ_r u``.
"""
from __future__ import annotations

from abc import abstractmethod
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor, nn

from .errors import ConfigError

Orders = Literal["top", "all"]
ORDERS = ("top", "all")


@dataclass
class Remainder:
    """``delta: (B, r)`` = ``Δ_1 … Δ_r`` (zeros where not corrected), ``sigma: (B, m)`` = ``Σ_r``,
    ``margin: (B,)`` tightens the constraint ``a·u >= b + margin`` (``None``: no margin)."""

    delta: Tensor
    sigma: Tensor
    margin: Tensor | None = None


class ResidualModel(nn.Module):
    """``(x: (B, n), t: (B,)) → Remainder`` for one barrier of relative degree ``r``.

    ``orders="top"`` corrects ``h^(r)`` only (the paper), ``"all"`` also ``h' … h^(r-1)``. A model with
    ``history = k > 0`` also takes the last ``k`` measured states and inputs; a rollout keeps them for it
    through `start_histories` and `observe_histories`.
    """

    history: int = 0

    def __init__(self, relative_degree: int, control_dim: int, orders: Orders = "all") -> None:
        super().__init__()
        if orders not in ORDERS:
            raise ConfigError(f"residual orders must be one of {ORDERS}, got {orders!r}")
        if relative_degree < 1 or control_dim < 1:
            raise ConfigError(f"residual needs relative_degree >= 1 and control_dim >= 1, got "
                              f"{relative_degree}, {control_dim}")
        self.relative_degree, self.control_dim, self.orders = relative_degree, control_dim, orders

    @abstractmethod
    def forward(self, x: Tensor, t: Tensor) -> Remainder:
        """The remainder at ``x: (B, n)``, ``t: (B,)``."""


class ZeroResidual(ResidualModel):
    """The zero remainder: the filter with it is the nominal filter, exactly."""

    def forward(self, x: Tensor, t: Tensor) -> Remainder:
        B = x.shape[0]
        return Remainder(torch.zeros(B, self.relative_degree, dtype=x.dtype, device=x.device),
                         torch.zeros(B, self.control_dim, dtype=x.dtype, device=x.device))


class WithoutMargin(ResidualModel):
    """A residual's remainder with ``margin = None``: the same weights, not a copy."""

    def __init__(self, model: ResidualModel) -> None:
        super().__init__(model.relative_degree, model.control_dim, model.orders)
        self.model = model

    @property
    def history(self) -> int:
        """The past steps the wrapped model takes (0: none)."""
        return int(getattr(self.model, "history", 0))

    def reset_history(self, x0: Tensor) -> None:
        """Start the wrapped model's per-rollout history at ``x0: (B, n)``."""
        self.model.reset_history(x0)

    def observe(self, x: Tensor, u: Tensor) -> None:
        """Append the measured ``x: (B, n)`` and the applied ``u: (B, m)`` to the wrapped model's history."""
        self.model.observe(x, u)

    def forward(self, x: Tensor, t: Tensor, history: Tensor | None = None) -> Remainder:
        rem = self.model(x, t) if history is None else self.model(x, t, history)
        return Remainder(rem.delta, rem.sigma, None)


def _with_history(policy: object) -> list[ResidualModel]:
    """The residuals of a filter ``policy`` that take a history (none for a plain policy)."""
    return [res for res in getattr(policy, "residuals", None) or [] if res is not None and res.history > 0]


def start_histories(policy: object, x0: Tensor) -> None:
    """Start the history of every residual of ``policy`` that takes one at the first measurement ``x0: (B, n)``."""
    for res in _with_history(policy):
        res.reset_history(x0)


def observe_histories(policy: object, x: Tensor, u: Tensor) -> None:
    """Append the measured ``x: (B, n)`` and the applied ``u: (B, m)`` to those histories (after each step's ``u``)."""
    for res in _with_history(policy):
        res.observe(x, u)

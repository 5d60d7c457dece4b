"""The jet of ``h`` along the drift, by automatic differentiation (`torch.func`).

For a barrier of relative degree ``r`` the jet holds ``h, ḣ, …, h^(r-1)`` (total time
derivatives along ``f``, ``∂/∂t`` included) and the two parts of ``h^(r) = drift + gain·u``:
``drift = L_f h^(r-1) + ∂_t h^(r-1)`` and ``gain = L_g h^(r-1)``. The HOCBF chain is then
evaluated on the jet, and a learned remainder corrects any order of it.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor
from torch.func import grad, jvp, vmap

from .barrier import Barrier
from .system import System

Level = Callable[[Tensor, Tensor], tuple[Tensor, ...]]


@dataclass
class Jet:
    """``values: (B, r)`` = ``h … h^(r-1)``; ``drift: (B,)`` and ``gain: (B, m)`` make ``h^(r)``."""

    values: Tensor
    drift: Tensor
    gain: Tensor

    @property
    def relative_degree(self) -> int:
        return self.values.shape[1]

    def top(self, u: Tensor) -> Tensor:
        """``h^(r) = drift + gain·u``: ``(B,)`` for ``u: (B, m)``."""
        return self.drift + (self.gain * u).sum(-1)

    def corrected(self, delta: Tensor | None, sigma: Tensor | None) -> Jet:
        """The jet plus a remainder: ``delta: (B, r)`` = ``Δ_1 … Δ_r``, ``sigma: (B, m)`` = ``Σ_r``."""
        values, drift, gain = self.values, self.drift, self.gain
        if delta is not None:
            r = self.relative_degree
            values = torch.cat([values[:, :1], values[:, 1:] + delta[:, : r - 1]], dim=1)
            drift = drift + delta[:, r - 1]
        if sigma is not None:
            gain = gain + sigma
        return Jet(values, drift, gain)


def per_sample(fn: Callable[[Tensor, Tensor], Tensor]) -> Callable[[Tensor, Tensor], Tensor]:
    """A batched user function ``fn(x: (B, n), t: (B,))`` as one of ``x: (n,)``, ``t: ()``."""
    return lambda x, t: fn(x.unsqueeze(0), t.unsqueeze(0))[0]


def _along_drift(level: Level, f: Callable[[Tensor, Tensor], Tensor]) -> Level:
    """One more order: append ``d/dt`` of the last value, ``∇φ·f + ∂_t φ``."""

    def next_level(x: Tensor, t: Tensor) -> tuple[Tensor, ...]:
        values, tangents = jvp(level, (x, t), (f(x, t), torch.ones_like(t)))
        return (*values, tangents[-1])

    return next_level


def levels(system: System, barrier: Barrier, order: int) -> Level:
    """Per-sample ``(x, t) → (h, ḣ, …, h^(order-1))`` along the drift."""
    f, h = per_sample(system.f), per_sample(barrier.h)
    level: Level = lambda x, t: (h(x, t),)  # noqa: E731
    for _ in range(order - 1):
        level = _along_drift(level, f)
    return level


def jet_function(system: System, barrier: Barrier, r: int) -> Callable[[Tensor, Tensor], Jet]:
    """Batched ``(x: (B, n), t: (B,)) → Jet`` for relative degree ``r``, by autodiff."""
    f, g = per_sample(system.f), per_sample(system.g)
    level = levels(system, barrier, r)

    def last(x: Tensor, t: Tensor) -> tuple[Tensor, tuple[Tensor, ...]]:
        values = level(x, t)
        return values[-1], values

    def one(x: Tensor, t: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        (gx, gt), values = grad(last, argnums=(0, 1), has_aux=True)(x, t)
        return torch.stack(values), gx @ f(x, t) + gt, gx @ g(x, t)

    batched = vmap(one)

    def jet(x: Tensor, t: Tensor) -> Jet:
        values, drift, gain = batched(x, t.to(x.dtype))
        return Jet(values, drift, gain)

    return jet


def lie_gain(system: System, barrier: Barrier, order: int, x: Tensor, t: Tensor) -> Tensor:
    """``L_g h^(order-1)`` at ``x: (B, n)``: ``(B, m)`` (the relative-degree test)."""
    level = levels(system, barrier, order)
    gx = vmap(grad(lambda x_, t_: level(x_, t_)[-1]))(x, t)
    return torch.einsum("bn,bnm->bm", gx, vmap(per_sample(system.g))(x, t))

"""The noise a plant declares on its measurements, carried to a barrier's ``h`` (for ``diff_window = "auto"``)."""
from __future__ import annotations

import torch
from torch import Tensor

from hocbf.barrier import Barrier


def declared_noise(plant: object) -> Tensor | None:
    """The measurement noise std per state entry ``(n,)`` of a plant's `MeasurementNoise` wrapper, or ``None``."""
    from hocbf.plant.wrappers import MeasurementNoise

    while plant is not None:
        if isinstance(plant, MeasurementNoise):
            return plant.std
        plant = getattr(plant, "inner", None)
    return None


def barrier_noise(barrier: Barrier, x: Tensor, t: Tensor, steps: Tensor, std: Tensor) -> float | None:
    """The std of ``h(x + ε)`` for ``ε ~ N(0, diag(std²))`` to first order, ``sqrt(E[Σ_i (∂h/∂x_i std_i)²])``,
    over the active samples of rollouts ``x: (B, T+1, n)`` at ``t: (T+1,)``; ``None`` for a vector barrier."""
    B, T1, n = x.shape
    active = torch.arange(T1)[None, :] <= steps[:, None]
    xs = x[active].detach().clone().requires_grad_(True)
    ts = t.expand(B, T1)[active]
    with torch.enable_grad():
        h = barrier.h(xs, ts)
        if h.dim() != 1:
            return None
        (grad,) = torch.autograd.grad(h.sum(), xs)
    return float(((grad * std.to(grad.dtype)) ** 2).sum(1).mean().sqrt())

"""The cart-pole: state ``(p, θ, ṗ, θ̇)`` with the pole upright at ``θ = 0``, control the force ``F`` on the cart."""
from __future__ import annotations

import torch
from torch import Tensor

from hocbf import System


class CartPole(System):
    """A cart of mass ``m_cart`` on a frictionless rail, a pole of length ``l`` with its mass ``m_pole`` at the tip.

    With ``D = m_cart + m_pole sin²θ`` (Lagrange's equations; the tip at ``(p + l sin θ, l cos θ)``):

    - ``p̈ = (F + m_pole sin θ (l θ̇² − gravity cos θ)) / D``
    - ``θ̈ = ((m_cart + m_pole) gravity sin θ − F cos θ − m_pole l θ̇² sin θ cos θ) / (l D)``

    Defaults are safe-control-gym's (``m_cart = 1``, ``m_pole = 0.1``, ``l = 0.5``), bounds ``|F| <= 10``.
    """

    state_dim = 4
    control_dim = 1
    defaults = {"m_cart": 1.0, "m_pole": 0.1, "l": 0.5, "gravity": 9.81}
    control_bounds = ((-10.0,), (10.0,))
    state_names = ("p", "theta", "v", "omega")
    state_labels = ("p", "θ", "v", "ω")  # the figures' axis text
    state_units, time_unit = ("m", "rad", "m/s", "rad/s"), "s"

    def f(self, x: Tensor, t: Tensor) -> Tensor:
        s, c, w = torch.sin(x[:, 1]), torch.cos(x[:, 1]), x[:, 3]
        D = self.m_cart + self.m_pole * s * s
        acc = self.m_pole * s * (self.l * w * w - self.gravity * c) / D
        ang = ((self.m_cart + self.m_pole) * self.gravity * s - self.m_pole * self.l * w * w * s * c) / (self.l * D)
        return torch.stack([x[:, 2], w, acc, ang], dim=-1)

    def g(self, x: Tensor, t: Tensor) -> Tensor:
        s, c = torch.sin(x[:, 1]), torch.cos(x[:, 1])
        D = self.m_cart + self.m_pole * s * s
        zero = torch.zeros_like(s)
        return torch.stack([zero, zero, 1.0 / D, -c / (self.l * D)], dim=-1).unsqueeze(-1)

"""The paper's differential-drive robot (section IV): state ``(x, y, θ)``, control ``ω``."""
from __future__ import annotations

import torch
from torch import Tensor

from hocbf import System


class Unicycle(System):
    """``ẋ = r u cos θ``, ``ẏ = r u sin θ``, ``θ̇ = (r/L) ω``.

    Parameters (the paper's Table I): wheel radius ``r``, wheel base ``L`` and ``u``, the
    mean wheel speed, a *parameter* here, not the control input; the control is ``ω``
    (the wheel-speed difference), bounded ``|ω| <= 1`` by default.
    """

    state_dim = 3
    control_dim = 1
    defaults = {"r": 0.1, "L": 0.1, "u": 1.0}
    control_bounds = ((-1.0,), (1.0,))
    #: axis text of the figures (``state_names``, the columns `hocbf fit` reads, stay x0, x1, x2)
    state_labels = ("x", "y", "θ")
    state_units, time_unit = ("m", "m", "rad"), "s"

    def f(self, x: Tensor, t: Tensor) -> Tensor:
        speed = self.r * self.u
        theta = x[:, 2]
        return torch.stack([speed * torch.cos(theta), speed * torch.sin(theta), torch.zeros_like(theta)], dim=-1)

    def g(self, x: Tensor, t: Tensor) -> Tensor:
        col = torch.zeros_like(x)
        col[:, 2] = self.r / self.L
        return col.unsqueeze(-1)

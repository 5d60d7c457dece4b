"""Adaptive cruise control (Ames et al. 2014) in SI units: state ``(v, z)``, control the wheel force ``u``."""
from __future__ import annotations

import torch
from torch import Tensor

from hocbf import System


class AdaptiveCruise(System):
    """``v̇ = (u − F_r(v))/mass``, ``ż = v0 − v``, ``F_r = f0 + f1 v + f2 v²``.

    ``v`` is the ego speed (m/s), ``z`` the gap to the lead car (m), which drives at the constant ``v0``
    (13.89 m/s = 50 km/h). Ames, Grizzle, Tabuada, *Control barrier function based quadratic programs
    with application to adaptive cruise control* (CDC 2014): ``mass = 1650`` kg, ``f0 = 0.1`` N,
    ``f1 = 5`` N·s/m, ``f2 = 0.25`` N·s²/m². The wheel force is bounded by ``±0.3·mass·9.81`` (±4856 N).
    """

    state_dim = 2
    control_dim = 1
    defaults = {"mass": 1650.0, "f0": 0.1, "f1": 5.0, "f2": 0.25, "v0": 13.89}
    control_bounds = ((-0.3 * 1650.0 * 9.81,), (0.3 * 1650.0 * 9.81,))
    state_names = ("v", "z")
    state_units, time_unit = ("m/s", "m"), "s"

    def rolling_resistance(self, v: Tensor) -> Tensor:
        """``F_r(v) = f0 + f1 v + f2 v²`` (N) for speeds ``v: (B,)``."""
        return self.f0 + self.f1 * v + self.f2 * v * v

    def f(self, x: Tensor, t: Tensor) -> Tensor:
        v = x[:, 0]
        return torch.stack([-self.rolling_resistance(v) / self.mass, self.v0 - v], dim=-1)

    def g(self, x: Tensor, t: Tensor) -> Tensor:
        col = torch.zeros_like(x)
        col[:, 0] = 1.0 / self.mass
        return col.unsqueeze(-1)

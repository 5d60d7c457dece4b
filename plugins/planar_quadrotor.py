"""A planar (2-D) quadrotor: state ``(x, z, θ, ẋ, ż, θ̇)``, control ``(T, τ)``, thrust and torque."""
from __future__ import annotations

import torch
from torch import Tensor

from hocbf import System


class PlanarQuadrotor(System):
    """``ẍ = −(T/mass) sin θ``, ``z̈ = (T/mass) cos θ − gravity``, ``θ̈ = τ/inertia``.

    The quadrotor of safe-control-gym's 2-D task with its two rotor forces summed into the thrust ``T``
    and their difference times the arm into the pitch torque ``τ``, in normalized units: ``mass = 1``,
    ``inertia = 0.01``, ``gravity = 9.81``. ``θ`` is the pitch, positive tilting the thrust toward −x.
    Default bounds: ``0 <= T <= 2·mass·gravity`` (twice the nominal hover thrust: a quadrotor 30% heavier
    still hovers), ``|τ| <= 0.5``.
    """

    state_dim = 6
    control_dim = 2
    defaults = {"mass": 1.0, "inertia": 0.01, "gravity": 9.81}
    control_bounds = ((0.0, -0.5), (19.62, 0.5))
    state_names = ("x", "z", "theta", "vx", "vz", "omega")
    state_labels = ("x", "z", "θ", "vx", "vz", "ω")  # the figures' axis text
    state_units, time_unit = ("m", "m", "rad", "m/s", "m/s", "rad/s"), "s"

    def f(self, x: Tensor, t: Tensor) -> Tensor:
        zero = torch.zeros_like(x[:, 0])
        return torch.stack([x[:, 3], x[:, 4], x[:, 5], zero, zero - self.gravity, zero], dim=-1)

    def g(self, x: Tensor, t: Tensor) -> Tensor:
        theta = x[:, 2]
        zero = torch.zeros_like(theta)
        thrust = torch.stack([zero, zero, zero, -torch.sin(theta) / self.mass, torch.cos(theta) / self.mass, zero], -1)
        torque = torch.stack([zero, zero, zero, zero, zero, zero + 1.0 / self.inertia], dim=-1)
        return torch.stack([thrust, torque], dim=-1)

"""A go-to-position controller for the planar quadrotor: PD on the position through thrust and attitude."""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from hocbf import ConfigError, Controller, System

from ._position import as_number
from .goal_controllers import system_param


class QuadrotorPD(Controller):
    """Cascaded PD for `planar-quadrotor`, from the (nominal) ``mass``, ``inertia`` and ``gravity``.

    The wanted acceleration (``kp``, ``kd``: one gain, or one per axis ``(x, z)``) ``a = kp (goal − (x, z)) − kd (ẋ, ż)`` needs the force ``F = mass (a + (0, gravity))``;
    its direction gives the attitude ``θ_d = atan2(−F_x, F_z)`` (at most ``max_tilt``), its projection on the
    body axis the thrust ``T = −F_x sin θ + F_z cos θ`` (``>= 0``), and ``τ = inertia (k_att (θ_d − θ) − k_rate θ̇)``.
    ``goal`` is a run-time parameter (``SafetyFilter.update({"quadrotor-pd.goal": ...})``).
    """

    runtime_params = ("goal",)

    def __init__(self, system: System, goal: Sequence[float] = (2.5, 1.0), kp: float | Sequence[float] = 2.0,
                 kd: float | Sequence[float] = 2.5,
                 k_att: float = 100.0, k_rate: float = 20.0, max_tilt: float = 0.6) -> None:
        if getattr(system, "state_dim", None) != 6 or getattr(system, "control_dim", None) != 2:
            raise ConfigError(f"controller 'quadrotor-pd' is made for the planar quadrotor (6 states, 2 inputs), "
                              f"not {type(system).__name__}")
        self.mass, self.inertia, self.gravity = (system_param("quadrotor-pd", system, p, "planar quadrotor")
                                                 for p in ("mass", "inertia", "gravity"))
        self.goal = torch.as_tensor(goal, dtype=torch.float64)
        if self.goal.shape != (2,):
            raise ConfigError(f"quadrotor-pd goal must be (x, z), got {goal!r}")
        k_att, k_rate, max_tilt = (as_number("quadrotor-pd", n, v) for n, v in
                                   (("k_att", k_att), ("k_rate", k_rate), ("max_tilt", max_tilt)))
        if not 0 < max_tilt < math.pi / 2:
            raise ConfigError(f"quadrotor-pd max_tilt must be in (0, π/2) rad, got {max_tilt!r}")
        self.kp, self.kd = _gains("kp", kp), _gains("kd", kd)
        self.k_att, self.k_rate, self.max_tilt = (float(v) for v in (k_att, k_rate, max_tilt))

    def __call__(self, x: Tensor, t: Tensor) -> Tensor:
        """``(B, 2)``: thrust and torque."""
        a = self.kp.to(x) * (self.goal.to(x) - x[:, :2]) - self.kd.to(x) * x[:, 3:5]
        fx, fz = self.mass * a[:, 0], self.mass * (a[:, 1] + self.gravity)
        theta = x[:, 2]
        theta_d = torch.atan2(-fx, fz).clamp(-self.max_tilt, self.max_tilt)
        thrust = (-fx * torch.sin(theta) + fz * torch.cos(theta)).clamp(min=0.0)
        torque = self.inertia * (self.k_att * (theta_d - theta) - self.k_rate * x[:, 5])
        return torch.stack([thrust, torque], dim=-1)


def _gains(name: str, value: float | Sequence[float]) -> Tensor:
    """A gain for both axes, or one per axis ``(x, z)``, as a float64 ``(2,)`` tensor of numbers >= 0."""
    try:
        out = torch.as_tensor(value, dtype=torch.float64).reshape(-1).expand(2).clone()
    except (TypeError, ValueError, RuntimeError):
        raise ConfigError(f"quadrotor-pd {name} must be a number or two (x, z), got {value!r}") from None
    if not bool((out >= 0).all()) or not bool(torch.isfinite(out).all()):
        raise ConfigError(f"quadrotor-pd {name} must be finite and >= 0, got {value!r}")
    return out

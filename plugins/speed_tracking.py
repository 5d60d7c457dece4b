"""The adaptive cruise control's nominal controller: track a set speed, a P-controller on the wheel force."""
from __future__ import annotations

from torch import Tensor

from hocbf import ConfigError, Controller, System

from ._position import as_number
from .goal_controllers import system_param


class SpeedTracking(Controller):
    """``u = F_r(v) − mass·k·(v − v_des)`` from the (nominal) `adaptive-cruise` ``mass``, ``f0``, ``f1``, ``f2``.

    The rolling resistance is cancelled and the speed error decays at rate ``k`` (1/s): the driver's
    cruise set-point ``v_des`` (22 m/s ≈ 80 km/h); it knows nothing of the lead car (the filter does).
    """

    def __init__(self, system: System, v_des: float = 22.0, k: float = 0.5, speed: int = 0) -> None:
        self.mass, self.f0, self.f1, self.f2 = (system_param("speed-tracking", system, p, "adaptive cruise")
                                                for p in ("mass", "f0", "f1", "f2"))
        v_des, k = as_number("speed-tracking", "v_des", v_des), as_number("speed-tracking", "k", k)
        if not k > 0:
            raise ConfigError(f"speed-tracking k must be > 0 (1/s), got {k!r}")
        self.v_des, self.k, self.speed = float(v_des), float(k), int(speed)

    def __call__(self, x: Tensor, t: Tensor) -> Tensor:
        """``(B, 1)``: the wheel force (N)."""
        v = x[:, self.speed]
        rolling = self.f0 + self.f1 * v + self.f2 * v * v
        return (rolling - self.mass * self.k * (v - self.v_des)).unsqueeze(-1)

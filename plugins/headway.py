"""The adaptive cruise control's time headway: ``h = z − T_h·v`` (Ames et al. 2014)."""
from __future__ import annotations

import math

from torch import Tensor

from hocbf import Barrier, ConfigError


class Headway(Barrier):
    """Keep the gap ``z = x[gap]`` at least ``T_h`` seconds of the ego speed ``v = x[speed]``: ``h = z − T_h v``.

    ``T_h = 1.8`` s ("half the speedometer" in metres), relative degree 1 on `adaptive-cruise`.
    """

    def __init__(self, T_h: float = 1.8, speed: int = 0, gap: int = 1) -> None:
        super().__init__()
        try:
            T_h = float(T_h)
        except (TypeError, ValueError):
            raise ConfigError(f"headway T_h must be a number of seconds, got {T_h!r}") from None
        if not (math.isfinite(T_h) and T_h >= 0):
            raise ConfigError(f"headway T_h must be finite and >= 0, got {T_h!r}")
        for name, value in (("speed", speed), ("gap", gap)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ConfigError(f"headway {name} must be a state index (an integer >= 0), got {value!r}")
        if speed == gap:
            raise ConfigError(f"headway speed and gap must be different state entries, both are {speed}")
        self.T_h, self.speed, self.gap = T_h, speed, gap

    def h(self, x: Tensor, t: Tensor) -> Tensor:
        return x[:, self.gap] - self.T_h * x[:, self.speed]

    def __repr__(self) -> str:
        return f"Headway(T_h={self.T_h:g})"

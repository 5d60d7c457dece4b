"""A bound on one state entry: ``h = x_i − bound`` (side ``"lower"``) or ``h = bound − x_i`` (``"upper"``)."""
from __future__ import annotations

import math

from torch import Tensor

from hocbf import Barrier, ConfigError

SIDES = ("lower", "upper")


class StateLimit(Barrier):
    """Keep ``x[index] >= bound`` (``side = "lower"``) or ``x[index] <= bound`` (``"upper"``): a scalar barrier.

    A floor or a ceiling of the planar quadrotor (``index = 1``), the cart's rail ends or the pole angle of the
    cart-pole; one bound per barrier (`box` gives several rows in one barrier, but the learned remainder
    corrects scalar barriers only).
    """

    def __init__(self, index: int = 0, bound: float = 0.0, side: str = "lower") -> None:
        super().__init__()
        if isinstance(index, bool) or not isinstance(index, int) or index < 0:
            raise ConfigError(f"state-limit index must be a state index (an integer >= 0), got {index!r}")
        if side not in SIDES:
            raise ConfigError(f"state-limit side must be one of {SIDES}, got {side!r}")
        try:
            bound = float(bound)
        except (TypeError, ValueError):
            raise ConfigError(f"state-limit bound must be a number, got {bound!r}") from None
        if not math.isfinite(bound):
            raise ConfigError(f"state-limit bound must be finite, got {bound!r}")
        self.index, self.bound, self.side = index, bound, side
        self._sign = 1.0 if side == "lower" else -1.0

    def h(self, x: Tensor, t: Tensor) -> Tensor:
        return self._sign * (x[:, self.index] - self.bound)

    def __repr__(self) -> str:
        return f"StateLimit(x[{self.index}] {'>=' if self.side == 'lower' else '<='} {self.bound:g})"

"""Axis-aligned bounds on chosen state entries: a vector barrier, one row per finite bound."""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from hocbf import Barrier, ConfigError

from ._position import as_position


class Box(Barrier):
    """``low_i <= x[position_i] <= high_i``: rows ``x[i] − low_i`` then ``high_i − x[i]`` per entry.

    ``low``/``high`` are one number per entry of ``position`` (or one for all); ``None`` or an
    infinite bound gives no row. Rows are labelled ``x[i]>=low_i`` / ``x[i]<=high_i`` (or with
    ``names``, e.g. a system's ``state_names``: ``px>=-1``).
    """

    def __init__(self, position: Sequence[int] = (0,), low: float | Sequence[float | None] | None = -1.0,
                 high: float | Sequence[float | None] | None = 1.0, names: Sequence[str] | None = None) -> None:
        super().__init__()
        self.position = as_position("box", position)
        d = len(self.position)
        if not d:
            raise ConfigError("box position must name at least one state index, got ()")
        lows, highs = _bounds("low", low, d), _bounds("high", high, d)
        for i, lo, hi in zip(self.position, lows, highs):
            if lo > -math.inf and hi < math.inf and not lo < hi:
                raise ConfigError(f"box bounds of x[{i}] must have low < high, got low = {lo:g}, high = {hi:g}")
        if names is not None and len(names) != d:
            raise ConfigError(f"box names must be {d} strings (one per entry of position), got {list(names)!r}")
        shown = [f"x[{i}]" for i in self.position] if names is None else [str(v) for v in names]
        index, sign, offset, labels = [], [], [], []
        for k, (i, lo, hi) in enumerate(zip(self.position, lows, highs)):
            if lo > -math.inf:  # x_i − low >= 0
                index.append(i), sign.append(1.0), offset.append(-lo), labels.append(f"{shown[k]}>={lo:g}")
            if hi < math.inf:  # high − x_i >= 0
                index.append(i), sign.append(-1.0), offset.append(hi), labels.append(f"{shown[k]}<={hi:g}")
        if not index:
            raise ConfigError("box has no finite bound: give low or high")
        self.low, self.high = lows, highs
        self.labels = labels
        self._index = index
        self._sign = torch.tensor(sign, dtype=torch.float64)
        self._offset = torch.tensor(offset, dtype=torch.float64)

    def h(self, x: Tensor, t: Tensor) -> Tensor:
        """``(B, q)``: one column per finite bound, in the order of ``labels``."""
        return x[:, self._index] * self._sign.to(x) + self._offset.to(x)

    def __repr__(self) -> str:
        return f"Box(position={self.position}, low={self.low}, high={self.high})"


def _bounds(name: str, value: float | Sequence[float | None] | None, d: int) -> list[float]:
    """``value`` as ``d`` floats (``None`` → ±inf), or a `ConfigError` naming the argument."""
    inf = -math.inf if name == "low" else math.inf
    values = [value] * d if value is None or isinstance(value, (int, float)) else list(value)
    if len(values) != d:
        raise ConfigError(f"box {name} must be one number or {d} (one per entry of position), got {value!r}")
    try:
        out = [inf if v is None else float(v) for v in values]
    except (TypeError, ValueError):
        raise ConfigError(f"box {name} must be numbers (or None for no bound), got {value!r}") from None
    if any(math.isnan(v) or v == -inf for v in out):
        raise ConfigError(f"box {name} must be finite numbers, None or {inf}, got {value!r}")
    return out

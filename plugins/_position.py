"""Shared argument handling for barriers on a position sub-vector of the state."""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from hocbf import ConfigError


def as_number(owner: str, name: str, value: float) -> float:
    """``value`` as a float, or a `ConfigError` naming the argument (`hocbf.registry.make` leaves a
    plugin's own errors as they are)."""
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{owner} {name} must be a number, got {value!r}") from None


def as_vector(owner: str, name: str, value: Sequence[float], dim: int) -> Tensor:
    """``value`` as a float64 tensor ``(dim,)``, or a `ConfigError` naming the argument."""
    try:
        out = torch.as_tensor(value, dtype=torch.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ConfigError(f"{owner} {name} must be {dim} numbers, got {value!r}") from None
    if out.numel() != dim:
        raise ConfigError(f"{owner} {name} must have {dim} entries (as many as position), got {value!r}")
    return out


def as_position(owner: str, position: Sequence[int]) -> list[int]:
    """The state indices of the position, checked."""
    pos = [int(i) for i in position]
    if len(set(pos)) != len(pos) or any(i < 0 for i in pos):
        raise ConfigError(f"{owner} position must be distinct state indices, got {position!r}")
    return pos

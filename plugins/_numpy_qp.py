"""Tensor ↔ numpy conversion shared by the QP backends that call numpy solvers."""
from __future__ import annotations

import numpy as np
import torch
from torch import Tensor


def as_array(t: Tensor) -> np.ndarray:
    """``t`` as a C-ordered float64 numpy array on the CPU."""
    return np.ascontiguousarray(t.detach().to("cpu", torch.float64).numpy())


def bound_array(bound: Tensor | None, like: np.ndarray, fill: float) -> np.ndarray:
    """The bound shaped like ``like: (B, m)``; ``fill`` (±inf) where none is given."""
    if bound is None:
        return np.full(like.shape, fill)
    return np.broadcast_to(as_array(bound), like.shape)

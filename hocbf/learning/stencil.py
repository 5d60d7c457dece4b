"""Polynomial stencils: the weights that read ``h^(1..r)(t_k)`` off a least-squares fit to nearby samples."""
from __future__ import annotations

import math

import numpy as np


def stencil_weights(offsets: np.ndarray, r: int, degree: int) -> np.ndarray:
    """Weights ``(..., r, P)`` that map samples at time ``offsets: (..., P)`` (from ``t_k``) to ``h^(1..r)(t_k)``."""
    scale = np.abs(offsets).max(axis=-1, keepdims=True)  # conditioning: fit in τ/scale
    tau = offsets / scale
    q = np.arange(degree + 1)
    V = tau[..., :, None] ** q / np.array([math.factorial(int(i)) for i in q])
    coef = np.linalg.pinv(V)  # (..., degree+1, P): the fitted p^(q)(0)·scale^q
    return coef[..., 1 : r + 1, :] / scale[..., None] ** np.arange(1, r + 1)[:, None]

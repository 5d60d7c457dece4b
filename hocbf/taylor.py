"""Truncated Taylor series in time, ``p(τ) = Σ_k p_k τ^k`` with ``p_k = p^(k)/k!``.

A series is a list of tensors of one shape (the batch). The HOCBF chain composes class-K
functions with the jet of ``h``; Faà di Bruno's formula is done here as series arithmetic.
"""
from __future__ import annotations

import math
from collections.abc import Callable

from torch import Tensor

Series = list[Tensor]


def from_derivatives(derivs: list[Tensor]) -> Series:
    """``[p, p', p'', …]`` → Taylor coefficients ``p^(k)/k!``."""
    return [d / math.factorial(k) for k, d in enumerate(derivs)]


def derivative(p: Series) -> Series:
    """``d/dτ``: one order shorter."""
    return [(k + 1) * p[k + 1] for k in range(len(p) - 1)]


def multiply(p: Series, q: Series, n: int) -> Series:
    """``p·q`` truncated to ``n`` coefficients."""
    return [sum(p[i] * q[k - i] for i in range(k + 1) if i < len(p) and k - i < len(q)) for k in range(n)]


def compose(alpha_derivative: Callable[[Tensor, int], Tensor], p: Series) -> Series:
    """``α∘p`` to the length of ``p``, from ``alpha_derivative(s, k) = α^(k)(s)``."""
    n = len(p)
    delta = [p[0] * 0, *p[1:]]
    out = [alpha_derivative(p[0], 0)] + [p[0] * 0 for _ in range(n - 1)]
    power: Series = [p[0] * 0 + 1] + [p[0] * 0 for _ in range(n - 1)]
    for k in range(1, n):
        power = multiply(power, delta, n)
        coef = alpha_derivative(p[0], k) / math.factorial(k)
        out = [o + coef * w for o, w in zip(out, power)]
    return out

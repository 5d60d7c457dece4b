"""A balancing controller for the cart-pole: linear state feedback that keeps the pole up and drives the cart."""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from hocbf import ConfigError, Controller, System

from ._position import as_number
from .goal_controllers import system_param


def place(A: np.ndarray, B: np.ndarray, poles: Sequence[float]) -> np.ndarray:
    """Gains ``K (1, n)`` with ``eig(A − B K) = poles`` for a single input (Ackermann's formula)."""
    n = A.shape[0]
    ctrb = np.hstack([np.linalg.matrix_power(A, k) @ B for k in range(n)])
    coeffs = np.poly(np.asarray(poles, dtype=float))  # s^n + c_1 s^{n-1} + ... + c_n
    phi = sum(c * np.linalg.matrix_power(A, n - k) for k, c in enumerate(coeffs))
    e_n = np.zeros((1, n))
    e_n[0, -1] = 1.0
    return e_n @ np.linalg.solve(ctrb, phi)


class CartPoleBalance(Controller):
    """``F = −K (p − goal, θ, ṗ, θ̇)``, ``K`` placing the poles of the (nominal) cart-pole linearized upright.

    ``K`` comes from the nominal ``m_cart``, ``m_pole``, ``l``, ``gravity`` (Ackermann's formula) with the closed-loop
    ``poles`` (real, negative); ``goal`` is the cart position, a run-time parameter.
    """

    runtime_params = ("goal",)

    def __init__(self, system: System, goal: float = 0.0,
                 poles: Sequence[float] = (-1.5, -2.0, -2.5, -3.0)) -> None:
        mc, mp, l, grav = (system_param("cart-pole-balance", system, p, "cart-pole")
                           for p in ("m_cart", "m_pole", "l", "gravity"))
        poles = [as_number("cart-pole-balance", "poles", p) for p in poles]
        if len(poles) != 4 or len(set(poles)) != 4 or not all(p < 0 for p in poles):
            raise ConfigError(f"cart-pole-balance poles must be 4 distinct negative numbers, got {poles!r}")
        A = np.array([[0, 0, 1, 0], [0, 0, 0, 1], [0, -mp * grav / mc, 0, 0], [0, (mc + mp) * grav / (l * mc), 0, 0]])
        B = np.array([[0.0], [0.0], [1 / mc], [-1 / (l * mc)]])
        self.gain = torch.as_tensor(place(A, B, poles), dtype=torch.float64)  # (1, 4)
        self.goal = torch.as_tensor(as_number("cart-pole-balance", "goal", goal), dtype=torch.float64)

    def __call__(self, x: Tensor, t: Tensor) -> Tensor:
        """``(B, 1)``: the force on the cart."""
        err = x.clone()
        err[:, 0] = x[:, 0] - self.goal.to(x)
        return -err @ self.gain.to(x).T

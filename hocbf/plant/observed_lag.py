"""`ObservedLag`: the `ActuatorLag` plant whose actuator state is part of the measurement, for `hocbf.with_actuator`."""
from __future__ import annotations

import torch
from torch import Tensor

from ..actuator import with_actuator
from ..errors import ShapeError
from ..system import System
from .base import Plant
from .wrappers import ActuatorLag


class ObservedLag(ActuatorLag):
    """``inner`` behind the lag ``τ u̇_a = u − u_a`` (the same step as `ActuatorLag`), measured as ``(y, u_a)``.

    Its state is ``(x, u_a)`` ``(B, n + m)``, the state of ``with_actuator(model, tau)``: a filter built on the
    augmented model runs on it directly. ``u_a`` is what an observer of the commands computes with the same ``τ``
    (each step's ``u_a ← u_a + (1 − e^{−dt/τ})(u − u_a)``); it is exact here because the plant's lag is that
    recursion. ``reset(z0)`` takes ``(B, n + m)`` (the actuator's start from ``z0[:, n:]``) or ``(B, n)`` (at rest).
    ``model`` is ``with_actuator(inner.model, tau)``: the continuous lag, where the plant holds each step's ``u_a``
    (the learned remainder covers the difference, of order ``dt/τ``).
    """

    def __init__(self, inner: Plant, tau: float) -> None:
        super().__init__(inner, tau)
        self._n = inner.state_dim
        self.state_dim = inner.state_dim + inner.control_dim

    def reset(self, x0: Tensor, t0: float = 0.0) -> Tensor:
        n = self._n
        if x0.ndim != 2 or x0.shape[1] not in (n, self.state_dim):
            raise ShapeError(f"{self.name} with an observed lag starts from (B, {self.state_dim}) = (x, u_a) or "
                             f"(B, {n}), got shape {tuple(x0.shape)}")
        y = self.inner.reset(x0[:, :n], t0)
        ua = x0[:, n:] if x0.shape[1] > n else torch.zeros(x0.shape[0], self.control_dim, dtype=x0.dtype)
        self._ua = ua.clone()
        return torch.cat([y, self._ua], dim=1)

    def step(self, u: Tensor, dt: float) -> Tensor:
        return torch.cat([super().step(u, dt), self._ua], dim=1)

    def disturb(self, dx: Tensor) -> None:
        self.inner.disturb(dx[:, : self._n])

    @property
    def state(self) -> Tensor:
        return torch.cat([self.inner.state, self._ua], dim=1)

    @property
    def model(self) -> System | None:
        model = self.inner.model
        return None if model is None else with_actuator(model, self.tau)

"""`Drifted`: a system with a constant drift added, ``x' = f(x, t) + d + g(x, t) u`` (the `Disturbance` plant's model)."""
from __future__ import annotations

import torch
from torch import Tensor

from ..system import System


class Drifted(System):
    """``system`` with the constant drift ``bias`` ``(n,)`` added to ``f``: what the `Disturbance` wrapper's bias does.

    Its parameters, input box and name are ``system``'s; `with_params` changes the inner system's and keeps the drift.
    Process noise is not part of it (a model is the deterministic part of the plant, as measurement noise is not).
    """

    def __init__(self, system: System, bias: Tensor) -> None:
        self.inner, self.bias = system, torch.as_tensor(bias, dtype=torch.float64).reshape(system.state_dim)
        self.state_dim, self.control_dim = system.state_dim, system.control_dim
        self.defaults = system.params
        System.__init__(self, control_bounds=system.control_bounds)

    def with_params(self, **changes: float) -> Drifted:
        """The drifted system of ``system.with_params(**changes)``."""
        return Drifted(self.inner.with_params(**changes), self.bias)

    def __getattr__(self, name: str):
        inner = self.__dict__.get("inner")  # what the plugin declares besides f and g (state names, position, ...)
        if inner is None or name.startswith("__"):
            raise AttributeError(name)
        return getattr(inner, name)

    @property
    def name(self) -> str:
        return self.inner.name

    def f(self, x: Tensor, t: Tensor) -> Tensor:
        return self.inner.f(x, t) + self.bias.to(x)

    def g(self, x: Tensor, t: Tensor) -> Tensor:
        return self.inner.g(x, t)

    def __repr__(self) -> str:
        return f"Drifted({self.inner!r}, bias={self.bias.tolist()})"

"""`Barrier`: a function ``h(x, t)`` whose superlevel set ``h >= 0`` is the safe set."""
from __future__ import annotations

from abc import ABC, abstractmethod

from torch import Tensor


class Barrier(ABC):
    """A (possibly time-varying) barrier function; subclasses implement ``h`` for batches.

    Set ``relative_degree`` (class or instance attribute) to declare it; it is then checked
    against the system, else detected on sample states.
    """

    relative_degree: int | None = None

    def __init__(self) -> None:
        pass

    @abstractmethod
    def h(self, x: Tensor, t: Tensor) -> Tensor:
        """Barrier values ``(B,)`` at states ``x: (B, n)`` and times ``t: (B,)``."""

    def __call__(self, x: Tensor, t: Tensor) -> Tensor:
        return self.h(x, t)

    @property
    def name(self) -> str:
        return getattr(self, "plugin_name", type(self).__name__)

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"

"""`Controller`: a nominal feedback law ``k(x, t)``."""
from __future__ import annotations

from abc import ABC, abstractmethod

from torch import Tensor


class Controller(ABC):
    """A nominal controller; subclasses implement ``__call__`` for batches."""

    @abstractmethod
    def __call__(self, x: Tensor, t: Tensor) -> Tensor:
        """Nominal inputs ``(B, m)`` at states ``x: (B, n)`` and times ``t: (B,)``."""

    @property
    def name(self) -> str:
        return getattr(self, "plugin_name", type(self).__name__)

"""`Barrier`: a function ``h(x, t)`` whose superlevel set ``h >= 0`` is the safe set."""
from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence

from torch import Tensor

from .edits import Edited


class Barrier(Edited, ABC):
    """A (possibly time-varying) barrier function; subclasses implement ``h`` for batches.

    Set ``relative_degree`` (class or instance attribute) to declare it; it is then checked
    against the system, else detected on sample states.

    A *vector* barrier returns ``(B, q)`` from ``h``: q rows, each its own HOCBF chain, named
    ``name[label]`` with ``labels`` (q strings, optional) or ``name[i]``.
    """

    relative_degree: int | None = None
    labels: Sequence[str] | None = None

    def __init__(self) -> None:
        pass

    @abstractmethod
    def h(self, x: Tensor, t: Tensor) -> Tensor:
        """Barrier values ``(B,)`` (or ``(B, q)``: q rows) at states ``x: (B, n)`` and times ``t: (B,)``."""

    def __call__(self, x: Tensor, t: Tensor) -> Tensor:
        return self.h(x, t)

    @property
    def name(self) -> str:
        return getattr(self, "plugin_name", type(self).__name__)

    def row_names(self, q: int | None) -> list[str]:
        """The names of the rows: ``[name]`` for a scalar barrier (``q is None``), else q of ``name[label]``."""
        if q is None:
            return [self.name]
        labels = list(self.labels) if self.labels is not None else [str(i) for i in range(q)]
        return [f"{self.name}[{label}]" for label in labels]

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"

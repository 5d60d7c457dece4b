"""The seam between the filter and its accelerators: what a compiled filter step offers, and a registry.

`SafetyFilter` and `simulate` know only these protocols. An accelerator (``hocbf.fastpath``, the
generated-code path) lives above the core, imports it, and registers a factory here under a name;
the facade ``hocbf/__init__.py`` imports it, and other packages can declare one in the entry point
group ``hocbf.accelerators``. The core never imports an accelerator.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from importlib.metadata import entry_points
from typing import Any, Protocol

from torch import Tensor

#: the accelerator `SafetyFilter(fast=...)` asks for
DEFAULT_ACCELERATOR = "fast"
#: the entry point group scanned for accelerators not registered in-process
ENTRY_POINT_GROUP = "hocbf.accelerators"


class FusedRollout(Protocol):
    """A filter + RK4 step of one real system and ``dt`` fused; the model plant hands it the rollout
    (`hocbf.plant.ModelPlant.fused_rollout`)."""

    def simulate(self, x0: Tensor, steps: int, t0: float, barriers: Sequence[Any],
                 goal: Callable[[Tensor], Tensor] | None, stop_on_goal: bool, tol: float,
                 check_start: bool) -> Any:
        """The `Trajectory` that `hocbf.simulate` of that system and ``dt`` would return."""


class CompiledStep(Protocol):
    """One filter's step as compiled code; every method returns ``None`` where the filter must run autodiff."""

    def run(self, x: Tensor, t: Tensor, u_nominal: Tensor | None, solve: bool) -> Any:
        """The `FilterResult` of ``x: (B, n)``, ``t: (B,)`` (``u_nominal: (B, m)`` given or the controller's)."""

    def fused_step(self, system: Any, dt: float) -> FusedRollout | None:
        """The rollout step of ``system`` with time step ``dt`` (``None``: `simulate` runs filter and RK4 apart)."""

    def describe(self) -> str:
        """What runs: rows generated or not, the QP fused or which backend, and why."""


#: ``factory(filter, strict) → CompiledStep``; ``strict`` is ``fast=True`` (``False``: ``fast="auto"``)
Accelerator = Callable[[Any, bool], CompiledStep]
_REGISTRY: dict[str, Accelerator] = {}


def register_accelerator(name: str, factory: Accelerator) -> None:
    """Make ``factory`` the accelerator called ``name`` (the last registration wins)."""
    _REGISTRY[name] = factory


def accelerator(name: str = DEFAULT_ACCELERATOR) -> Accelerator | None:
    """The accelerator ``name``: registered in-process, else from the ``hocbf.accelerators`` entry points."""
    if name not in _REGISTRY:
        for ep in entry_points(group=ENTRY_POINT_GROUP):
            if ep.name == name:
                _REGISTRY[name] = ep.load()
                break
    return _REGISTRY.get(name)

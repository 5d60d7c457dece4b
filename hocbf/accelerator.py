"""The seam between the filter and its accelerators: what a compiled filter step offers.

`SafetyFilter` and the model plant know only these protocols. An accelerator (``hocbf.fastpath``,
the generated-code path) lives above the core and imports it; it is a plugin of the group
``accelerators`` (`hocbf.registry`: the entry point group ``hocbf.accelerators``, or
``hocbf.register("accelerators", name, factory)``), loaded on a filter's first call. The core never
imports an accelerator.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Protocol

from torch import Tensor

#: the accelerator `SafetyFilter(fast=...)` asks for
DEFAULT_ACCELERATOR = "fast"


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

"""`Plant`: a batched real system that is stepped and measured, not a model that is differentiated."""
from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from torch import Tensor

from ..errors import ConfigError
from ..system import System

if TYPE_CHECKING:
    from ..barrier import Barrier
    from ..accelerator import FusedRollout


class Plant(ABC):
    """A batch of ``B`` real systems: ``reset(x0) → y``, ``step(u, dt) → y`` with ``y: (B, n)`` the *measured*
    state; ``state`` is the true one ``(B, n)`` (what safety is judged on) and ``t: (B,)`` the time.

    ``model`` is the `System` whose RK4 the plant is, or ``None`` (then no ``oracle`` filter exists for it).
    ``seed`` seeds every random draw; `reset` restarts the draws, so a reset from the same ``x0`` repeats.
    """

    state_dim: int
    control_dim: int
    seed: int = 0

    @abstractmethod
    def reset(self, x0: Tensor, t0: float = 0.0) -> Tensor:
        """Start every system at ``x0: (B, n)``; the first measurement ``(B, n)``."""

    @abstractmethod
    def step(self, u: Tensor, dt: float) -> Tensor:
        """Hold ``u: (B, m)`` for ``dt``; the measurement ``(B, n)`` after it (a row of NaN: that system failed)."""

    @property
    @abstractmethod
    def state(self) -> Tensor:
        """The true state ``(B, n)``."""

    @property
    @abstractmethod
    def t(self) -> Tensor:
        """The time ``(B,)``."""

    def disturb(self, dx: Tensor) -> None:
        """Add ``dx: (B, n)`` to the true state (an additive disturbance); plants that cannot refuse it."""
        raise ConfigError(f"plant {self.name!r} cannot take an additive disturbance (it has no disturb())")

    @property
    def model(self) -> System | None:
        """The `System` this plant integrates exactly, or ``None``."""
        return None

    def fused_rollout(self, policy: Any, x0: Tensor, dt: float, barriers: Sequence[Barrier]) -> FusedRollout | None:
        """A rollout of ``policy`` from ``x0`` that this plant runs itself (one generated loop, the same numbers as
        `simulate_plant`'s steps), or ``None``: `simulate_plant` steps the plant. An optional capability."""
        return None

    @property
    def name(self) -> str:
        return getattr(self, "plugin_name", type(self).__name__)


def check_dims(plant: Plant, nominal: System) -> None:
    """Refuse a plant whose ``state_dim``/``control_dim`` differ from the nominal model's, naming both."""
    if plant.state_dim != nominal.state_dim or plant.control_dim != nominal.control_dim:
        raise ConfigError(f"plant {plant.name!r} has state_dim={plant.state_dim}, control_dim={plant.control_dim} "
                          f"but the nominal system {nominal.name!r} has state_dim={nominal.state_dim}, "
                          f"control_dim={nominal.control_dim}; they must match")

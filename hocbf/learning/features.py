"""Input features of a residual network: ``(x: (B, n), t: (B,)) → (B, d)``.

`default_features` builds them from the system and the barrier, without knowing either by name:
an angle state (``f`` and ``g`` are ``2π``-periodic in it and depend on it) becomes ``cos, sin``;
a barrier with ``center_at(t)`` and ``position`` turns those entries into obstacle-relative
coordinates ``p − center_at(t)``; time is an input only when ``h`` or ``f`` still depend on it.
For the unicycle and a static circle this gives ``x, y, cos θ, sin θ``.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import Tensor

from hocbf.barrier import Barrier
from hocbf.chain import sample_states
from hocbf.errors import CheckpointError
from hocbf.system import System

Features = Callable[[Tensor, Tensor], Tensor]


class StateFeatures:
    """Featurized states: the plain entries, ``cos, sin`` of ``angles``, ``position`` relative to a center.

    Args:
        state_dim: ``n``.
        angles: state indices fed as ``(cos, sin)``.
        position: state indices fed as ``x[:, position] − center_at(t)`` (``None``: none).
        center_at: ``t: (B,) → (B, len(position))``, e.g. a moving barrier's ``center_at``.
        time: append ``t`` as an input.
    """

    def __init__(self, state_dim: int, angles: Sequence[int] = (), position: Sequence[int] | None = None,
                 center_at: Callable[[Tensor], Tensor] | None = None, time: bool = False) -> None:
        self.state_dim, self.angles = int(state_dim), [int(i) for i in angles]
        self.position = None if position is None else [int(i) for i in position]
        if (self.position is None) != (center_at is None):
            raise ValueError("StateFeatures needs both position and center_at, or neither")
        self.center_at, self.time = center_at, bool(time)
        self.plain = [i for i in range(self.state_dim) if i not in self.angles]

    @property
    def dim(self) -> int:
        """The number of features ``d``."""
        return len(self.plain) + 2 * len(self.angles) + int(self.time)

    def __call__(self, x: Tensor, t: Tensor) -> Tensor:
        """Features ``(B, d)`` of ``x: (B, n)``, ``t: (B,)``."""
        z = x
        if self.position is not None:
            z = x.clone()
            z[:, self.position] = x[:, self.position] - self.center_at(t.to(x.dtype))
        parts = [z[:, self.plain]]
        if self.angles:
            ang = x[:, self.angles]
            parts += [torch.cos(ang), torch.sin(ang)]
        if self.time:
            parts.append(t.to(x.dtype)[:, None])
        return torch.cat(parts, dim=1)

    def spec(self) -> dict[str, Any]:
        """A JSON-able description (the checkpoint stores it; `from_spec` rebuilds it)."""
        return {"kind": "state", "state_dim": self.state_dim, "angles": self.angles, "position": self.position,
                "time": self.time}

    @classmethod
    def from_spec(cls, spec: dict[str, Any], barrier: Barrier | None = None) -> StateFeatures:
        """Rebuild from `spec`; obstacle-relative features take ``center_at`` from ``barrier``."""
        center_at = None
        if spec.get("position") is not None:
            center_at = getattr(barrier, "center_at", None)
            if center_at is None:
                raise CheckpointError("this residual's features are relative to a moving barrier's center: pass "
                                      "the barrier (one with center_at(t)) when loading it")
        return cls(spec["state_dim"], spec["angles"], spec["position"], center_at, spec["time"])

    def __repr__(self) -> str:
        return (f"StateFeatures(n={self.state_dim}, angles={self.angles}, position={self.position}, "
                f"time={self.time})")


def angle_states(system: System, samples: tuple[Tensor, Tensor] | None = None) -> list[int]:
    """State indices in which ``f`` and ``g`` are ``2π``-periodic and on which they depend."""
    x, t = samples if samples is not None else sample_states(system, n=16, seed=1)
    f0, g0 = system.f(x, t), system.g(x, t)
    out = []
    for i in range(system.state_dim):
        shift = torch.zeros_like(x)
        shift[:, i] = 2 * math.pi
        periodic = (torch.allclose(system.f(x + shift, t), f0, atol=1e-9)
                    and torch.allclose(system.g(x + shift, t), g0, atol=1e-9))
        shift[:, i] = 0.37
        depends = not (torch.allclose(system.f(x + shift, t), f0, atol=1e-12)
                       and torch.allclose(system.g(x + shift, t), g0, atol=1e-12))
        if periodic and depends:
            out.append(i)
    return out


def default_features(system: System, barrier: Barrier) -> StateFeatures:
    """The default featurization for ``barrier`` on ``system`` (see the module docstring)."""
    x, t = sample_states(system, n=16, seed=1)
    angles = angle_states(system, (x, t))
    center_at, position = getattr(barrier, "center_at", None), getattr(barrier, "position", None)
    relative = callable(center_at) and position is not None
    later = t + 1.3
    moves = not torch.allclose(barrier.h(x, later), barrier.h(x, t), atol=1e-12)
    drifts = not (torch.allclose(system.f(x, later), system.f(x, t), atol=1e-12)
                  and torch.allclose(system.g(x, later), system.g(x, t), atol=1e-12))
    time = drifts or (moves and not relative)
    if relative:
        angles = [i for i in angles if i not in position]
        return StateFeatures(system.state_dim, angles, position, center_at, time)
    return StateFeatures(system.state_dim, angles, time=time)

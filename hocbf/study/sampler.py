"""Initial-state samplers: ``sampler(n, generator) → (n, state_dim)`` float64 starts."""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol

import torch
from torch import Tensor

from ..errors import ConfigError
from .schema import SamplerSpec


class Sampler(Protocol):
    """Draws ``n`` initial states ``(n, state_dim)`` from ``generator``."""

    state_dim: int

    def __call__(self, n: int, generator: torch.Generator) -> Tensor: ...


def _wrap(angle: Tensor) -> Tensor:
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


class BoxSampler:
    """Positions uniform in ``[low, high]``; the heading entry points at ``goal`` (or is ``heading``)
    plus ``N(0, heading_std²)``; other entries are ``fill`` (zeros by default)."""

    def __init__(self, state_dim: int, low: Sequence[float], high: Sequence[float],
                 position: Sequence[int] = (0, 1), heading: str | float | None = None,
                 heading_index: int = 2, heading_std: float = 0.0, goal: Sequence[float] | None = None,
                 fill: Sequence[float] | None = None) -> None:
        self.state_dim = state_dim
        self.low = torch.as_tensor(low, dtype=torch.float64)
        self.high = torch.as_tensor(high, dtype=torch.float64)
        self.position = list(position)
        self.heading, self.heading_index, self.heading_std = heading, heading_index, float(heading_std)
        self.goal = None if goal is None else torch.as_tensor(goal, dtype=torch.float64)
        self.fill = torch.zeros(state_dim, dtype=torch.float64) if fill is None else torch.as_tensor(fill, dtype=torch.float64)
        if heading == "goal" and (self.goal is None or len(self.position) != 2):
            raise ConfigError('sampler heading = "goal" needs a [goal] table and a 2-D position')

    def __call__(self, n: int, generator: torch.Generator) -> Tensor:
        """``(n, state_dim)``: positions first, then the heading noise, from ``generator``."""
        x = self.fill.expand(n, self.state_dim).clone()
        p = self.low + (self.high - self.low) * torch.rand(n, len(self.position), generator=generator, dtype=torch.float64)
        x[:, self.position] = p
        if self.heading is not None:
            if self.heading == "goal":
                gx, gy = self.goal[0], self.goal[1]
                base = torch.atan2(gy - p[:, 1], gx - p[:, 0])
            else:
                base = torch.full((n,), float(self.heading), dtype=torch.float64)
            noise = torch.randn(n, generator=generator, dtype=torch.float64)
            x[:, self.heading_index] = _wrap(base + self.heading_std * noise)
        return x


class ListSampler:
    """The given ``states: (k, n)`` in turn (``n > k`` starts cycle through them; one state: a fixed start)."""

    def __init__(self, states: Sequence[Sequence[float]]) -> None:
        self.states = torch.as_tensor(states, dtype=torch.float64).reshape(len(states), -1)
        self.state_dim = self.states.shape[1]

    def __call__(self, n: int, generator: torch.Generator) -> Tensor:
        """``(n, state_dim)``; the generator is not used."""
        idx = torch.arange(n) % self.states.shape[0]
        return self.states[idx].clone()


class WithIncluded:
    """``included: (k, n)`` fixed starts followed by ``n`` from ``base``: ``(k + n, state_dim)``."""

    def __init__(self, included: Sequence[Sequence[float]], base: Sampler) -> None:
        self.included = torch.as_tensor(included, dtype=torch.float64).reshape(len(included), -1)
        self.base, self.state_dim = base, base.state_dim

    def __call__(self, n: int, generator: torch.Generator) -> Tensor:
        return torch.cat([self.included, self.base(n, generator)], dim=0)


def make_sampler(spec: SamplerSpec, state_dim: int, goal: Sequence[float] | None = None,
                 source: str = "study") -> tuple[Sampler, Sampler]:
    """``(train, evaluation)`` samplers of ``spec``; the evaluation one puts ``include`` first."""
    def check(name: str, states) -> None:
        for s in states:
            if len(s) != state_dim:
                raise ConfigError(f"{source}: sampler.{name}: states need {state_dim} entries "
                                  f"(the system's state_dim), got {list(s)}")

    if spec.fill is not None:
        check("fill", [spec.fill])
    check("include", spec.include)
    if spec.kind == "box":
        _check_box(spec, state_dim, source)
        try:
            base: Sampler = BoxSampler(state_dim, spec.low, spec.high, spec.positions, spec.heading,
                                       spec.heading_index, spec.heading_std, goal, spec.fill)
        except ConfigError as exc:
            raise ConfigError(f"{source}: sampler.heading: {exc}") from None
    else:
        check("state" if spec.kind == "fixed" else "states", spec.listed)
        base = ListSampler(spec.listed)
    return base, (WithIncluded(spec.include, base) if spec.include else base)


def _check_box(spec: SamplerSpec, state_dim: int, source: str) -> None:
    """The box's entries fit a ``state_dim``-state system; the error names the key the user wrote."""
    given = spec.model_fields_set
    if max(spec.positions) >= state_dim:
        key = "position" if "position" in given else "low"
        raise ConfigError(f"{source}: sampler.{key}: the box has entries {list(spec.positions)}"
                          f"{'' if key == 'position' else ' (one per entry of low and high)'}, but the system has "
                          f"{state_dim} states (entries 0..{state_dim - 1}); "
                          + ("give position = [...] with the state entries of low and high"
                             if key != "position" else "use entries < state_dim"))
    if spec.heading is not None and spec.heading_index >= state_dim:
        key = "heading_index" if "heading_index" in given else "heading"
        raise ConfigError(f"{source}: sampler.{key}: the heading entry is {spec.heading_index}"
                          f"{'' if key == 'heading_index' else ' (heading_index, default 2)'}, but the system has "
                          f"{state_dim} states; set heading_index < {state_dim}, or remove heading")

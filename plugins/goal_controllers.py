"""Nominal go-to-goal controllers: a heading controller for the unicycle, PD for the double integrator."""
from __future__ import annotations

import inspect
import math
from collections.abc import Sequence

import torch
from torch import Tensor

from hocbf import ConfigError, Controller, System

from ._position import as_number, as_vector


def wrap(angle: Tensor) -> Tensor:
    """Angles wrapped to ``[−π, π)``."""
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


def system_param(controller: str, system: System, name: str, made_for: str) -> float:
    """``system.<name>`` as a float, or a `ConfigError` that says which system ``controller`` is made for."""
    try:
        return float(getattr(system, name))
    except (AttributeError, TypeError, ValueError):
        params = sorted(getattr(system, "params", {}) or {})
        raise ConfigError(
            f"controller {controller!r} reads the {made_for} parameter {name!r}, which "
            f"{type(system).__name__} (params {params}) lacks: pass system= a {made_for}, or write a "
            "Controller plugin for this system (docs/plugins.md, 'Write a controller')") from None


class HeadingController(Controller):
    """``ω = (L/r)·k·wrap(atan2(gy − y, gx − x) − θ)`` from the (nominal) unicycle's ``r`` and ``L``;
    ``goal`` is a run-time parameter (``SafetyFilter.update({"go-to-goal.goal": ...})``)."""

    runtime_params = ("goal",)

    def __init__(self, system: System, goal: Sequence[float] = (2.5, 2.5), k: float = 0.5) -> None:
        self.goal = as_vector("heading", "goal", goal, 2)
        L, r = (system_param("heading", system, p, "unicycle") for p in ("L", "r"))
        self.gain = L / r * as_number("heading", "k", k)

    def __call__(self, x: Tensor, t: Tensor) -> Tensor:
        goal = self.goal.to(x)
        bearing = torch.atan2(goal[1] - x[:, 1], goal[0] - x[:, 0])
        return (self.gain * wrap(bearing - x[:, 2])).unsqueeze(-1)


class PDController(Controller):
    """``a = mass·(kp (goal − p) − kd v)`` for the double integrator; ``goal`` is a run-time parameter."""

    runtime_params = ("goal",)

    def __init__(self, system: System, goal: Sequence[float] = (2.5, 2.5), kp: float = 0.5, kd: float = 1.0) -> None:
        self.goal = as_vector("pd", "goal", goal, 2)
        self.mass = system_param("pd", system, "mass", "double integrator")
        self.kp, self.kd = as_number("pd", "kp", kp), as_number("pd", "kd", kd)

    def __call__(self, x: Tensor, t: Tensor) -> Tensor:
        return self.mass * (self.kp * (self.goal.to(x) - x[:, :2]) - self.kd * x[:, 2:])


def GoToGoal(system: System, goal: Sequence[float] = (2.5, 2.5), **gains: float) -> Controller:
    """The go-to-goal controller that fits ``system`` (the unicycle or the double integrator)."""
    from .double_integrator import DoubleIntegrator
    from .unicycle import Unicycle

    cls = HeadingController if isinstance(system, Unicycle) else PDController if isinstance(
        system, DoubleIntegrator) else None
    if cls is not None:
        try:  # a gain the chosen controller lacks is the user's error (make checks only GoToGoal's own signature)
            inspect.signature(cls).bind(system, goal, **gains)
        except TypeError as exc:
            raise ConfigError(f"go-to-goal ({cls.__name__} for {type(system).__name__}): {exc}") from None
        return cls(system, goal, **gains)
    raise ConfigError(f"go-to-goal knows the unicycle and the double integrator, not {type(system).__name__}; "
                      "write a Controller plugin for it")

"""`HocbfEnv`: a gymnasium ``Env`` of one system, its barriers, a goal, a start sampler, ``dt`` and ``steps``."""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from ..barrier import Barrier
from ..errors import ConfigError, NonFiniteError
from ..goal import BoxGoal
from ..simulate import rk4_step
from ..system import System


@dataclass(frozen=True)
class Reward:
    """``r = progress·(d_t − d_{t+1}) − effort·‖u‖² + goal_bonus·[goal reached] − violation·[some h < 0]``,
    ``d`` the distance from the position to the goal's center."""

    progress: float = 10.0
    effort: float = 0.01
    goal_bonus: float = 10.0
    violation: float = 0.0


def time_varying(barriers: Sequence[Barrier], state_dim: int, seed: int = 0) -> bool:
    """Whether some barrier's ``h`` changes with ``t`` at random states (then the observation carries ``t``)."""
    gen = torch.Generator().manual_seed(seed)
    x = 4 * torch.rand(16, state_dim, generator=gen, dtype=torch.float64) - 2
    t0, t1 = torch.zeros(16, dtype=torch.float64), torch.full((16,), 7.0, dtype=torch.float64)
    return any(not torch.allclose(b(x, t0), b(x, t1), rtol=0, atol=1e-12) for b in barriers)


class HocbfEnv(gym.Env):
    """Observation: the state ``(n,)`` (and ``t`` where a barrier is time-varying); action: the control ``(m,)``
    in the system's box (an action outside it is clipped to it, ``info["action_clipped"]``; a None or NaN action
    is an error); RK4 steps of ``dt > 0``; ``terminated`` in the goal, ``truncated`` after ``steps >= 1``;
    ``info``: ``h`` ``(q,)`` the barrier values and ``violation`` (some ``h < 0``)."""

    metadata = {"render_modes": []}

    def __init__(self, system: System, barriers: Sequence[Barrier], goal: BoxGoal | None, sampler,
                 dt: float, steps: int, reward: Reward | None = None) -> None:
        if sampler.state_dim != system.state_dim:
            raise ConfigError(f"HocbfEnv: the sampler draws {sampler.state_dim} states, system {system.name} has "
                              f"{system.state_dim}")
        if isinstance(dt, bool) or not isinstance(dt, (int, float)) or not 0 < float(dt) < math.inf:
            raise ConfigError(f"HocbfEnv: dt must be a finite number > 0 (seconds per step), got {dt!r}")
        if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or int(steps) < 1:
            raise ConfigError(f"HocbfEnv: steps must be a whole number >= 1 (steps per episode), got {steps!r}")
        self.system, self.barriers, self.goal, self.sampler = system, list(barriers), goal, sampler
        self.dt, self.steps, self.reward_spec = float(dt), int(steps), reward or Reward()
        self.with_time = time_varying(self.barriers, system.state_dim)
        n, m = system.state_dim, system.control_dim
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (n + int(self.with_time),), np.float64)
        box = system.control_bounds
        low, high = (np.full(m, -np.inf), np.full(m, np.inf)) if box is None else (np.asarray(box[0], np.float64),
                                                                                   np.asarray(box[1], np.float64))
        self.action_space = gym.spaces.Box(low, high, (m,), np.float64)
        self.state = torch.zeros(1, n, dtype=torch.float64)
        self.time, self.count = 0.0, 0

    # the state the safety filter reads: x (1, n), t (1,)
    @property
    def t(self) -> Tensor:
        return torch.full((1,), self.time, dtype=torch.float64)

    def _obs(self) -> np.ndarray:
        x = self.state[0].numpy()
        return np.append(x, self.time) if self.with_time else x.copy()

    def _distance(self, x: Tensor) -> float:
        if self.goal is None:
            return 0.0
        p = x[0, self.goal.position]
        return float(torch.linalg.vector_norm(p - self.goal.center.to(p)))

    def _h(self) -> np.ndarray:
        return np.array([float(b(self.state, self.t)[0]) for b in self.barriers])

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        gen = torch.Generator().manual_seed(int(self.np_random.integers(2**62)))
        self.state = self.sampler(1, gen).to(torch.float64).reshape(1, -1)
        self.time, self.count = 0.0, 0
        h = self._h()
        return self._obs(), {"h": h, "violation": bool((h < 0).any())}

    def step(self, action):
        m = self.system.control_dim
        if action is None:
            raise ConfigError(f"HocbfEnv.step: the action is None; system {self.system.name} takes {m} number(s)")
        try:
            given = np.asarray(action, dtype=np.float64).reshape(1, -1)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"HocbfEnv.step: the action must be {m} number(s), got {action!r}: {exc}") from None
        if given.shape[1] != m:
            raise ConfigError(f"HocbfEnv.step: action has {given.shape[1]} entries, system {self.system.name} takes "
                              f"{m}")
        if not np.isfinite(given).all():
            raise NonFiniteError(f"HocbfEnv.step: the action is NaN/inf: {given[0].tolist()} (SafetyFilterWrapper "
                                 "replaces a non-finite action by a safe one)")
        # the action space is the input box: an action outside it is clipped (as the plant's actuators would)
        clipped = np.clip(given, self.action_space.low, self.action_space.high)
        u = torch.as_tensor(clipped)
        before = self._distance(self.state)
        self.state = rk4_step(self.system, self.state, self.t, u, self.dt)
        self.time += self.dt
        self.count += 1
        h = self._h()
        violation = bool((h < 0).any())
        reached = bool(self.goal.reached(self.state)[0]) if self.goal is not None else False
        spec = self.reward_spec
        reward = (spec.progress * (before - self._distance(self.state)) - spec.effort * float((u * u).sum())
                  + spec.goal_bonus * reached - spec.violation * violation)
        info = {"h": h, "violation": violation, "reached_goal": reached,
                "action_clipped": bool((clipped != given).any())}
        return self._obs(), float(reward), reached, self.count >= self.steps and not reached, info


def study_scene(path: str | Path, cell: str | None = None, quick: bool = False, imports: Sequence[str] = ()):
    """``(config, scene, system)`` of a study file: ``cell`` (a sweep cell's name) and its plant (the real
    model), or ``None``: the first cell and the nominal model."""
    from ..study import load_study
    from ..study.scene import build_scene

    config = load_study(path, quick=quick, imports=imports)
    cells = {c.name: c for c in config.cells}
    if cell is not None and cell not in cells:
        raise ConfigError(f"{path}: no sweep cell {cell!r}; the cells are {list(cells)}")
    scene = build_scene(config, cells[cell] if cell is not None else config.cells[0])
    return config, scene, scene.real if cell is not None else scene.nominal


def from_study(path: str | Path, cell: str | None = None, quick: bool = False, reward: Reward | None = None,
               imports: Sequence[str] = ()) -> HocbfEnv:
    """The env of a study file: ``cell`` (a sweep cell's name) picks its plant (the real model) and barriers;
    ``None``: the nominal model and the first cell's barriers. Training starts, ``dt``, ``steps`` and the goal."""
    return scene_env(*study_scene(path, cell, quick, imports), reward)


def scene_env(config, scene, system: System, reward: Reward | None = None) -> HocbfEnv:
    """The env of ``study_scene``'s triple: ``system``, the scene's barriers, goal and training starts."""
    return HocbfEnv(system, scene.barriers, scene.goal, scene.train_sampler, config.integration.dt,
                    config.integration.steps, reward)

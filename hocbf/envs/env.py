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
    """``r = progress·(d_t − d_{t+1}) − effort·‖u‖² + goal_bonus·[goal reached] − violation·[some h < 0]
    − intervention·‖u_filtered − u_policy‖²``, ``d`` the distance from the position to the goal's center, ``u``
    what the robot does; the last term is `SafetyFilterWrapper`'s (a bare env has no filter: it is 0 there)."""

    progress: float = 10.0
    effort: float = 0.01
    goal_bonus: float = 10.0
    violation: float = 0.0
    intervention: float = 0.0

    def __post_init__(self) -> None:
        for name in ("progress", "effort", "goal_bonus", "violation", "intervention"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ConfigError(f"Reward.{name} must be a finite number, got {value!r}")
        if self.intervention < 0:
            raise ConfigError(f"Reward.intervention must be >= 0 (a penalty), got {self.intervention!r}")


#: where an episode starts (`scene_env`'s ``starts``, ``hocbf train-policy --starts``): ``study``: the study's
#: training sampler; ``workspace``: uniform over the ``[plot]`` window, any heading, outside every barrier
STARTS = ("study", "workspace")


def check_starts(starts: str) -> str:
    """``starts`` if it is one of `STARTS`, else a `ConfigError` naming the allowed values."""
    if starts not in STARTS:
        raise ConfigError(f"--starts must be one of {list(STARTS)}, got {starts!r}")
    return starts


class WorkspaceSampler:
    """Positions uniform in the window ``[low, high]`` ``(2,)``, the heading entry uniform in ``[-π, π)``, the other
    entries ``fill`` ``(n,)``; a draw with some ``h(x, 0) < 0`` is drawn again (the env's episodes start at
    ``t = 0``; the filter keeps the robot in the safe set, so those are the states it can lead to)."""

    #: redraws of the unsafe rows before giving up (a window that is nearly all obstacle)
    ROUNDS = 100

    def __init__(self, state_dim: int, low: Sequence[float], high: Sequence[float], position: Sequence[int],
                 heading_index: int | None, fill: Sequence[float] | None, barriers: Sequence[Barrier]) -> None:
        self.state_dim = state_dim
        self.low = torch.as_tensor(low, dtype=torch.float64)
        self.high = torch.as_tensor(high, dtype=torch.float64)
        self.position, self.heading_index = list(position), heading_index
        self.fill = (torch.zeros(state_dim, dtype=torch.float64) if fill is None
                     else torch.as_tensor(fill, dtype=torch.float64))
        self.barriers = list(barriers)

    def draw(self, n: int, generator: torch.Generator) -> Tensor:
        """``(n, state_dim)`` from the window, safe or not."""
        x = self.fill.expand(n, self.state_dim).clone()
        u = torch.rand(n, len(self.position), generator=generator, dtype=torch.float64)
        x[:, self.position] = self.low + (self.high - self.low) * u
        if self.heading_index is not None:
            x[:, self.heading_index] = (2 * torch.rand(n, generator=generator, dtype=torch.float64) - 1) * math.pi
        return x

    def unsafe(self, x: Tensor) -> Tensor:
        """``(n,)``: some barrier's ``h(x, 0) < 0``."""
        t = torch.zeros(x.shape[0], dtype=torch.float64)
        bad = torch.zeros(x.shape[0], dtype=torch.bool)
        for barrier in self.barriers:
            bad |= barrier(x, t) < 0
        return bad

    def __call__(self, n: int, generator: torch.Generator) -> Tensor:
        """``(n, state_dim)`` safe starts from ``generator``."""
        x = self.draw(n, generator)
        for _ in range(self.ROUNDS):
            bad = self.unsafe(x)
            if not bad.any():
                return x
            x[bad] = self.draw(int(bad.sum()), generator)
        raise ConfigError(f"--starts workspace: {self.ROUNDS} draws from the window {self.low.tolist()} .. "
                          f"{self.high.tolist()} found no state with every h >= 0: widen [plot] xlim / ylim")


#: how far `workspace_sampler` reaches past the ``[plot]`` window, in window widths on each side: a filter can push a
#: robot out of the drawn window (experiment 3's moving obstacle drags it to x = 4-6), and a policy that never
#: started there does not come back
WORKSPACE_MARGIN = 0.5


def check_margin(margin: float) -> float:
    """``margin`` if it is a finite number >= 0 (window widths), else a `ConfigError` naming the option."""
    if isinstance(margin, bool) or not isinstance(margin, (int, float)) or not 0 <= margin < math.inf:
        raise ConfigError(f"--workspace-margin must be a finite number >= 0, got {margin!r} (window widths added "
                          "on each side of the [plot] window)")
    return margin


def workspace_sampler(config, scene, margin: float = WORKSPACE_MARGIN) -> WorkspaceSampler:
    """The `WorkspaceSampler` of a study: its ``[plot]`` ``xlim`` × ``ylim``, grown by ``margin`` × its width and
    height on every side, over the ``[sampler]``'s two position entries; its heading entry (if it has a heading),
    its ``fill``, the scene's barriers."""
    spec, plot = config.sampler, config.plot
    check_margin(margin)
    where = f"{config.source}: --starts workspace"
    if plot.xlim is None or plot.ylim is None:
        raise ConfigError(f"{where} draws positions from the [plot] window: give xlim = [x_min, x_max] and "
                          "ylim = [y_min, y_max] in [plot]")
    if spec.kind != "box" or len(spec.positions) != 2:
        raise ConfigError(f"{where} needs a [sampler] of kind = \"box\" with 2 position entries (low, high of "
                          f"length 2) to know which state entries x, y are; got kind = {spec.kind!r}")
    heading = spec.heading_index if spec.heading is not None else None
    low = torch.tensor([plot.xlim[0], plot.ylim[0]], dtype=torch.float64)
    high = torch.tensor([plot.xlim[1], plot.ylim[1]], dtype=torch.float64)
    width = high - low
    return WorkspaceSampler(scene.nominal.state_dim, low - margin * width, high + margin * width, spec.positions,
                            heading, spec.fill, scene.barriers)


def time_varying(barriers: Sequence[Barrier], state_dim: int, seed: int = 0) -> bool:
    """Whether some barrier's ``h`` changes with ``t`` at random states (then the observation carries ``t``)."""
    gen = torch.Generator().manual_seed(seed)
    x = 4 * torch.rand(16, state_dim, generator=gen, dtype=torch.float64) - 2
    t0, t1 = torch.zeros(16, dtype=torch.float64), torch.full((16,), 7.0, dtype=torch.float64)
    return any(not torch.allclose(b(x, t0), b(x, t1), rtol=0, atol=1e-12) for b in barriers)


class HocbfEnv(gym.Env):
    """Observation: the state ``(n,)`` (and ``t / time_scale`` where a barrier is time-varying: ``time_scale``,
    by default the episode's horizon ``dt·steps``, keeps that entry in ``[0, 1]`` as a network wants it, where a
    raw ``t`` of 0-200 would saturate it); action: the control ``(m,)``
    in the system's box (an action outside it is clipped to it, ``info["action_clipped"]``; a None or NaN action
    is an error); RK4 steps of ``dt > 0``; ``terminated`` in the goal, ``truncated`` after ``steps >= 1``;
    ``info``: ``h`` ``(q,)`` the barrier values and ``violation`` (some ``h < 0``)."""

    metadata = {"render_modes": []}

    def __init__(self, system: System, barriers: Sequence[Barrier], goal: BoxGoal | None, sampler,
                 dt: float, steps: int, reward: Reward | None = None, time_scale: float | None = None) -> None:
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
        scale = float(dt) * int(steps) if time_scale is None else time_scale
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not 0 < scale < math.inf:
            raise ConfigError(f"HocbfEnv: time_scale must be a finite number > 0 (the time observed is t / "
                              f"time_scale), got {time_scale!r}")
        self.time_scale = float(scale)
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
        return np.append(x, self.time / self.time_scale) if self.with_time else x.copy()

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
               imports: Sequence[str] = (), starts: str = "study", margin: float = WORKSPACE_MARGIN) -> HocbfEnv:
    """The env of a study file: ``cell`` (a sweep cell's name) picks its plant (the real model) and barriers;
    ``None``: the nominal model and the first cell's barriers. ``starts`` (`STARTS`; ``margin`` for
    ``"workspace"``), ``dt``, ``steps`` and the goal."""
    return scene_env(*study_scene(path, cell, quick, imports), reward, starts, margin)


def scene_env(config, scene, system: System, reward: Reward | None = None, starts: str = "study",
              margin: float = WORKSPACE_MARGIN) -> HocbfEnv:
    """The env of ``study_scene``'s triple: ``system``, the scene's barriers and goal; episodes start from the
    study's training sampler (``starts = "study"``) or over the workspace (``"workspace"``: `workspace_sampler`
    with ``margin``)."""
    sampler = scene.train_sampler if check_starts(starts) == "study" else workspace_sampler(config, scene, margin)
    return HocbfEnv(system, scene.barriers, scene.goal, sampler, config.integration.dt, config.integration.steps,
                    reward)

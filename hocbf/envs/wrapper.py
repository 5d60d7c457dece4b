"""`SafetyFilterWrapper`: every action through ``SafetyFilter.filter(x, t, u_nominal=action)``; the vector form
filters all sub-envs in one batched call."""
from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import VectorActionWrapper, VectorEnv

from ..errors import ConfigError, ShapeError
from ..safety_filter import FilterResult, SafetyFilter
from .env import HocbfEnv


def check_filter(env_system, safety_filter: SafetyFilter, where: str) -> None:
    """A `ConfigError` when ``safety_filter`` is built on another system than the env's (class and sizes)."""
    if not isinstance(safety_filter, SafetyFilter):
        raise ConfigError(f"{where} takes a hocbf.SafetyFilter, got {type(safety_filter).__name__}")
    fs = safety_filter.system
    mine, theirs = type(env_system).__name__, type(fs).__name__
    if (type(fs) is not type(env_system) or fs.state_dim != env_system.state_dim
            or fs.control_dim != env_system.control_dim):
        raise ConfigError(f"{where}: the safety filter is built on {theirs} (state_dim {fs.state_dim}, control_dim "
                          f"{fs.control_dim}), the env's system is {mine} (state_dim "
                          f"{env_system.state_dim}, control_dim {env_system.control_dim}): build the filter on the "
                          "env's system")


def _hocbf_env(env: gym.Env, where: str) -> HocbfEnv:
    base = env.unwrapped
    if not isinstance(base, HocbfEnv):
        raise ConfigError(f"{where} wraps a hocbf.envs.HocbfEnv (it reads the state), got {type(base).__name__}")
    return base


def filter_info(result: FilterResult) -> dict[str, np.ndarray]:
    """The info entries of a filter step: ``u_nominal, u_filtered: (B, m)``, ``qp_status, intervened: (B,)``
    (``u_nominal`` is what the filter got: the safe action where the given one was not finite)."""
    u, k = result.u.detach().numpy(), result.u_nominal.detach().numpy()
    return {"u_nominal": k, "u_filtered": u, "qp_status": result.status.numpy(),
            "intervened": np.abs(u - k).max(axis=1) > 1e-9}


def safe_nominal(actions: np.ndarray, system) -> tuple[np.ndarray, np.ndarray]:
    """``(u_nominal, nonfinite)``: ``actions: (B, m)`` with every row holding a NaN/inf replaced by the safe action
    (the centre of the system's input box, 0 for an unbounded input), and which rows were replaced ``(B,)``."""
    bad = ~np.isfinite(actions).all(1)
    if bad.any():
        box = system.control_bounds
        m = actions.shape[1]
        lo, hi = (np.full(m, -np.inf), np.full(m, np.inf)) if box is None else (np.asarray(box[0], np.float64),
                                                                                np.asarray(box[1], np.float64))
        centre = np.where(np.isfinite(lo) & np.isfinite(hi), (lo + hi) / 2, np.clip(0.0, lo, hi))
        actions = np.where(bad[:, None], centre, actions)
    return actions, bad


def as_actions(actions, B: int, m: int, where: str) -> np.ndarray:
    """``actions`` as a float64 ``(B, m)`` array, or a `ShapeError` naming the sizes (``None``: an error too)."""
    if actions is None:
        raise ShapeError(f"{where}: the action is None; pass {m} number(s) per env")
    try:
        arr = np.asarray(actions, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ShapeError(f"{where}: the action must be numbers, {m} per env, got {actions!r}: {exc}") from None
    if arr.size != B * m:
        raise ShapeError(f"{where}: got {arr.size} action entries (shape {arr.shape}), expected {B} env(s) x {m} "
                         f"control(s) = {B * m}")
    return arr.reshape(B, m)


def intervention_penalty(weight: float, info: dict[str, np.ndarray]) -> np.ndarray | float:
    """``weight·‖u_filtered − u_nominal‖²`` of a filter step's ``info`` (``(B,)`` for ``(B, m)`` entries, a float
    for ``(m,)``): `Reward.intervention`'s term, 0 where the filter let the policy's action through."""
    du = np.asarray(info["u_filtered"], dtype=np.float64) - np.asarray(info["u_nominal"], dtype=np.float64)
    cost = weight * (du * du).sum(axis=-1)
    return float(cost) if np.ndim(cost) == 0 else cost


class SafetyFilterWrapper(gym.ActionWrapper):
    """Filters each action of a `HocbfEnv`; ``info`` gains ``u_nominal``, ``u_filtered`` ``(m,)``,
    ``qp_status``, ``intervened`` and ``nonfinite_action``; ``interventions`` counts the filtered steps that
    changed ``u``. Given a gymnasium vector env it returns a `VectorSafetyFilterWrapper` (one batched filter
    call per step). The reward is the env's for the filtered ``u`` minus `Reward.intervention` ``·‖u_filtered −
    u_nominal‖²`` (the env's ``reward_spec``; ``info["intervention_penalty"]``).

    A non-finite action (a NaN/inf entry, e.g. a diverged policy) is never passed to the filter, which would
    raise `NonFiniteError`: the safe action replaces it, the filter's answer to the nominal input at the centre
    of the input box (0 for an unbounded input), and ``info["nonfinite_action"]`` is True that step."""

    def __new__(cls, env, safety_filter: SafetyFilter):
        if isinstance(env, VectorEnv):
            return VectorSafetyFilterWrapper(env, safety_filter)
        return super().__new__(cls)

    def __init__(self, env: gym.Env, safety_filter: SafetyFilter) -> None:
        super().__init__(env)
        self.base = _hocbf_env(env, "SafetyFilterWrapper")
        check_filter(self.base.system, safety_filter, "SafetyFilterWrapper")
        self.safety_filter = safety_filter
        self.interventions = 0
        self._info: dict[str, Any] = {}

    def action(self, action) -> np.ndarray:
        given = as_actions(action, 1, self.base.system.control_dim, "SafetyFilterWrapper")
        safe, bad = safe_nominal(given, self.base.system)
        result = self.safety_filter.filter(self.base.state, self.base.t, u_nominal=torch.as_tensor(safe))
        self._info = {k: v[0] for k, v in filter_info(result).items()}
        self._info["nonfinite_action"] = bool(bad[0])
        self.interventions += int(self._info["intervened"])
        return self._info["u_filtered"].copy()

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(self.action(action))
        penalty = intervention_penalty(self.base.reward_spec.intervention, self._info)
        self._info["intervention_penalty"] = penalty
        return obs, reward - penalty, terminated, truncated, {**info, **self._info}


class VectorSafetyFilterWrapper(VectorActionWrapper):
    """`SafetyFilterWrapper` of a gymnasium vector env of `HocbfEnv`: one ``filter`` call on the ``(N, n)``
    states per step; ``infos`` gains the same keys as arrays ``(N, ...)``; ``rewards`` less each sub-env's
    intervention penalty ``(N,)``."""

    def __init__(self, env: VectorEnv, safety_filter: SafetyFilter) -> None:
        super().__init__(env)
        systems = env.get_attr("system")
        check_filter(systems[0], safety_filter, "SafetyFilterWrapper")
        self.safety_filter = safety_filter
        self.interventions = 0
        self._info: dict[str, np.ndarray] = {}

    def actions(self, actions) -> np.ndarray:
        x = torch.cat([torch.as_tensor(s) for s in self.env.get_attr("state")], 0)
        t = torch.as_tensor(np.asarray(self.env.get_attr("time"), dtype=np.float64))
        system = self.env.get_attr("system")[0]
        given = as_actions(actions, x.shape[0], system.control_dim, "VectorSafetyFilterWrapper")
        safe, bad = safe_nominal(given, system)
        result = self.safety_filter.filter(x, t, u_nominal=torch.as_tensor(safe))
        self._info = {**filter_info(result), "nonfinite_action": bad}
        self.interventions += int(self._info["intervened"].sum())
        return self._info["u_filtered"].copy()

    def step(self, actions):
        obs, rewards, terminated, truncated, infos = self.env.step(self.actions(actions))
        weights = np.asarray([spec.intervention for spec in self.env.get_attr("reward_spec")], dtype=np.float64)
        penalty = intervention_penalty(1.0, self._info) * weights
        self._info["intervention_penalty"] = penalty
        rewards = rewards - penalty
        mask = np.ones(self.num_envs, dtype=bool)
        for key, value in self._info.items():
            infos[key], infos[f"_{key}"] = value, mask
        return obs, rewards, terminated, truncated, infos

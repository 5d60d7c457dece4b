"""`SafetyFilterWrapper`: every action through ``SafetyFilter.filter(x, t, u_nominal=action)``; the vector form
filters all sub-envs in one batched call."""
from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import VectorActionWrapper, VectorEnv

from ..errors import ConfigError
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
    """The info entries of a filter step: ``u_nominal, u_filtered: (B, m)``, ``qp_status, intervened: (B,)``."""
    u, k = result.u.detach().numpy(), result.u_nominal.detach().numpy()
    return {"u_nominal": k, "u_filtered": u, "qp_status": result.status.numpy(),
            "intervened": np.abs(u - k).max(axis=1) > 1e-9}


class SafetyFilterWrapper(gym.ActionWrapper):
    """Filters each action of a `HocbfEnv`; ``info`` gains ``u_nominal``, ``u_filtered`` ``(m,)``,
    ``qp_status`` and ``intervened``; ``interventions`` counts the filtered steps that changed ``u``.
    Given a gymnasium vector env it returns a `VectorSafetyFilterWrapper` (one batched filter call per step)."""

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
        u_nom = torch.as_tensor(np.asarray(action, dtype=np.float64).reshape(1, -1))
        result = self.safety_filter.filter(self.base.state, self.base.t, u_nominal=u_nom)
        self._info = {k: v[0] for k, v in filter_info(result).items()}
        self.interventions += int(self._info["intervened"])
        return self._info["u_filtered"].copy()

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(self.action(action))
        return obs, reward, terminated, truncated, {**info, **self._info}


class VectorSafetyFilterWrapper(VectorActionWrapper):
    """`SafetyFilterWrapper` of a gymnasium vector env of `HocbfEnv`: one ``filter`` call on the ``(N, n)``
    states per step; ``infos`` gains the same keys as arrays ``(N, ...)``."""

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
        u_nom = torch.as_tensor(np.asarray(actions, dtype=np.float64).reshape(x.shape[0], -1))
        result = self.safety_filter.filter(x, t, u_nominal=u_nom)
        self._info = filter_info(result)
        self.interventions += int(self._info["intervened"].sum())
        return self._info["u_filtered"].copy()

    def step(self, actions):
        obs, rewards, terminated, truncated, infos = self.env.step(self.actions(actions))
        mask = np.ones(self.num_envs, dtype=bool)
        for key, value in self._info.items():
            infos[key], infos[f"_{key}"] = value, mask
        return obs, rewards, terminated, truncated, infos

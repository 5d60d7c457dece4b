"""Gymnasium environments from study scenes, the safety-filter wrapper and policy training (extra ``rl``).

``import hocbf.envs`` registers ``hocbf/Unicycle-v0`` with gymnasium.
"""
from __future__ import annotations

try:
    import gymnasium  # noqa: F401
except ModuleNotFoundError as exc:  # the core installs without the extra
    raise ModuleNotFoundError(
        f"hocbf.envs needs gymnasium ({exc.name} is missing): install the rl extra, pip install -e \".[rl]\" "
        "(gymnasium, stable-baselines3, sb3-contrib)", name=exc.name) from exc

from .env import (STARTS, WORKSPACE_MARGIN, HocbfEnv, Reward, WorkspaceSampler, from_study, scene_env, study_scene,
                  time_varying, workspace_sampler)
from .registration import UNICYCLE_ID, register_envs
from .wrapper import SafetyFilterWrapper, VectorSafetyFilterWrapper

register_envs()

__all__ = ["STARTS", "WORKSPACE_MARGIN", "HocbfEnv", "Reward", "SafetyFilterWrapper", "UNICYCLE_ID",
           "VectorSafetyFilterWrapper", "WorkspaceSampler", "from_study", "register_envs", "scene_env", "study_scene",
           "time_varying", "workspace_sampler"]

"""Controller plugin ``policy``: a saved Stable-Baselines3 / sb3-contrib policy (.zip) as the nominal ``k(x, t)``."""
from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from hocbf import ConfigError, Controller, System

#: ``algo`` names and where their class lives
ALGOS = {"TRPO": "sb3_contrib", "PPO": "stable_baselines3", "A2C": "stable_baselines3", "SAC": "stable_baselines3",
         "TD3": "stable_baselines3", "DDPG": "stable_baselines3", "TQC": "sb3_contrib"}


def load_model(path: str | Path, algo: str):
    """The sb3 model saved at ``path`` (``algo`` names its class); errors name the file."""
    import importlib

    name = str(algo).upper()
    if name not in ALGOS:
        raise ConfigError(f"controller 'policy': algo must be one of {sorted(ALGOS)}, got {algo!r}")
    try:
        cls = getattr(importlib.import_module(ALGOS[name]), name)
    except ModuleNotFoundError as exc:
        raise ConfigError(f"controller 'policy' needs {exc.name}: install the rl extra, pip install -e \".[rl]\"") from exc
    file = Path(path)
    if not file.is_file():
        raise ConfigError(f"controller 'policy': policy file {str(file)!r} does not exist (path is relative to the "
                          "working directory; make one with: hocbf train-policy STUDY.toml --out FILE.zip)")
    if not zipfile.is_zipfile(file):
        raise ConfigError(f"controller 'policy': {str(file)!r} is not a Stable-Baselines3 policy (.zip of "
                          "model.save)")
    try:
        return cls.load(file, device="cpu")
    except Exception as exc:  # noqa: BLE001 - sb3 raises many kinds on a foreign zip
        raise ConfigError(f"controller 'policy': {str(file)!r} is not a {name} policy saved by Stable-Baselines3: "
                          f"{type(exc).__name__}: {exc}") from exc


class PolicyController(Controller):
    """``k(x, t) = π(x)`` or ``π([x, t])`` (when the policy observes ``n + 1`` entries), the policy's
    deterministic action for a batch, in its action box."""

    def __init__(self, system: System, path: str, algo: str = "TRPO") -> None:
        self.path, self.algo = str(path), str(algo).upper()
        self.model = load_model(path, algo)
        obs, act = self.model.observation_space, self.model.action_space
        n, m = system.state_dim, system.control_dim
        obs_shape, act_shape = tuple(getattr(obs, "shape", ()) or ()), tuple(getattr(act, "shape", ()) or ())
        if len(obs_shape) != 1 or obs_shape[0] not in (n, n + 1):
            raise ConfigError(f"controller 'policy': {self.path!r} observes shape {obs_shape}, system {system.name} "
                              f"has {n} states (the policy must observe ({n},), or ({n + 1},) with time)")
        if act_shape != (m,):
            raise ConfigError(f"controller 'policy': {self.path!r} acts with shape {act_shape}, system "
                              f"{system.name} takes {m} control(s): shape ({m},)")
        self.with_time = obs_shape[0] == n + 1
        self.low = torch.as_tensor(np.asarray(act.low, dtype=np.float64))
        self.high = torch.as_tensor(np.asarray(act.high, dtype=np.float64))

    def observation(self, x: Tensor, t: Tensor) -> Tensor:
        """What the policy observes: ``(B, n)`` or ``(B, n + 1)``."""
        return torch.cat([x, t.to(x).reshape(-1, 1)], 1) if self.with_time else x

    @torch.no_grad()
    def __call__(self, x: Tensor, t: Tensor) -> Tensor:
        policy = self.model.policy
        obs = self.observation(x, t).to(torch.float32)
        u = policy._predict(obs, deterministic=True).to(x.dtype).reshape(x.shape[0], -1)
        return torch.clamp(u, self.low.to(x), self.high.to(x))

    def __repr__(self) -> str:
        return f"PolicyController({self.path!r}, algo={self.algo})"


def _register() -> None:
    """``policy`` for the studies that import this module (``[study] imports``) where the package's entry
    point is not installed yet; an installed entry point (the same class) is left as it is."""
    from hocbf import plugins, register

    if "policy" not in plugins("controllers"):
        register("controllers", "policy", PolicyController)


_register()

"""Controller plugin ``policy``: a saved Stable-Baselines3 / sb3-contrib policy (.zip) as the nominal ``k(x, t)``.

Security: an SB3 zip stores some of the model's attributes (its policy class, its spaces, its schedules) as
cloudpickle, and Stable-Baselines3's own ``ALGO.load`` unpickles them, which runs whatever code the file carries
(SB3 documents this). This plugin never does: `safe_objects` reads the zip's JSON and passes every pickled entry
through SB3's ``custom_objects`` (the algorithm's own ``MlpPolicy``, ``Box`` spaces and constant schedules rebuilt
from the entries' readable fields, anything else ``None``), and SB3 reads the weights with torch's
``weights_only`` loader. A policy that needs a pickled object to work (a custom policy class, a non-``Box`` space,
a ``policy_kwargs`` class outside `SAFE_CLASSES`) is refused with a `ConfigError`. See docs/security.md.
"""
from __future__ import annotations

import json
import re
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from hocbf import ConfigError, Controller, NonFiniteError, System

#: ``algo`` names and where their class lives
ALGOS = {"TRPO": "sb3_contrib", "PPO": "stable_baselines3", "A2C": "stable_baselines3", "SAC": "stable_baselines3",
         "TD3": "stable_baselines3", "DDPG": "stable_baselines3", "TQC": "sb3_contrib"}


#: the classes a policy's pickled ``policy_kwargs`` may name (by the readable text SB3 stores beside the pickle)
SAFE_CLASSES = {f"<class 'torch.nn.modules.activation.{name}'>": ("torch.nn", name)
                for name in ("ReLU", "Tanh", "ELU", "LeakyReLU", "Sigmoid", "SiLU", "GELU", "Softplus")} | {
    f"<class 'torch.optim.{mod}.{name}'>": ("torch.optim", name)
    for mod, name in (("adam", "Adam"), ("adamw", "AdamW"), ("sgd", "SGD"), ("rmsprop", "RMSprop"))} | {
    "<class 'stable_baselines3.common.torch_layers.FlattenExtractor'>":
        ("stable_baselines3.common.torch_layers", "FlattenExtractor")}
_BOX = "<class 'gymnasium.spaces.box.Box'>"


def safe_objects(file: Path, cls: Any) -> dict[str, Any]:
    """SB3 ``custom_objects`` for every cloudpickled entry of the zip's ``data``: what ``cls.load`` then unpickles
    is nothing. Each is rebuilt from the readable fields SB3 stores beside the pickle, or ``None``."""
    try:
        with zipfile.ZipFile(file) as archive:
            data = json.loads(archive.read("data").decode())
    except (KeyError, ValueError, UnicodeDecodeError, zipfile.BadZipFile) as exc:
        raise ConfigError(f"controller 'policy': {str(file)!r} is not a {cls.__name__} policy saved by "
                          f"Stable-Baselines3: no readable 'data' entry ({exc})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"controller 'policy': {str(file)!r} is not a {cls.__name__} policy saved by "
                          "Stable-Baselines3: its 'data' entry is not a JSON object")
    objects: dict[str, Any] = {}
    for key, item in data.items():
        if not (isinstance(item, dict) and ":serialized:" in item):
            continue
        kind = str(item.get(":type:", ""))
        if key == "policy_class":
            objects[key] = _policy_class(file, item, cls)
        elif key in ("observation_space", "action_space"):
            objects[key] = _box(file, key, item)
        elif key == "policy_kwargs":
            objects[key] = _policy_kwargs(file, item)
        elif "Schedule" in kind:  # only training reads a schedule: its constant, where SB3 wrote one
            found = re.search(r"val=([-+0-9.eE]+|inf|nan)\)", str(item.get("value_schedule", "")))
            objects[key] = float(found.group(1)) if found else 0.0
        elif kind.endswith("TrainFreq'>"):  # training state too, which SB3 checks while it loads
            from stable_baselines3.common.type_aliases import TrainFreq, TrainFrequencyUnit

            objects[key] = TrainFreq(1, TrainFrequencyUnit.STEP)
        elif kind.startswith("<class 'numpy.float"):  # an entropy target, a scalar of training
            objects[key] = 0.0
        else:  # buffers, the last observation, episode statistics: training state, not the policy
            objects[key] = None
    return objects


def _policy_class(file: Path, item: dict[str, Any], cls: Any) -> type:
    """The algorithm's own ``MlpPolicy``, where the file's policy class comes from the same module."""
    policy = cls.policy_aliases["MlpPolicy"]
    if item.get("__module__") != policy.__module__:
        raise ConfigError(f"controller 'policy': {str(file)!r} holds a policy class from module "
                          f"{item.get('__module__')!r}, not {cls.__name__}'s MlpPolicy ({policy.__module__}): hocbf "
                          "loads no pickled class from a policy file (see docs/security.md)")
    return policy


def _box(file: Path, key: str, item: dict[str, Any]):
    """A `gymnasium.spaces.Box` rebuilt from its readable ``low``, ``high``, ``_shape`` and ``dtype``."""
    from gymnasium.spaces import Box

    def array(text: Any) -> np.ndarray:
        words = str(text).replace("[", " ").replace("]", " ").split()
        if "..." in words:
            raise ValueError("elided")
        return np.array([float(w) for w in words], dtype=np.float64).reshape(shape)

    try:
        if item.get(":type:") != _BOX:
            raise ValueError(f"a {item.get(':type:')}, not a Box")
        shape = tuple(int(n) for n in item["_shape"])
        dtype = np.dtype(str(item["dtype"]))
        return Box(array(item["low"]), array(item["high"]), shape, dtype)
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"controller 'policy': {str(file)!r}: its {key} cannot be rebuilt without unpickling "
                          f"({type(exc).__name__}: {exc}); the policy plugin takes Box spaces only") from None


def _policy_kwargs(file: Path, item: dict[str, Any]) -> dict[str, Any]:
    """``policy_kwargs`` from their readable fields: plain values, and classes of `SAFE_CLASSES`."""
    import importlib

    kwargs = {}
    for name, value in item.items():
        if name.startswith(":"):
            continue
        if isinstance(value, str) and value in SAFE_CLASSES:
            module, attr = SAFE_CLASSES[value]
            value = getattr(importlib.import_module(module), attr)
        elif isinstance(value, str) and value.startswith(("<", "{", "[")):
            raise ConfigError(f"controller 'policy': {str(file)!r}: policy_kwargs.{name} is a pickled object "
                              f"({value[:80]}); hocbf loads none from a policy file, only the classes "
                              f"{sorted(v[1] for v in SAFE_CLASSES.values())} (see docs/security.md)")
        kwargs[name] = value
    return kwargs


def load_model(path: str | Path, algo: str):
    """The sb3 model saved at ``path`` (``algo`` names its class), loaded without unpickling anything
    (`safe_objects`); errors name the file."""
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
    objects = safe_objects(file, cls)
    try:
        return cls.load(file, device="cpu", custom_objects=objects)
    except Exception as exc:  # noqa: BLE001 - sb3 raises many kinds on a foreign zip
        raise ConfigError(f"controller 'policy': {str(file)!r} is not a {name} policy saved by Stable-Baselines3: "
                          f"{type(exc).__name__}: {exc}") from exc


def time_scale(file: Path) -> float:
    """The ``time_scale`` the policy in ``file`` was trained with (it observed ``t / time_scale``): from the zip's
    ``OBSERVATION_ENTRY``, or 1 (the raw ``t``) for a zip made elsewhere."""
    from hocbf.envs.train import OBSERVATION_ENTRY

    try:
        with zipfile.ZipFile(file) as archive:
            if OBSERVATION_ENTRY not in archive.namelist():
                return 1.0
            scale = json.loads(archive.read(OBSERVATION_ENTRY).decode()).get("time_scale", 1.0)
    except (ValueError, UnicodeDecodeError, AttributeError) as exc:
        raise ConfigError(f"controller 'policy': {str(file)!r}: its {OBSERVATION_ENTRY} is not a JSON object "
                          f"({exc})") from None
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not 0 < scale < float("inf"):
        raise ConfigError(f"controller 'policy': {str(file)!r}: {OBSERVATION_ENTRY} gives time_scale = {scale!r}, "
                          "not a finite number > 0")
    return float(scale)


class PolicyController(Controller):
    """``k(x, t) = π(x)`` or ``π([x, t / time_scale])`` (when the policy observes ``n + 1`` entries; the scale
    `hocbf train-policy` wrote into the zip, 1 for a zip made elsewhere), the policy's deterministic action for a
    batch, in its action box.

    The zip is loaded without running its pickles (`load_model`); weights alone are read, and a file that needs
    a pickled object is refused. Load a policy from someone else only this way, never with SB3's ``ALGO.load``.
    """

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
        self.time_scale = time_scale(Path(path))
        self.low = torch.as_tensor(np.asarray(act.low, dtype=np.float64))
        self.high = torch.as_tensor(np.asarray(act.high, dtype=np.float64))

    def observation(self, x: Tensor, t: Tensor) -> Tensor:
        """What the policy observes: ``(B, n)`` or ``(B, n + 1)``, the last entry ``t / time_scale``."""
        return torch.cat([x, t.to(x).reshape(-1, 1) / self.time_scale], 1) if self.with_time else x

    @torch.no_grad()
    def __call__(self, x: Tensor, t: Tensor) -> Tensor:
        """``π(x)`` (or ``π([x, t])``) for ``x: (B, n)``, ``t: (B,)``: ``(B, m)``; a NaN/inf state is a
        `NonFiniteError` naming it (the policy's distribution would raise a bare ``ValueError``)."""
        policy = self.model.policy
        obs = self.observation(x, t).to(torch.float32)
        bad = ~torch.isfinite(obs).all(1)  # in the policy's float32: 1e300 is inf there
        if bool(bad.any()):
            i = int(torch.nonzero(bad)[0])
            when = f", t = {float(t.reshape(-1)[i])}" if self.with_time else ""
            raise NonFiniteError(f"controller 'policy' ({self.path}): state {i} ({int(bad.sum())} of {len(bad)}) is "
                                 f"NaN/inf (or beyond float32, the policy's dtype): x = {x[i].tolist()}{when}; the "
                                 "policy needs a finite state (check the plant, or the estimate, that gave it)")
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

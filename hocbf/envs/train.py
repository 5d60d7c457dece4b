"""``hocbf train-policy``: a TRPO (sb3-contrib, the paper's) or PPO go-to-goal policy on a study's env,
optionally shielded by the study's nominal safety filter."""
from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError
from ..output_path import writable_file
from .env import WORKSPACE_MARGIN, HocbfEnv, Reward, check_margin, check_starts, scene_env, study_scene
from .wrapper import SafetyFilterWrapper

#: ``hocbf train-policy``'s default budget (environment steps) and network
DEFAULT_STEPS = 100_000
NET_ARCH = [64, 64]
ALGOS = ("TRPO", "PPO")


@dataclass
class TrainReport:
    """What training saw: episodes' returns, steps with some ``h < 0``, filter interventions, CPU seconds."""

    path: Path
    algo: str
    steps: int
    shielded: bool
    starts: str = "study"
    violations: int = 0
    interventions: int = 0
    returns: list[float] = field(default_factory=list)
    reached: list[bool] = field(default_factory=list)
    cpu_s: float = 0.0

    def final_return(self, last: int = 10) -> float:
        """Mean return of the ``last`` finished episodes (``nan`` before any)."""
        return float(np.mean(self.returns[-last:])) if self.returns else float("nan")

    def summary(self) -> str:
        reached = np.mean(self.reached[-10:]) if self.reached else float("nan")
        return (f"{self.algo} {self.steps} steps{' (shielded)' if self.shielded else ''}, {self.starts} starts: "
                f"{len(self.returns)} episodes, final return {self.final_return():.2f} (last 10), "
                f"goal reached {reached:.0%} (last 10), {self.violations} steps with h < 0, "
                f"{self.interventions} filter interventions, {self.cpu_s:.0f} s CPU -> {self.path}")


def algorithm(algo: str):
    """The sb3 / sb3-contrib class of ``algo`` (``"TRPO"`` or ``"PPO"``)."""
    name = algo.upper()
    if name == "TRPO":
        from sb3_contrib import TRPO

        return TRPO
    if name == "PPO":
        from stable_baselines3 import PPO

        return PPO
    raise ConfigError(f"--algo must be one of {list(ALGOS)}, got {algo!r}")


def make_callback(report: TrainReport, total: int, progress: bool):
    """An sb3 callback that counts violations, interventions and episode returns (and shows a tqdm bar)."""
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm.auto import tqdm

    class Recorder(BaseCallback):
        def _on_training_start(self) -> None:
            self.bar = tqdm(total=total, desc=f"train-policy {report.algo}", unit="step", disable=not progress)
            self.running = np.zeros(self.training_env.num_envs)

        def _on_step(self) -> bool:
            self.bar.update(self.training_env.num_envs)
            self.running += self.locals["rewards"]
            for i, (done, info) in enumerate(zip(self.locals["dones"], self.locals["infos"])):
                report.violations += int(info.get("violation", False))
                report.interventions += int(info.get("intervened", False))
                if done:
                    report.returns.append(float(self.running[i]))
                    report.reached.append(bool(info.get("reached_goal", False)))
                    self.running[i] = 0.0
            return True

        def _on_training_end(self) -> None:
            self.bar.close()

    return Recorder()


def policy_path(out: str | Path) -> Path:
    """Where `train_policy` saves: ``out`` ending in ``.zip`` (SB3 appends it: ``NAME`` is ``NAME.zip``; a folder,
    or a path ending in ``/``: ``policy.zip`` in it), checked writable before any training."""
    text = str(out)
    if not text.strip():
        raise ConfigError("--out is empty: give the policy's file, e.g. policy.zip")
    return writable_file(text, "policy.zip", f"--out {out}:", suffix=".zip")


#: the formats of SB3's logger (``stable_baselines3.common.logger.configure``)
LOG_FORMATS = ("stdout", "csv", "json", "log", "tensorboard")


def check_log_formats(formats: Sequence[str]) -> list[str]:
    """``formats`` if SB3 writes each (tensorboard: if installed), else a `ConfigError` naming the bad one."""
    for fmt in formats:
        if fmt not in LOG_FORMATS:
            raise ConfigError(f"--log-format {fmt!r}: SB3's logger writes {', '.join(LOG_FORMATS)}")
    if "tensorboard" in formats:
        try:
            import torch.utils.tensorboard  # noqa: F401
        except ImportError:
            raise ConfigError("--log-format tensorboard needs the tensorboard package: pip install tensorboard") \
                from None
    return list(formats)


def load_callback(spec: str) -> Any:
    """The SB3 callback ``MODULE:NAME`` names (a ``BaseCallback`` subclass or factory, called with no argument,
    or an instance); a `ConfigError` naming what is missing."""
    import importlib

    module, _, name = spec.partition(":")
    if not module or not name:
        raise ConfigError(f"--callback {spec!r}: give MODULE:NAME, e.g. my_callbacks:StopOnGoal")
    try:
        obj = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"--callback {spec!r}: {type(exc).__name__}: {exc} (add --import MODULE for a file)") \
            from None
    from stable_baselines3.common.callbacks import BaseCallback

    callback = obj if isinstance(obj, BaseCallback) else obj()
    if not isinstance(callback, BaseCallback):
        raise ConfigError(f"--callback {spec!r} gave a {type(callback).__name__}, not an SB3 BaseCallback")
    return callback


def check_reward(reward: Reward | None, shield: bool) -> Reward:
    """``reward`` (default `Reward()`), refused where it penalises interventions of a filter that is not there."""
    reward = Reward() if reward is None else reward
    if not isinstance(reward, Reward):
        raise ConfigError(f"reward must be a hocbf.envs.Reward, got {type(reward).__name__}")
    if reward.intervention and not shield:
        raise ConfigError(f"--intervention-penalty {reward.intervention:g} needs --shield: without the filter "
                          "nothing intervenes")
    return reward


def train_policy(study: str | Path, out: str | Path = "policy.zip", algo: str = "TRPO", steps: int = DEFAULT_STEPS,
                 seed: int = 0, shield: bool = False, cell: str | None = None, reward: Reward | None = None,
                 progress: bool = True, quick: bool = False, callbacks: Sequence[Any] = (),
                 log: str | Path | None = None, log_formats: Sequence[str] = ("csv",),
                 starts: str = "study", workspace_margin: float = WORKSPACE_MARGIN) -> TrainReport:
    """Train on ``from_study(study, cell, starts=starts)`` (inside `SafetyFilterWrapper` of the study's nominal
    filter when ``shield``; ``reward.intervention`` then penalises its changes of the action), save the model to
    `policy_path` ``(out)`` (the report's ``path``); seeded: the same arguments give the same policy (one thread).

    ``starts`` (`hocbf.envs.env.STARTS`): ``"study"``, the study's training sampler; ``"workspace"``, uniform over the ``[plot]``
    window grown by ``workspace_margin`` window widths on every side, with any heading and every ``h >= 0`` (a
    policy to be filtered then sees the states the filter leads it to, inside the window and past it).

    ``callbacks``: SB3 callbacks (``BaseCallback``) run beside the report's recorder; ``log``: a folder for SB3's
    logger in ``log_formats`` (any of `LOG_FORMATS`: ``csv`` writes ``progress.csv``, ``tensorboard`` event
    files for ``tensorboard --logdir``)."""
    import torch
    from stable_baselines3.common.env_util import make_vec_env

    if steps < 1:
        raise ConfigError(f"--steps must be >= 1, got {steps}")
    cls = algorithm(algo)
    check_starts(starts)
    check_margin(workspace_margin)
    reward = check_reward(reward, shield)
    out = policy_path(out)
    report = TrainReport(out, algo.upper(), steps, shield, starts)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # reproducible (and fair on a shared machine)
    start = time.process_time()
    try:
        from ..safety_filter import SafetyFilter

        def make() -> HocbfEnv:
            config, scene, system = study_scene(study, cell, quick)
            env = scene_env(config, scene, system, reward, starts, workspace_margin)
            if not shield:
                return env
            # the shield is the study's nominal filter (what a designer has); the policy's action is its k
            return SafetyFilterWrapper(env, SafetyFilter(scene.nominal, scene.cbfs, None, scene.solver))

        venv = make_vec_env(make, n_envs=1, seed=seed)
        n_steps = min(2048, max(64, steps))
        total = -(-steps // n_steps) * n_steps  # sb3 collects whole rollouts of n_steps
        model = cls("MlpPolicy", venv, seed=seed, n_steps=n_steps, batch_size=min(128, n_steps),
                    policy_kwargs={"net_arch": list(NET_ARCH)}, device="cpu", verbose=0)
        if log is not None:
            from stable_baselines3.common.logger import configure

            model.set_logger(configure(str(log), check_log_formats(log_formats)))
        from stable_baselines3.common.callbacks import CallbackList

        model.learn(total_timesteps=steps, callback=CallbackList([make_callback(report, total, progress),
                                                                   *callbacks]))
        report.steps = int(model.num_timesteps)
        out.parent.mkdir(parents=True, exist_ok=True)
        model.save(out)
        write_observation(out, venv.envs[0].unwrapped)
    finally:
        torch.set_num_threads(threads)
    report.cpu_s = time.process_time() - start
    return report


#: the entry of a policy zip that says how its observation was made (SB3 reads only its own entries)
OBSERVATION_ENTRY = "hocbf-observation.json"


def write_observation(path: Path, env: HocbfEnv) -> None:
    """Add `OBSERVATION_ENTRY` to the saved zip: whether the policy observes time and its ``time_scale``, so the
    ``policy`` controller feeds it ``t / time_scale`` as in training."""
    import json
    import zipfile

    with zipfile.ZipFile(path, "a") as archive:
        archive.writestr(OBSERVATION_ENTRY, json.dumps({"with_time": env.with_time, "time_scale": env.time_scale}))


def goal_rate(study: str | Path, path: str | Path, algo: str = "TRPO", cell: str | None = None,
              quick: bool = False) -> tuple[float, float]:
    """The saved policy alone (no filter) from the study's evaluation starts: the fraction that reach the goal
    within ``steps``, and the fraction that keep every ``h >= 0`` (one batched rollout)."""
    import torch
    from hocbf_plugins.policy_controller import PolicyController

    from ..simulate import simulate

    config, scene, system = study_scene(study, cell, quick)
    x0 = scene.eval_sampler(config.evaluation.starts, torch.Generator().manual_seed(config.evaluation.seed))
    traj = simulate(system, PolicyController(scene.nominal, str(path), algo), x0, config.integration.dt,
                    config.integration.steps, barriers=scene.barriers, goal=scene.goal, stop_on_goal=True,
                    check_start=False)
    return float(traj.reached_goal.double().mean()), float(traj.safe.double().mean())

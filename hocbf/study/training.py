"""The study's call into `hocbf.learning`: one residual training per cell and `Training` variant."""
from __future__ import annotations

import dataclasses
import difflib
import math
import re
import time
from dataclasses import dataclass
from typing import Any

from ..errors import ConfigError
from ..residual import ResidualModel
from .methods import Training
from .plants import train_changes
from .scene import Scene, refuse_huge


#: Lightning strategies whose ranks start as new processes of this one (the others re-run the command line)
SPAWNING = ("spawn", "fork", "notebook")


@dataclass
class Trained:
    """The residuals of one training (one per barrier), its wall ``seconds``, held-out ``rmse`` and ``margin``
    (both averaged over barriers), and the margin's calibration: the fewest held-out scores ``margin_n``
    over barriers, the ``coverage`` asked for and the least ``coverage_achieved`` (NaN without a margin), the
    largest ``exceeded`` fraction of held-out rows whose constraint error passes the margin, and the widest
    differentiation half-width ``diff_window`` of the last round (chosen from the noise level by default)."""

    residuals: list[ResidualModel]
    seconds: float
    rmse: float
    margin: float
    margin_n: float = float("nan")
    coverage: float = float("nan")
    coverage_achieved: float = float("nan")
    exceeded: float = float("nan")
    diff_window: float = float("nan")
    findings: list[Any] = dataclasses.field(default_factory=list)


def train_config(scene: Scene, training: Training) -> Any:
    """The `TrainConfig` of ``scene``'s study for ``training``: the ``[train]`` table over the study's
    ``dt``, ``steps`` and ``seed``, with the variant's ``orders`` and ``margin``."""
    from ..learning import TrainConfig

    config = scene.config
    settings = {"dt": config.integration.dt, "steps": config.integration.steps, "seed": config.seed,
                "progress": False, **config.train}  # [train] was checked when the study was loaded
    changes = train_changes(scene.cell)  # a sweep's train.<field> of this cell
    settings.update(changes)
    if "diff_method" not in settings and _noisy(scene):
        settings["diff_method"] = "savgol"  # noisy measurements: Savitzky-Golay, its window from the noise level
    settings.update(orders=training.orders, margin=training.margin)
    try:
        train_cfg = TrainConfig(**settings)
    except ConfigError as exc:
        where = f"sweep cell {scene.cell.name!r}" if changes else "[train]"
        raise ConfigError(f"{config.source}: {where}: {exc}") from exc
    _check_devices(train_cfg, config)
    _check_memory(train_cfg, scene)
    _check_launch(train_cfg, config.source)
    return train_cfg


def _noisy(scene: Scene) -> bool:
    """Whether the scene's plant declares measurement noise."""
    from ..learning.noise import declared_noise

    std = declared_noise(scene.plant)
    return std is not None and bool((std > 0).any())


#: Lightning's accelerator names (whether this machine has one is not checked: a Ray cluster's nodes may)
ACCELERATORS = ("cpu", "gpu", "cuda", "mps", "tpu", "hpu", "auto")


def _check_memory(cfg: Any, scene: Scene) -> None:
    """Refuse a ``[train]`` whose buffer or network would not fit this machine's memory (before allocating)."""
    n, m, r = scene.nominal.state_dim, scene.nominal.control_dim, max(c.relative_degree for c in scene.cbfs)
    rows, past = min(cfg.trajectories * cfg.steps, cfg.capacity), cfg.history * (n + m)
    refuse_huge(scene.config, rows * (2 * n + m + 2 * r + 4 + past) * 8 * len(scene.cbfs),
                {"train.trajectories": cfg.trajectories,
                 ("train.steps" if "steps" in scene.config.train else "integration.steps"): cfg.steps},
                "the training buffer")
    widths = [n + 1 + past, *cfg.hidden, (m + 1) * r]
    weights = sum(a * b + b for a, b in zip(widths, widths[1:]))
    refuse_huge(scene.config, 4 * (4 * weights + 3 * cfg.batch_size * sum(widths)) * len(scene.cbfs),
                {"train.hidden": 1}, "the residual networks (weights, gradients, Adam state, a batch)")


def _strategies() -> list[str]:
    """The strategy names Lightning knows (``"auto"`` and its registry)."""
    from lightning.pytorch.strategies import StrategyRegistry

    return ["auto", *StrategyRegistry.available_strategies()]


def _check_devices(cfg: Any, config: Any) -> None:
    """``accelerator``, ``devices`` and ``strategy`` of ``[train]`` checked now, not when training starts."""
    accelerator, devices, strategy = cfg.accelerator, cfg.devices, cfg.strategy
    if accelerator not in ACCELERATORS:
        near = difflib.get_close_matches(str(accelerator), ACCELERATORS, n=1)
        hint = f" (did you mean {near[0]!r}?)" if near else ""
        raise config.error(["train", "accelerator"], f"unknown accelerator {accelerator!r}{hint}; Lightning's "
                                                     f"accelerators: {', '.join(ACCELERATORS)}")
    ok = (isinstance(devices, int) and (devices >= 1 or devices == -1)) or (
        isinstance(devices, str) and (devices == "auto" or re.fullmatch(r"\s*(-1|\d+(\s*,\s*\d+)*\s*,?)\s*", devices)))
    if not ok:
        raise config.error(["train", "devices"], f'must be an integer >= 1, -1 (all), "auto" or a list such as '
                                                 f'"0,1", got {devices!r}')
    known = _strategies()
    if strategy not in known:
        near = difflib.get_close_matches(strategy, known, n=1)
        hint = f" (did you mean {near[0]!r}?)" if near else ""
        raise config.error(["train", "strategy"], f"unknown Lightning strategy {strategy!r}{hint}; the strategies: "
                                                  f"{', '.join(known)}")


def _check_launch(cfg: Any, source: str) -> None:
    """Refuse several devices under a Lightning strategy that starts its ranks by re-running the command."""
    strategy, devices = cfg.strategy, cfg.devices
    one = devices in (1, "1") or (isinstance(devices, str) and "," in devices
                                  and len([d for d in devices.split(",") if d.strip()]) == 1)
    if one or any(word in strategy for word in SPAWNING):
        return
    raise ConfigError(f"{source}: [train]: devices = {devices!r} with strategy = {strategy!r}: Lightning would start "
                      "each further rank by re-running this command (`hocbf run`: the whole study once per device); "
                      'set strategy = "ddp_spawn" for several devices per training, or devices = 1 and run cells side '
                      "by side (--workers, or --executor ray with --ray-gpus-per-task)")


def train(scene: Scene, training: Training) -> Trained:
    """Train the residuals of every barrier of ``scene`` on its real system (paper Algorithm 1)."""
    from ..learning import train_residuals

    cfg = train_config(scene, training)
    start = time.perf_counter()
    real = scene.plant if scene.config.plant is not None and scene.plant is not None else scene.real
    result = train_residuals(real, scene.nominal_filter, scene.train_sampler, cfg, goal=scene.goal,
                             t0=scene.config.integration.t0)
    seconds = float(getattr(result, "seconds", time.perf_counter() - start))
    calibrations = [c for c in getattr(result, "coverage", []) if c]
    nan = float("nan")
    last = [w[-1] for w in getattr(result, "windows", []) if w]
    return Trained(list(result.residuals), seconds, _mean_rmse(result.rmse), _mean(result.margins),
                   min((float(c["n"]) for c in calibrations), default=nan),
                   max((float(c["nominal"]) for c in calibrations), default=nan),
                   min((float(c["achieved"]) for c in calibrations), default=nan),
                   max((float(c.get("exceeded", nan)) for c in calibrations), default=nan),
                   float(max(last)) if last else nan,
                   result.findings() if hasattr(result, "findings") else [])


def _mean(values: Any) -> float:
    values = [float(v) for v in (values or [])]
    return sum(values) / len(values) if values else math.nan


def _mean_rmse(rmse: Any) -> float:
    """The learned held-out RMSE averaged over barriers (entries are dicts with ``"learned"`` or numbers)."""
    if isinstance(rmse, (int, float)):
        return float(rmse)
    return _mean([r["learned"] if isinstance(r, dict) else r for r in (rmse or [])])

"""The ``[plant]`` table of a study made into one cell's `Plant` (sweep keys ``plant.<field>`` applied)."""
from __future__ import annotations

import math
import warnings
from typing import Any

from ..errors import ConfigError
from ..plant import ModelPlant, Plant, check_dims, wrap
from ..registry import make_plant
from ..system import System
from .config import PLANT_PREFIX, TRAIN_PREFIX, Cell, StudyConfig
from .schema import PLANT_WRAPPERS, PlantSpec, TrainTable

#: why an ``oracle`` row has no numbers on a plant without a model
NO_MODEL = "not run: plant {name!r} has no model (the oracle filter needs the real dynamics)"


def system_changes(cell: Cell) -> dict[str, float]:
    """The cell's changes of the model's parameters (the keys without ``plant.``)."""
    return {k: v for k, v in cell.params.items() if not k.startswith((PLANT_PREFIX, TRAIN_PREFIX))}


def train_changes(cell: Cell) -> dict[str, Any]:
    """The cell's changes of ``[train]`` fields (``train.diff_method`` → ``diff_method``); a whole number is an
    ``int`` again (the sweep stores numbers as floats: ``train.seed = 1.0`` seeds as 1)."""
    whole = lambda v: int(v) if isinstance(v, float) and v.is_integer() else v  # noqa: E731
    return {k[len(TRAIN_PREFIX):]: whole(v) for k, v in cell.params.items() if k.startswith(TRAIN_PREFIX)}


def plant_changes(cell: Cell) -> dict[str, Any]:
    """The cell's changes of ``[plant]`` fields and parameters (``plant.noise_std`` → ``noise_std``)."""
    return {k[len(PLANT_PREFIX):]: v for k, v in cell.params.items() if k.startswith(PLANT_PREFIX)}


def axis_value(config: StudyConfig, cell: Cell, axis: str, nominal: dict[str, float] | None = None) -> float | str:
    """The value of sweep axis ``axis`` in ``cell`` (its own, else the ``nominal`` system's or the study's)."""
    value = cell.params.get(axis, (nominal or {}).get(axis, axis_default(config, axis)))
    return value if isinstance(value, str) else float(value)


def axis_default(config: StudyConfig, axis: str) -> float | str:
    """The value of sweep axis ``axis`` in a cell that does not set it (a model parameter, a [plant] or [train]
    field)."""
    if axis.startswith(TRAIN_PREFIX):
        key = axis[len(TRAIN_PREFIX):]
        if key in config.train:
            return config.train[key]
        field = TrainTable.model_fields.get(key)  # the TrainConfig default
        value = field.default if field is not None else math.nan
        return value if isinstance(value, (str, int, float)) and value is not None else math.nan
    if not axis.startswith(PLANT_PREFIX):
        return float(config.system.params.get(axis, math.nan))
    spec, key = config.plant or PlantSpec(), axis[len(PLANT_PREFIX):]
    value = getattr(spec, key, None) if key in (*PLANT_WRAPPERS, "seed") else spec.params.get(key)
    return float(value) if isinstance(value, (int, float)) else math.nan


def build_plant(config: StudyConfig, cell: Cell, nominal: System, real: System) -> Plant:
    """The cell's plant: ``[plant]`` with the cell's ``plant.*`` values, wrapped, its dimensions checked."""
    spec = config.plant or PlantSpec()
    over = plant_changes(cell)
    wrappers = {k: over.pop(k, getattr(spec, k)) for k in PLANT_WRAPPERS}
    delay = wrappers["delay"]
    if isinstance(delay, float):
        if not delay.is_integer():
            raise ConfigError(f"plant.delay must be a whole number of steps, got {delay!r}")
        wrappers["delay"] = int(delay)
    steps = config.integration.steps
    if isinstance(wrappers["delay"], int) and wrappers["delay"] >= steps:
        warnings.warn(f"{config.name}: cell {cell.name!r}: plant.delay = {wrappers['delay']} steps is not shorter than "
                      f"the rollout ([integration] steps = {steps}): the controller and the filter only ever see "
                      "the first measurement", UserWarning, stacklevel=2)
    seed = over.pop("seed", spec.seed)
    params = {**spec.params, **over}
    if spec.name == "model":
        base: Plant = ModelPlant(real.with_params(**params) if params else real, seed=int(seed))
    else:
        base = make_plant(spec.name, seed=int(seed), **params)
    plant = wrap(base, **wrappers, predictor=nominal if spec.predict else None)
    check_dims(plant, nominal)
    return plant

"""`Scene`: the objects a study file describes, built for one sweep cell (nominal and real model)."""
from __future__ import annotations

import inspect
import os
import re
from dataclasses import dataclass
from functools import cached_property
from typing import Any

from ..barrier import Barrier
from ..chain import HOCBF
from ..controller import Controller
from ..errors import ConfigError, HocbfError
from ..plant import Plant
from ..goal import BoxGoal
from ..qp import QPBackend
from ..registry import lookup, make_barrier, make_controller, make_solver, make_system
from ..safety_filter import SafetyFilter
from ..system import System
from .config import PLUGIN_HINT, Cell, StudyConfig, import_modules
from .plants import build_plant, system_changes
from .sampler import Sampler, make_sampler
from .schema import BarrierSpec
from .config_errors import at


@dataclass
class Scene:
    """One cell's nominal and real systems, barriers, HOCBFs (on the nominal), controller, goal and samplers."""

    config: StudyConfig
    cell: Cell
    nominal: System
    real: System
    barriers: list[Barrier]
    cbfs: list[HOCBF]
    controller: Controller
    goal: BoxGoal | None
    train_sampler: Sampler
    eval_sampler: Sampler
    solver: QPBackend | str  # a backend, or "auto" (the filter picks one for its rows)
    #: the cell's real plant (``[plant]``; absent: the model plant of ``real``)
    plant: Plant | None = None

    @cached_property
    def nominal_filter(self) -> SafetyFilter:
        """The filter on the nominal model (no residual)."""
        return SafetyFilter(self.nominal, self.cbfs, self.controller, self.solver, **self._fast)

    @cached_property
    def oracle_filter(self) -> SafetyFilter:
        """The filter built on the real model (same controller and solver): what perfect learning gives."""
        specs = self.config.barriers_of(self.cell)
        cbfs = [_hocbf(spec, bar, self.real, self.config, spec.where)
                for spec, bar in zip(specs, self.barriers)]
        return SafetyFilter(self.real, cbfs, self.controller, self.solver, **self._fast)

    @property
    def _fast(self) -> dict[str, Any]:
        spec = self.config.solver
        return {"fast": spec.fast, **({"policy": spec.policy} if isinstance(self.solver, str) else {})}


def build_system(config: StudyConfig) -> System:
    """The nominal system of the study (its ``imports`` imported first: a worker process registers them too)."""
    import_modules(config.imports, None, config.source)
    spec = config.system
    kwargs: dict[str, Any] = dict(spec.params)
    if spec.control_bounds is not None:  # absent: the plugin's default box
        kwargs["control_bounds"] = None if spec.control_bounds == "none" else spec.control_bounds
    return _guard(config, "system", lambda: make_system(spec.name, **kwargs))


def build_barriers(config: StudyConfig, cell: Cell) -> list[Barrier]:
    """The barriers of ``cell`` (its scenario's or the study's)."""
    return [_guard(config, spec.where, lambda s=spec: make_barrier(s.name, **s.params))
            for spec in config.barriers_of(cell)]


def build_scene(config: StudyConfig, cell: Cell) -> Scene:
    """Build every object of ``cell``; a plugin's error names the file and the table it came from."""
    src = config.source
    nominal = build_system(config)
    real = _guard(config, f"sweep (cell {cell.name!r})", lambda: nominal.with_params(**system_changes(cell)))
    plant = _guard(config, "plant", lambda: build_plant(config, cell, nominal, real))
    real = plant.model or real  # the model plant's [plant] params change the oracle's model too
    barriers = build_barriers(config, cell)
    starts = config.evaluation.starts + len(config.sampler.include)
    width = nominal.state_dim + nominal.control_dim + len(barriers) + 2  # x, u, h, t, flags per step
    refuse_huge(config, starts * (config.integration.steps + 1) * width * 8 * ROLLOUT_COPIES,
                {"evaluation.starts": starts, "integration.steps": config.integration.steps},
                "the evaluation rollouts of one method")
    cbfs = [_hocbf(spec, bar, nominal, config, spec.where)
            for spec, bar in zip(config.barriers_of(cell), barriers)]
    controller = _guard(config, "controller", lambda: _controller(config, nominal))
    solver = "auto" if config.solver.name == "auto" else _guard(
        config, "solver", lambda: make_solver(config.solver.name, policy=config.solver.policy, **config.solver.params))
    goal = _goal(config, nominal)
    train_sampler, eval_sampler = make_sampler(config.sampler, nominal.state_dim,
                                               None if config.goal is None else config.goal.center, src)
    return Scene(config, cell, nominal, real, barriers, cbfs, controller, goal, train_sampler, eval_sampler, solver,
                 plant)


#: float64 copies of a rollout alive at once (the trajectory, RK4 stages, the float32 arrays saved)
ROLLOUT_COPIES = 4


def physical_memory() -> int:
    """This machine's memory in bytes (``2**62`` where the OS does not say)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 2 ** 62


def refuse_huge(config: StudyConfig, need: float, keys: dict[str, float], what: str) -> None:
    """A `ConfigError` naming ``keys`` (``"table.key": value``, the largest blamed) when ``what`` would need more
    than this machine's memory."""
    have = physical_memory()
    if need > have:
        names = " x ".join(keys)
        raise config.error(max(keys, key=keys.get).split("."), f"{what} would need about {need / 2**30:.3g} GiB "
                                                               f"({names}), more than this machine's "
                                                               f"{have / 2**30:.3g} GiB; lower {names}")


def _goal(config: StudyConfig, system: System) -> BoxGoal | None:
    """The goal box on ``system``'s state, or ``None`` for a study without ``[goal]``."""
    spec = config.goal
    if spec is None:
        return None
    bad = [i for i in spec.position if i >= system.state_dim]
    if bad:
        key = ["goal", "position" if "position" in spec.model_fields_set else "center"]
        raise config.error(key, f"the goal compares state entries {list(spec.position)}, but system "
                                f"{config.system.name!r} has {system.state_dim} states (entries 0.."
                                f"{system.state_dim - 1}); set goal.position")
    return BoxGoal(spec.center, spec.half_width, spec.position)


def _controller(config: StudyConfig, system: System) -> Controller:
    spec = config.controller
    factory = lookup("controllers", spec.name)
    try:
        takes_system = "system" in inspect.signature(factory).parameters
    except (TypeError, ValueError):
        takes_system = True
    if takes_system and "system" in spec.params:
        raise ConfigError("params.system: the controller gets the study's nominal system; remove it")
    params = {"system": system, **spec.params} if takes_system else dict(spec.params)
    return make_controller(spec.name, **params)


def _hocbf(spec: BarrierSpec, barrier: Barrier, system: System, config: StudyConfig, where: str) -> HOCBF:
    kwargs = {} if spec.relative_degree is None else {"relative_degree": spec.relative_degree}
    if spec.K is not None:
        return _guard(config, where, lambda: HOCBF.exponential(barrier, system, spec.K, **kwargs))
    return _guard(config, where, lambda: HOCBF(barrier, system, spec.alphas, spec.c, **kwargs))


def _guard(config: StudyConfig, where: str, build):
    """Run ``build()``; a hocbf error or a bad keyword becomes a `ConfigError` naming the file, the line of the
    table ``where`` (``barriers[0]``, ``controller``, ``sweep (cell 'slow')``) and the table."""
    try:
        return build()
    except HocbfError as exc:
        hint = PLUGIN_HINT if isinstance(exc, ConfigError) and "plugin named" in str(exc) else ""
        kind = "" if isinstance(exc, ConfigError) else f"{type(exc).__name__}: "
        path = [int(p) if p.isdigit() else p for p in re.findall(r"\w+", where.split(" (")[0])]
        raise ConfigError(f"{at(config.source, config.text, path)}: {where}: {kind}{exc}{hint}") from exc

"""Study files (TOML): load, validate against `hocbf.study.schema`, and resolve into a `StudyConfig`.

Every unknown key, wrong type or bad value is a `ConfigError` naming the file, the line and the key path
the user wrote (`hocbf.study.config_errors`). The tables are declared in `hocbf.study.schema` (docs/studies.md lists
them); what needs a plugin (the system's parameters) is checked here once ``[study] imports`` are imported.
"""
from __future__ import annotations

import copy
import hashlib
import importlib
import importlib.util
import itertools
import json
import re
import sys
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from ..errors import ConfigError
from .schema import (METHOD_TRAIN_KEYS, BarrierSpec, EvaluationSpec, ExecutorSpec, GoalSpec, IntegrationSpec,
                     PlantSpec, PlotSpec, PluginSpec, SamplerSpec, SolverSpec, StudyFile, SweepSpec, SystemSpec,
                     TrainTable)
from .config_errors import config_error, located

__all__ = ["BarrierSpec", "Cell", "EvaluationSpec", "ExecutorSpec", "GoalSpec", "IntegrationSpec", "PlotSpec",
           "PluginSpec", "SamplerSpec", "Scenario", "SolverSpec", "StudyConfig", "SystemSpec", "apply_quick",
           "import_modules", "load_study", "parse_study"]

#: what ``--quick`` changes when the study file has no ``[quick]`` table
DEFAULT_QUICK: dict[str, Any] = {
    "max_cells": 2,
    "train": {"trajectories": 2, "rounds": 1, "steps": 25, "epochs": 2, "min_steps": 10},
    "evaluation": {"starts": 4},
    "integration": {"steps": 40},
}

#: top-level tables that say how to run the study, not what it computes: left out of the fingerprint
RUN_TABLES = ("executor",)


@dataclass(frozen=True)
class Scenario:
    """A named set of barriers that replaces the study's (a sweep axis)."""

    name: str
    barriers: tuple[BarrierSpec, ...]


@dataclass(frozen=True)
class Cell:
    """One sweep cell: the real system is the nominal one with ``params`` changed, in ``scenario``."""

    index: int
    name: str
    params: dict[str, float]
    scenario: str | None = None


@dataclass(frozen=True)
class StudyConfig:
    """A validated study file; ``raw`` is the TOML (with ``--quick`` applied) it came from."""

    name: str
    description: str
    seed: int
    source: str
    raw: dict[str, Any]
    quick: bool
    system: SystemSpec
    barriers: tuple[BarrierSpec, ...]
    controller: PluginSpec
    goal: GoalSpec | None
    sampler: SamplerSpec
    integration: IntegrationSpec
    solver: SolverSpec
    train: dict[str, Any]
    evaluation: EvaluationSpec
    scenarios: tuple[Scenario, ...]
    cells: tuple[Cell, ...]
    axes: tuple[str, ...]
    plot: PlotSpec
    executor: ExecutorSpec = field(default_factory=ExecutorSpec)
    #: modules that register plugins: names, or absolute paths of files (imported again in worker processes)
    imports: tuple[str, ...] = ()
    #: the ``[plant]`` table (``None``: the model plant, as before plants existed)
    plant: PlantSpec | None = None
    text: str | None = field(default=None, repr=False, compare=False)

    @property
    def has_goal(self) -> bool:
        """Whether the study has a ``[goal]`` (without one, ``goal_rate`` has no meaning)."""
        return self.goal is not None

    def error(self, path: Sequence[str | int], message: str) -> ConfigError:
        """A `ConfigError` naming this study's file, the line of key ``path`` and the path."""
        return located(self.source, self.text, path, message)

    def barriers_of(self, cell: Cell) -> tuple[BarrierSpec, ...]:
        """The barriers of ``cell`` (its scenario's, else the study's)."""
        for scenario in self.scenarios:
            if scenario.name == cell.scenario:
                return scenario.barriers
        return self.barriers

    @property
    def fingerprint(self) -> str:
        """A hash of everything that decides the results (for ``--resume``; not where the cells run)."""
        raw = {k: v for k, v in self.raw.items() if k not in RUN_TABLES}
        text = json.dumps({"raw": raw, "quick": self.quick}, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def load_study(path: str | Path, quick: bool = False, imports: Sequence[str] = ()) -> StudyConfig:
    """Read and validate the study file at ``path`` (``quick``: apply its ``[quick]`` overrides; ``imports``:
    modules imported with the study's own ``[study] imports``, as ``hocbf run --import``)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")  # a UTF-8 byte-order mark is dropped
    except FileNotFoundError:
        raise ConfigError(f"study file {path} does not exist") from None
    except OSError as exc:  # a folder, no permission, ...
        raise ConfigError(f"study file {path} cannot be read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: not UTF-8 text ({exc})") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    return parse_study(raw, str(path), quick, text=text, imports=imports, folder=path.parent)


def parse_study(raw: Mapping[str, Any], source: str, quick: bool = False, text: str | None = None,
                imports: Sequence[str] = (), folder: str | Path | None = None) -> StudyConfig:
    """Validate a study given as a TOML dict; ``source`` names it in errors, ``text`` (its TOML) gives lines."""
    raw = copy.deepcopy(dict(raw))
    config = _parse(raw, source, text, "", imports, folder)
    if not quick:
        return config
    merged = apply_quick(raw, source, text)
    return _parse(merged, source, text, " (with its --quick overrides)", imports, folder, quick=True)


def validate(raw: Mapping[str, Any], source: str, text: str | None = None, note: str = "") -> StudyFile:
    """``raw`` checked against the schema (`StudyFile`); the first problem is a `ConfigError`."""
    try:
        return StudyFile.model_validate(raw)
    except ValidationError as exc:
        raise config_error(exc, raw, source, text, note) from None


def apply_quick(raw: Mapping[str, Any], source: str, text: str | None = None) -> dict[str, Any]:
    """The study dict with ``[quick]`` (or `DEFAULT_QUICK`) merged into its tables."""
    over = copy.deepcopy(DEFAULT_QUICK)
    quick = raw.get("quick")
    if quick is not None:
        if not isinstance(quick, dict):
            raise located(source, text, ["quick"], "must be a table")
        for key, value in quick.items():
            if value is None:
                continue
            over[key] = {**over.get(key, {}), **value} if isinstance(value, dict) else value
    merged = {k: copy.deepcopy(v) for k, v in raw.items() if k != "quick"}
    for key in ("train", "evaluation", "integration"):
        if key in over:
            merged[key] = {**merged.get(key, {}), **over[key]}
    merged["__max_cells__"] = over.get("max_cells")
    return merged


def import_modules(names: Sequence[str], folder: str | Path | None, source: str = "study",
                   key: str = "study.imports") -> None:
    """Import each module of ``names`` (a file ``NAME.py`` in ``folder`` first, else an importable module),
    so that its `hocbf.register` calls run before the plugins are looked up."""
    for name in names:
        file = _file(name, folder)
        try:
            if file.is_file():
                module = file.stem
                if module not in sys.modules or getattr(sys.modules[module], "__file__", None) != str(file):
                    spec = importlib.util.spec_from_file_location(module, file)
                    loaded = importlib.util.module_from_spec(spec)
                    sys.modules[module] = loaded
                    spec.loader.exec_module(loaded)
            else:
                importlib.import_module(name)
        except ImportError as exc:
            raise ConfigError(f"{source}: {key}: cannot import {name!r} ({exc}); give a module on the Python "
                              f"path or a file {name}.py next to the study") from None
        except ConfigError:
            raise
        except Exception as exc:  # the user's module failed: name it
            raise ConfigError(f"{source}: {key}: importing {name!r} failed: {type(exc).__name__}: {exc}") from exc


#: a module name of ``[study] imports`` (``my_plugins``, ``pkg.mod``)
MODULE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*$")
#: a file of ``[study] imports``, relative to the study's folder (``my_plugins.py``, ``sub/mod.py``)
MODULE_FILE = re.compile(r"^([A-Za-z0-9_][A-Za-z0-9_.-]*/)*[A-Za-z_][A-Za-z0-9_]*\.py$")


def check_imports(names: Sequence[str], folder: str | Path | None, source: str, text: str | None = None) -> None:
    """Refuse a ``[study] imports`` entry that is neither a module name nor a file inside the study's folder
    (``../x.py``, ``/abs/x.py``, a link that leads out): a study runs only code that sits beside it."""
    root = Path(folder or ".").resolve()
    for i, name in enumerate(names):
        plain = MODULE.fullmatch(name) or (MODULE_FILE.fullmatch(name) and ".." not in name.split("/"))
        file = _file(name, folder) if plain else None
        if plain and (not file.is_file() or file.resolve().is_relative_to(root)):
            continue
        where = "leads out of" if plain else "is not a module name or a file inside"
        raise located(source, text, ["study", "imports", i],
                      f"{name!r} {where} the study's folder {root}: imports are module names (my_plugins, "
                      "pkg.mod) or files beside the study (my_plugins.py, sub/mod.py); '../', absolute paths and "
                      "links out are refused, since they would run any file on disk (copy it next to the study, "
                      "or pass it yourself with --import)")


def _file(name: str, folder: str | Path | None) -> Path:
    """Where module ``name`` would be as a file in ``folder`` (``my_plugins`` → ``folder/my_plugins.py``)."""
    return Path(folder or ".") / (name if name.endswith(".py") else f"{name.replace('.', '/')}.py")


def _resolve(names: Sequence[str], folder: str | Path | None) -> list[str]:
    """``names`` with those that are files in ``folder`` as absolute paths (what a worker process imports)."""
    return [str(_file(n, folder).resolve()) if _file(n, folder).is_file() else n for n in names]


def _parse(raw: dict[str, Any], source: str, text: str | None, note: str, imports: Sequence[str],
           folder: str | Path | None, quick: bool = False) -> StudyConfig:
    file = validate(raw, source, text, note)
    if not quick and file.quick is not None:  # check [quick]'s tables now, not only under --quick
        validate(apply_quick(raw, source, text), source, text, " (with its --quick overrides)")
    check_imports(file.study.imports, folder, source, text)
    found = [*_resolve(imports, Path.cwd()), *_resolve(file.study.imports, folder)]
    import_modules(imports, Path.cwd(), source, "--import")
    import_modules(file.study.imports, folder, source)
    train = file.train.model_dump(exclude_unset=True)  # what the file sets (checked as TrainConfig fields)
    scenarios = tuple(Scenario(s.name, s.barriers) for s in file.sweep.scenarios) if file.sweep else ()
    cells, axes = _cells(file.sweep, file.system, source, text, file.plant)
    if file.max_cells is not None:
        cells = cells[:file.max_cells]
    executor = ExecutorSpec(**file.executor.model_dump()) if file.executor is not None else ExecutorSpec()
    return StudyConfig(name=file.study.name, description=file.study.description, seed=file.study.seed,
                       source=source, raw=raw, quick=quick, system=file.system, barriers=file.barriers,
                       controller=file.controller, goal=file.goal, sampler=file.sampler,
                       integration=file.integration, solver=file.solver, train=train, evaluation=file.evaluation,
                       scenarios=scenarios, cells=cells, axes=axes, plot=file.plot, executor=executor,
                       imports=tuple(found), text=text, plant=file.plant)


#: the prefix of a sweep key that sets a ``[plant]`` field (``plant.noise_std``) or a plant parameter
PLANT_PREFIX = "plant."
#: the prefix of a sweep key that sets a ``[train]`` field (``train.diff_method``)
TRAIN_PREFIX = "train."


def value_text(value: float | str) -> str:
    """A swept value as a cell's name shows it (``0.7``, ``savgol``)."""
    return value if isinstance(value, str) else f"{value:g}"


def _cells(sweep: SweepSpec | None, system: SystemSpec, source: str, text: str | None,
           plant: PlantSpec | None = None) -> tuple[tuple[Cell, ...], tuple[str, ...]]:
    if sweep is None:
        return (Cell(0, "nominal", {}),), ()
    known = _system_params(system, source, text)
    model = plant is None or plant.name == "model"

    def check(path: list[str | int], key: str, values: Sequence[Any] = ()) -> None:
        if key.startswith(TRAIN_PREFIX):
            field = key[len(TRAIN_PREFIX):]
            if field in METHOD_TRAIN_KEYS or field not in TrainTable.model_fields:
                raise located(source, text, [*path, key], f"is not a [train] field that a cell may set (the fields "
                                                          f"of hocbf.learning.TrainConfig but orders and margin)")
            return
        if any(isinstance(v, str) for v in values):
            raise located(source, text, [*path, key], f"must be a number, got {next(v for v in values if isinstance(v, str))!r}")
        if key.startswith(PLANT_PREFIX):
            if not key[len(PLANT_PREFIX):] or key[len(PLANT_PREFIX):] in ("name", "params"):
                raise located(source, text, [*path, key], "sweeps a [plant] field: plant.noise_std, plant.delay, "
                                                          "plant.lag, plant.bias, plant.process_std, plant.seed "
                                                          "or plant.<a parameter of the plant>")
            return
        if not model:
            raise located(source, text, [*path, key], f"changes the model's parameters, but [plant] name = "
                                                      f"{plant.name!r} is not the model plant: sweep plant.{key}")
        if key not in known:
            raise located(source, text, [*path, key], f"is not a parameter of system {system.name!r} (its "
                                                      f"parameters: {', '.join(known)})")

    changes: list[tuple[str | None, dict[str, float]]] = []
    for i, cell in enumerate(sweep.cells or ()):
        params = dict(cell.model_extra or {})
        for key in params:
            check(["sweep", "cells", i], key, [params[key]])
        changes.append((cell.name, params))
    if sweep.grid is not None:
        for key in sweep.grid:
            check(["sweep", "grid"], key, sweep.grid[key])
        for combo in itertools.product(*sweep.grid.values()):
            changes.append((None, dict(zip(sweep.grid, combo))))
    if not changes:
        changes.append(("nominal", {}))
    cells, axes = [], []
    for scenario in sweep.scenarios or [None]:
        for name, params in changes:
            base = name or (",".join(f"{k}={value_text(v)}" for k, v in params.items()) or "nominal")
            full = f"{scenario.name}/{base}" if scenario is not None else base
            cells.append(Cell(len(cells), full, params, scenario.name if scenario else None))
            axes.extend(k for k in params if k not in axes)
    names = [c.name for c in cells]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise located(source, text, ["sweep", "cells"], f"cell names must be unique, {dupes} repeat")
    return tuple(cells), tuple(axes)


def _system_params(system: SystemSpec, source: str, text: str | None) -> list[str]:
    from ..registry import lookup

    try:
        cls = lookup("systems", system.name)
    except ConfigError as exc:
        raise located(source, text, ["system", "name"], f"{exc}{PLUGIN_HINT}") from None
    defaults = getattr(cls, "defaults", None)
    if defaults is None:
        return sorted(system.params)
    return list(defaults)


#: how to make a plugin that the study names visible (appended to an unknown-plugin error)
PLUGIN_HINT = ("; to make a plugin visible: install a package that declares it as an entry point (group "
               "hocbf.<group>), or call hocbf.register(group, name, obj) in a module that the study imports: "
               '[study] imports = ["my_plugins"] (my_plugins.py next to the study, or on the Python path) or '
               "hocbf run --import my_plugins")

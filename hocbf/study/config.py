"""Study files (TOML): load, validate, and the resolved `StudyConfig`.

Every unknown key or wrong type is a `ConfigError` that names the key path and the file.
The layout (see ``docs/studies.md``)::

    [study]        name, description, seed
    [system]       name, params, control_bounds
    [[barriers]]   name, params, K | (alphas, c), relative_degree, label
    [controller]   name, params
    [goal]         center, half_width, position
    [sampler]      kind = "box" | "fixed" | "list", ...
    [integration]  dt, steps, t0, stop_on_goal
    [solver]       name, policy, params, fast
    [train]        any field of hocbf.learning.TrainConfig (but orders, margin: set per method)
    [evaluation]   starts, seed, tolerance, methods
    [sweep]        cells = [...] | grid = {param = [...]}, scenarios = [...]
    [plot]         xlim, ylim, times, h_starts
    [executor]     kind = "local" | "ray", workers, address, cpus_per_task, gpus_per_task (not in the fingerprint)
    [quick]        max_cells and partial [train], [evaluation], [integration] for --quick
"""
from __future__ import annotations

import copy
import hashlib
import itertools
import json
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import ConfigError
from .annotations import annotation_name, field_types, fits
from .tables import Table, length, non_negative, positive

#: what ``--quick`` changes when the study file has no ``[quick]`` table (train keys that the
#: installed TrainConfig lacks are dropped)
DEFAULT_QUICK: dict[str, Any] = {
    "max_cells": 2,
    "train": {"trajectories": 2, "rounds": 1, "steps": 25, "epochs": 2, "min_steps": 10},
    "evaluation": {"starts": 4},
    "integration": {"steps": 40},
}

#: [train] keys the study sets itself: per method (orders, margin)
METHOD_TRAIN_KEYS = ("orders", "margin")

#: where the cells run (`hocbf.study.executors`)
EXECUTORS = ("local", "ray")
#: top-level tables that say how to run the study, not what it computes: left out of the fingerprint
RUN_TABLES = ("executor",)


@dataclass(frozen=True)
class PluginSpec:
    """A registered plugin by ``name`` with keyword ``params``."""

    name: str
    params: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class SystemSpec:
    """The nominal system: plugin ``name``, its ``params`` and an optional input box."""

    name: str
    params: dict[str, Any]
    control_bounds: tuple[tuple[float, ...], tuple[float, ...]] | None | str = "default"


@dataclass(frozen=True)
class BarrierSpec:
    """One barrier and its HOCBF chain: ECBF gains ``K`` or class-K ``alphas`` with constants ``c``."""

    name: str
    params: dict[str, Any]
    K: tuple[float, ...] | None = None
    alphas: str | tuple[str, ...] = "linear"
    c: float | tuple[float, ...] | None = None
    relative_degree: int | None = None
    label: str = ""
    where: str = "barriers"


@dataclass(frozen=True)
class GoalSpec:
    """The goal box ``|p − center|_∞ <= half_width`` on the state entries ``position``."""

    center: tuple[float, ...]
    half_width: float
    position: tuple[int, ...] = (0, 1)


@dataclass(frozen=True)
class SamplerSpec:
    """Initial states: ``box`` (uniform positions, heading toward the goal + noise), ``fixed`` or ``list``;
    ``include`` are starts put before the sampled ones in the evaluation."""

    kind: str
    low: tuple[float, ...] = ()
    high: tuple[float, ...] = ()
    position: tuple[int, ...] = (0, 1)
    heading: str | float | None = None
    heading_index: int = 2
    heading_std: float = 0.0
    fill: tuple[float, ...] | None = None
    states: tuple[tuple[float, ...], ...] = ()
    include: tuple[tuple[float, ...], ...] = ()


@dataclass(frozen=True)
class IntegrationSpec:
    """Fixed-step RK4: step ``dt``, at most ``steps`` steps from time ``t0``."""

    dt: float
    steps: int
    t0: float = 0.0
    stop_on_goal: bool = True


@dataclass(frozen=True)
class SolverSpec:
    """The QP backend by name, its infeasibility ``policy`` and other keyword ``params``; ``fast``: the
    filter step as generated code (`SafetyFilter(fast=True)`, equal to the autodiff one to rounding)."""

    name: str = "closed-form"
    policy: str = "slack"
    params: dict[str, Any] = field(default_factory=dict)
    fast: bool = False


@dataclass(frozen=True)
class EvaluationSpec:
    """``starts`` seeded evaluation starts (same for every method and cell), the safety ``tolerance``."""

    starts: int
    seed: int
    tolerance: float
    methods: tuple[str, ...]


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
class PlotSpec:
    """Figure settings: axis limits, the times a moving obstacle is drawn at, starts in the h(t) plot."""

    xlim: tuple[float, float] | None = None
    ylim: tuple[float, float] | None = None
    times: tuple[float, ...] | None = None
    h_starts: int = 1


@dataclass(frozen=True)
class ExecutorSpec:
    """Where the cells run: ``kind = "local"`` (``workers`` processes on this machine) or ``"ray"`` (one task per
    cell on the Ray cluster at ``address``, each holding ``cpus_per_task`` CPUs and ``gpus_per_task`` GPUs)."""

    kind: str = "local"
    workers: int = 1
    address: str | None = None
    cpus_per_task: float = 1.0
    gpus_per_task: float = 0.0

    def __post_init__(self) -> None:
        number = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)  # noqa: E731
        checks = [
            ("kind", self.kind in EXECUTORS, f"one of {EXECUTORS} (--executor)"),
            ("workers", isinstance(self.workers, int) and not isinstance(self.workers, bool) and self.workers >= 1,
             "an integer >= 1 (--workers)"),
            ("address", self.address is None or (isinstance(self.address, str) and self.address.strip() != ""),
             'a Ray address such as "HEAD:6379" or "ray://HEAD:10001" (--address)'),
            ("cpus_per_task", number(self.cpus_per_task) and self.cpus_per_task > 0,
             "a number > 0 (--ray-cpus-per-task)"),
            ("gpus_per_task", number(self.gpus_per_task) and self.gpus_per_task >= 0,
             "a number >= 0 (--ray-gpus-per-task)"),
        ]
        for name, ok, want in checks:
            if not ok:
                raise ConfigError(f"executor.{name}: must be {want}, got {getattr(self, name)!r}")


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


def load_study(path: str | Path, quick: bool = False) -> StudyConfig:
    """Read and validate the study file at ``path`` (``quick``: apply its ``[quick]`` overrides)."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"study file {path} does not exist") from None
    except OSError as exc:  # a folder, no permission, ...
        raise ConfigError(f"study file {path} cannot be read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: not UTF-8 text ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    return parse_study(raw, str(path), quick)


def parse_study(raw: Mapping[str, Any], source: str, quick: bool = False) -> StudyConfig:
    """Validate a study given as a TOML dict; ``source`` names it in errors."""
    raw = copy.deepcopy(dict(raw))
    config = _parse(raw, source, quick=False)
    if not quick:
        return config
    merged = apply_quick(raw, source)
    return _parse(merged, f"{source} (with its --quick overrides)", quick=True)


def apply_quick(raw: Mapping[str, Any], source: str) -> dict[str, Any]:
    """The study dict with ``[quick]`` (or `DEFAULT_QUICK`) merged into its tables."""
    top = Table(raw, "", source)
    quick = top.table("quick")
    over = copy.deepcopy(DEFAULT_QUICK)
    fields = train_fields()
    if fields is not None:
        over["train"] = {k: v for k, v in over["train"].items() if k in fields}
    if quick is not None:
        user = {"max_cells": quick.take("max_cells", "int", None, positive)}
        for key in ("train", "evaluation", "integration"):
            user[key] = quick.take(key, "table", None)
        quick.finish()
        for key, value in user.items():
            if value is None:
                continue
            if isinstance(value, dict):
                over[key] = {**over.get(key, {}), **value}
            else:
                over[key] = value
    merged = {k: copy.deepcopy(v) for k, v in raw.items() if k != "quick"}
    for key in ("train", "evaluation", "integration"):
        merged[key] = {**merged.get(key, {}), **over.get(key, {})}
    merged["__max_cells__"] = over.get("max_cells")
    return merged


def train_fields() -> dict[str, Any] | None:
    """The fields of `hocbf.learning.TrainConfig` with their annotations (``None`` if not installed)."""
    try:
        from ..learning import TrainConfig
    except ImportError:
        return None
    return field_types(TrainConfig)


def _parse(raw: dict[str, Any], source: str, quick: bool) -> StudyConfig:
    top = Table(raw, "", source)
    max_cells = top.take("__max_cells__", "int", None)  # set by apply_quick
    study = top.table("study", required=True)
    name = study.take("name", "str")
    description = study.take("description", "str", "")
    seed = study.take("seed", "int", 0, non_negative)
    study.finish()

    system = _system(top.table("system", required=True))
    barriers = tuple(_barrier(t) for t in top.tables("barriers", required=True))
    if not barriers:
        raise top.error("barriers", "needs at least one [[barriers]] table")
    controller = _plugin(top.table("controller", required=True))
    goal_table = top.table("goal")
    goal = _goal(goal_table) if goal_table is not None else None
    sampler = _sampler(top.table("sampler", required=True))
    integration = _integration(top.table("integration", required=True))
    solver = _solver(top.table("solver"))
    train = _train(top.table("train") or Table({}, "train", source))
    evaluation = _evaluation(top.table("evaluation", required=True))
    scenarios, cells, axes = _sweep(top.table("sweep"), system, source)
    plot = _plot(top.table("plot"))
    executor = _executor(top.table("executor"))
    if not quick:
        quick_table = top.table("quick")
        if quick_table is not None:  # check its keys now, not only under --quick
            apply_quick({"quick": quick_table.data}, source)
    else:
        top.known.append("quick")
    top.finish()
    if max_cells is not None:
        cells = cells[:max_cells]
    return StudyConfig(name=name, description=description, seed=seed, source=source, raw=raw, quick=quick,
                       system=system, barriers=barriers, controller=controller, goal=goal, sampler=sampler,
                       integration=integration, solver=solver, train=train, evaluation=evaluation,
                       scenarios=scenarios, cells=cells, axes=axes, plot=plot, executor=executor)


def _plugin(t: Table) -> PluginSpec:
    spec = PluginSpec(t.take("name", "str"), t.take("params", "table", {}))
    t.finish()
    return spec


def _system(t: Table) -> SystemSpec:
    name = t.take("name", "str")
    params = t.take("params", "table", {})
    for key, value in params.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise t.error(f"params.{key}", f"must be a number, got {value!r}")
    bounds: Any = t.take("control_bounds", ("matrix", "str"), "default",
                         lambda v: None if not isinstance(v, str) or v == "none" else
                         'must be [u_min, u_max] or "none"')
    if isinstance(bounds, tuple):
        if len(bounds) != 2 or len(bounds[0]) != len(bounds[1]):
            raise t.error("control_bounds", f"needs [u_min, u_max], two lists of the same length, got {bounds!r}")
    elif bounds == "none":
        bounds = None
    t.finish()
    return SystemSpec(name, params, bounds)


def _barrier(t: Table) -> BarrierSpec:
    name = t.take("name", "str")
    params = t.take("params", "table", {})
    K = t.take("K", "numbers", None)
    alphas = t.take("alphas", ("str", "strs"), "linear")
    c = t.take("c", ("number", "numbers"), None)
    if K is not None and (c is not None or t.has("alphas")):
        raise t.error("K", "give either K (an exponential CBF) or alphas and c (an HOCBF chain), not both")
    if K is None and c is None:
        raise t.error(None, "needs K (an exponential CBF, e.g. K = [1, 6]) or c (the HOCBF constants)")
    relative_degree = t.take("relative_degree", "int", None, positive)
    label = t.take("label", "str", name)
    t.finish()
    return BarrierSpec(name, params, K, alphas, c, relative_degree, label, t.where)


def _goal(t: Table) -> GoalSpec:
    center = t.take("center", "numbers")
    spec = GoalSpec(center, t.take("half_width", "number", check=positive),
                    t.take("position", "ints", (0, 1), length(len(center))))
    t.finish()
    return spec


def _sampler(t: Table) -> SamplerSpec:
    kinds = ("box", "fixed", "list")
    kind = t.take("kind", "str", "box", lambda v: None if v in kinds else f"must be one of {kinds}")
    include = t.take("include", "matrix", ())
    fill = t.take("fill", "numbers", None)
    if kind == "box":
        low = t.take("low", "numbers")
        high = t.take("high", "numbers", check=length(len(low)))
        if any(a > b for a, b in zip(low, high)):
            raise t.error("low", f"must be <= high {list(high)} entrywise")
        flat = [i for i, (a, b) in enumerate(zip(low, high)) if a == b]
        if flat:
            raise t.error("high", f"the start box has zero width in entry {flat[0]} (low = high = {high[flat[0]]}); "
                                  'widen it, or give the starts with kind = "fixed" or "list"')
        position = t.take("position", "ints", tuple(range(len(low))), length(len(low)))
        heading = t.take("heading", ("number", "str"), None,
                         lambda v: None if not isinstance(v, str) or v == "goal" else 'must be "goal" or a number')
        heading_index = t.take("heading_index", "int", 2, non_negative)
        heading_std = t.take("heading_std", "number", 0.0, non_negative)
        t.finish()
        return SamplerSpec(kind, low, high, position, heading, heading_index, heading_std, fill, (), include)
    if kind == "fixed":
        state = t.take("state", "numbers")
        t.finish()
        return SamplerSpec(kind, states=(state,), include=include, fill=fill)
    states = t.take("states", "matrix", check=lambda v: None if v else "needs at least one state")
    if len({len(s) for s in states}) != 1:
        raise t.error("states", "every state must have the same number of entries")
    t.finish()
    return SamplerSpec(kind, states=states, include=include, fill=fill)


def _integration(t: Table) -> IntegrationSpec:
    spec = IntegrationSpec(t.take("dt", "number", check=positive), t.take("steps", "int", check=positive),
                           t.take("t0", "number", 0.0), t.take("stop_on_goal", "bool", True))
    t.finish()
    return spec


def _solver(t: Table | None) -> SolverSpec:
    if t is None:
        return SolverSpec()
    spec = SolverSpec(t.take("name", "str", "closed-form"),
                      t.take("policy", "str", "slack",
                             lambda v: None if v in ("slack", "raise") else 'must be "slack" or "raise"'),
                      t.take("params", "table", {},
                             lambda v: 'takes no "policy": set [solver] policy itself' if "policy" in v else None),
                      t.take("fast", "bool", False))
    t.finish()
    return spec


def _train(t: Table) -> dict[str, Any]:
    fields = train_fields()
    out: dict[str, Any] = {}
    for key, value in t.data.items():
        if key in METHOD_TRAIN_KEYS:
            raise t.error(key, "is set per method (learned, learned-nomargin: orders = \"all\"; "
                               "learned-top: orders = \"top\", no margin); remove it")
        if fields is None:  # the learning package is not installed: checked when training starts
            out[key] = value
            continue
        if key not in fields:
            known = [k for k in fields if k not in METHOD_TRAIN_KEYS]
            raise t.error(key, f"unknown key; [train] takes the fields of hocbf.learning.TrainConfig: "
                               f"{', '.join(known)}")
        ok, converted = fits(value, fields[key])
        if not ok:
            raise t.error(key, f"must be {annotation_name(fields[key])}, got {value!r}")
        out[key] = converted
    return out


def _evaluation(t: Table) -> EvaluationSpec:
    from .methods import METHODS

    methods = t.take("methods", "strs", tuple(METHODS))
    for m in methods:
        if m not in METHODS:
            raise t.error("methods", f"unknown method {m!r}; the methods are {', '.join(METHODS)}")
    if len(set(methods)) != len(methods):
        raise t.error("methods", "lists a method twice")
    spec = EvaluationSpec(t.take("starts", "int", check=positive), t.take("seed", "int", 0, non_negative),
                          t.take("tolerance", "number", 0.0, non_negative), methods)
    t.finish()
    return spec


def _sweep(t: Table | None, system: SystemSpec, source: str) -> tuple[tuple[Scenario, ...], tuple[Cell, ...], tuple[str, ...]]:
    if t is None:
        return (), (Cell(0, "nominal", {}),), ()
    known = _system_params(system, source)
    changes: list[tuple[str | None, dict[str, float]]] = []
    cell_tables = t.tables("cells")
    grid = t.table("grid")
    if cell_tables and grid is not None:
        raise t.error("grid", "give either cells or grid, not both")
    for ct in cell_tables:
        name = ct.take("name", "str", None)
        params = {}
        for key in list(ct.data):
            if key == "name":
                continue
            if key not in known:
                raise ct.error(key, f"is not a parameter of system {system.name!r} (its parameters: "
                                    f"{', '.join(known)})")
            params[key] = ct.take(key, "number")
        ct.finish()
        changes.append((name, params))
    if grid is not None:
        axes_values = []
        for key in list(grid.data):
            if key not in known:
                raise grid.error(key, f"is not a parameter of system {system.name!r} (its parameters: "
                                      f"{', '.join(known)})")
            axes_values.append((key, grid.take(key, "numbers", check=lambda v: None if v else "needs a value")))
        grid.finish()
        for combo in itertools.product(*[v for _, v in axes_values]):
            changes.append((None, dict(zip([k for k, _ in axes_values], combo))))
    if not changes:
        changes.append(("nominal", {}))
    scenarios = []
    for st in t.tables("scenarios"):
        sname = st.take("name", "str", check=lambda v: None if v and "/" not in v else "must be non-empty, no '/'")
        bars = tuple(_barrier(b) for b in st.tables("barriers", required=True))
        if not bars:
            raise st.error("barriers", "needs at least one barrier")
        st.finish()
        scenarios.append(Scenario(sname, bars))
    if len({s.name for s in scenarios}) != len(scenarios):
        raise t.error("scenarios", "two scenarios have the same name")
    t.finish()
    cells, axes = [], []
    for scenario in scenarios or [None]:
        for name, params in changes:
            base = name or (",".join(f"{k}={v:g}" for k, v in params.items()) or "nominal")
            full = f"{scenario.name}/{base}" if scenario is not None else base
            cells.append(Cell(len(cells), full, params, scenario.name if scenario else None))
            axes.extend(k for k in params if k not in axes)
    names = [c.name for c in cells]
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise t.error("cells", f"cell names must be unique, {dupes} repeat")
    return tuple(scenarios), tuple(cells), tuple(axes)


def _system_params(system: SystemSpec, source: str) -> list[str]:
    from ..registry import lookup

    try:
        cls = lookup("systems", system.name)
    except ConfigError as exc:
        raise ConfigError(f"{source}: system.name: {exc}") from None
    defaults = getattr(cls, "defaults", None)
    if defaults is None:
        return sorted(system.params)
    return list(defaults)


def _executor(t: Table | None) -> ExecutorSpec:
    if t is None:
        return ExecutorSpec()
    values = {"kind": t.take("kind", "str", "local"), "workers": t.take("workers", "int", 1),
              "address": t.take("address", "str", None), "cpus_per_task": t.take("cpus_per_task", "number", 1.0),
              "gpus_per_task": t.take("gpus_per_task", "number", 0.0)}
    t.finish()
    try:
        return ExecutorSpec(**values)
    except ConfigError as exc:
        raise ConfigError(f"{t.source}: {exc}") from None


def _plot(t: Table | None) -> PlotSpec:
    if t is None:
        return PlotSpec()
    spec = PlotSpec(t.take("xlim", "numbers", None, length(2)), t.take("ylim", "numbers", None, length(2)),
                    t.take("times", "numbers", None), t.take("h_starts", "int", 1, positive))
    t.finish()
    return spec

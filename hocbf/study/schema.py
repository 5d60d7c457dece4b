"""The study file, declared once: one pydantic model per TOML table, with types, defaults and checks.

Error messages (`hocbf.study.config_errors`), ``hocbf schema`` (the JSON Schema, for taplo / Even Better TOML) and the
reference table of ``docs/studies.md`` (`reference_markdown`) are all generated from these models. Checks that
need a plugin (a system's parameters, its ``state_dim``) run later, in `hocbf.study.config` and
`hocbf.study.scene`. A validator that blames one key of its table starts its message with ``@key: ``.
"""
from __future__ import annotations

import math
import typing
from dataclasses import dataclass
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, StrictBool, StrictInt, StrictStr, model_validator
from pydantic.json_schema import SkipJsonSchema, WithJsonSchema

from ..errors import ConfigError
from ..learning.config import TrainConfig

Float = Annotated[float, Field(strict=True, allow_inf_nan=False)]
Int = StrictInt
Str = StrictStr
Bool = StrictBool
PositiveInt = Annotated[StrictInt, Field(gt=0)]
Index = Annotated[StrictInt, Field(ge=0)]

#: the evaluated methods (`hocbf.study.methods.METHODS` defines each under these names)
MethodName = Literal["none", "nominal", "learned", "learned-nomargin", "learned-top", "oracle"]
METHOD_NAMES: tuple[str, ...] = typing.get_args(MethodName)


def finite_values(value: Any, key: str) -> None:
    """Refuse NaN or inf anywhere in a plugin's params (nested lists and tables included)."""
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"@{key}: must be finite, got {value!r}")
    if isinstance(value, list):
        for v in value:
            finite_values(v, key)
    if isinstance(value, dict):
        for k, v in value.items():
            finite_values(v, f"{key}.{k}")


def distinct(values: tuple[int, ...], key: str) -> None:
    """Refuse an index list that repeats an entry."""
    if len(set(values)) != len(values):
        raise ValueError(f"@{key}: lists an index twice, got {list(values)}")


class Table(BaseModel):
    """A TOML table: unknown keys refused, lists read as tuples, frozen once validated."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class StudyTable(Table):
    """``[study]``: the name (the default output folder), a description, the seed of training and sampling."""

    name: Str = Field(description="the study's name: runs/<name> is the default output folder")
    description: Str = Field("", description="free text (not in the fingerprint's meaning)")
    seed: Index = Field(0, description="seeds training and the training starts")
    imports: tuple[Str, ...] = Field((), description="modules that call hocbf.register, or files NAME.py next "
                                                     "to the study, imported before the plugins are looked up")


class PluginSpec(Table):
    """A registered plugin by ``name`` with keyword ``params`` (``[controller]``)."""

    name: Str = Field(description="a hocbf.controllers plugin (hocbf plugins lists them)")
    params: dict[str, Any] = Field(default_factory=dict, description="keyword arguments of the plugin")

    @model_validator(mode="after")
    def _finite(self) -> PluginSpec:
        finite_values(self.params, "params")
        return self


Bounds = tuple[tuple[Float, ...], tuple[Float, ...]]


class SystemSpec(Table):
    """``[system]``: the nominal system: plugin ``name``, its ``params`` and an optional input box."""

    name: Str = Field(description="a hocbf.systems plugin")
    params: dict[str, Float] = Field(default_factory=dict, description="its nominal parameters")
    control_bounds: Bounds | Literal["none"] | None = Field(
        None, description='[[u_min...], [u_max...]] or "none" (no box); absent: the plugin\'s default')

    @model_validator(mode="after")
    def _box(self) -> SystemSpec:
        b = self.control_bounds
        if isinstance(b, tuple) and len(b[0]) != len(b[1]):
            raise ValueError(f"@control_bounds: needs [u_min, u_max], two lists of the same length, got "
                             f"{[list(b[0]), list(b[1])]}")
        return self


class BarrierSpec(Table):
    """``[[barriers]]``: one barrier and its HOCBF chain: ECBF gains ``K`` or class-K ``alphas`` with ``c``."""

    name: Str = Field(description="a hocbf.barriers plugin")
    params: dict[str, Any] = Field(default_factory=dict, description="keyword arguments of the barrier")
    K: tuple[Float, ...] | None = Field(None, description="exponential-CBF gains, e.g. [1, 6]")
    alphas: Str | tuple[Str, ...] = Field("linear", description='class-K functions: "linear", "cubic", or a list')
    c: Float | tuple[Float, ...] | None = Field(None, description="HOCBF constants c_j > 0 (with alphas)")
    relative_degree: PositiveInt | None = Field(None, description="default: found from the system")
    label: Str = Field("", description="its name in figures (default: name)")
    _where: str = PrivateAttr("barriers")

    @model_validator(mode="after")
    def _chain(self) -> BarrierSpec:
        finite_values(self.params, "params")
        if self.K is not None and (self.c is not None or "alphas" in self.model_fields_set):
            raise ValueError("@K: give either K (an exponential CBF) or alphas and c (an HOCBF chain), not both")
        if self.K is None and self.c is None:
            raise ValueError("needs K (an exponential CBF, e.g. K = [1, 6]) or c (the HOCBF constants)")
        if not self.label:
            object.__setattr__(self, "label", self.name)
        return self

    @property
    def where(self) -> str:
        """Its key path in the study file (``barriers[0]``, ``sweep.scenarios[1].barriers[0]``)."""
        return self._where


class GoalSpec(Table):
    """``[goal]``: the goal box ``|p − center|_∞ <= half_width`` on the state entries ``position``."""

    center: tuple[Float, ...] = Field(min_length=1, description="the goal's centre")
    half_width: Annotated[Float, Field(gt=0)] = Field(description="half the side of the square")
    position: tuple[Index, ...] = Field((0, 1), description="the state entries compared with center")

    @model_validator(mode="after")
    def _entries(self) -> GoalSpec:
        if len(self.position) != len(self.center):
            key = "position" if "position" in self.model_fields_set else "center"
            raise ValueError(f"@{key}: center has {len(self.center)} entries and position {len(self.position)} "
                             f"(position: {list(self.position)}); they must match")
        distinct(self.position, "position")
        return self


#: the keys each sampler kind takes besides kind, include and fill
SAMPLER_KEYS = {"box": ("low", "high", "position", "heading", "heading_index", "heading_std"),
                "fixed": ("state",), "list": ("states",)}


class SamplerSpec(Table):
    """``[sampler]``: initial states: ``box`` (uniform positions, heading toward the goal + noise), ``fixed`` or
    ``list``; ``include`` are starts put before the sampled ones in the evaluation."""

    kind: Literal["box", "fixed", "list"] = Field("box", description="how the starts are drawn")
    low: tuple[Float, ...] = Field((), description="box: lower corner of the positions")
    high: tuple[Float, ...] = Field((), description="box: upper corner of the positions")
    position: tuple[Index, ...] | None = Field(None, description="box: the state entries of low/high "
                                                                 "(default 0, 1, ...)")
    heading: Float | Literal["goal"] | None = Field(None, description='box: "goal" (toward it) or an angle')
    heading_index: Index = Field(2, description="box: the heading's state entry")
    heading_std: Annotated[Float, Field(ge=0)] = Field(0.0, description="box: heading noise (rad)")
    fill: tuple[Float, ...] | None = Field(None, description="the other state entries (default zeros)")
    state: tuple[Float, ...] | None = Field(None, description="fixed: the one start")
    states: tuple[tuple[Float, ...], ...] = Field((), description="list: the starts, in turn")
    include: tuple[tuple[Float, ...], ...] = Field((), description="starts put first in the evaluation")

    @model_validator(mode="after")
    def _kind(self) -> SamplerSpec:
        given = self.model_fields_set
        for kind, keys in SAMPLER_KEYS.items():
            for key in keys:
                if kind != self.kind and key in given:
                    raise ValueError(f'@{key}: unknown key for kind = "{self.kind}" (it is a key of kind = '
                                     f'"{kind}"); kind = "{self.kind}" takes {", ".join(SAMPLER_KEYS[self.kind])}')
        if self.kind == "box":
            self._box(given)
            if self.position is None:  # resolved for the readers; model_fields_set still says it was not written
                object.__setattr__(self, "position", tuple(range(len(self.low))))
        elif self.kind == "fixed" and self.state is None:
            raise ValueError("@state: missing; it must be a list of numbers")
        elif self.kind == "list":
            if not self.states:
                raise ValueError("@states: needs at least one state")
            if len({len(s) for s in self.states}) != 1:
                raise ValueError("@states: every state must have the same number of entries")
        return self

    def _box(self, given: set[str]) -> None:
        for key in ("low", "high"):
            if key not in given:
                raise ValueError(f"@{key}: missing; it must be a list of numbers")
            if not getattr(self, key):
                raise ValueError(f"@{key}: needs at least one entry")
        n = len(self.position) if self.position is not None else None
        if len(self.low) != len(self.high):  # blame the one that disagrees with position, else low
            key = "high" if n is not None and len(self.low) == n else "low"
            raise ValueError(f"@{key}: low has {len(self.low)} entries and high {len(self.high)}; they must match")
        if n is not None and n != len(self.low):
            raise ValueError(f"@position: has {n} entries, low and high {len(self.low)}; they must match")
        if any(a > b for a, b in zip(self.low, self.high)):
            raise ValueError(f"@low: must be <= high {list(self.high)} entrywise")
        flat = [i for i, (a, b) in enumerate(zip(self.low, self.high)) if a == b]
        if flat:
            raise ValueError(f"@high: the start box has zero width in entry {flat[0]} (low = high = "
                             f'{self.high[flat[0]]}); widen it, or give the starts with kind = "fixed" or "list"')
        distinct(self.positions, "position")
        if self.heading is not None and self.heading_index in self.positions:
            key = "heading_index" if "heading_index" in given else "heading"
            raise ValueError(f"@{key}: the heading entry {self.heading_index} is also a position entry "
                             f"{list(self.positions)}; set heading_index to another state entry")

    @property
    def listed(self) -> tuple[tuple[float, ...], ...]:
        """The given starts: ``(state,)`` for ``fixed``, ``states`` for ``list``."""
        return (self.state,) if self.kind == "fixed" and self.state is not None else self.states

    @property
    def positions(self) -> tuple[int, ...]:
        """The state entries of the box (``position``, default ``0, 1, …``)."""
        return self.position if self.position is not None else tuple(range(len(self.low)))


class IntegrationSpec(Table):
    """``[integration]``: fixed-step RK4: step ``dt``, at most ``steps`` steps from time ``t0``."""

    dt: Annotated[Float, Field(gt=0)] = Field(description="the step (zero-order hold on u)")
    steps: PositiveInt = Field(description="at most this many steps per rollout")
    t0: Float = Field(0.0, description="the start time")
    stop_on_goal: Bool = Field(True, description="a state freezes once in the goal")


class SolverSpec(Table):
    """``[solver]``: the QP backend by name, its infeasibility ``policy`` and other keyword ``params``; ``fast``:
    the filter step as generated code (`SafetyFilter(fast=True)`, equal to the autodiff one to rounding)."""

    name: Str = Field("auto", description='a hocbf.solvers plugin, or "auto" (closed form for one row, else exact multi-row)')
    policy: Literal["least-violation", "slack", "raise"] = Field(
        "least-violation", description="what an infeasible QP does (least-violation: unit-free, docs/math.md)")
    params: dict[str, Any] = Field(default_factory=dict, description="keyword arguments of the backend")
    fast: Bool | Literal["auto"] = Field(
        "auto", description='the generated fast path: "auto" where it validates, true, or false (docs/fastpath.md)')

    @model_validator(mode="after")
    def _params(self) -> SolverSpec:
        if "policy" in self.params:
            raise ValueError('@params: takes no "policy": set [solver] policy itself')
        finite_values(self.params, "params")
        if self.name == "auto" and self.params:
            raise ValueError('@params: name = "auto" picks the backend and takes no params: name one to pass them')
        return self


class EvaluationSpec(Table):
    """``[evaluation]``: ``starts`` seeded evaluation starts (same for every method and cell), the safety
    ``tolerance``, the ``methods`` compared."""

    starts: PositiveInt = Field(description="evaluation starts per cell (the same for every method)")
    seed: Index = Field(0, description="seeds the evaluation starts")
    tolerance: Annotated[Float, Field(ge=0)] = Field(0.0, description="safe_rate_tol counts min h >= -tolerance")
    methods: tuple[MethodName, ...] = Field(METHOD_NAMES, description="the methods compared, in this order")

    @model_validator(mode="after")
    def _methods(self) -> EvaluationSpec:
        if not self.methods:
            raise ValueError(f"@methods: needs at least one method; the methods are {', '.join(METHOD_NAMES)}")
        if len(set(self.methods)) != len(self.methods):
            raise ValueError("@methods: lists a method twice")
        return self


class CellTable(Table):
    """One ``[sweep] cells`` entry: an optional ``name`` and the real system's changed parameters."""

    model_config = ConfigDict(extra="allow", frozen=True, allow_inf_nan=False)
    __pydantic_extra__: dict[str, Float | Str]
    name: Str | None = Field(None, description="the cell's name (default: its parameters)")


class ScenarioTable(Table):
    """``[[sweep.scenarios]]``: a named set of barriers that replaces the study's (a sweep axis)."""

    name: Annotated[Str, Field(min_length=1, pattern=r"^[^/]+$")] = Field(description="non-empty, no '/'")
    barriers: tuple[BarrierSpec, ...] = Field(min_length=1, description="[[sweep.scenarios.barriers]]")


class SweepSpec(Table):
    """``[sweep]``: the real systems: ``cells`` or a ``grid`` of parameter values, times ``scenarios``."""

    cells: tuple[CellTable, ...] | None = Field(None, description="[{name, <param> = value}, ...]")
    grid: dict[str, tuple[Float | Str, ...]] | None = Field(None, description="<param> = [values]: every "
                                                                             "combination")
    scenarios: tuple[ScenarioTable, ...] = Field((), description="barrier sets, each crossed with the cells")

    @model_validator(mode="after")
    def _cells(self) -> SweepSpec:
        if self.cells is not None and self.grid is not None:
            raise ValueError("@grid: give either cells or grid, not both")
        if self.cells is not None and not self.cells:
            raise ValueError("@cells: needs at least one cell (remove [sweep] for the nominal system alone)")
        if self.grid is not None:
            if not self.grid:
                raise ValueError("@grid: needs at least one parameter")
            for key, values in self.grid.items():
                if not values:
                    raise ValueError(f"@grid.{key}: needs a value")
        if len({s.name for s in self.scenarios}) != len(self.scenarios):
            raise ValueError("@scenarios: two scenarios have the same name")
        return self


NonNegative = Annotated[Float, Field(ge=0)]
#: the [plant] keys that wrap any plant (`hocbf.plant.wrap`); each is a sweep axis as ``plant.<key>``
PLANT_WRAPPERS = ("noise_std", "delay", "lag", "bias", "process_std")


class PlantSpec(Table):
    """``[plant]``: the real plant the methods run on: a ``hocbf.plants`` plugin by ``name`` with ``params``, and
    the wrappers any plant takes (measurement noise and delay, actuator lag, additive disturbance)."""

    name: Str = Field("model", description='a hocbf.plants plugin; "model": the study\'s system with the sweep\'s '
                                           "parameters, RK4")
    params: dict[str, Any] = Field(default_factory=dict, description="keyword arguments of the plant")
    seed: Index = Field(0, description="seeds the plant's noise (each reset repeats it)")
    noise_std: NonNegative | tuple[NonNegative, ...] = Field(0.0, description="measurement noise std, one number "
                                                                              "or one per state entry")
    delay: Annotated[StrictInt, Field(ge=0)] = Field(0, description="measurement delay in steps")
    predict: Bool = Field(False, description="advance the delayed measurement to the present through [system] "
                                             "with the commands sent since (a Smith predictor)")
    lag: NonNegative = Field(0.0, description="first-order actuator time constant (0: none)")
    bias: Float | tuple[Float, ...] = Field(0.0, description="constant additive disturbance on x' per entry")
    process_std: NonNegative | tuple[NonNegative, ...] = Field(0.0, description="process noise std (per sqrt time)")

    @model_validator(mode="after")
    def _finite(self) -> PlantSpec:
        finite_values(self.params, "params")
        return self


class PlotSpec(Table):
    """``[plot]``: axis limits, the times a moving obstacle is drawn at, starts in the h(t) plot."""

    xlim: tuple[Float, Float] | None = Field(None, description="[x_min, x_max] of the trajectory panels")
    ylim: tuple[Float, Float] | None = Field(None, description="[y_min, y_max]")
    times: tuple[Float, ...] | None = Field(None, description="times a moving obstacle is drawn at")
    h_starts: PositiveInt = Field(1, description="starts drawn in the h(t) plot")


#: where the cells run (`hocbf.study.executors`)
EXECUTORS = ("local", "ray")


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



def _declared(kind: str, **schema: Any) -> Any:
    """A value checked by a validator (not by its type), declared as ``kind`` in the JSON Schema."""
    return Annotated[Any, WithJsonSchema({"type": kind, **schema}), kind]


class ExecutorTable(Table):
    """``[executor]``: where the cells run (the flags override it; not in the fingerprint). Checked by
    `hocbf.study.config.ExecutorSpec`, which the flags go through too."""

    kind: _declared("string", enum=["local", "ray"]) = Field("local", description='"local" processes or a "ray" '
                                                                                 "cluster (--executor)")
    workers: _declared("integer", minimum=1) = Field(1, description="local: processes (--workers)")
    address: _declared("string") = Field(None, description='ray: "HEAD:6379" or "ray://HEAD:10001" (--address)')
    cpus_per_task: _declared("number", exclusiveMinimum=0) = Field(1.0, description="ray: CPUs per cell's task")
    gpus_per_task: _declared("number", minimum=0) = Field(0.0, description="ray: GPUs per cell's task")

    @model_validator(mode="after")
    def _spec(self) -> ExecutorTable:
        try:
            ExecutorSpec(**self.model_dump())
        except ValueError as exc:
            raise ValueError("@" + str(exc).removeprefix("executor.")) from None
        return self


#: [train] keys the study sets itself: per method (`hocbf.study.methods`)
METHOD_TRAIN_KEYS = ("orders", "margin")


def _without_method_keys(schema: dict[str, Any]) -> None:
    for key in METHOD_TRAIN_KEYS:
        schema["properties"].pop(key)


class TrainTable(TrainConfig):
    """``[train]``: the fields of `hocbf.learning.TrainConfig` but ``orders`` and ``margin`` (set per method);
    ``dt``, ``steps`` and ``seed`` are the study's (``[integration]``, ``[study]``) unless given here."""

    model_config = ConfigDict(json_schema_extra=_without_method_keys)

    @model_validator(mode="before")
    @classmethod
    def _per_method(cls, data: Any) -> Any:
        for key in METHOD_TRAIN_KEYS:
            if isinstance(data, dict) and key in data:
                raise ValueError(f'@{key}: is set per method (learned, learned-nomargin: orders = "all"; '
                                 'learned-top: orders = "top", no margin); remove it')
        return data


class QuickTable(Table):
    """``[quick]``: what ``--quick`` changes: partial ``[train]``, ``[evaluation]``, ``[integration]``."""

    max_cells: PositiveInt | None = Field(None, description="run only the first cells (default 2)")
    train: dict[str, Any] | None = Field(None, description="over [train]")
    evaluation: dict[str, Any] | None = Field(None, description="over [evaluation]")
    integration: dict[str, Any] | None = Field(None, description="over [integration]")


class StudyFile(Table):
    """A study file (TOML): see docs/studies.md."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, title="hocbf study file")
    study: StudyTable
    system: SystemSpec
    barriers: tuple[BarrierSpec, ...] = Field(min_length=1, description="[[barriers]]: one table per barrier")
    controller: PluginSpec
    goal: GoalSpec | None = Field(None, description="absent: no goal (goal_rate reads -)")
    sampler: SamplerSpec
    integration: IntegrationSpec
    solver: SolverSpec = Field(default_factory=SolverSpec)
    train: TrainTable = Field(default_factory=TrainTable, description="the fields of hocbf.learning.TrainConfig "
                                                                      "(orders and margin: set per method)")
    evaluation: EvaluationSpec
    plant: PlantSpec | None = Field(None, description="absent: the model plant (the sweep's system, RK4)")
    sweep: SweepSpec | None = Field(None, description="absent: one cell, the nominal system")
    plot: PlotSpec = Field(default_factory=PlotSpec)
    executor: ExecutorTable | None = None
    quick: QuickTable | None = None
    max_cells: SkipJsonSchema[PositiveInt | None] = Field(None, alias="__max_cells__")

    @model_validator(mode="after")
    def _where(self) -> StudyFile:
        for i, spec in enumerate(self.barriers):
            spec._where = f"barriers[{i}]"
        for j, scenario in enumerate(self.sweep.scenarios if self.sweep else ()):
            for i, spec in enumerate(scenario.barriers):
                spec._where = f"sweep.scenarios[{j}].barriers[{i}]"
        return self


#: the tables of a study file in the order the docs list them
TABLES: dict[str, type[BaseModel]] = {
    "study": StudyTable, "system": SystemSpec, "barriers": BarrierSpec, "controller": PluginSpec,
    "goal": GoalSpec, "sampler": SamplerSpec, "integration": IntegrationSpec, "solver": SolverSpec,
    "train": TrainTable, "evaluation": EvaluationSpec, "plant": PlantSpec, "sweep": SweepSpec,
    "sweep.cells": CellTable, "sweep.scenarios": ScenarioTable, "plot": PlotSpec, "executor": ExecutorTable,
    "quick": QuickTable,
}
ARRAYS = ("barriers", "sweep.scenarios")


def json_schema() -> dict[str, Any]:
    """The JSON Schema of a study file (``hocbf schema``)."""
    schema = StudyFile.model_json_schema(by_alias=False)
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", **schema}


def type_name(annotation: Any) -> str:
    """An annotation as the docs and the error messages name it: ``a number``, ``a list of integers``, …"""
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin is Annotated:
        declared = {"string": "a string", "integer": "an integer", "number": "a number"}
        named = [declared[a] for a in args[1:] if isinstance(a, str) and a in declared]
        return named[0] if named else type_name(args[0])
    if origin is typing.Union or type(annotation).__name__ == "UnionType":
        names = [type_name(a) for a in args if a is not type(None)]
        return " or ".join(dict.fromkeys(names))
    if origin is Literal:
        return "one of " + ", ".join(repr(a).replace("'", '"') for a in args)
    if origin is tuple:
        if len(args) == 2 and args[1] is not Ellipsis and type_name(args[0]) == type_name(args[1]) == "a number":
            return "a list of two numbers"
        item = type_name(args[0]) if args else "values"
        plural = {"a number": "numbers", "an integer": "integers", "a string": "strings",
                  "a list of numbers": "lists of numbers"}.get(item, item)
        if isinstance(args[0], type) and issubclass(args[0], BaseModel):
            return "an array of tables"
        return f"a list of {plural}"
    if origin is dict:
        if not args or args[1] is Any:
            return "a table"
        return "a table of " + {"a number": "numbers"}.get(type_name(args[1]), type_name(args[1]))
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return "a table"
    return {float: "a number", int: "an integer", str: "a string", bool: "true or false"}.get(annotation, "a value")


def keys(model: type[BaseModel]) -> dict[str, Any]:
    """The fields of ``model`` that a study file may write (those its JSON Schema shows)."""
    shown = model.model_json_schema(by_alias=False).get("properties", {})
    return {k: f for k, f in model.model_fields.items() if k in shown}


def _default(field: Any) -> str:
    if field.is_required():
        return "required"
    value = field.get_default(call_default_factory=True)
    if value is None or value == {}:
        return "-"
    if isinstance(value, BaseModel):
        return "-"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, tuple):
        value = list(value)
    return f"`{value!r}`".replace("'", '"')


def reference_markdown() -> str:
    """The reference table of docs/studies.md: every key of every table, its type, default and meaning."""
    lines = ["| key | type | default | meaning |", "| --- | --- | --- | --- |"]
    for table, model in TABLES.items():
        header = f"[[{table}]]" if table in ARRAYS else f"[{table}]"
        for key, field in keys(model).items():
            kind = type_name(field.annotation)
            lines.append(f"| `{header} {key}` | {kind} | {_default(field)} | {field.description or ''} |")
    return "\n".join(lines) + "\n"

"""`TrainConfig`: the settings of a residual training, one pydantic model for Python and the study's ``[train]``.

Every field is checked by its type here; a bad value is a `ConfigError` that names the field
(``[train] history (TrainConfig.history) must be an integer >= 0 ...``). Nested in the study schema
(`hocbf.study.schema.TrainTable`), the same checks give pydantic's errors, which the study turns into
``FILE:LINE: train.history: ...``.
"""
from __future__ import annotations

import difflib
import math
import numbers
import re
from collections.abc import Callable
from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError, WithJsonSchema, model_validator

from hocbf.errors import ConfigError
from hocbf.residual import ORDERS

from .margin import POLICIES, SCOPES
from .mlp import ACTIVATIONS, DTYPES
from .targets import AUTO, METHODS, Differentiator

MARGINS = ("conformal", "off")


def _refuse(value: Any, want: str) -> None:
    raise ValueError(f"must be {want}, got {value!r}")


def _number(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _integral(value: Any, low: float = -math.inf) -> bool:
    """Whether ``value`` is a whole number ``>= low`` (an ``int``, or a whole ``float`` as a sweep gives)."""
    return _number(value) and math.isfinite(value) and int(value) == value and value >= low


def _whole(low: int, note: str = "", optional: bool = False) -> Any:
    """An integer ``>= low`` (`_integral`); ``optional``: or ``None``."""
    want = f"an integer >= {low}{note}"

    def check(value: Any) -> int | None:
        if value is None and optional:
            return None
        if not _integral(value, low):
            _refuse(value, want)
        return int(value)

    return Annotated[int | None if optional else int, BeforeValidator(check),
                     WithJsonSchema({"type": "integer", "minimum": low})]


def _real(want: str, ok: Callable[[float], bool], optional: bool = False, **schema: float) -> Any:
    """A finite number that passes ``ok`` (named ``want`` in errors); ``optional``: or ``None``."""

    def check(value: Any) -> float | None:
        if value is None and optional:
            return None
        if _number(value) and not math.isfinite(value):
            raise ValueError(f"must be finite, got {value!r}")
        if not _number(value) or not ok(value):
            _refuse(value, want)
        return float(value)

    return Annotated[float | None if optional else float, BeforeValidator(check),
                     WithJsonSchema({"type": "number", **schema})]


def _one_of(options: tuple[str, ...]) -> Any:
    """One of the strings ``options``."""

    def check(value: Any) -> str:
        if not isinstance(value, str) or value not in options:
            _refuse(value, f"one of {options}")
        return value

    return Annotated[Literal[options], BeforeValidator(check)]


def _typed(kind: type, want: str, json: dict[str, Any]) -> Any:
    """A value of Python type ``kind`` (``str`` or ``bool``: no conversion, ``1`` is not ``true``)."""

    def check(value: Any) -> Any:
        if not isinstance(value, kind):
            _refuse(value, want)
        return value

    return Annotated[kind, BeforeValidator(check), WithJsonSchema(json)]


def _widths(value: Any) -> tuple[int, ...]:
    if not isinstance(value, (list, tuple)) or not value or not all(_integral(w, 1) for w in value):
        _refuse(value, "a non-empty list of widths >= 1")
    return tuple(int(w) for w in value)


def _window(value: Any) -> int | str | None:
    if value is None or value == AUTO:
        return value
    if not _integral(value, 1):
        _refuse(value, f'an integer >= 1 or "{AUTO}" (the savgol half-width)')
    return int(value)


def _devices(value: Any) -> int | str:
    if isinstance(value, str):
        return value
    if not _integral(value):
        _refuse(value, 'an integer, "auto" or a list such as "0,1"')
    return int(value)


Count = _whole(1)
Positive = _real("a number > 0", lambda v: v > 0, exclusiveMinimum=0)
NonNegative = _real("a number >= 0", lambda v: v >= 0, minimum=0)
Fraction = _real("in (0, 1)", lambda v: 0 < v < 1, exclusiveMinimum=0, exclusiveMaximum=1)
Text = _typed(str, "a string", {"type": "string"})
Widths = Annotated[tuple[int, ...], BeforeValidator(_widths),
                   WithJsonSchema({"type": "array", "items": {"type": "integer", "minimum": 1}, "minItems": 1})]
Window = Annotated[int | Literal["auto"] | None, BeforeValidator(_window),
                   WithJsonSchema({"anyOf": [{"type": "integer", "minimum": 1}, {"const": AUTO}]})]
Devices = Annotated[int | str, BeforeValidator(_devices), WithJsonSchema({"type": ["integer", "string"]})]


class TrainConfig(BaseModel):
    """Settings of a residual training (the defaults are the paper's experiment: 40 trajectories, 2×200 tanh).

    Rollouts: ``trajectories`` in ``rounds`` batches; fitting: ``epochs`` per round over the whole buffer with
    Adam and a cosine decay; targets by ``diff_method``; the margin ``"conformal"`` (calibrated on held-out
    rows, `hocbf.learning.margin`) or ``"off"`` (the paper); ``ensemble = K > 1`` networks whose spread makes
    the margin locally adaptive (`hocbf.learning.ensemble`). Each field says what it does (``hocbf schema
    --markdown`` lists them as the ``[train]`` keys). Build one with keywords; ``model_copy(update=...)``
    changes some, ``model_dump(mode="json")`` is the plain dict a checkpoint keeps (``TrainConfig(**d)``
    rebuilds it).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    trajectories: Count = Field(40, description="real-system rollouts in all (calib_fraction of them held out)")
    rounds: Count = Field(4, description="Algorithm 1 in rounds (at most trajectories): roll out under the "
                                         "current residuals, append, refit")
    steps: Count = Field(1000, description="steps of dt per rollout at most (a study: [integration] steps); a "
                                           "rollout's rows stop where it got away")
    dt: Positive = Field(0.2, description="the step (a study: [integration] dt)")
    exploration_std: NonNegative = Field(0.3, description="Gaussian noise on the nominal control, times each "
                                                          "input's half-range where the system has an input box")
    hidden: Widths = Field(
        (200, 200), description="the hidden widths: one network's budget (an ensemble's members: hidden/√K each)")
    activation: _one_of(tuple(sorted(ACTIVATIONS))) = Field("tanh", description="of the hidden layers")
    dtype: _one_of(tuple(sorted(DTYPES))) = Field("float32", description="of the networks")
    epochs: Count = Field(20, description="passes over the whole buffer per round (more on a small buffer: "
                                          "min_steps)")
    min_steps: Count = Field(300, description="optimizer steps per round at least")
    batch_size: Count = Field(1024, description="rows per optimizer step")
    lr: Positive = Field(5e-3, description="Adam's learning rate, decayed (cosine) to lr·min_lr_ratio")
    weight_decay: NonNegative = Field(0.0, description="Adam's weight decay")
    min_lr_ratio: _real("in [0, 1]", lambda v: 0 <= v <= 1, minimum=0, maximum=1) = Field(
        0.01, description="the learning rate's floor, a fraction of lr")
    orders: _one_of(ORDERS) = Field("all", description='the orders learned: "all" or the "top" one (a study: '
                                                       "set per method)")
    margin: _one_of(MARGINS) = Field("conformal", description='"conformal" (calibrated) or "off" (the paper; a '
                                                              "study: set per method)")
    margin_quantile: Fraction = Field(0.95, description="the coverage the conformal margin is calibrated to")
    margin_near: _real("in (0, 1]", lambda v: 0 < v <= 1, exclusiveMinimum=0, maximum=1) = Field(
        0.25, description="the fraction of held-out rows nearest the boundary that calibrate it")
    margin_scope: _one_of(SCOPES) = Field("trajectory", description="a calibration score per held-out "
                                                                    "trajectory, or per row")
    margin_policy: _one_of(POLICIES) = Field("warn", description="a margin short of its coverage warns, or "
                                                                 "raises")
    calib_fraction: _real("in (0, 1): held-out trajectories are needed for the RMSE and the margin",
                          lambda v: 0 < v < 1, exclusiveMinimum=0, exclusiveMaximum=1) = Field(
        0.25, description="the trajectories held out for the RMSE (and the margin, with calib_rollouts = 0)")
    calib_rollouts: _whole(0, " (0: calibrate on the held-out share of the training rounds)") = Field(
        20, description="fresh rollouts under the final filter that calibrate the margin (runs of one filter "
                        "are exchangeable; 20 reach the 95% quantile)")
    ensemble: _whole(1, " (the ensemble size)") = Field(
        5, description="networks whose spread s(x) makes the margin κ·s(x) and turns the remainder off where "
                       "the data is thin; 1: one network, a constant margin")
    margin_kappa: _real("a number > 0 (the margin is κ times the ensemble's spread), or absent to calibrate it",
                        lambda v: v > 0, optional=True, exclusiveMinimum=0) = Field(
        None, description="κ of the ensemble's margin κ·s(x); absent: calibrated")
    diff_method: _one_of(METHODS) = Field("central", description="targets by an interpolating stencil, or "
                                                                 "Savitzky-Golay (a noisy plant's default)")
    diff_step: Count = Field(1, description="the stencil's spacing in samples")
    diff_window: Window = Field(
        AUTO, description='the savgol half-width, or "auto": chosen from the noise level')
    diff_degree: _whole(1, optional=True) = Field(None, description="the savgol degree (>= r); absent: r + 1")
    history: _whole(0, " (the past measured states and inputs the residual takes)") = Field(
        0, description="k > 0: the residual also takes the last k measured states and inputs (HistoryResidual)")
    capacity: Count = Field(1_000_000, description="rows the replay buffer keeps")
    seed: _whole(0) = Field(0, description="seeds the rollouts, the held-out split and the networks (a study: "
                                           "[study] seed)")
    accelerator: Text = Field("cpu", description='Lightning\'s accelerator: "cpu", "gpu", "auto", ...')
    devices: Devices = Field(1, description='Lightning\'s devices: a count, -1 (all), "auto" or a list such as "0,1"')
    strategy: Text = Field("auto", description='Lightning\'s strategy (several devices: "ddp_spawn")')
    num_threads: _whole(1, optional=True) = Field(1, description="torch threads while training (None: as is)")
    progress: _typed(bool, "true or false", {"type": "boolean"}) = Field(False, description="Lightning's "
                                                                                            "progress bar")

    def __init__(self, **settings: Any) -> None:
        try:
            super().__init__(**settings)
        except ValidationError as exc:
            raise ConfigError(_named(exc)) from None

    # nested in another model (the study's [train]) pydantic validates without this __init__: its errors stay
    # pydantic's, for the outer model to name the file, line and key
    __init__.__pydantic_base_init__ = True  # type: ignore[attr-defined]

    @model_validator(mode="after")
    def _rounds(self) -> TrainConfig:
        if self.rounds > self.trajectories:
            raise ValueError(f"@rounds: cannot exceed trajectories ({self.trajectories}), got {self.rounds}")
        return self

    def differentiator(self) -> Differentiator:
        """The target differentiation settings."""
        return Differentiator(self.diff_method, self.diff_step, self.diff_window, self.diff_degree)


def _named(exc: ValidationError) -> str:
    """The first error of ``exc`` as ``[train] KEY (TrainConfig.KEY) must be ...``."""
    error = exc.errors(include_url=False)[0]
    key = ".".join(str(part) for part in error["loc"])
    if error["type"] == "extra_forbidden":
        near = difflib.get_close_matches(key, list(TrainConfig.model_fields), n=1)
        hint = f" (did you mean {near[0]!r}?)" if near else ""
        return f"TrainConfig got an unknown setting {key!r}{hint}; it takes {', '.join(TrainConfig.model_fields)}"
    reason = str(error["ctx"]["error"]) if error["type"] == "value_error" else error["msg"]
    blamed = re.match(r"^@(\w+): (.*)$", reason, re.S)
    if blamed:
        key, reason = blamed.groups()
    return f"[train] {key} (TrainConfig.{key}) {reason}"

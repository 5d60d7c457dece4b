"""Wrappers any `Plant` takes: measurement noise and delay (and a predictor of it), a first-order actuator lag,
an additive disturbance."""
from __future__ import annotations

import math
import numbers
from collections import deque
from collections.abc import Sequence

import torch
from torch import Tensor

from ..errors import ConfigError
from ..system import System
from .base import Plant
from .drifted import Drifted
from .model import rk4_step

Std = float | Sequence[float]


def _std(name: str, value: Std, n: int, signed: bool = False) -> Tensor:
    """``value`` (a number or one per state entry) as ``(n,)`` float64; a negative or non-finite one is refused."""
    vals = [value] * n if isinstance(value, numbers.Real) else list(value)
    if len(vals) != n or not all(isinstance(v, numbers.Real) and not isinstance(v, bool) for v in vals):
        raise ConfigError(f"plant {name} must be a number or {n} numbers (one per state entry), got {value!r}")
    if any(not math.isfinite(v) or (not signed and v < 0) for v in vals):
        want = "finite" if signed else "finite and >= 0"
        raise ConfigError(f"plant {name} must be {want}, got {value!r}")
    return torch.tensor([float(v) for v in vals], dtype=torch.float64)


class Wrapper(Plant):
    """A plant around ``inner``: everything it does not change is the inner plant's."""

    def __init__(self, inner: Plant) -> None:
        self.inner = inner
        self.state_dim, self.control_dim, self.seed = inner.state_dim, inner.control_dim, inner.seed

    def reset(self, x0: Tensor, t0: float = 0.0) -> Tensor:
        return self.inner.reset(x0, t0)

    def step(self, u: Tensor, dt: float) -> Tensor:
        return self.inner.step(u, dt)

    def disturb(self, dx: Tensor) -> None:
        self.inner.disturb(dx)

    @property
    def state(self) -> Tensor:
        return self.inner.state

    @property
    def t(self) -> Tensor:
        return self.inner.t

    @property
    def model(self) -> System | None:
        return self.inner.model

    @property
    def name(self) -> str:
        return self.inner.name

    def _generator(self, salt: int) -> torch.Generator:
        return torch.Generator().manual_seed(self.seed * 7919 + salt)


class MeasurementNoise(Wrapper):
    """``y = x + ε``, ``ε ~ N(0, diag(std²))`` drawn anew each measurement (``std``: a number or one per entry)."""

    def __init__(self, inner: Plant, std: Std) -> None:
        super().__init__(inner)
        self.std = _std("noise_std", std, inner.state_dim)

    def _noisy(self, y: Tensor) -> Tensor:
        # drawn and scaled in place in one buffer: the numbers of a torch.randn per step, bit for bit, at half
        # its cost (a fused addcmul would round differently)
        eps = self._eps.normal_(generator=self._gen)
        return y + (eps.mul_(self._scale) if eps.dtype == y.dtype else eps.to(y.dtype) * self._scale)

    def reset(self, x0: Tensor, t0: float = 0.0) -> Tensor:
        self._gen = self._generator(1)
        y = self.inner.reset(x0, t0)
        self._eps = torch.empty(y.shape, dtype=torch.float64)
        self._scale = self.std.to(y.dtype)
        return self._noisy(y)

    def step(self, u: Tensor, dt: float) -> Tensor:
        return self._noisy(self.inner.step(u, dt))


class MeasurementDelay(Wrapper):
    """The measurement ``k`` steps old: ``y_j = y^inner_{max(j − k, 0)}``."""

    def __init__(self, inner: Plant, steps: int) -> None:
        super().__init__(inner)
        if isinstance(steps, bool) or not isinstance(steps, numbers.Integral) or steps < 0:
            raise ConfigError(f"plant delay must be an integer number of steps >= 0, got {steps!r}")
        self.steps = int(steps)

    def reset(self, x0: Tensor, t0: float = 0.0) -> Tensor:
        y = self.inner.reset(x0, t0)
        # a ring of the last k+1 measurements, filled as they come (a delay longer than the run costs nothing)
        self._first, self._past = y, deque([y], maxlen=self.steps + 1)
        return y

    def step(self, u: Tensor, dt: float) -> Tensor:
        self._past.append(self.inner.step(u, dt))  # drops the oldest once full
        return self._past[0] if len(self._past) == self._past.maxlen else self._first


class DelayPredictor(MeasurementDelay):
    """The measurement ``k`` steps old advanced ``k`` steps by ``model`` (RK4) with the commands sent since:
    ``ŷ_j = Φ_model(y_{j−k}; u_{j−k}, …, u_{j−1})``, a Smith predictor of the current state.

    What a controller with a known sensor delay computes from its own commands (the first ``k`` steps advance
    ``y_0`` by the commands sent so far). Where ``model`` is the plant's dynamics the prediction is the state;
    otherwise its error is the model's, over ``k`` steps, and the learned remainder sees it on the predicted
    states (``docs/learning.md``: a delayed state paired with the current input leaves the input gain
    unidentifiable; a predicted one pairs the input with the state it acts on).
    """

    def __init__(self, inner: Plant, steps: int, model: System) -> None:
        super().__init__(inner, steps)
        if model.state_dim != inner.state_dim or model.control_dim != inner.control_dim:
            raise ConfigError(f"the delay predictor's model {model.name!r} has {model.state_dim} states and "
                              f"{model.control_dim} inputs, plant {inner.name!r} {inner.state_dim} and "
                              f"{inner.control_dim}")
        self.predictor = model

    def reset(self, x0: Tensor, t0: float = 0.0) -> Tensor:
        self._sent: deque[tuple[Tensor, float]] = deque(maxlen=self.steps)  # the commands since the measurement
        return super().reset(x0, t0)

    def step(self, u: Tensor, dt: float) -> Tensor:
        y = super().step(u, dt)
        if not self.steps:
            return y
        self._sent.append((u.clone(), dt))
        t = self.inner.t - sum(h for _, h in self._sent)  # when y was measured
        for u_k, h in self._sent:
            y = rk4_step(self.predictor, y, t, u_k, h)
            t = t + h
        return y


class ActuatorLag(Wrapper):
    """A first-order lag ``τ u̇_a = u − u_a`` (``u_a = 0`` at reset), exact over each held step."""

    def __init__(self, inner: Plant, tau: float) -> None:
        super().__init__(inner)
        if not isinstance(tau, numbers.Real) or not math.isfinite(tau) or tau <= 0:
            raise ConfigError(f"plant lag (the actuator time constant) must be a number > 0, got {tau!r}")
        self.tau = float(tau)

    def reset(self, x0: Tensor, t0: float = 0.0) -> Tensor:
        self._ua = torch.zeros(x0.shape[0], self.control_dim, dtype=x0.dtype)
        return self.inner.reset(x0, t0)

    def step(self, u: Tensor, dt: float) -> Tensor:
        # the lagged input at the end of the step, held over it (zero-order hold of the filtered command)
        self._ua = self._ua + (1.0 - math.exp(-dt / self.tau)) * (u - self._ua)
        return self.inner.step(self._ua, dt)

    @property
    def model(self) -> System | None:
        return None


class Disturbance(Wrapper):
    """After each step ``x += bias·dt + process_std·√dt·N(0, I)`` (a constant drift and Brownian process noise)."""

    def __init__(self, inner: Plant, bias: Std = 0.0, process_std: Std = 0.0) -> None:
        super().__init__(inner)
        self.bias = _std("bias", bias, inner.state_dim, signed=True)
        self.process_std = _std("process_std", process_std, inner.state_dim)

    def reset(self, x0: Tensor, t0: float = 0.0) -> Tensor:
        self._gen = self._generator(2)
        y = self.inner.reset(x0, t0)
        self._w = torch.empty(y.shape, dtype=torch.float64)  # drawn in place: the stream of a randn per step
        return y

    def step(self, u: Tensor, dt: float) -> Tensor:
        self.inner.step(u, dt)
        x = self.inner.state
        w = self._w.normal_(generator=self._gen).to(x.dtype)
        self.inner.disturb(self.bias.to(x.dtype) * dt + self.process_std.to(x.dtype) * math.sqrt(dt) * w)
        return self.inner.state

    @property
    def model(self) -> System | None:
        """The inner model with the drift ``bias`` (`Drifted`; the process noise, like measurement noise, is not in it)."""
        model = self.inner.model
        if model is None or not bool(self.bias.any()):
            return model
        return Drifted(model, self.bias)


def wrap(plant: Plant, noise_std: Std = 0.0, delay: int = 0, lag: float = 0.0, bias: Std = 0.0,
         process_std: Std = 0.0, predictor: System | None = None) -> Plant:
    """``plant`` with the wrappers whose settings are not off, input side first: lag, disturbance, noise, delay
    (with ``predictor``, a model: the delayed measurement advanced to the present, `DelayPredictor`)."""
    zero = lambda v: isinstance(v, numbers.Real) and v == 0  # noqa: E731 - a list of zeros is still checked
    if not (isinstance(lag, numbers.Real) and lag == 0):
        plant = ActuatorLag(plant, lag)
    if not (zero(bias) and zero(process_std)):
        plant = Disturbance(plant, bias, process_std)
    if not zero(noise_std):
        plant = MeasurementNoise(plant, noise_std)
    if not (isinstance(delay, numbers.Integral) and not isinstance(delay, bool) and delay == 0):
        plant = MeasurementDelay(plant, delay) if predictor is None else DelayPredictor(plant, delay, predictor)
    return plant

"""The one rollout: a policy on a `Plant`, fed its measurements, judged on its true states (`simulate_plant`).

`hocbf.simulate` is this loop on the model plant. A plant may offer a rollout of its own
(`Plant.fused_rollout`: the model plant hands a fast filter's fused C loop over); the step loop
runs wherever it offers none.
"""
from __future__ import annotations

import functools
import math
import numbers
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields, replace
from typing import Literal

import torch
from torch import Tensor

from ..barrier import Barrier
from ..errors import ConfigError, NonFiniteError, ShapeError
from ..qp import OPTIMAL
from ..residual import observe_histories, start_histories
from ..system import System
from .base import Plant
from .model import ModelPlant, rk4_step
from .recompute import recompute

Policy = Callable[[Tensor, Tensor], Tensor]


@dataclass
class Trajectory:
    """A batch of rollouts: ``t: (T+1,)``, ``x: (B, T+1, n)``, ``u: (B, T, m)``,
    ``h: (B, T+1, q)`` (or ``None``), per state ``safe, reached_goal: (B,)`` bool,
    ``min_h: (B,)``, ``steps, infeasible: (B,)`` int; ``tol`` is the safety tolerance; ``h_names``
    names the q columns of ``h`` (a vector barrier gives several: ``box[x_max]``)."""

    t: Tensor
    x: Tensor
    u: Tensor
    h: Tensor | None
    safe: Tensor
    min_h: Tensor
    reached_goal: Tensor
    steps: Tensor
    infeasible: Tensor
    tol: float = 0.0
    h_names: tuple[str, ...] = ()

    @property
    def batch(self) -> int:
        return self.x.shape[0]

    @property
    def safe_rate(self) -> float:
        return float(self.safe.double().mean())

    def safe_within(self, tol: float) -> Tensor:
        """``min h >= −tol`` per state: ``(B,)`` bool."""
        return self.min_h >= -tol


@dataclass
class Recorder:
    """The buffers a batched rollout fills: ``xs: (B, T+1, n)``, ``us: (B, T, m)``, ``hs: (B, T+1, q)``
    (``None`` without barriers), per state ``active, reached: (B,)`` bool, ``n_steps, infeasible: (B,)``
    int and ``min_h: (B,)`` (`observe` replaces it, the fast path's loop updates it in place)."""

    xs: Tensor
    us: Tensor
    hs: Tensor | None
    active: Tensor
    reached: Tensor
    n_steps: Tensor
    infeasible: Tensor
    min_h: Tensor

    @classmethod
    def start(cls, x: Tensor, steps: int, m: int, q: int) -> Recorder:
        """Empty buffers for ``steps`` steps from ``x: (B, n)`` (recorded as the first state)."""
        (B, n), dtype = x.shape, x.dtype
        rec = cls(torch.empty(B, steps + 1, n, dtype=dtype), torch.zeros(B, steps, m, dtype=dtype),
                  torch.empty(B, steps + 1, q, dtype=dtype) if q else None, torch.ones(B, dtype=torch.bool),
                  torch.zeros(B, dtype=torch.bool), torch.zeros(B, dtype=torch.long), torch.zeros(B, dtype=torch.long),
                  torch.full((B,), float("inf"), dtype=dtype))
        rec.xs[:, 0] = x
        return rec

    def observe(self, k: int, x: Tensor, t: Tensor, barriers: Sequence[Barrier],
                goal: Callable[[Tensor], Tensor] | None, stop_on_goal: bool) -> None:
        """Record step ``k`` at the states ``x: (B, n)``: the barriers' rows, ``min h`` and the goal."""
        if barriers:
            h = barrier_values(barriers, x, t)
            self.hs[:, k] = h
            # out of place, on a copy of `active` (changed in place later): a differentiable rollout's graph keeps
            # each step's min_h and mask
            self.min_h = torch.where(self.active.clone(), torch.minimum(self.min_h, h.min(1).values), self.min_h)
        if goal is not None:
            self.reached |= goal(x) & self.active
            if stop_on_goal:
                self.active &= ~self.reached

    def trajectory(self, t0: float, dt: float, T: int, tol: float, h_names: Sequence[str] = ()) -> Trajectory:
        """The `Trajectory` of the first ``T`` steps (``h_names``: the columns of ``h``)."""
        B, dtype = self.xs.shape[0], self.xs.dtype
        barriers = self.hs is not None
        min_h = self.min_h if barriers else torch.full((B,), float("nan"), dtype=dtype)
        return Trajectory(
            t=t0 + dt * torch.arange(T + 1, dtype=dtype), x=self.xs[:, : T + 1], u=self.us[:, :T],
            h=self.hs[:, : T + 1] if barriers else None,
            safe=min_h >= -tol if barriers else torch.ones(B, dtype=torch.bool), min_h=min_h,
            reached_goal=self.reached, steps=self.n_steps, infeasible=self.infeasible, tol=tol, h_names=tuple(h_names))


def barrier_values(barriers: Sequence[Barrier], x: Tensor, t: Tensor) -> Tensor:
    """Every barrier's rows at ``x: (B, n)`` side by side: ``(B, q)`` (a vector barrier gives several)."""
    return torch.cat([bar.h(x, t).reshape(x.shape[0], -1) for bar in barriers], 1)


def barrier_names(barriers: Sequence[Barrier], x: Tensor, t: Tensor) -> list[str]:
    """The names of the columns of `barrier_values` (one call of each ``h`` at ``x``)."""
    names = []
    for bar in barriers:
        h = bar.h(x, t)
        names += bar.row_names(h.shape[1] if h.dim() == 2 else None)
    return names


@dataclass
class PlantTrajectory(Trajectory):
    """A `Trajectory` of true states plus what the policy saw: ``y: (B, T+1, n)`` measured states, ``h_y``
    the barriers at them (or ``None``) and ``nonfinite: (B,)`` bool, rollouts the plant lost (NaN) partway."""

    y: Tensor | None = None
    h_y: Tensor | None = None
    nonfinite: Tensor | None = None

    def measured(self) -> Trajectory:
        """The same rollouts as the controller measured them (what learning may use)."""
        return replace(self, x=self.y, h=self.h_y)

    def of_states(self) -> Trajectory:
        """The plain `Trajectory` of the true states (what `hocbf.simulate` returns)."""
        return Trajectory(**{f.name: getattr(self, f.name) for f in fields(Trajectory)})


def check_steps(what: str, dt: float, steps: int) -> None:
    """Refuse a time step that is not ``0 < dt < inf`` or a step count that is not an integer ``>= 0``."""
    if not 0 < dt < math.inf or isinstance(steps, bool) or not isinstance(steps, numbers.Integral) or steps < 0:
        raise ConfigError(f"{what} needs a time step dt > 0 and an integer steps >= 0, got dt={dt!r}, steps={steps!r}")


def filter_of(policy: Policy):
    """``policy`` when it is a safety filter (``filter`` and ``cbfs``: its QP statuses are counted), else ``None``."""
    return policy if hasattr(policy, "filter") and hasattr(policy, "cbfs") else None


#: what ``differentiable`` may be: no graph, the graph of every step, or the graph recomputed per segment
Differentiable = bool | Literal["checkpoint"]
#: one step of the plant: ``(x, t, u) → (x_next, y_next)``, the true state and the measurement, ``(B, n)`` each
Advance = Callable[[Tensor, Tensor, Tensor], tuple[Tensor, Tensor]]


def simulate_plant(plant: Plant, policy: Policy, x0: Tensor, dt: float, steps: int, t0: float = 0.0,
                   barriers: Sequence[Barrier] | None = None, goal: Callable[[Tensor], Tensor] | None = None,
                   stop_on_goal: bool = False, tol: float = 0.0, check_start: bool = True, *,
                   on_nonfinite: Literal["freeze", "raise"] = "freeze",
                   differentiable: Differentiable = False) -> PlantTrajectory:
    """Roll ``policy(y, t)`` out on ``plant`` from ``x0: (B, n)`` for ``steps`` steps of ``dt``: the policy sees the
    measurements ``y``, safety and the goal are judged on the true states.

    ``policy`` is any ``(y, t) → u``; a `SafetyFilter`'s QP statuses are counted per state, and ``barriers``
    default to its own. With ``stop_on_goal`` a state freezes once ``goal(x)`` holds, and the loop ends when every
    state has. A rollout whose plant state turns NaN/inf is frozen at its last finite state and marked in
    ``nonfinite`` (``on_nonfinite="freeze"``), or raises `NonFiniteError` naming it (``"raise"``: `hocbf.simulate`).
    Where the plant offers a rollout of its own (`Plant.fused_rollout`) that runs instead, with the same numbers;
    the model plant's (a fast filter's fused C loop) raises on NaN/inf either way.

    A rollout is data: it runs without autograd, and a filter in it runs its generated code. With
    ``differentiable=True`` it keeps the graph through every step (the plant's step, the filter, a learned
    residual), so that ``traj.x``, ``traj.u``, ``traj.h`` and ``traj.min_h`` can be backpropagated to ``x0``,
    run-time parameters and weights that require grad: the filter then runs autodiff, no fused rollout is used,
    and memory grows linearly with ``steps``. ``differentiable="checkpoint"`` gives the same numbers and
    gradients with less memory (`recompute`, a checkpoint that lets the filter's `torch.func` jets run): the graph
    keeps the state at the start of each segment of `segment_length` ``= ⌈√steps⌉`` steps, and the backward pass
    runs each segment again, so the saved graph holds one state per segment instead of every step's jets and
    QPs, and the backward pass holds one segment's graph at a time, for one more forward pass of compute.
    Gradients reach ``x0`` and every leaf tensor the policy reads that requires grad (run-time parameters,
    weights, and through them what was computed from leaves before the rollout). A segment run twice must give
    the same steps: it needs the model plant (`ModelPlant`, what `hocbf.simulate` rolls out on), no residual with
    a history, and a policy that is a function of ``(y, t)`` (torch's random state is replayed) whose parameters
    do not change before the backward pass.
    """
    check_differentiable("simulate_plant", differentiable)
    with torch.enable_grad() if differentiable else torch.no_grad():
        return _rollout(plant, policy, x0, dt, steps, t0, barriers, goal, stop_on_goal, tol, check_start,
                        on_nonfinite, differentiable)


def check_differentiable(what: str, differentiable: object) -> None:
    """Refuse a ``differentiable`` that is not ``False``, ``True`` or ``"checkpoint"``, naming the three."""
    if not (isinstance(differentiable, bool) or (isinstance(differentiable, str) and differentiable == "checkpoint")):
        raise ConfigError(f"{what}: differentiable must be False (no graph), True (the graph of every step) or "
                          "'checkpoint' (the graph recomputed in segments of about sqrt(steps) steps), got "
                          f"{differentiable!r}")


def segment_length(steps: int) -> int:
    """The steps of one checkpointed segment: ``⌈√steps⌉`` (at least 1), so that segments and steps per segment,
    what the saved graph and the recomputed one hold, are about equal."""
    return max(1, math.isqrt(max(steps - 1, 0)) + 1)


def _check_checkpoint(plant: Plant, policy: Policy) -> None:
    """Refuse a checkpointed rollout whose steps are not functions of the state (a stateful plant or residual)."""
    if not isinstance(plant, ModelPlant) or type(plant).step is not ModelPlant.step:
        raise ConfigError(f"simulate_plant: differentiable='checkpoint' runs each segment's steps again in the "
                          f"backward pass and needs a plant whose step is a function of its state (ModelPlant, what "
                          f"hocbf.simulate rolls out on); plant {plant.name!r} may keep state of its own (noise draws, "
                          "delays, lags): use differentiable=True")
    if any(getattr(res, "history", 0) for res in getattr(policy, "residuals", None) or [] if res is not None):
        raise ConfigError("simulate_plant: differentiable='checkpoint' runs each segment's steps again in the "
                          "backward pass, and a residual with a history (history > 0) keeps state of its own between "
                          "steps: use differentiable=True")


@dataclass
class _End:
    """Where `_Loop.run` stopped: the state ``x``, measurement ``y``, time ``t``, the steps ``T`` it ran, whether
    the measurement is still the state (``exact``), the rollouts lost (``bad: (B,)``) and the measurements
    ``ys`` and barriers at them ``hs_y`` (``None`` while exact)."""

    x: Tensor
    y: Tensor
    t: Tensor
    T: int
    exact: bool
    bad: Tensor
    ys: Tensor | None = None
    hs_y: Tensor | None = None


@dataclass
class _Loop:
    """What every step of one rollout shares (the policy, its filter or ``None``, the barriers, the goal, the rule
    for NaN/inf, ``dt`` and the model's ``name`` for errors); `run` steps it."""

    policy: Policy
    filt: object
    barriers: list[Barrier]
    goal: Callable[[Tensor], Tensor] | None
    stop_on_goal: bool
    on_nonfinite: str
    dt: float
    name: str

    def run(self, rec: Recorder, n: int, advance: Advance, x: Tensor, y: Tensor, t: Tensor, exact: bool,
            k0: int = 0) -> _End:
        """Up to ``n`` steps of ``advance`` from ``x, y: (B, n_x)`` at ``t: (B,)``, recorded in ``rec`` from its
        index 0 (step ``k0`` of the rollout, for errors); it stops early once no state is active."""
        barriers, policy, filt = self.barriers, self.policy, self.filt
        ys = hs_y = None  # the measurements and the barriers at them, once they differ from the states
        bad = torch.zeros(x.shape[0], dtype=torch.bool)
        T = n
        for k in range(n + 1):
            rec.observe(k, x, t, barriers, self.goal, self.stop_on_goal)
            active = rec.active
            if not exact and ys is None:
                ys, hs_y = rec.xs.clone(), None if rec.hs is None else rec.hs.clone()
            if ys is not None:
                ys[:, k] = y
                if barriers:
                    hs_y[:, k] = barrier_values(barriers, y, t)
            if k == n or not bool(active.any()):
                T = k
                break
            if filt is not None:
                result = filt.filter(y, t)
                u = result.u
                rec.infeasible += ((result.status != OPTIMAL) & active).long()
            else:
                u = policy(y, t)
            observe_histories(policy, y, u)
            x_next, y_next = advance(x, t, u)
            exact = exact and y_next is x_next
            finite = torch.isfinite(x_next).all(1) if y_next is x_next else (
                torch.isfinite(x_next).all(1) & torch.isfinite(y_next).all(1))
            lost = active & ~finite
            if self.on_nonfinite == "raise" and bool(lost.any()):
                i = int(torch.nonzero(lost)[0])
                raise NonFiniteError(f"simulation of {self.name} became NaN/inf at step {k0 + k}, state {i} "
                                     f"(x = {x[i].tolist()}, u = {u[i].tolist()}): check f, g and the policy")
            bad |= lost
            active &= ~lost
            on = active[:, None].clone()  # its own tensor: autograd keeps it, and `active` changes in place
            x = torch.where(on, x_next, x)
            y = x if exact else torch.where(on, y_next, y)
            rec.n_steps += active.long()
            rec.us[:, k] = torch.where(on, u, rec.us[:, k])
            t = t + self.dt
            rec.xs[:, k + 1] = x
        return _End(x, y, t, T, exact, bad, ys, hs_y)


def _checkpointed(loop: _Loop, rec: Recorder, steps: int, model: System, x: Tensor, t: Tensor) -> _End:
    """`_Loop.run` on ``model``'s RK4 in segments of `segment_length` steps, each through `recompute`: autograd
    keeps a segment's first state and ``min h`` and runs its steps again in the backward pass."""
    dt, m, q = loop.dt, rec.us.shape[2], 0 if rec.hs is None else rec.hs.shape[2]

    def advance(x: Tensor, t: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        x_next = rk4_step(model, x, t, u, dt)  # what ModelPlant.step does, as a function of the state
        return x_next, x_next

    def segment(x: Tensor, min_h: Tensor, *, t: Tensor, active: Tensor, reached: Tensor, k0: int, n: int) -> tuple:
        seg = Recorder.start(x, n, m, q)
        seg.min_h, seg.active, seg.reached = min_h.clone(), active.clone(), reached.clone()  # run changes them
        end = loop.run(seg, n, advance, x, x, t, True, k0)
        return (end.x, seg.xs, seg.us, seg.hs, seg.min_h), (end.t, end.T, end.bad, seg.active, seg.reached,
                                                            seg.n_steps, seg.infeasible)

    length, k0 = segment_length(steps), 0
    bad = torch.zeros(x.shape[0], dtype=torch.bool)
    while True:
        n = min(length, steps - k0)
        run = functools.partial(segment, t=t, active=rec.active, reached=rec.reached, k0=k0, n=n)
        (x, xs, us, hs, rec.min_h), (t, T, lost, rec.active, rec.reached, n_steps, infeasible) = recompute(
            run, x, rec.min_h)
        rec.xs[:, k0 + 1: k0 + T + 1] = xs[:, 1: T + 1]
        rec.us[:, k0: k0 + T] = us[:, :T]
        if hs is not None:
            rec.hs[:, k0: k0 + T + 1] = hs[:, : T + 1]
        rec.n_steps += n_steps
        rec.infeasible += infeasible
        bad |= lost
        k0 += T
        if T < n or k0 == steps:  # every state stopped, or the last step
            return _End(x, x, t, k0, True, bad)


def _rollout(plant: Plant, policy: Policy, x0: Tensor, dt: float, steps: int, t0: float,
             barriers: Sequence[Barrier] | None, goal: Callable[[Tensor], Tensor] | None, stop_on_goal: bool,
             tol: float, check_start: bool, on_nonfinite: str, differentiable: Differentiable) -> PlantTrajectory:
    """The body of `simulate_plant`, in the autograd mode it chose."""
    if not isinstance(x0, Tensor) or x0.ndim != 2 or x0.shape[1] != plant.state_dim:
        raise ShapeError(f"x0 must be a float tensor of shape (B, {plant.state_dim}) for plant {plant.name!r}")
    check_steps("simulate_plant", dt, steps)
    if on_nonfinite not in ("freeze", "raise"):
        raise ConfigError(f"simulate_plant on_nonfinite must be 'freeze' or 'raise', got {on_nonfinite!r}")
    checkpointed = differentiable == "checkpoint"
    if checkpointed:
        _check_checkpoint(plant, policy)
    filt = filter_of(policy)
    if barriers is None and filt is not None:
        barriers = [cbf.barrier for cbf in filt.cbfs]
    barriers = list(barriers or [])
    B = x0.shape[0]
    fused = None if differentiable else plant.fused_rollout(policy, x0, dt, barriers)
    if fused is not None:
        traj = fused.simulate(x0, steps, t0, barriers, goal, stop_on_goal, tol, check_start)
        plant.reset(traj.x[:, -1], float(traj.t[-1]))  # the plant ends where its rollout did
        return PlantTrajectory(**vars(traj), y=traj.x, h_y=traj.h, nonfinite=torch.zeros(B, dtype=torch.bool))
    y = plant.reset(x0, t0)
    exact = y is plant.state  # the plant measures its state itself (the model plant): y is x, stored once
    x, t = plant.state.clone(), plant.t.clone()
    y = x if exact else y
    if filt is not None and check_start:
        filt.check_start(y, t)
    names = barrier_names(barriers, x, t) if barriers else []
    rec = Recorder.start(x, steps, plant.control_dim, len(names))
    start_histories(policy, y)
    loop = _Loop(policy, filt, barriers, goal, stop_on_goal, on_nonfinite, dt,
                 plant.model.name if plant.model is not None else plant.name)
    if checkpointed:
        end = _checkpointed(loop, rec, steps, plant.model, x, t)
    else:
        def advance(x: Tensor, t: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
            y_next = plant.step(u, dt)
            return plant.state, y_next
        end = loop.run(rec, steps, advance, x, y, t, exact)
    traj = rec.trajectory(t0, dt, end.T, tol, names)
    if checkpointed:
        plant.reset(traj.x[:, -1], float(traj.t[-1]))  # the plant ends where its rollout did
    ys, hs_y, T = end.ys, end.hs_y, end.T
    return PlantTrajectory(**vars(traj), y=traj.x if ys is None else ys[:, : T + 1],
                           h_y=traj.h if ys is None or hs_y is None else hs_y[:, : T + 1], nonfinite=end.bad)

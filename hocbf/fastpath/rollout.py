"""A rollout under a fast filter: the filter, the real system's RK4 step and the bookkeeping in C.

`simulate_fused` is the model plant's rollout (`hocbf.simulate`, `hocbf.plant.ModelPlant.fused_rollout`)
for a filter with a fused step, with the same semantics
(zero-order hold, goal freezing, per-state counters, the same errors); only the nominal
controller, jets, chains, QP and RK4 run as one generated loop over states, and the per-step
bookkeeping as two more C calls. The goal test stays in torch, and so does a learned residual whose
network is not fused into the kernel (`network`).
"""
from __future__ import annotations

import ctypes
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from ..barrier import Barrier
from ..errors import NonFiniteError
from ..goal import BoxGoal
from ..plant.model import rk4_step
from ..plant.rollout import Recorder, Trajectory, barrier_values
from ..system import System
from .cbuild import BuildError
from .codegen import Layout, StepSpec, c_kernel
from ..errors import FastPathWarning
from .result import raise_if_infeasible
from .program import TraceError
from .trace import trace

if TYPE_CHECKING:
    from .filter import FastFilter


@dataclass
class FusedStep:
    """The compiled filter + RK4 step of one (filter, real system, ``dt``), with its output layout."""

    fast: FastFilter
    system: System
    dt: float
    compiled: Any
    spec: StepSpec
    layout: Layout
    fn: Callable[..., int]
    record: Callable[..., None]
    commit: Callable[..., int]
    box_goal: Callable[..., int]

    def run(self, x: Tensor, t: Tensor, out: Tensor) -> int:
        """Fill ``out: (B, width)`` with one row per state (see `Layout`); the C kernel's code."""
        extra = self.fast._extra_inputs(self.compiled, x, t) if self.extra else ()
        return self.fn(x.shape[0], x.data_ptr(), t.data_ptr(), *[e.data_ptr() for e in extra], out.data_ptr())

    def simulate(self, x0: Tensor, steps: int, t0: float, barriers: Sequence[Barrier],
                 goal: Callable[[Tensor], Tensor] | None, stop_on_goal: bool, tol: float,
                 check_start: bool) -> Trajectory:
        """`hocbf.simulate` of this step's filter on its system (the `hocbf.accelerator.FusedRollout` seam)."""
        return simulate_fused(self, self.system, x0, self.dt, steps, t0, barriers, goal, stop_on_goal, tol,
                              check_start)

    @property
    def extra(self) -> bool:
        """Whether torch computes inputs per step (a residual, an untraceable controller)."""
        return len(self.spec.arguments) > 2


def fused_step(fast: FastFilter, system: System, dt: float) -> FusedStep | None:
    """The fused step of ``fast`` on the real ``system`` (cached), or ``None`` where there is none."""
    compiled = fast._ensure()
    if compiled is None or compiled.c is None or compiled.spec.qp is None:
        return None
    spec = compiled.spec
    if system.state_dim != spec.n or system.control_dim != spec.m:
        return None
    key = (compiled.stamp, id(system), type(system), tuple(system._params.items()), float(dt))
    if key in fast._rollouts:
        return fast._rollouts[key]
    try:
        rk4 = trace(lambda x, t, u: (rk4_step(system, x, t, u, dt),), {"x": spec.n, "t": 0, "u": spec.m}, ["x_next"])
        fn = c_kernel(spec, compiled.step, rk4)
    except (TraceError, BuildError) as exc:
        warnings.warn(f"hocbf fast rollout off for {system!r}: {exc}; the filter and RK4 run apart",
                      FastPathWarning, stacklevel=3)
        fast._rollouts[key] = None
        return None
    lib = fn._hocbf_lib
    record, commit = lib.hocbf_record, lib.hocbf_commit
    record.argtypes = [ctypes.c_int64] * 2 + [ctypes.c_void_p] + [ctypes.c_int64] * 2 + [ctypes.c_void_p] * 2 + \
        [ctypes.c_int64, ctypes.c_void_p]
    record.restype = None
    commit.argtypes = [ctypes.c_int64] * 3 + [ctypes.c_void_p] + [ctypes.c_int64] * 4 + [ctypes.c_void_p] * 3 + \
        [ctypes.c_int64, ctypes.c_void_p, ctypes.c_int64, ctypes.c_void_p, ctypes.c_void_p]
    commit.restype = ctypes.c_int64
    box_goal = lib.hocbf_box_goal
    box_goal.argtypes = [ctypes.c_int64] * 2 + [ctypes.c_void_p, ctypes.c_int64] + [ctypes.c_void_p] * 5 + \
        [ctypes.c_int64]
    box_goal.restype = ctypes.c_int64
    step = FusedStep(fast, system, float(dt), compiled, spec, spec.layout(True), fn, record, commit, box_goal)
    fast._rollouts[key] = step
    return step


def simulate_fused(step: FusedStep, system: System, x0: Tensor, dt: float, steps: int, t0: float,
                   barriers: Sequence[Barrier], goal: Callable[[Tensor], Tensor] | None, stop_on_goal: bool,
                   tol: float, check_start: bool) -> Trajectory:
    """`hocbf.simulate` of the fast filter ``step.fast`` on ``system`` (the filter's own barriers)."""
    fast, lay = step.fast, step.layout
    B, n = x0.shape
    m, q, W = step.spec.m, step.spec.q, lay.width
    dtype = torch.float64
    x = x0.to(dtype).clone().contiguous()
    t = torch.full((B,), float(t0), dtype=dtype)
    if check_start:
        fast.check_start(x, t)
    rec = Recorder.start(x, steps, m, q)
    xs, us, hs, active, reached, n_steps, infeasible, min_h = (
        rec.xs, rec.us, rec.hs, rec.active, rec.reached, rec.n_steps, rec.infeasible, rec.min_h)
    T = steps
    off_h, off_u, off_s, off_x = (lay.offset(k) for k in ("h", "u", "status", "x_next"))
    xs_stride, us_stride, hs_stride = (steps + 1) * n, steps * m, (steps + 1) * q
    ptr = {name: v.data_ptr() for name, v in (("x", x), ("xs", xs), ("us", us), ("hs", hs), ("active", active),
                                              ("n_steps", n_steps), ("infeasible", infeasible), ("min_h", min_h))}
    raise_infeasible = getattr(fast.solver, "policy", "slack") == "raise"
    box = _box_goal(goal)
    if box is not None:
        ptr.update(pos=box[0].data_ptr(), center=box[1].data_ptr(), half=box[2].data_ptr(), reached=reached.data_ptr())
    buffer = torch.empty(B, W, dtype=dtype)
    for k in range(steps + 1):
        out, bad = (buffer, step.run(x, t, buffer)) if k < steps else (None, 0)
        if out is not None and bad < 0:
            step.record(B, q, out.data_ptr(), W, off_h, ptr["active"], ptr["hs"] + 8 * k * q, hs_stride, ptr["min_h"])
        else:  # the last state, or a non-finite constraint: h as `simulate` computes it
            h = barrier_values(barriers, x, t)
            hs[:, k] = h
            min_h.copy_(torch.where(active, torch.minimum(min_h, h.min(1).values), min_h))
        if box is not None:
            any_active = step.box_goal(B, n, ptr["x"], len(box[0]), ptr["pos"], ptr["center"], ptr["half"],
                                       ptr["active"], ptr["reached"], int(stop_on_goal)) > 0
        else:
            if goal is not None:
                reached |= goal(x) & active
                if stop_on_goal:
                    active &= ~reached
            any_active = bool(active.any())
        if k == steps or not any_active:
            T = k
            break
        if bad >= 0:  # the autodiff filter raises the error that names the state (or returns finite rows)
            result = fast.source._filter_autodiff(x, t)
            out = _unfused_row(step, result, system, x, t, dt)
        elif raise_infeasible:
            raise_if_infeasible(out[:, off_s].to(torch.int64), B)
        nonfinite = step.commit(B, n, m, out.data_ptr(), W, off_u, off_s, off_x, ptr["active"], ptr["x"],
                                ptr["xs"] + 8 * (k + 1) * n, xs_stride, ptr["us"] + 8 * k * m, us_stride,
                                ptr["n_steps"], ptr["infeasible"])
        if nonfinite >= 0:
            u = out[nonfinite, off_u:off_u + m]
            raise NonFiniteError(f"simulation of {system.name} became NaN/inf at step {k}, state {nonfinite} "
                                 f"(x = {x[nonfinite].tolist()}, u = {u.tolist()}): check f, g and the policy")
        t.add_(dt)
    return rec.trajectory(t0, dt, T, tol, fast.source.row_names)


def _box_goal(goal: Callable[[Tensor], Tensor] | None) -> tuple[Tensor, Tensor, Tensor] | None:
    """A `BoxGoal`'s ``(position, center, half_width)`` as C arrays (``None`` for any other goal)."""
    if type(goal) is not BoxGoal:
        return None
    pos = torch.tensor(goal.position, dtype=torch.int64)
    return pos, goal.center.to(torch.float64).contiguous(), goal.half_width.to(torch.float64).contiguous()


def _unfused_row(step: FusedStep, result, system: System, x: Tensor, t: Tensor, dt: float) -> Tensor:
    """A state row built from an autodiff filter result and a torch RK4 step."""
    lay = step.layout
    out = torch.zeros(x.shape[0], lay.width, dtype=torch.float64)
    out[:, lay.offset("u"):lay.offset("u") + step.spec.m] = result.u
    out[:, lay.offset("status")] = result.status.to(torch.float64)
    out[:, lay.offset("x_next"):] = rk4_step(system, x, t, result.u, dt)
    return out

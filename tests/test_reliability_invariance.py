"""Invariance: with the model right the filter keeps the safe set (min h >= -1e-9) on a random sample of closed
loops; with an input bound too tight, every infeasible step is reported and the policies do what they say."""
from __future__ import annotations

import math
import re

import pytest
import torch

import hocbf
from hocbf import HOCBF, RELAXED, OPTIMAL, InfeasibleError, SafetyFilter, simulate
from hocbf.qp import QPProblem

F64 = torch.float64
TOL = 1e-9


def uniform(gen: torch.Generator, lo: float, hi: float) -> float:
    return lo + (hi - lo) * float(torch.rand(1, generator=gen, dtype=F64))


def random_closed_loop(seed: int, system: str, barrier: str):
    """A seeded random (system, barrier, gains) closed loop and starts inside every HOCBF set ``C_j``."""
    gen = torch.Generator().manual_seed(seed)
    u = lambda lo, hi: uniform(gen, lo, hi)  # noqa: E731
    if system == "unicycle":  # the input box off: the constraint row alone is always feasible (a != 0)
        sys = hocbf.make_system("unicycle", r=u(0.05, 0.15), L=u(0.05, 0.15), u=u(0.5, 1.5), control_bounds=None)
    else:
        sys = hocbf.make_system("double-integrator", mass=u(0.5, 2.0), drag=u(0.0, 0.5), control_bounds=None)
    if barrier == "circle":
        bar = hocbf.make_barrier("circle", center=(u(-0.5, 0.5), u(-0.5, 0.5)), radius=u(0.5, 1.5))
    elif barrier == "ellipse":
        bar = hocbf.make_barrier("ellipse", center=(u(-0.5, 0.5), u(-0.5, 0.5)), axes=(u(0.5, 1.5), u(0.5, 1.5)),
                                 angle=u(0.0, math.pi))
    else:
        bar = hocbf.make_barrier("moving-circle", center=(u(-2.0, -1.0), u(-0.5, 0.5)),
                                 velocity=(u(0.0, 0.1), u(-0.05, 0.05)), radius=u(0.3, 0.8))
    p1, p2 = u(0.3, 3.0), u(0.3, 3.0)
    if seed % 3 == 2:  # a nonlinear chain (cubic alpha_1), not an ECBF
        cbf = HOCBF(bar, sys, alphas=["cubic", "linear"], c=[p1, p2])
    else:
        cbf = HOCBF.exponential(bar, sys, K=[p1 * p2, p1 + p2])
    ctrl = hocbf.make_controller("go-to-goal", system=sys, goal=(2.5, 2.5))
    p = -2.5 + 1.5 * torch.rand(32, 2, generator=gen, dtype=F64)
    if system == "unicycle":
        rest = torch.atan2(2.5 - p[:, 1:], 2.5 - p[:, :1]) + 0.3 * torch.randn(32, 1, generator=gen, dtype=F64)
    else:
        rest = 0.3 * torch.randn(32, 2, generator=gen, dtype=F64)
    x0 = torch.cat([p, rest], 1)
    inside = (cbf.psi(x0, torch.zeros(len(x0), dtype=F64)) > 0).all(1)
    return sys, cbf, ctrl, x0[inside]


#: 8 random loops: every system with every barrier, two ECBFs with a cubic-chain variant among them
CASES = [(seed, system, barrier) for seed, (system, barrier) in enumerate(
    [(s, b) for s in ("unicycle", "double-integrator") for b in ("circle", "ellipse", "moving-circle")] * 2)][:8]


def flow_min_h(system, policy, barrier, x0: torch.Tensor, dt: float, steps: int) -> float:
    """``min h`` along the closed loop ``x' = f + g·policy(x, t)``, the policy evaluated at every RK4 stage (the
    continuous-time loop the HOCBF guarantee is about, to RK4's accuracy; `simulate` holds ``u`` over a step)."""
    x, t = x0.clone(), torch.zeros(len(x0), dtype=F64)
    field = lambda x, t: system.dynamics(x, t, policy(x, t))  # noqa: E731
    low = barrier.h(x, t)
    for _ in range(steps):
        k1 = field(x, t)
        k2 = field(x + dt / 2 * k1, t + dt / 2)
        k3 = field(x + dt / 2 * k2, t + dt / 2)
        k4 = field(x + dt * k3, t + dt)
        x, t = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4), t + dt
        low = torch.minimum(low, barrier.h(x, t))
    return float(low.min())


@pytest.mark.parametrize("seed, system, barrier", CASES, ids=[f"{s}-{b}-{i}" for i, s, b in CASES])
def test_nominal_closed_loop_stays_safe(seed, system, barrier):
    sys, cbf, ctrl, x0 = random_closed_loop(seed, system, barrier)
    assert len(x0) >= 8  # the sample is not empty
    filt = SafetyFilter(sys, [cbf], ctrl, solver="closed-form", fast=True)
    dt, steps = (0.1, 250) if system == "unicycle" else (0.05, 250)
    assert flow_min_h(sys, filt, cbf.barrier, x0, dt, steps) >= -TOL
    traj = simulate(sys, filt, x0, dt, steps, check_start=False)
    assert int(traj.infeasible.sum()) == 0
    zoh = float(traj.min_h.min())
    if zoh < -TOL:
        # zero-order hold: the constraint holds at the samples only, so h may dip by O(dt) (a unicycle sliding
        # along an ellipse: -7e-6 at dt = 0.1); the dip must shrink with the step, or it is not the sampling
        finer = float(simulate(sys, filt, x0, dt / 2, 2 * steps, check_start=False).min_h.min())
        assert -TOL > finer > zoh and -finer <= 0.6 * -zoh, (zoh, finer)
    # the filter did work: unfiltered, the same starts come closer (most of them collide)
    bare = simulate(sys, ctrl, x0, dt, steps, barriers=[cbf.barrier])
    assert float(bare.min_h.min()) < zoh


def test_two_barriers_with_the_autodiff_filter_stay_safe():
    """The double integrator between a static and a moving obstacle, several rows, an exact QP, no fast path."""
    sys = hocbf.make_system("double-integrator", mass=1.3, drag=0.2, control_bounds=None)
    bars = [hocbf.make_barrier("circle", center=(0.0, 0.0), radius=0.8),
            hocbf.make_barrier("moving-circle", center=(-1.0, 1.2), velocity=(0.05, -0.08), radius=0.4)]
    cbfs = [HOCBF.exponential(bars[0], sys, K=[1.0, 2.5]), HOCBF(bars[1], sys, alphas=["cubic", "linear"], c=[1.0, 2.0])]
    ctrl = hocbf.make_controller("go-to-goal", system=sys, goal=(2.0, 2.0))
    gen = torch.Generator().manual_seed(7)
    x0 = torch.cat([-2.5 + torch.rand(24, 2, generator=gen, dtype=F64), torch.zeros(24, 2, dtype=F64)], 1)
    t0 = torch.zeros(24, dtype=F64)
    x0 = x0[(cbfs[0].psi(x0, t0) > 0).all(1) & (cbfs[1].psi(x0, t0) > 0).all(1)]
    traj = simulate(sys, SafetyFilter(sys, cbfs, ctrl, solver="active-set"), x0, 0.05, 150, check_start=False)
    assert int(traj.infeasible.sum()) == 0
    assert float(traj.h.min()) >= -TOL
    assert float(simulate(sys, ctrl, x0, 0.05, 150, barriers=bars).min_h.min()) < 0  # unfiltered: a collision


# --- a bad input bound: infeasible steps reported, policies applied ---------------------------------------

def tight_setup(policy: str, solver: str = "closed-form"):
    """The paper's unicycle with |ω| <= 0.01: it cannot turn away from the obstacle in time."""
    sys = hocbf.make_system("unicycle", control_bounds=((-0.01,), (0.01,)))
    circle = hocbf.make_barrier("circle", center=(0.0, 0.0), radius=1.5)
    cbf = HOCBF.exponential(circle, sys, K=[1.0, 6.0])
    ctrl = hocbf.make_controller("go-to-goal", system=sys, goal=(2.5, 2.5))
    gen = torch.Generator().manual_seed(3)
    p = -2.5 + torch.rand(8, 2, generator=gen, dtype=F64)
    x0 = torch.cat([p, torch.atan2(2.5 - p[:, 1:], 2.5 - p[:, :1])], 1)
    return sys, SafetyFilter(sys, [cbf], ctrl, solver=solver, policy=policy), x0


def relaxed_solution(k, a, b, lo, hi, rho):
    """``argmin ½(u−k)² + ½ρ(b − a u)²`` over ``[lo, hi]``: the slack QP of one row and one input when
    ``a u < b`` on the whole box (then the slack ``b − a u`` is active everywhere)."""
    return torch.clamp((k + rho * a * b) / (1 + rho * a * a), lo, hi)


@pytest.mark.parametrize("solver", ["closed-form", "active-set", "daqp", "piqp"])
def test_every_infeasible_step_is_reported_and_slack_relaxes_it(solver):
    sys, filt, x = tight_setup("slack", solver)
    lo, hi = (v.item() for v in sys.bounds(x))
    rho = filt.solver.slack_weight
    t = torch.zeros(len(x), dtype=F64)
    counted = torch.zeros(len(x), dtype=torch.long)
    checked = 0
    for step in range(60):
        res = filt.filter(x, t)
        a, b, k = res.a[:, 0, 0], res.b[:, 0], res.u_nominal[:, 0]
        best = torch.maximum(a * lo, a * hi)  # the most a·u can be on the box
        clear = (best - b).abs() > 1e-7  # away from the feasibility boundary, where rounding decides
        assert torch.equal(res.status[clear] == RELAXED, (best < b)[clear]), step
        assert bool(((res.u[:, 0] >= lo - 1e-9) & (res.u[:, 0] <= hi + 1e-9)).all())  # the box stays hard
        ok = res.status == OPTIMAL
        assert bool((a[ok] * res.u[ok, 0] >= b[ok] - 1e-7).all())
        bad = res.status == RELAXED
        if bool(bad.any()):  # the slack QP's solution, not some other fallback
            want = relaxed_solution(k[bad], a[bad], b[bad], lo, hi, rho)
            torch.testing.assert_close(res.u[bad, 0], want, atol=1e-6, rtol=0)
            checked += int(bad.sum())
        counted += bad.long()
        x = hocbf.rk4_step(sys, x, t, res.u, 0.2)
        t = t + 0.2
    assert checked > 20  # the bound does bite
    _, fresh, x0 = tight_setup("slack", solver)
    traj = simulate(sys, fresh, x0, 0.2, 60, check_start=False)
    assert torch.equal(traj.infeasible, counted)  # the simulator counts exactly the infeasible steps, per state


def test_raise_policy_raises_at_the_first_infeasible_step_naming_the_states():
    sys, slack, x = tight_setup("slack")
    t = torch.zeros(len(x), dtype=F64)
    for step in range(100):
        res = slack.filter(x, t)
        if bool((res.status == RELAXED).any()):
            break
        x = hocbf.rk4_step(sys, x, t, res.u, 0.2)
        t = t + 0.2
    else:
        pytest.fail("the tight bound never made the QP infeasible")
    first = torch.nonzero(res.status == RELAXED).flatten().tolist()
    _, strict, x0 = tight_setup("raise")
    with pytest.raises(InfeasibleError, match=rf"{len(first)} of 8 .*states {re.escape(str(first))}"):
        simulate(sys, strict, x0, 0.2, step + 1, check_start=False)
    simulate(sys, strict, x0, 0.2, step, check_start=False)  # one step fewer: nothing infeasible yet, no error


def test_slack_with_several_rows_reports_per_state():
    """Two barriers and a tight box: the state rushing at an obstacle is infeasible and relaxed (box kept), the
    state at rest far from both is optimal, in the same batch."""
    sys = hocbf.make_system("double-integrator", control_bounds=((-0.05, -0.05), (0.05, 0.05)))
    bars = [hocbf.make_barrier("circle", center=(1.0, 0.0), radius=0.5),
            hocbf.make_barrier("circle", center=(-1.0, 0.0), radius=0.5)]
    cbfs = [HOCBF.exponential(b, sys, K=[1.0, 2.0]) for b in bars]
    ctrl = hocbf.make_controller("go-to-goal", system=sys, goal=(0.0, 2.0))
    # state 0: near the right obstacle, moving at it (ḧ + 2ḣ + h >= 0 needs a_x <= -0.13); state 1: at rest far away
    x = torch.tensor([[0.45, 0.0, 1.0, 0.0], [0.0, 3.0, 0.0, 0.0]], dtype=F64)
    t = torch.zeros(2, dtype=F64)
    for solver in ("active-set", "daqp", "piqp"):
        res = SafetyFilter(sys, cbfs, ctrl, solver=solver).filter(x, t)
        assert res.status.tolist() == [RELAXED, OPTIMAL], solver
        assert bool((res.u.abs() <= 0.05 + 1e-9).all())
        assert res.slack is not None and float(res.slack[0].max()) > 0 and float(res.slack[1].abs().max()) < 1e-7
    problem = QPProblem(res.u_nominal, res.a, res.b, *(v.expand(2, 2) for v in sys.bounds(x)))
    with pytest.raises(InfeasibleError, match=r"1 of 2 .*states \[0\]"):
        hocbf.make_solver("daqp", policy="raise")(problem)

"""The filter in the loop: the paper's experiment-1 geometry with the nominal model."""
from __future__ import annotations

import pytest
import torch
from conftest import paper_starts

import hocbf
from hocbf import HOCBF, BoxGoal, InfeasibleError, SafetyFilter, simulate

GOAL = BoxGoal((2.5, 2.5), 0.25)


def setup(unicycle, circle, solver="closed-form", policy="slack"):
    cbf = HOCBF.exponential(circle, unicycle, K=[1, 6])
    ctrl = hocbf.make_controller("go-to-goal", system=unicycle, goal=(2.5, 2.5))
    return SafetyFilter(unicycle, [cbf], ctrl, solver=solver, policy=policy), ctrl


def test_nominal_closed_loop_is_safe_and_reaches_goal(unicycle, circle):
    filt, ctrl = setup(unicycle, circle)
    x0 = paper_starts(50)
    traj = simulate(unicycle, filt, x0, dt=0.2, steps=1000, goal=GOAL, stop_on_goal=True)
    assert bool(traj.safe.all()), traj.min_h.min()
    assert bool(traj.reached_goal.all())
    assert float(traj.min_h.min()) >= 0.0
    assert traj.x.shape[0] == 50 and traj.h.shape[2] == 1 and traj.u.shape[2] == 1
    assert float(traj.u.abs().max()) <= 1.0 + 1e-12

    lo, hi = unicycle.bounds(x0)
    unfiltered = simulate(unicycle, lambda x, t: ctrl(x, t).clamp(lo, hi), x0, dt=0.2, steps=1000,
                          barriers=[circle], goal=GOAL, stop_on_goal=True)
    assert int((~unfiltered.safe).sum()) >= 40  # heading straight at the obstacle


def test_filter_result_fields(unicycle, circle):
    filt, _ = setup(unicycle, circle)
    x = paper_starts(7)
    res = filt.filter(x, torch.zeros(7, dtype=torch.float64))
    assert res.u.shape == (7, 1) and res.a.shape == (7, 1, 1) and res.b.shape == (7, 1) and res.h.shape == (7, 1)
    torch.testing.assert_close(res.h[:, 0], circle.h(x, torch.zeros(7, dtype=torch.float64)))
    assert bool((res.a[:, 0, 0] * res.u[:, 0] >= res.b[:, 0] - 1e-9).all() | (res.status == 1).any())


def test_infeasible_is_counted_and_raise_policy_raises(unicycle):
    tight = unicycle.with_params().with_params()
    tight.control_bounds = ((-0.01,), (0.01,))  # a bad input bound: cannot turn in time
    circle = hocbf.make_barrier("circle", center=(0, 0), radius=1.5)
    filt, _ = setup(tight, circle)
    x0 = paper_starts(10)
    traj = simulate(tight, filt, x0, dt=0.2, steps=200)
    assert int(traj.infeasible.sum()) > 0
    strict, _ = setup(tight, circle, policy="raise")
    with pytest.raises(InfeasibleError, match="infeasible"):
        simulate(tight, strict, x0, dt=0.2, steps=200)


def test_moving_obstacle_nominal_model_is_safe(unicycle):
    bar = hocbf.make_barrier("moving-circle", center=(-2.0, 0.0), velocity=(0.06, 0.0), radius=0.5)
    filt, _ = setup(unicycle, bar)
    traj = simulate(unicycle, filt, paper_starts(20), dt=0.2, steps=1000, goal=GOAL, stop_on_goal=True)
    assert float(traj.min_h.min()) >= 0.0 and bool(traj.reached_goal.all())


def test_start_outside_the_chain_sets_warns(unicycle, circle):
    fast = unicycle.with_params(u=10.0)
    cbf = HOCBF.exponential(circle, fast, K=[0.04, 0.4])
    filt = SafetyFilter(fast, [cbf], hocbf.make_controller("go-to-goal", system=fast))
    with pytest.warns(UserWarning, match="psi_1"):
        filt.check_start(paper_starts(5), torch.zeros(5, dtype=torch.float64))


def test_nan_dynamics_named(unicycle, circle):
    class Broken(type(unicycle)):
        def f(self, x, t):
            out = super().f(x, t)
            return out / (x[:, :1] > 0).to(x.dtype)  # inf once x <= 0

    sys = Broken()
    filt, _ = setup(unicycle, circle)
    with pytest.raises(hocbf.NonFiniteError, match="Unicycle|Broken"):
        simulate(sys, filt, paper_starts(3), dt=0.2, steps=10)

"""Property tests the core ones lack: the filter's QP on its real rows, minimal intervention, a zero residual in
the whole filter, the time-varying MIMO jet, order-3 chains, and the nominal model untouched by ``with_params``."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, assume, given, note, settings
from hypothesis import strategies as st
from reference_qp import solve as reference

import hocbf
from hocbf import HOCBF, RELAXED, OPTIMAL, Barrier, SafetyFilter, System, ZeroResidual

F64 = torch.float64
SETTINGS = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
coord = st.floats(-3.0, 3.0, allow_nan=False)
speed = st.floats(-1.5, 1.5, allow_nan=False)
positive = st.floats(0.2, 2.0, allow_nan=False)


@st.composite
def double_integrator_filters(draw):
    """A double integrator with a box, two static obstacles and a moving one (three rows), random gains."""
    sys = hocbf.make_system("double-integrator", mass=draw(positive), drag=draw(st.floats(0.0, 1.0)),
                            control_bounds=((-draw(positive),) * 2, (draw(positive),) * 2))
    bars = [hocbf.make_barrier("circle", center=(draw(coord), draw(coord)), radius=draw(st.floats(0.2, 1.0))),
            hocbf.make_barrier("ellipse", center=(draw(coord), draw(coord)), axes=(draw(positive), draw(positive))),
            hocbf.make_barrier("moving-circle", center=(draw(coord), draw(coord)), velocity=(draw(speed), draw(speed)),
                               radius=draw(st.floats(0.2, 1.0)))]
    p = [draw(positive) for _ in range(6)]
    cbfs = [HOCBF.exponential(bars[0], sys, K=[p[0] * p[1], p[0] + p[1]]),
            HOCBF(bars[1], sys, alphas="linear", c=p[2:4]),
            HOCBF.exponential(bars[2], sys, K=[p[4] * p[5], p[4] + p[5]])]
    ctrl = hocbf.make_controller("go-to-goal", system=sys, goal=(draw(coord), draw(coord)))
    note(f"bounds {sys.control_bounds}, barriers {bars}, goal {ctrl.goal.tolist()}")
    n = draw(st.integers(1, 6))
    x = torch.tensor(draw(st.lists(st.tuples(coord, coord, speed, speed), min_size=n, max_size=n)), dtype=F64)
    t = torch.tensor(draw(st.lists(st.floats(0.0, 10.0), min_size=n, max_size=n)), dtype=F64)
    # states in the safe set (h > 0 for every barrier), where the filter works. (Linear chains only: a cubic
    # alpha_1 far from a narrow ellipse asks for |u| ~ 1e4, and DAQP and PIQP then fail the relaxed QP, whose
    # slack cost is ~1e17: a named ConfigError, a limit of those backends, not checked here.)
    safe = torch.stack([bar.h(x, t) for bar in bars], 1).min(1).values > 0
    assume(bool(safe.any()))
    return sys, cbfs, ctrl, x[safe], t[safe]


@pytest.mark.slow
@SETTINGS
@given(double_integrator_filters(), st.sampled_from(["active-set", "daqp", "piqp"]))
def test_filter_solution_satisfies_every_row_it_reports_feasible(case, solver):
    sys, cbfs, ctrl, x, t = case
    res = SafetyFilter(sys, cbfs, ctrl, solver=solver).filter(x, t)
    lo, hi = (v.numpy() for v in sys.bounds(x))
    for i in range(len(x)):
        A, b, k, u = res.a[i].numpy(), res.b[i].numpy(), res.u_nominal[i].numpy(), res.u[i].numpy()
        scale = 1.0 + np.abs(b).max() + np.abs(A).max()
        assert (u >= lo - 1e-9).all() and (u <= hi + 1e-9).all()  # the box is hard, feasible or not
        ref = reference(k, A, b, lo, hi)
        if int(res.status[i]) == OPTIMAL:
            assert (A @ u - b).min() >= -1e-7 * scale, (solver, A @ u - b)
            if ref is not None:
                np.testing.assert_allclose(u, ref, atol=1e-5 * scale)
        else:
            assert int(res.status[i]) == RELAXED
            assert ref is None or (A @ ref - b).min() < 1e-6 * scale  # no point clearly satisfies every row
            assert float(res.slack[i].min()) >= -1e-9


@SETTINGS
@given(st.lists(st.tuples(coord, coord, st.floats(-math.pi, math.pi)), min_size=1, max_size=8),
       st.floats(0.05, 0.2), st.floats(0.05, 0.2), st.floats(0.3, 2.0), positive, positive, st.floats(0.05, 2.0))
def test_closed_form_filter_is_feasible_exactly_when_the_box_allows(states, r, L, u, p1, p2, bound):
    sys = hocbf.make_system("unicycle", r=r, L=L, u=u, control_bounds=((-bound,), (bound,)))
    cbf = HOCBF.exponential(hocbf.make_barrier("circle", center=(0.0, 0.0), radius=1.0), sys, K=[p1 * p2, p1 + p2])
    x = torch.tensor(states, dtype=F64)
    res = SafetyFilter(sys, [cbf], hocbf.make_controller("go-to-goal", system=sys)).filter(x, torch.zeros(len(x),
                                                                                                         dtype=F64))
    a, b, uu = res.a[:, 0, 0], res.b[:, 0], res.u[:, 0]
    best = a.abs() * bound  # the most a·u can be with |u| <= bound
    clear = (best - b).abs() > 1e-9 * (1 + b.abs())
    assert torch.equal((res.status == RELAXED)[clear], (best < b)[clear])
    ok = res.status == OPTIMAL
    assert bool((a[ok] * uu[ok] >= b[ok] - 1e-9 * (1 + b[ok].abs())).all())
    assert bool((uu.abs() <= bound).all())


@pytest.mark.slow
@SETTINGS
@given(double_integrator_filters())
def test_filter_leaves_a_safe_nominal_input_alone(case):
    sys, cbfs, ctrl, x, t = case
    for solver in ("active-set", "daqp", "piqp"):
        res = SafetyFilter(sys, cbfs, ctrl, solver=solver).filter(x, t)
        lo, hi = sys.bounds(x)
        k = res.u_nominal
        slack = ((res.a @ k[..., None])[..., 0] - res.b).min(1).values
        inside = (slack > 1e-6) & ((k > lo + 1e-6) & (k < hi - 1e-6)).all(1)  # k is strictly feasible
        torch.testing.assert_close(res.u[inside], k[inside], atol=1e-6, rtol=0)


@pytest.mark.slow
@SETTINGS
@given(double_integrator_filters())
def test_zero_residuals_give_the_nominal_filter_exactly(case):
    sys, cbfs, ctrl, x, t = case
    plain = SafetyFilter(sys, cbfs, ctrl, solver="active-set")
    zero = plain.with_residuals([ZeroResidual(c.relative_degree, sys.control_dim) for c in cbfs])
    a, b = plain.filter(x, t), zero.filter(x, t)
    for name in ("u", "status", "a", "b", "h"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name


@SETTINGS
@given(st.lists(st.tuples(coord, coord, speed, speed), min_size=1, max_size=8), st.floats(0.0, 20.0),
       positive, st.floats(0.0, 1.0), st.tuples(coord, coord), st.tuples(speed, speed), st.floats(0.2, 1.5),
       positive, positive)
def test_moving_obstacle_mimo_row_equals_closed_form(states, time, mass, drag, center, velocity, radius, p1, p2):
    x = torch.tensor(states, dtype=F64)
    t = torch.full((len(x),), time, dtype=F64)
    sys = hocbf.make_system("double-integrator", mass=mass, drag=drag)
    bar = hocbf.make_barrier("moving-circle", center=center, velocity=velocity, radius=radius)
    a, b = HOCBF.exponential(bar, sys, K=[p1 * p2, p1 + p2]).constraint(x, t)
    d = x[:, :2] - torch.tensor(center, dtype=F64) - t[:, None] * torch.tensor(velocity, dtype=F64)
    w = x[:, 2:] - torch.tensor(velocity, dtype=F64)  # the robot's velocity relative to the obstacle
    h = (d * d).sum(1) - radius**2
    hd = 2 * (d * w).sum(1)
    drift = 2 * (w * w).sum(1) - 2 * drag / mass * (d * x[:, 2:]).sum(1)
    torch.testing.assert_close(a, 2 * d / mass, atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(b, -(drift + (p1 + p2) * hd + p1 * p2 * h), atol=1e-9, rtol=1e-10)


class Chain3(System):
    """``x''' = k u`` on the first entry: relative degree 3 for ``h = x_0 − wall``."""

    state_dim, control_dim = 3, 1
    defaults = {"k": 1.0}

    def f(self, x, t):
        return torch.stack([x[:, 1], x[:, 2], torch.zeros_like(x[:, 0])], dim=-1)

    def g(self, x, t):
        return torch.cat([torch.zeros(len(x), 2, 1, dtype=x.dtype), torch.full((len(x), 1, 1), self.k, dtype=x.dtype)], 1)


class Wall(Barrier):
    def h(self, x, t):
        return x[:, 0] + 1.0


@SETTINGS
@given(st.lists(st.tuples(coord, coord, coord), min_size=1, max_size=8), positive, positive, positive, positive)
def test_order_three_chain_equals_the_ecbf(states, p1, p2, p3, k):
    """``(s + p1)(s + p2)(s + p3)``: the ECBF of its coefficients is the linear chain with c = (p1, p2, p3)."""
    x = torch.tensor(states, dtype=F64)
    t = torch.zeros(len(x), dtype=F64)
    sys = Chain3(k=k)
    K = [p1 * p2 * p3, p1 * p2 + p1 * p3 + p2 * p3, p1 + p2 + p3]  # k_0, k_1, k_2
    ecbf = HOCBF.exponential(Wall(), sys, K=K)
    chain = HOCBF(Wall(), sys, alphas="linear", c=[p1, p2, p3])
    assert ecbf.relative_degree == chain.relative_degree == 3
    for got, want in zip(ecbf.constraint(x, t), chain.constraint(x, t)):
        torch.testing.assert_close(got, want, atol=1e-9, rtol=1e-9)
    p, v, acc = x[:, 0] + 1, x[:, 1], x[:, 2]
    a, b = ecbf.constraint(x, t)
    torch.testing.assert_close(a[:, 0], torch.full_like(p, k), atol=1e-12, rtol=0)
    torch.testing.assert_close(b, -(K[2] * acc + K[1] * v + K[0] * p), atol=1e-9, rtol=1e-10)


@SETTINGS
@given(st.fixed_dictionaries({"mass": positive, "drag": st.floats(0.0, 1.0)}), positive)
def test_building_the_real_system_leaves_the_nominal_filter_alone(params, bound):
    nominal = hocbf.make_system("double-integrator", control_bounds=((-bound, -1.0), (bound, 1.0)))
    cbf = HOCBF.exponential(hocbf.make_barrier("circle", radius=0.7), nominal, K=[1.0, 3.0])
    x = torch.tensor([[1.0, -0.5, 0.3, 0.2], [-2.0, 1.0, -0.1, 0.4]], dtype=F64)
    t = torch.zeros(2, dtype=F64)
    before_rows, before = cbf.constraint(x, t), nominal.params
    real = nominal.with_params(**params)
    assert real is not nominal and nominal.params == before and real.params == {**before, **params}
    assert real.control_bounds == nominal.control_bounds == ((-bound, -1.0), (bound, 1.0))
    for got, want in zip(cbf.constraint(x, t), before_rows):
        assert torch.equal(got, want)
    torch.testing.assert_close(real.dynamics(x, t, torch.ones(2, 2, dtype=F64))[:, 2:],
                               (1.0 - params["drag"] * x[:, 2:]) / params["mass"])

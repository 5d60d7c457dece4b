"""Property tests over random states, parameters and gains (hypothesis)."""
from __future__ import annotations

import math

import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import hocbf
from hocbf import HOCBF, ZeroResidual

SETTINGS = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
coord = st.floats(-3.0, 3.0, allow_nan=False)
positive = st.floats(0.05, 2.0, allow_nan=False)


def batch(draw_states):
    return torch.tensor(draw_states, dtype=torch.float64)


@SETTINGS
@given(states=st.lists(st.tuples(coord, coord, st.floats(-math.pi, math.pi)), min_size=1, max_size=8),
       r=positive, L=positive, u=positive, k0=positive, k1=positive, radius=st.floats(0.1, 2.0))
def test_autodiff_row_equals_closed_form(states, r, L, u, k0, k1, radius):
    x = batch(states)
    sys = hocbf.make_system("unicycle", r=r, L=L, u=u)
    bar = hocbf.make_barrier("circle", center=(0.0, 0.0), radius=radius)
    # a linear chain with c = (k0, k1): ḧ + (k0 + k1)ḣ + k0 k1 h >= 0
    cbf = HOCBF(bar, sys, alphas="linear", c=[k0, k1], relative_degree=2)
    a, b = cbf.constraint(x, torch.zeros(len(x), dtype=torch.float64))
    X, Y, T = x.unbind(1)
    h = X**2 + Y**2 - radius**2
    hd = 2 * r * u * (X * torch.cos(T) + Y * torch.sin(T))
    torch.testing.assert_close(a[:, 0], 2 * r**2 * u * (Y * torch.cos(T) - X * torch.sin(T)) / L, atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(b, -(2 * (r * u) ** 2 + (k0 + k1) * hd + k0 * k1 * h), atol=1e-10, rtol=1e-10)


@SETTINGS
@given(states=st.lists(st.tuples(coord, coord, coord, coord), min_size=1, max_size=8),
       p1=positive, p2=positive, mass=positive, drag=st.floats(0.0, 1.0))
def test_chain_equals_ecbf(states, p1, p2, mass, drag):
    x = batch(states)
    sys = hocbf.make_system("double-integrator", mass=mass, drag=drag)
    bar = hocbf.make_barrier("ellipse", center=(0.5, -0.2), axes=(1.0, 0.6), angle=0.3)
    t = torch.zeros(len(x), dtype=torch.float64)
    ecbf = HOCBF.exponential(bar, sys, K=[p1 * p2, p1 + p2])
    chain = HOCBF(bar, sys, alphas="linear", c=[p2, p1])
    jet = ecbf.jet(x, t)
    a, b = ecbf.constraint(x, t)
    a2, b2 = chain.constraint(x, t)
    torch.testing.assert_close(a, a2, atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(b, b2, atol=1e-9, rtol=1e-9)
    torch.testing.assert_close(b, -(jet.drift + (p1 + p2) * jet.values[:, 1] + p1 * p2 * jet.values[:, 0]),
                               atol=1e-9, rtol=1e-9)


@SETTINGS
@given(states=st.lists(st.tuples(coord, coord, st.floats(-math.pi, math.pi)), min_size=1, max_size=8),
       t=st.floats(0.0, 20.0), c1=positive, c2=positive)
def test_zero_residual_gives_the_nominal_row_exactly(states, t, c1, c2):
    x = batch(states)
    tt = torch.full((len(x),), t, dtype=torch.float64)
    bar = hocbf.make_barrier("moving-circle", center=(-2.0, 0.0), velocity=(0.06, 0.0), radius=0.5)
    cbf = HOCBF(bar, hocbf.make_system("unicycle"), alphas=["cubic", "linear"], c=[c1, c2])
    a0, b0 = cbf.constraint(x, tt)
    a1, b1 = cbf.constraint(x, tt, ZeroResidual(2, 1))
    assert torch.equal(a0, a1) and torch.equal(b0, b1)


@SETTINGS
@given(params=st.fixed_dictionaries({"r": positive, "L": positive, "u": positive}))
def test_with_params_never_mutates(params):
    nominal = hocbf.make_system("unicycle")
    before = nominal.params
    real = nominal.with_params(**params)
    assert nominal.params == before
    assert real.params == {**before, **params}
    assert real.control_bounds == nominal.control_bounds

"""The autodiff jet and HOCBF chain against closed forms."""
from __future__ import annotations

import math

import pytest
import torch

import hocbf
from hocbf import HOCBF, Barrier, Cubic, System, ZeroResidual
from hocbf.errors import ConfigError, NonFiniteError, RelativeDegreeError, ShapeError


def states(rng, B=200, n=3, scale=2.0):
    return scale * torch.randn(B, n, generator=rng, dtype=torch.float64)


@pytest.mark.parametrize("params", [{}, {"r": 0.07}, {"L": 0.13}, {"u": 0.7}])
def test_unicycle_circle_ecbf_matches_closed_form(rng, circle, params):
    sys = hocbf.make_system("unicycle", **params)
    cbf = HOCBF.exponential(circle, sys, K=[1, 6])
    x = states(rng)
    t = torch.zeros(len(x), dtype=torch.float64)
    a, b = cbf.constraint(x, t)
    r, L, u = sys.r, sys.L, sys.u
    X, Y, T = x.unbind(1)
    h = X**2 + Y**2 - 1.5**2
    a_ref = 2 * r**2 * u * (Y * torch.cos(T) - X * torch.sin(T)) / L
    b_ref = -(2 * (r * u) ** 2 + 12 * r * u * (X * torch.cos(T) + Y * torch.sin(T)) + h)
    assert a.shape == (200, 1) and b.shape == (200,)
    torch.testing.assert_close(a[:, 0], a_ref, atol=1e-10, rtol=0)
    torch.testing.assert_close(b, b_ref, atol=1e-10, rtol=0)


def test_moving_circle_time_terms_match_closed_form(rng, unicycle):
    bar = hocbf.make_barrier("moving-circle", center=(-2.0, 0.0), velocity=(0.06, 0.02), radius=0.5)
    cbf = HOCBF.exponential(bar, unicycle, K=[1, 6])
    x = states(rng)
    t = 10 * torch.rand(len(x), generator=rng, dtype=torch.float64)
    a, b = cbf.constraint(x, t)
    s = unicycle.r * unicycle.u
    X, Y, T = x.unbind(1)
    dx, dy = X - (-2 + 0.06 * t), Y - 0.02 * t
    vx, vy = s * torch.cos(T) - 0.06, s * torch.sin(T) - 0.02
    h = dx**2 + dy**2 - 0.25
    hd = 2 * (dx * vx + dy * vy)
    a_ref = 2 * (dy * s * torch.cos(T) - dx * s * torch.sin(T)) * unicycle.r / unicycle.L
    b_ref = -(2 * (vx**2 + vy**2) + 6 * hd + h)
    torch.testing.assert_close(a[:, 0], a_ref, atol=1e-10, rtol=0)
    torch.testing.assert_close(b, b_ref, atol=1e-10, rtol=0)


def test_double_integrator_mimo_matches_closed_form(rng):
    sys = hocbf.make_system("double-integrator", mass=2.0, drag=0.3)
    bar = hocbf.make_barrier("circle", center=(0.5, -0.5), radius=1.0)
    cbf = HOCBF.exponential(bar, sys, K=[2, 3])
    x = states(rng, n=4)
    t = torch.zeros(len(x), dtype=torch.float64)
    a, b = cbf.constraint(x, t)
    p, v = x[:, :2] - torch.tensor([0.5, -0.5], dtype=torch.float64), x[:, 2:]
    h = (p * p).sum(1) - 1
    hd = 2 * (p * v).sum(1)
    a_ref = 2 * p / 2.0
    b_ref = -(2 * (v * v).sum(1) - 2 * 0.3 / 2.0 * (p * v).sum(1) + 3 * hd + 2 * h)
    assert a.shape == (200, 2)
    torch.testing.assert_close(a, a_ref, atol=1e-10, rtol=0)
    torch.testing.assert_close(b, b_ref, atol=1e-10, rtol=0)


def test_exponential_equals_linear_chain(rng, unicycle, circle):
    ecbf = HOCBF.exponential(circle, unicycle, K=[2, 3])  # s² + 3s + 2 = (s + 1)(s + 2)
    chain = HOCBF(circle, unicycle, alphas="linear", c=[1.0, 2.0])
    x = states(rng)
    t = torch.zeros(len(x), dtype=torch.float64)
    for got, want in zip(ecbf.constraint(x, t), chain.constraint(x, t)):
        torch.testing.assert_close(got, want, atol=1e-12, rtol=0)
    assert sorted(ecbf.c) == pytest.approx([1.0, 2.0])


class TripleIntegrator(System):
    """A user system written with only f, g and the class attributes (relative degree 3 for h = p)."""

    state_dim, control_dim = 3, 1
    defaults = {"k": 1.0}

    def f(self, x, t):
        return torch.stack([x[:, 1], x[:, 2], torch.zeros_like(x[:, 0])], dim=-1)

    def g(self, x, t):
        return torch.stack([torch.zeros_like(x[:, 0]), torch.zeros_like(x[:, 0]), self.k * torch.ones_like(x[:, 0])],
                           dim=-1).unsqueeze(-1)


class Wall(Barrier):
    """``h = p + 1`` (stay right of -1), with its own __init__."""

    def __init__(self, offset: float = 1.0):
        super().__init__()
        self.offset = offset

    def h(self, x, t):
        return x[:, 0] + self.offset


def test_relative_degree_detected(unicycle, circle):
    assert HOCBF.exponential(circle, unicycle, K=[1, 6]).relative_degree == 2
    assert HOCBF(Wall(), TripleIntegrator(), c=1.0).relative_degree == 3


def test_nonlinear_chain_order_three_matches_hand_derivation(rng):
    c1, c2, c3 = 0.5, 1.5, 2.0
    cbf = HOCBF(Wall(), TripleIntegrator(), alphas=[Cubic(), Cubic(), "linear"], c=[c1, c2, c3])
    x = states(rng, n=3, scale=0.7)
    t = torch.zeros(len(x), dtype=torch.float64)
    a, b = cbf.constraint(x, t)
    p, v, acc = x[:, 0] + 1, x[:, 1], x[:, 2]
    psi1 = v + c1 * p**3
    psi2 = acc + 3 * c1 * p**2 * v + c2 * psi1**3
    dpsi2 = c1 * (6 * p * v**2 + 3 * p**2 * acc) + 3 * c2 * psi1**2 * (acc + 3 * c1 * p**2 * v)  # without u
    torch.testing.assert_close(a[:, 0], torch.ones_like(p), atol=1e-12, rtol=0)
    torch.testing.assert_close(b, -(dpsi2 + c3 * psi2), atol=1e-10, rtol=1e-12)
    psi = cbf.psi(x, t)
    torch.testing.assert_close(psi, torch.stack([p, psi1, psi2], 1), atol=1e-10, rtol=1e-12)


def test_user_function_class_k_by_autodiff(rng, unicycle, circle):
    user = HOCBF(circle, unicycle, alphas=lambda s: s + s**3, c=[1.0, 2.0])
    x = states(rng)
    t = torch.zeros(len(x), dtype=torch.float64)
    a, b = user.constraint(x, t)
    jet = user.jet(x, t)
    h, hd, hdd = jet.values[:, 0], jet.values[:, 1], jet.drift
    psi1 = hd + (h + h**3)
    torch.testing.assert_close(b, -(hdd + (1 + 3 * h**2) * hd + 2 * (psi1 + psi1**3)), atol=1e-9, rtol=1e-12)


def test_zero_residual_is_nominal_exactly(rng, unicycle, circle):
    cbf = HOCBF.exponential(circle, unicycle, K=[1, 6])
    x = states(rng)
    t = torch.zeros(len(x), dtype=torch.float64)
    a0, b0 = cbf.constraint(x, t)
    a1, b1 = cbf.constraint(x, t, ZeroResidual(2, 1))
    assert torch.equal(a0, a1) and torch.equal(b0, b1)


def test_declared_relative_degree_must_match(unicycle, circle):
    circle.relative_degree = 1
    with pytest.raises(RelativeDegreeError, match="declares relative degree 1"):
        HOCBF(circle, unicycle)


def test_shape_errors_name_the_function(circle):
    class Bad(TripleIntegrator):
        def f(self, x, t):
            return x[:, :2]

    with pytest.raises(ShapeError, match=r"Bad.f\(x, t\).*expected \(64, 3\)"):
        HOCBF(Wall(), Bad())


def test_nan_in_user_function_is_named(rng, unicycle):
    class NanBarrier(Barrier):
        def h(self, x, t):
            return torch.sqrt(x[:, 0]) + x[:, 1] ** 2  # NaN for x < 0

    cbf = HOCBF(NanBarrier(), unicycle, relative_degree=2, samples=(torch.rand(8, 3, dtype=torch.float64) + 0.5,
                                                                    torch.zeros(8, dtype=torch.float64)))
    x = torch.tensor([[-1.0, 0.5, 0.1]], dtype=torch.float64)
    with pytest.raises(NonFiniteError, match="NanBarrier"):
        cbf.constraint(x, torch.zeros(1, dtype=torch.float64))


@pytest.mark.parametrize("K", [[1, -6], [-1, 1], [0, 1]])
def test_non_hurwitz_gain_refused(unicycle, circle, K):
    with pytest.raises(ConfigError, match="not Hurwitz"):
        HOCBF.exponential(circle, unicycle, K=K)


def test_nonpositive_c_refused(unicycle, circle):
    with pytest.raises(ConfigError, match="c_j must be > 0"):
        HOCBF(circle, unicycle, c=[1.0, 0.0])


def test_for_initial_set_puts_every_start_inside(unicycle, circle):
    from conftest import paper_starts

    x0 = paper_starts(50)
    t0 = torch.zeros(50, dtype=torch.float64)
    fast = unicycle.with_params(u=10.0)  # time rescaled 10x: with the same gains every start is outside C_2
    tight = HOCBF.exponential(circle, fast, K=[0.04, 0.4])
    assert bool((tight.psi(x0, t0)[:, 1] < 0).all())
    cbf = HOCBF.for_initial_set(circle, fast, "linear", x0, margin=0.05)
    assert bool((cbf.psi(x0, t0) > 0).all())
    assert all(c > 0 for c in cbf.c)


def test_complex_poles_use_the_ecbf_row(rng, unicycle, circle):
    cbf = HOCBF.exponential(circle, unicycle, K=[1, 1])  # s² + s + 1: complex poles
    x = states(rng)
    t = torch.zeros(len(x), dtype=torch.float64)
    jet = cbf.jet(x, t)
    a, b = cbf.constraint(x, t)
    torch.testing.assert_close(b, -(jet.drift + jet.values[:, 1] + jet.values[:, 0]), atol=1e-12, rtol=0)
    with pytest.raises(ConfigError, match="complex poles"):
        cbf.psi(x, t)


class ExactRemainder(hocbf.ResidualModel):
    """The remainder of ``true`` against ``nominal`` (two HOCBFs of one barrier), from their jets: what a perfect
    learner would return (``Δ_j`` of every order, ``Σ_r``)."""

    def __init__(self, nominal: HOCBF, true: HOCBF) -> None:
        super().__init__(nominal.relative_degree, nominal.system.control_dim)
        self.nominal, self.true = nominal, true

    def forward(self, x, t):
        a, b = self.nominal.jet(x, t), self.true.jet(x, t)
        r = self.relative_degree
        delta = torch.cat([(b.values - a.values)[:, 1:], (b.drift - a.drift)[:, None]], 1).reshape(-1, r)
        return hocbf.Remainder(delta, b.gain - a.gain)


@pytest.mark.parametrize("fast", [False, True])
def test_the_exact_remainder_makes_the_nominal_filter_the_oracle(fast):
    """Learned vs exact: the nominal chain corrected by the true system's remainder gives the true system's rows.
    The drift enters every order (a position bias makes ḣ differ, a velocity bias ḧ), so a remainder added with
    the wrong sign or at the wrong order changes the rows."""
    from hocbf.plant.drifted import Drifted

    nominal = hocbf.make_system("double-integrator")
    true = Drifted(nominal.with_params(mass=1.3), torch.tensor([0.2, -0.1, 0.3, 0.15], dtype=torch.float64))
    bar = hocbf.make_barrier("circle", center=(0.0, 0.0), radius=1.0)
    cbf, oracle_cbf = (HOCBF.exponential(bar, s, (1.0, 3.0)) for s in (nominal, true))
    ctrl = hocbf.make_controller("pd", system=nominal, goal=(2.5, 2.5), kp=0.5, kd=1.0)
    learned = hocbf.SafetyFilter(nominal, [cbf], ctrl, residuals=[ExactRemainder(cbf, oracle_cbf)], fast=fast)
    oracle = hocbf.SafetyFilter(true, [oracle_cbf], ctrl, fast=False)
    g = torch.Generator().manual_seed(0)
    x = torch.cat([-2.5 + 2 * torch.rand(64, 2, generator=g, dtype=torch.float64),
                   torch.rand(64, 2, generator=g, dtype=torch.float64)], 1)
    t = torch.zeros(64, dtype=torch.float64)
    got, want = learned.filter(x, t), oracle.filter(x, t)
    scale = float(want.b.abs().max())
    torch.testing.assert_close(got.a, want.a, rtol=1e-12, atol=1e-12 * scale)
    torch.testing.assert_close(got.b, want.b, rtol=1e-12, atol=1e-12 * scale)
    torch.testing.assert_close(got.u, want.u, rtol=1e-10, atol=1e-10)
    nominal_rows = hocbf.SafetyFilter(nominal, [cbf], ctrl, fast=False).filter(x, t)
    assert float((nominal_rows.b - want.b).abs().max()) > 1e-2 * scale  # the remainder matters here


def test_ecbf_sets_take_the_largest_pole_first():
    """K = [2, 3]: s² + 3s + 2 = (s + 1)(s + 2), so c = [2, 1] (largest first, as documented) and
    ψ_1 = ḣ + 2h; the row alone is symmetric in c_1, c_2, the sets ψ_j are not."""
    system = hocbf.make_system("double-integrator")
    bar = hocbf.make_barrier("circle", center=(0.0, 0.0), radius=1.0)
    cbf = HOCBF.exponential(bar, system, (2.0, 3.0))
    assert cbf.c == pytest.approx([2.0, 1.0], rel=1e-12)
    x = torch.tensor([[1.5, -0.5, 0.3, 0.8], [-2.0, 1.0, -0.4, 0.1]], dtype=torch.float64)
    t = torch.zeros(2, dtype=torch.float64)
    p, v = x[:, :2], x[:, 2:]
    h, hdot = (p * p).sum(1) - 1.0, 2 * (p * v).sum(1)
    torch.testing.assert_close(cbf.psi(x, t), torch.stack([h, hdot + 2 * h], 1), rtol=1e-12, atol=1e-12)

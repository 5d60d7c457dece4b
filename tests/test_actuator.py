"""`with_actuator`: a first-order actuator lag as one more order of the model (relative degree r + 1, closed forms)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import hocbf
from hocbf import HOCBF, ConfigError, SafetyFilter, detect_relative_degree, with_actuator
from hocbf.actuator import LiftedBarrier, LiftedController
from hocbf.chain import sample_states
from hocbf.plant import ActuatorLag, ModelPlant, simulate_plant
from hocbf.plant.observed_lag import ObservedLag

UNI = hocbf.make_system("unicycle", r=0.1, L=0.13, u=0.8)
DI = hocbf.make_system("double-integrator", mass=1.7)
CIRCLE = hocbf.make_barrier("circle", center=(0.3, -0.2), radius=1.5)


def _states(system, n=16, seed=0):
    x, t = sample_states(system, n, seed)
    return x, t


def test_the_augmented_system_is_the_lag_in_series():
    aug = with_actuator(UNI, 0.6)
    assert (aug.state_dim, aug.control_dim) == (4, 1)
    z, t = _states(aug)
    u = torch.randn(z.shape[0], 1, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    dz = aug.dynamics(z, t, u)
    torch.testing.assert_close(dz[:, :3], UNI.dynamics(z[:, :3], t, z[:, 3:]), rtol=0, atol=1e-15)
    torch.testing.assert_close(dz[:, 3:], (u - z[:, 3:]) / 0.6, rtol=0, atol=1e-15)


def test_relative_degree_is_one_more():
    """Detected by the framework's own code: r on the plain model, r + 1 on the augmented one (SISO and MIMO)."""
    for system in (UNI, DI):
        aug = with_actuator(system, 0.4)
        x, t = _states(system)
        z, tz = _states(aug)
        r = detect_relative_degree(system, CIRCLE, x, t)
        assert r == 2
        assert detect_relative_degree(aug, aug.lift(CIRCLE), z, tz) == r + 1
        assert HOCBF(aug.lift(CIRCLE), aug, c=1.0).relative_degree == r + 1


def test_a_declared_relative_degree_is_lifted_too():
    class Declared(hocbf.Barrier):
        relative_degree = 2

        def h(self, x, t):
            return 1.0 - x[:, 0] ** 2 - x[:, 1] ** 2

    lifted = with_actuator(UNI, 0.6).lift(Declared())
    assert isinstance(lifted, LiftedBarrier) and lifted.relative_degree == 3 and lifted.name == "Declared"
    assert HOCBF(lifted, with_actuator(UNI, 0.6)).relative_degree == 3  # the declaration agrees with detection


def test_unicycle_jet_equals_its_closed_form():
    """h = |p − c|² − R² on the lagged unicycle: with s = r·u, k = r/L, d = p − c, Q = d·(cos θ, sin θ),
    P = d·(−sin θ, cos θ): ḣ = 2sQ, ḧ = 2s² + 2skPω_a, h''' = 2sk(−kQω_a² − Pω_a/τ) + (2skP/τ)·ω_c."""
    tau = 0.6
    aug = with_actuator(UNI, tau)
    cbf = aug.lift(HOCBF.exponential(CIRCLE, UNI, K=[1.0, 6.0]))
    z, t = _states(aug, 32)
    jet = cbf.jet(z, t)
    s, k = UNI.r * UNI.u, UNI.r / UNI.L
    dx, dy, th, wa = z[:, 0] - 0.3, z[:, 1] + 0.2, z[:, 2], z[:, 3]
    Q = dx * torch.cos(th) + dy * torch.sin(th)
    P = -dx * torch.sin(th) + dy * torch.cos(th)
    values = torch.stack([dx**2 + dy**2 - 1.5**2, 2 * s * Q, 2 * s**2 + 2 * s * k * wa * P], 1)
    drift = 2 * s * k * (-k * Q * wa**2 - P * wa / tau)
    gain = (2 * s * k * P / tau)[:, None]
    torch.testing.assert_close(jet.values, values, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(jet.drift, drift, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(jet.gain, gain, rtol=1e-12, atol=1e-12)
    # the QP row of the lifted ECBF: K = (s² + 6s + 1)(s + 1/τ), so a = L_g h'' and b = −(drift + Σ k_j h^(j))
    p = 1.0 / tau
    assert cbf.K == pytest.approx([p, 1.0 + 6.0 * p, 6.0 + p])
    a, b = cbf.constraint(z, t)
    torch.testing.assert_close(a, gain, rtol=1e-12, atol=1e-12)
    K = torch.tensor(cbf.K, dtype=torch.float64)
    torch.testing.assert_close(b, -(drift + (values * K).sum(1)), rtol=1e-10, atol=1e-10)


def test_mimo_double_integrator_jet_with_one_time_constant_per_input():
    """p' = v, v' = u_a/mass, u_a' = (u_c − u_a)/τ_i: h''' = 6 v·u_a/mass + Σ_i 2 d_i (u_c,i − u_a,i)/(τ_i mass)."""
    taus = (0.3, 0.8)
    aug = with_actuator(DI, taus)
    assert {"tau_0", "tau_1"} <= set(aug.params) and aug.state_dim == 6
    cbf = HOCBF(aug.lift(CIRCLE), aug, c=[1.0, 2.0, 3.0])
    z, t = _states(aug, 32, seed=3)
    jet = cbf.jet(z, t)
    mass, tau = 1.7, torch.tensor(taus, dtype=torch.float64)
    d, v, ua = z[:, :2] - torch.tensor([0.3, -0.2], dtype=torch.float64), z[:, 2:4], z[:, 4:]
    torch.testing.assert_close(jet.values[:, 1], 2 * (d * v).sum(1), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(jet.values[:, 2], 2 * (v * v).sum(1) + 2 * (d * ua).sum(1) / mass,
                               rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(jet.drift, 6 * (v * ua).sum(1) / mass - 2 * (d * ua / tau).sum(1) / mass,
                               rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(jet.gain, 2 * d / (tau * mass), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("bad", [0.0, -0.5, math.nan, math.inf, True, "0.6", None, (0.3, 0.0), (0.1, 0.2, 0.3)])
def test_a_time_constant_that_is_not_positive_is_refused_by_name(bad):
    system = DI if isinstance(bad, tuple) else UNI
    with pytest.raises(ConfigError, match="with_actuator tau"):
        with_actuator(system, bad)
    aug = with_actuator(UNI, 0.6)
    if isinstance(bad, float):
        with pytest.raises(ConfigError, match="tau"):
            aug.with_params(tau=bad)


def test_parameters_pass_through_and_the_real_nominal_pair_still_works():
    nominal = with_actuator(UNI, 0.6)
    assert nominal.params == {**UNI.params, "tau": 0.6} and nominal.control_bounds == UNI.control_bounds
    real = nominal.with_params(L=0.1, tau=0.5)
    assert real.inner.L == 0.1 and real.params["tau"] == 0.5 and nominal.inner.L == 0.13  # nominal unchanged
    assert real.control_bounds == nominal.control_bounds
    z, t = _states(nominal)
    torch.testing.assert_close(real.f(z, t), with_actuator(UNI.with_params(L=0.1), 0.5).f(z, t), rtol=0, atol=0)
    with pytest.raises(ConfigError, match="no parameter"):
        nominal.with_params(mass=2.0)
    bounded = with_actuator(hocbf.make_system("unicycle", control_bounds=((-0.5,), (0.7,))), 0.6)
    assert bounded.control_bounds == ((-0.5,), (0.7,))
    with pytest.raises(ConfigError, match="already has parameter"):
        with_actuator(with_actuator(UNI, 0.6), 0.2)  # 'tau' taken: two lags need other names


def test_lift_states_and_controllers_and_project():
    aug = with_actuator(UNI, 0.6)
    x = torch.tensor([[-2.0, -2.0, 0.7], [1.0, 0.5, -0.3]], dtype=torch.float64)
    z = aug.lift(x)
    assert z.shape == (2, 4) and torch.equal(z[:, :3], x) and torch.equal(z[:, 3], torch.zeros(2, dtype=torch.float64))
    assert torch.equal(aug.lift(x, u0=0.25)[:, 3], torch.full((2,), 0.25, dtype=torch.float64))
    assert torch.equal(aug.project(z), x)
    ctrl = hocbf.make_controller("go-to-goal", system=UNI, goal=(2.5, 2.5))
    lifted = aug.lift(ctrl)
    t = torch.zeros(2, dtype=torch.float64)
    assert isinstance(lifted, LiftedController) and torch.equal(lifted(z + 0.0, t), ctrl(x, t))
    assert torch.equal(aug.lift(lambda x, t: x[:, 2:3])(z, t), x[:, 2:3])  # a plain function too
    bar, fn = aug.lift([CIRCLE, ctrl])
    assert torch.equal(bar(z, t), CIRCLE(x, t)) and isinstance(fn, LiftedController)
    with pytest.raises(hocbf.ShapeError, match=r"\(B, 3\)"):
        aug.lift(z)
    with pytest.raises(ConfigError, match="lift takes"):
        aug.lift(3.0)


def test_lifting_an_hocbf_adds_one_linear_order():
    aug = with_actuator(UNI, 0.5)
    plain = HOCBF(CIRCLE, UNI, alphas="linear", c=[2.0, 3.0])
    lifted = aug.lift(plain, pole=4.0)
    assert lifted.relative_degree == 3 and lifted.c == [2.0, 3.0, 4.0]
    assert aug.lift(plain).c[-1] == pytest.approx(2.0)  # default pole 1/τ
    with pytest.raises(ConfigError, match="pole"):
        aug.lift(plain, pole=0.0)
    with pytest.raises(ConfigError, match="is on"):
        aug.lift(HOCBF(CIRCLE, DI))


def test_observed_lag_is_the_lag_plant_measured_with_its_actuator():
    """Same commands → the same true x as the `lag` wrapper, bit for bit; the measured u_a is the wrapper's."""
    x0 = torch.tensor([[-2.0, -2.0, 0.7], [-1.5, -2.2, 0.9]], dtype=torch.float64)
    lag, obs = ActuatorLag(ModelPlant(UNI), 0.6), ObservedLag(ModelPlant(UNI), 0.6)
    lag.reset(x0)
    y = obs.reset(with_actuator(UNI, 0.6).lift(x0))
    assert y.shape == (2, 4) and obs.state_dim == 4
    gen = torch.Generator().manual_seed(0)
    for _ in range(10):
        u = torch.rand(2, 1, generator=gen, dtype=torch.float64) * 2 - 1
        lag.step(u, 0.2)
        y = obs.step(u, 0.2)
        assert torch.equal(y[:, :3], lag.state) and torch.equal(y[:, 3:], lag._ua) and torch.equal(obs.state, y)
    assert obs.model is not None and obs.model.params["tau"] == 0.6 and ActuatorLag(ModelPlant(UNI), 0.6).model is None


def test_a_filter_on_the_augmented_model_runs_on_the_observed_lag():
    aug = with_actuator(UNI, 0.6)
    cbf = aug.lift(HOCBF.exponential(CIRCLE, UNI, K=[1.0, 6.0]))
    ctrl = aug.lift(hocbf.make_controller("go-to-goal", system=UNI, goal=(2.5, 2.5)))
    filt = SafetyFilter(aug, [cbf], ctrl, solver="closed-form")
    x0 = aug.lift(torch.tensor([[-2.0, -2.0, 0.785], [-2.4, -1.6, 0.9]], dtype=torch.float64))
    with torch.no_grad():
        traj = simulate_plant(ObservedLag(ModelPlant(UNI), 0.6), filt, x0, 0.2, 150)
    assert traj.x.shape == (2, 151, 4) and bool(traj.safe.all())
    assert np.isfinite(traj.min_h.numpy()).all()

"""The benchmark suite's built-in plugins (issue 20): planar quadrotor, cart-pole, adaptive cruise control, the
state-limit and headway barriers and their nominal controllers, against closed forms written here."""
from __future__ import annotations

import math
from importlib.metadata import entry_points

import numpy as np
import pytest
import torch

import hocbf
from hocbf import BoxGoal, ConfigError, HOCBF, SafetyFilter, simulate

B = 64


@pytest.fixture(autouse=True)
def _float64():
    """These tests build tensors in float64 without naming it; the default is restored after each (a module-level
    set_default_dtype would leak into every later test of the session: SB3's float32 policies broke)."""
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


def states(n: int, scale: list[float], seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    x = (2 * torch.rand(B, n, generator=gen, dtype=torch.float64) - 1) * torch.tensor(scale, dtype=torch.float64)
    return x, torch.zeros(B, dtype=torch.float64)


# -- entry points -------------------------------------------------------------------------------------------

NAMES = {"hocbf.systems": ["planar-quadrotor", "cart-pole", "adaptive-cruise"],
         "hocbf.barriers": ["state-limit", "headway"],
         "hocbf.controllers": ["quadrotor-pd", "cart-pole-balance", "speed-tracking"]}


@pytest.mark.parametrize("group", sorted(NAMES))
def test_entry_points_are_declared(group):
    declared = {ep.name: ep.value for ep in entry_points(group=group)}
    for name in NAMES[group]:
        assert declared[name].startswith("hocbf_plugins."), (group, name)


def test_plugins_resolve_by_name():
    quad = hocbf.make_system("planar-quadrotor")
    assert (quad.state_dim, quad.control_dim) == (6, 2) and quad.params == {"mass": 1.0, "inertia": 0.01,
                                                                            "gravity": 9.81}
    cart = hocbf.make_system("cart-pole", m_pole=0.2)
    assert (cart.state_dim, cart.control_dim, cart.m_pole) == (4, 1, 0.2)
    acc = hocbf.make_system("adaptive-cruise")
    assert (acc.state_dim, acc.control_dim, acc.mass, acc.v0) == (2, 1, 1650.0, 13.89)
    assert acc.control_bounds[1][0] == pytest.approx(0.3 * 1650 * 9.81)
    assert quad.control_bounds[1][0] == pytest.approx(2 * 9.81)  # twice the hover thrust
    assert hocbf.make_barrier("state-limit", index=1, bound=0.5).side == "lower"
    assert hocbf.make_barrier("headway").T_h == 1.8
    assert hocbf.make_controller("quadrotor-pd", system=quad).goal.tolist() == [2.5, 1.0]
    assert hocbf.make_controller("cart-pole-balance", system=cart).gain.shape == (1, 4)
    assert hocbf.make_controller("speed-tracking", system=acc).v_des == 22.0


# -- dynamics against closed forms --------------------------------------------------------------------------

def test_planar_quadrotor_f_g():
    quad = hocbf.make_system("planar-quadrotor", mass=1.3, inertia=0.02, gravity=9.0)
    x, t = states(6, [3, 3, 1.5, 2, 2, 4])
    f, g = quad.f(x, t), quad.g(x, t)
    assert f.shape == (B, 6) and g.shape == (B, 6, 2)
    u = torch.randn(B, 2, generator=torch.Generator().manual_seed(1))
    T, tau, th = u[:, 0], u[:, 1], x[:, 2]
    want = torch.stack([x[:, 3], x[:, 4], x[:, 5], -T / 1.3 * torch.sin(th), T / 1.3 * torch.cos(th) - 9.0,
                        tau / 0.02], dim=-1)
    torch.testing.assert_close(quad.dynamics(x, t, u), want)
    torch.testing.assert_close(f[:, 4], torch.full((B,), -9.0))
    torch.testing.assert_close(g[:, 5, 0], torch.zeros(B))  # thrust gives no torque
    torch.testing.assert_close(g[:, 3:5, 1], torch.zeros(B, 2))  # torque gives no force


def test_cart_pole_f_g_solve_lagranges_equations():
    """``p̈, θ̈`` from the mass matrix of the point-mass pole, solved numerically (not the plugin's closed form)."""
    mc, mp, l, grav = 1.2, 0.3, 0.7, 9.5
    cart = hocbf.make_system("cart-pole", m_cart=mc, m_pole=mp, l=l, gravity=grav)
    x, t = states(4, [2, 1.2, 2, 3])
    F = torch.randn(B, 1, generator=torch.Generator().manual_seed(2)) * 5
    got = cart.dynamics(x, t, F)
    assert cart.f(x, t).shape == (B, 4) and cart.g(x, t).shape == (B, 4, 1)
    for i in range(B):
        p, th, v, w = x[i].tolist()
        M = np.array([[mc + mp, mp * l * math.cos(th)], [mp * l * math.cos(th), mp * l * l]])
        rhs = np.array([F[i, 0].item() + mp * l * w * w * math.sin(th), mp * grav * l * math.sin(th)])
        acc = np.linalg.solve(M, rhs)
        np.testing.assert_allclose(got[i].numpy(), [v, w, acc[0], acc[1]], rtol=1e-10, atol=1e-10)
    # upright is an unstable equilibrium, and pushing the cart forward tips the pole back
    up = torch.zeros(1, 4)
    assert cart.f(up, t[:1]).abs().max() == 0
    assert cart.g(up, t[:1])[0, 2, 0] > 0 and cart.g(up, t[:1])[0, 3, 0] < 0
    assert cart.f(torch.tensor([[0.0, 0.1, 0.0, 0.0]]), t[:1])[0, 3] > 0


def test_adaptive_cruise_f_g_in_si_units():
    acc = hocbf.make_system("adaptive-cruise", mass=2000.0)
    x, t = states(2, [30, 100])
    x[:, 0] = x[:, 0].abs()
    u = torch.randn(B, 1, generator=torch.Generator().manual_seed(3)) * 3000
    v = x[:, 0]
    rolling = 0.1 + 5.0 * v + 0.25 * v**2
    want = torch.stack([(u[:, 0] - rolling) / 2000.0, 13.89 - v], dim=-1)
    torch.testing.assert_close(acc.dynamics(x, t, u), want)
    torch.testing.assert_close(acc.g(x, t)[:, :, 0], torch.tensor([1 / 2000.0, 0.0]).expand(B, 2))


# -- barriers ------------------------------------------------------------------------------------------------

def test_state_limit_and_headway_values():
    x, t = states(6, [3, 3, 1, 1, 1, 1])
    floor = hocbf.make_barrier("state-limit", index=1, bound=0.2, side="lower")
    ceiling = hocbf.make_barrier("state-limit", index=1, bound=2.5, side="upper")
    torch.testing.assert_close(floor.h(x, t), x[:, 1] - 0.2)
    torch.testing.assert_close(ceiling.h(x, t), 2.5 - x[:, 1])
    disc = hocbf.make_barrier("circle", center=(0.5, 1.0), radius=0.7)  # on (x, z) = state[:2]
    torch.testing.assert_close(disc.h(x, t), (x[:, 0] - 0.5) ** 2 + (x[:, 1] - 1.0) ** 2 - 0.49)
    y = torch.tensor([[20.0, 50.0], [10.0, 10.0]])
    torch.testing.assert_close(hocbf.make_barrier("headway", T_h=1.8).h(y, t[:2]), torch.tensor([14.0, -8.0]))


@pytest.mark.parametrize("kwargs", [{"side": "middle"}, {"index": -1}, {"index": 1.5}, {"bound": math.inf},
                                    {"bound": "low"}])
def test_state_limit_refuses_bad_arguments(kwargs):
    with pytest.raises(ConfigError, match="state-limit"):
        hocbf.make_barrier("state-limit", **kwargs)


@pytest.mark.parametrize("kwargs", [{"T_h": -1.0}, {"speed": 1}, {"gap": "z"}])
def test_headway_refuses_bad_arguments(kwargs):
    with pytest.raises(ConfigError, match="headway"):
        hocbf.make_barrier("headway", **kwargs)


QUAD_BARRIERS = {"floor": ("state-limit", {"index": 1, "bound": 0.0, "side": "lower"}),
                 "ceiling": ("state-limit", {"index": 1, "bound": 3.0, "side": "upper"}),
                 "disc": ("circle", {"center": (0.0, -0.2), "radius": 0.7})}


@pytest.mark.parametrize("system, barrier, params, degree", [
    ("planar-quadrotor", *QUAD_BARRIERS["floor"], 2),
    ("planar-quadrotor", *QUAD_BARRIERS["ceiling"], 2),
    ("planar-quadrotor", *QUAD_BARRIERS["disc"], 2),
    ("cart-pole", "state-limit", {"index": 0, "bound": 2.4, "side": "upper"}, 2),
    ("cart-pole", "state-limit", {"index": 0, "bound": -2.4, "side": "lower"}, 2),
    ("cart-pole", "state-limit", {"index": 1, "bound": 0.2, "side": "upper"}, 2),
    ("adaptive-cruise", "headway", {"T_h": 1.8}, 1),
], ids=lambda v: v if isinstance(v, str) else None)
def test_relative_degree_as_detected(system, barrier, params, degree):
    sys_ = hocbf.make_system(system)
    cbf = HOCBF.exponential(hocbf.make_barrier(barrier, **params), sys_, K=[1.0] * degree)
    assert cbf.relative_degree == degree


def test_quadrotor_floor_row_is_the_closed_form():
    """The floor's ECBF row ``z̈ + 3ż + z >= 0``: ``a = (cos θ / mass, 0)``, ``b = gravity − 3ż − z``."""
    quad = hocbf.make_system("planar-quadrotor", mass=1.3)
    cbf = HOCBF.exponential(hocbf.make_barrier("state-limit", index=1, bound=0.0), quad, K=[1.0, 3.0])
    x, t = states(6, [3, 3, 1, 2, 2, 4])
    a, b = cbf.constraint(x, t)
    torch.testing.assert_close(a, torch.stack([torch.cos(x[:, 2]) / 1.3, torch.zeros(B)], dim=-1))
    torch.testing.assert_close(b, 9.81 - 3 * x[:, 4] - x[:, 1])


def test_headway_row_is_the_closed_form():
    """``ḣ + h >= 0`` with ``ḣ = v0 − v − T_h (u − F_r)/mass``."""
    acc = hocbf.make_system("adaptive-cruise")
    cbf = HOCBF.exponential(hocbf.make_barrier("headway"), acc, K=[1.0])
    x = torch.tensor([[20.0, 50.0], [15.0, 30.0]])
    t = torch.zeros(2)
    a, b = cbf.constraint(x, t)
    v, z = x[:, 0], x[:, 1]
    rolling = 0.1 + 5 * v + 0.25 * v**2
    torch.testing.assert_close(a[:, 0], torch.full((2,), -1.8 / 1650))
    torch.testing.assert_close(b, -((13.89 - v) + 1.8 * rolling / 1650 + (z - 1.8 * v)))


# -- controllers ---------------------------------------------------------------------------------------------

def test_cart_pole_balance_places_the_poles():
    cart = hocbf.make_system("cart-pole")
    ctrl = hocbf.make_controller("cart-pole-balance", system=cart, poles=(-1.0, -2.0, -3.0, -4.0))
    mc, mp, l, grav = 1.0, 0.1, 0.5, 9.81
    A = np.array([[0, 0, 1, 0], [0, 0, 0, 1], [0, -mp * grav / mc, 0, 0], [0, (mc + mp) * grav / (l * mc), 0, 0]])
    Bm = np.array([[0], [0], [1 / mc], [-1 / (l * mc)]])
    eig = np.linalg.eigvals(A - Bm @ ctrl.gain.numpy())
    np.testing.assert_allclose(sorted(eig.real), [-4, -3, -2, -1], atol=1e-8)
    with pytest.raises(ConfigError, match="poles"):
        hocbf.make_controller("cart-pole-balance", system=cart, poles=(-1.0, 2.0, -3.0, -4.0))


def test_nominal_controllers_reach_their_goals_on_the_nominal_model():
    quad = hocbf.make_system("planar-quadrotor")
    ctrl = hocbf.make_controller("quadrotor-pd", system=quad, goal=(1.0, 1.5), kp=2.0, kd=3.0)
    x0 = torch.tensor([[-1.0, 0.5, 0.0, 0.0, 0.0, 0.0], [0.5, 2.5, 0.1, 0.3, -0.2, 0.0]])
    traj = simulate(quad, ctrl, x0, dt=0.02, steps=400)
    torch.testing.assert_close(traj.x[:, -1, :2], torch.tensor([[1.0, 1.5]]).expand(2, 2), atol=0.02, rtol=0)
    cart = hocbf.make_system("cart-pole")
    ctrl = hocbf.make_controller("cart-pole-balance", system=cart, goal=1.0)
    traj = simulate(cart, ctrl, torch.tensor([[-0.8, 0.05, 0.0, 0.0]]), dt=0.02, steps=400)
    assert traj.x[0, :, 1].abs().max() < 0.3 and abs(traj.x[0, -1, 0].item() - 1.0) < 0.02
    acc = hocbf.make_system("adaptive-cruise")
    ctrl = hocbf.make_controller("speed-tracking", system=acc, v_des=22.0)
    traj = simulate(acc, ctrl, torch.tensor([[15.0, 100.0]]), dt=0.1, steps=200)
    assert abs(traj.x[0, -1, 0].item() - 22.0) < 0.01
    with pytest.raises(ConfigError, match="cart-pole"):
        hocbf.make_controller("cart-pole-balance", system=acc)
    with pytest.raises(ConfigError, match="planar quadrotor"):
        hocbf.make_controller("quadrotor-pd", system=acc)


# -- closed loop: the oracle filter keeps h >= 0, the nominal one on a wrong model does not -----------------

def rollout(nominal, real, barriers, controller, x0, K, dt, steps):
    cbfs = [HOCBF.exponential(hocbf.make_barrier(name, **p), nominal, K=K) for name, p in barriers]
    return simulate(real, SafetyFilter(nominal, cbfs, controller), x0, dt=dt, steps=steps)


def test_quadrotor_oracle_keeps_floor_ceiling_and_disc():
    quad = hocbf.make_system("planar-quadrotor")
    heavy = quad.with_params(mass=1.3)
    ctrl = hocbf.make_controller("quadrotor-pd", system=quad, goal=(2.5, 0.3), kp=(0.8, 3.0), kd=(2.5, 3.0),
                                 max_tilt=0.35)
    x0 = torch.zeros(3, 6)
    x0[:, 0], x0[:, 1] = torch.tensor([-2.8, -2.5, -2.2]), torch.tensor([0.6, 1.5, 2.4])
    bars = list(QUAD_BARRIERS.values())
    oracle = rollout(heavy, heavy, bars, ctrl, x0, [1.0, 3.0], 0.02, 300)
    assert oracle.min_h.min() >= 0.0
    nominal = rollout(quad, heavy, bars[:1], ctrl, x0, [1.0, 3.0], 0.02, 300)
    assert nominal.min_h.min() < -0.1  # the heavier quad sinks through the floor the nominal filter promises


def test_cart_pole_oracle_keeps_the_pole_within_its_limits():
    cart = hocbf.make_system("cart-pole")
    real = cart.with_params(m_pole=0.3, l=0.7)
    ctrl = hocbf.make_controller("cart-pole-balance", system=cart, goal=1.0)
    bars = [("state-limit", {"index": 1, "bound": 0.12, "side": "upper"}),
            ("state-limit", {"index": 1, "bound": -0.12, "side": "lower"})]
    x0 = torch.tensor([[-1.0, 0.05, 0.0, 0.0], [-0.6, -0.08, 0.0, 0.0], [-0.8, 0.0, 0.0, 0.0]])
    oracle = rollout(real, real, bars, ctrl, x0, [1.0, 3.0], 0.02, 300)
    assert oracle.min_h.min() >= 0.0
    assert oracle.x[:, :, 0].abs().max() < 4.0  # the cart does not run off either


def test_adaptive_cruise_oracle_keeps_the_headway():
    acc = hocbf.make_system("adaptive-cruise")
    heavy = acc.with_params(mass=2145.0)
    ctrl = hocbf.make_controller("speed-tracking", system=acc, v_des=22.0)
    x0 = torch.tensor([[24.0, 60.0], [20.0, 80.0], [18.0, 100.0]])
    bars = [("headway", {"T_h": 1.8})]
    oracle = rollout(heavy, heavy, bars, ctrl, x0, [1.0], 0.1, 300)
    assert oracle.min_h.min() >= -1e-9 * 60  # h is in metres; the filter rides h = 0 at the lead car's speed
    torch.testing.assert_close(oracle.x[:, -1, 0], torch.full((3,), 13.89), atol=0.01, rtol=0)
    nominal = rollout(acc, heavy, bars, ctrl, x0, [1.0], 0.1, 300)
    assert nominal.min_h.min() < -0.1  # a heavier car brakes later than its model


@pytest.mark.parametrize("name, system, bad", [
    ("quadrotor-pd", "planar-quadrotor", {"max_tilt": "big"}), ("speed-tracking", "adaptive-cruise", {"k": "x"}),
    ("cart-pole-balance", "cart-pole", {"goal": "x"}), ("cart-pole-balance", "cart-pole", {"poles": ["a", 1, 2, 3]})])
def test_a_controller_argument_that_is_no_number_is_a_named_error(name, system, bad):
    key = next(iter(bad))
    with pytest.raises(ConfigError, match=f"{name} {key} must be a number"):
        hocbf.make_controller(name, system=hocbf.make_system(system), **bad)

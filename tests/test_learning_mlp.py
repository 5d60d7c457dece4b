"""MLPResidual: default features, orders, standardization, margin setting, plugin entry point, zero = nominal."""
from __future__ import annotations

import math

import pytest
import torch

import hocbf
from hocbf import HOCBF, ConfigError, SafetyFilter, ZeroResidual
from hocbf.learning import MLPResidual, default_features


@pytest.fixture
def unicycle():
    return hocbf.make_system("unicycle")


def _states(n=16, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(n, 3, generator=gen, dtype=torch.float64), torch.rand(n, generator=gen, dtype=torch.float64) * 5


def test_default_features_unicycle_static_circle(unicycle):
    """x, y, cos θ, sin θ: θ is found as an angle (f, g 2π-periodic in it), the barrier is static (no t)."""
    feats = default_features(unicycle, hocbf.make_barrier("circle", center=(0, 0), radius=1.5))
    x, t = _states()
    z = feats(x, t)
    assert feats.dim == 4 and z.shape == (16, 4)
    torch.testing.assert_close(z, torch.stack([x[:, 0], x[:, 1], x[:, 2].cos(), x[:, 2].sin()], 1))
    assert feats(x + torch.tensor([0, 0, 2 * math.pi], dtype=x.dtype), t).allclose(z)


def test_default_features_moving_circle_are_obstacle_relative(unicycle):
    bar = hocbf.make_barrier("moving-circle", center=(-2, 0), velocity=(0.06, 0), radius=0.5)
    feats = default_features(unicycle, bar)
    x, t = _states()
    z = feats(x, t)
    assert feats.dim == 4 and not feats.time
    torch.testing.assert_close(z[:, :2], x[:, :2] - bar.center_at(t))


def test_default_features_double_integrator_has_no_angles():
    di = hocbf.make_system("double-integrator")
    feats = default_features(di, hocbf.make_barrier("circle", radius=1.0))
    assert feats.angles == [] and feats.dim == 4


@pytest.mark.parametrize("orders", ["all", "top"])
def test_remainder_shapes_and_orders(unicycle, orders):
    cbf = HOCBF.exponential(hocbf.make_barrier("circle", radius=1.5), unicycle, K=[1, 6])
    model = MLPResidual.for_hocbf(cbf, orders=orders, hidden=(16, 16))
    x, t = _states()
    rem = model(x, t)
    assert rem.delta.shape == (16, 2) and rem.sigma.shape == (16, 1) and rem.margin is None
    assert rem.delta.dtype == torch.float64
    if orders == "top":
        assert torch.equal(rem.delta[:, 0], torch.zeros(16, dtype=torch.float64))
        assert model.corrected_orders == [1]
    else:
        assert model.corrected_orders == [0, 1]


def test_standardization_scales_the_outputs(unicycle):
    model = MLPResidual(2, 1, in_dim=3, hidden=(8,))
    x, t = _states(200)
    u = torch.randn(200, 1, dtype=torch.float64) * 3
    residual = torch.stack([torch.full((200,), 5.0), torch.linspace(-2, 2, 200)], 1).to(torch.float64)
    model.set_standardization(x, t, u, residual)
    torch.testing.assert_close(model.in_mean, x.mean(0))
    torch.testing.assert_close(model.out_mean, residual.mean(0))
    assert float(model.out_scale[0]) < 1e-4  # a constant order: a tiny floor, not a division by zero
    torch.testing.assert_close(model.sigma_scale, model.out_scale[-1:] / u.pow(2).mean(0).sqrt())


def test_margin_setting_and_view(unicycle):
    model = MLPResidual(2, 1, in_dim=3, hidden=(8,))
    x, t = _states()
    model.margin.fill_(0.25)
    assert torch.equal(model(x, t).margin, torch.full((16,), 0.25, dtype=torch.float64))
    view = model.without_margin()
    assert view(x, t).margin is None and torch.equal(view(x, t).delta, model(x, t).delta)
    model.use_margin = False
    assert model(x, t).margin is None


def test_zero_residual_gives_the_nominal_constraint_exactly(unicycle):
    cbf = HOCBF.exponential(hocbf.make_barrier("moving-circle", center=(-2, 0), velocity=(0.06, 0), radius=0.5),
                            unicycle, K=[1, 6])
    x, t = _states()
    a0, b0 = cbf.constraint(x, t)
    for zero in (ZeroResidual(2, 1), _zeroed(MLPResidual.for_hocbf(cbf, hidden=(8, 8)))):
        a, b = cbf.constraint(x, t, zero)
        assert torch.equal(a, a0) and torch.equal(b, b0)
        ctrl = hocbf.make_controller("go-to-goal", system=unicycle)
        f0 = SafetyFilter(unicycle, [cbf], ctrl)
        assert torch.equal(f0.with_residuals([zero])(x, t), f0(x, t))


def _zeroed(model: MLPResidual) -> MLPResidual:
    with torch.no_grad():
        model.net[-1].weight.zero_()
        model.net[-1].bias.zero_()
    return model


def test_registered_as_a_residual_plugin():
    model = hocbf.make("residuals", "mlp", relative_degree=2, control_dim=2, in_dim=4, hidden=[32])
    assert isinstance(model, MLPResidual) and model.hidden == [32]
    assert model(torch.zeros(3, 4, dtype=torch.float64), torch.zeros(3)).sigma.shape == (3, 2)


def test_bad_settings_are_named():
    with pytest.raises(ConfigError, match="in_dim"):
        MLPResidual(2, 1)
    with pytest.raises(ConfigError, match="activation"):
        MLPResidual(2, 1, in_dim=3, activation="sigmoid")
    with pytest.raises(ConfigError, match="orders"):
        MLPResidual(2, 1, in_dim=3, orders="some")

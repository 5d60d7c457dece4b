"""Run-time parameters (no retrace, equal to autodiff and to a rebuilt filter) and fused learned networks."""
from __future__ import annotations

import pytest
import torch
from conftest import paper_starts

import hocbf
from hocbf import HOCBF, Barrier, SafetyFilter, simulate
from hocbf.errors import ConfigError, ShapeError
from hocbf.fastpath import compile_filter, compiler
from hocbf.learning.mlp import MLPResidual

BACKENDS = ["c", "python"] if compiler() is not None else ["python"]
TOL = 1e-12
CHANGES = [{"moving-circle.center": (0.5, 0.3), "moving-circle.velocity": (0.1, -0.2), "go-to-goal.goal": (1.0, 2.0)},
           {"moving-circle.center": (-1.0, 1.0), "moving-circle.velocity": (0.0, 0.0), "go-to-goal.goal": (3.0, -1.0)},
           {"moving-circle.center": (2.0, -2.0)}]


@pytest.fixture(autouse=True)
def kernel_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("HOCBF_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "kernels"))


def moving_filter(center=(-2.0, 0.0), velocity=(0.06, 0.0), goal=(2.5, 2.5), fast=False, residual=None):
    system = hocbf.make_system("unicycle")
    bar = hocbf.make_barrier("moving-circle", center=center, velocity=velocity, radius=0.5)
    ctrl = hocbf.make_controller("go-to-goal", system=system, goal=goal)
    cbf = HOCBF.exponential(bar, system, K=[1.0, 6.0])
    filt = SafetyFilter(system, [cbf], ctrl, fast=fast)
    return filt.with_residuals([residual(cbf)]) if residual else filt


def states(B, seed=0):
    g = torch.Generator().manual_seed(seed)
    return 2 * torch.randn(B, 3, generator=g, dtype=torch.float64), 5 * torch.rand(B, generator=g, dtype=torch.float64)


def assert_close(got, want, tol=TOL):
    for name in ("u", "u_nominal", "a", "b", "h"):
        torch.testing.assert_close(getattr(got, name), getattr(want, name), atol=tol, rtol=tol, msg=name)


@pytest.mark.parametrize("backend", BACKENDS)
def test_updates_equal_autodiff_and_rebuilt_without_retrace(backend):
    filt = moving_filter()
    fast = compile_filter(filt, backend=backend)
    assert fast.traces == 1 and "read at each call" in fast.describe()
    x, t = states(40 if backend == "c" else 8)
    before = fast.filter(x, t).u.clone()
    values = {"moving-circle.center": (-2.0, 0.0), "moving-circle.velocity": (0.06, 0.0), "go-to-goal.goal": (2.5, 2.5)}
    for change in CHANGES:
        filt.update(change)
        values.update(change)
        got = fast.filter(x, t)
        assert_close(got, filt._filter_autodiff(x, t))
        rebuilt = moving_filter(values["moving-circle.center"], values["moving-circle.velocity"],
                                values["go-to-goal.goal"])
        assert_close(got, rebuilt.filter(x, t))
        assert not torch.allclose(got.u, before)  # the change reached the generated code
    assert fast.traces == 1
    assert filt.runtime_params()["moving-circle.center"].tolist() == [2.0, -2.0]


def test_update_reaches_the_fused_rollout():
    filt = moving_filter(fast=True)
    real = hocbf.make_system("unicycle", u=0.7)
    x0 = paper_starts(10)
    simulate(real, filt, x0, dt=0.2, steps=20)
    filt.update({"moving-circle.center": (-1.0, -0.5), "go-to-goal.goal": (2.0, 3.0)})
    got = simulate(real, filt, x0, dt=0.2, steps=200)
    want = simulate(real, moving_filter((-1.0, -0.5), goal=(2.0, 3.0)), x0, dt=0.2, steps=200)
    torch.testing.assert_close(got.x, want.x, atol=1e-9, rtol=1e-9)
    assert filt.compiled().traces == 1


def test_keyword_update_and_errors_name_the_parameter():
    filt = moving_filter(fast=True)
    with pytest.raises(ConfigError, match=r"unknown run-time parameter\(s\) \['center'\].*'moving-circle.center', "
                                          r"'moving-circle.velocity', 'go-to-goal.goal'"):
        filt.update(center=(1.0, 2.0))
    with pytest.raises(ShapeError, match=r"'moving-circle.center' has shape \(2,\), got \(3,\)"):
        filt.update({"moving-circle.center": (1.0, 2.0, 3.0)})
    with pytest.raises(ConfigError, match="must be finite"):
        filt.update({"go-to-goal.goal": (float("nan"), 0.0)})
    assert filt.runtime_params()["moving-circle.center"].tolist() == [-2.0, 0.0]  # nothing was set


class Gate(Barrier):
    """A barrier whose ``h`` branches in Python on its run-time parameter: it is traced as a constant."""

    runtime_params = ("level",)

    def __init__(self) -> None:
        self.level = torch.tensor(1.0, dtype=torch.float64)

    def h(self, x, t):
        offset = 0.5 if float(self.level) > 2 else 0.0
        return (x[:, :2] ** 2).sum(-1) - self.level - offset


def test_parameter_with_a_python_branch_is_baked_and_retraced():
    system = hocbf.make_system("unicycle")
    ctrl = hocbf.make_controller("go-to-goal", system=system)
    filt = SafetyFilter(system, [HOCBF.exponential(Gate(), system, K=[1.0, 6.0])], ctrl, fast=True)
    x, t = states(30)
    fast = compile_filter(filt)
    assert "as constants" in fast.describe()
    for level in (1.5, 3.0):
        filt.update({"Gate.level": level})
        assert_close(fast.filter(x, t), filt._filter_autodiff(x, t))
    assert fast.traces == 3


def mlp(dtype="float64", activation="tanh", orders="all", margin=0.0, seed=0):
    def make(cbf):
        torch.manual_seed(seed)
        model = MLPResidual.for_hocbf(cbf, hidden=(24, 20), dtype=dtype, activation=activation, orders=orders)
        g = torch.Generator().manual_seed(seed)
        x = 2 * torch.randn(64, 3, generator=g, dtype=torch.float64)
        t = torch.rand(64, generator=g, dtype=torch.float64)
        res = 0.3 + 0.2 * torch.randn(64, 2, generator=g, dtype=torch.float64)
        model.set_standardization(x, t, torch.randn(64, 1, generator=g, dtype=torch.float64), res)
        model.margin.fill_(margin)
        return model.requires_grad_(False)  # frozen as fit_residual leaves a trained model: the kernel fuses it
    return make


def float64_copy(model):
    twin = MLPResidual(model.relative_degree, model.control_dim, model.in_dim, features=model.features,
                       orders=model.orders, hidden=model.hidden, activation=model.activation, dtype="float64")
    twin.load_state_dict({k: v.double() for k, v in model.state_dict().items()})
    return twin


@pytest.mark.parametrize("dtype,activation,orders,margin", [("float64", "tanh", "all", 0.0),
                                                            ("float32", "tanh", "top", 0.05),
                                                            ("float64", "relu", "all", 0.1),
                                                            ("float64", "silu", "top", 0.0)])
def test_learned_network_fused_equals_autodiff(dtype, activation, orders, margin):
    filt = moving_filter(residual=mlp(dtype, activation, orders, margin))
    fast = compile_filter(filt)
    assert fast._compiled.spec.networks and "fused into the kernel" in fast.describe()
    assert "r" not in fast._compiled.spec.arguments
    x, t = states(45)
    exact = filt.with_residuals([float64_copy(filt.residuals[0])])
    assert_close(fast.filter(x, t), exact.filter(x, t), 1e-9)
    if dtype == "float32":  # torch's own float32 forward: the network's rounding
        assert_close(fast.filter(x, t), filt.filter(x, t), 1e-4)
    filt.update({"moving-circle.center": (0.5, -0.5)})  # the features read the obstacle's center
    exact.update({"moving-circle.center": (0.5, -0.5)})
    assert_close(fast.filter(x, t), exact.filter(x, t), 1e-9)
    assert fast.traces == 1


def test_learned_rollout_and_in_place_training_retraces():
    filt = moving_filter(fast=True, residual=mlp())
    real = hocbf.make_system("unicycle", u=0.7)
    x0 = paper_starts(20)
    want = simulate(real, moving_filter(residual=mlp()), x0, dt=0.2, steps=150)
    torch.testing.assert_close(simulate(real, filt, x0, dt=0.2, steps=150).x, want.x, atol=1e-8, rtol=1e-8)
    model = filt.residuals[0]
    with torch.no_grad():
        model.net[0].weight.mul_(1.5)
    x, t = states(20)
    assert_close(filt.filter(x, t), filt._filter_autodiff(x, t), 1e-9)
    assert filt.compiled().traces == 2


def test_untraceable_activation_stays_in_torch():
    filt = moving_filter(residual=mlp(activation="softplus"))
    fast = compile_filter(filt)
    assert not fast._compiled.spec.networks and "softplus" in fast.describe()
    x, t = states(30)
    assert_close(fast.filter(x, t), filt.filter(x, t), 1e-10)


@pytest.mark.parametrize("backend", BACKENDS)
def test_per_call_params_equal_rebuilt_and_do_not_persist(backend):
    filt = moving_filter(fast=True)
    fast = compile_filter(filt, backend=backend)
    x, t = states(40 if backend == "c" else 8, seed=3)
    stored = filt.runtime_params()
    plain = fast.filter(x, t)
    for change in CHANGES:
        values = {"center": (-2.0, 0.0), "velocity": (0.06, 0.0), "goal": (2.5, 2.5)}
        values.update({key.split(".")[1]: v for key, v in change.items()})
        rebuilt = moving_filter(values["center"], values["velocity"], values["goal"])
        want = rebuilt.filter(x, t)
        for got in (fast.filter(x, t, params=change), filt.filter(x, t, params=change)):
            assert_close(got, want)
            assert not torch.allclose(got.h, plain.h)  # the change reached the kernel
        torch.testing.assert_close(filt(x, t, params=change), want.u, atol=TOL, rtol=TOL)
        # autodiff with per-call params is the same rebuilt filter
        assert_close(moving_filter().filter(x, t, params=change), want)
        # with a given action too
        action = torch.linspace(-1, 1, x.shape[0], dtype=torch.float64).reshape(-1, 1)
        assert_close(fast.filter(x, t, u_nominal=action, params=change), rebuilt.filter(x, t, u_nominal=action))
        assert {k: v.tolist() for k, v in filt.runtime_params().items()} == {k: v.tolist() for k, v in stored.items()}
        assert_close(fast.filter(x, t), plain)  # the next call without params uses the stored ones
    assert fast.traces == 2  # once with the controller, once with k given; never for a parameter


def test_per_call_params_errors_name_the_parameter_and_list_the_known_ones():
    filt = moving_filter(fast=True)
    x, t = states(4)
    known = r"'moving-circle.center', 'moving-circle.velocity', 'go-to-goal.goal'"
    with pytest.raises(ConfigError, match=r"unknown run-time parameter\(s\) \['radius'\].*" + known):
        filt(x, t, params={"radius": 1.0})
    with pytest.raises(ShapeError, match=r"'go-to-goal.goal' has shape \(2,\), got \(4, 2\).*'moving-circle.center' "
                                         r"\(2,\)"):
        filt(x, t, params={"go-to-goal.goal": torch.zeros(4, 2)})
    with pytest.raises(ConfigError, match="must be a dict.*" + known):
        filt.filter(x, t, params=[("go-to-goal.goal", (1.0, 1.0))])
    assert filt.runtime_params()["go-to-goal.goal"].tolist() == [2.5, 2.5]


def test_per_call_params_of_a_baked_parameter_equal_autodiff():
    system = hocbf.make_system("unicycle")
    ctrl = hocbf.make_controller("go-to-goal", system=system)
    filt = SafetyFilter(system, [HOCBF.exponential(Gate(), system, K=[1.0, 6.0])], ctrl, fast=True)
    x, t = states(30)
    for level in (1.5, 3.0):
        got = filt.filter(x, t, params={"Gate.level": level})
        filt.update({"Gate.level": level})
        assert_close(got, filt._filter_autodiff(x, t))
        filt.update({"Gate.level": 1.0})
    assert float(filt.cbfs[0].barrier.level) == 1.0


@pytest.mark.parametrize("dtype,orders,kappa,flat,nomargin", [("float64", "all", 1.5, 0.0, False),
                                                               ("float64", "top", 0.0, 0.05, False),
                                                               ("float32", "all", 2.0, 0.02, False),
                                                               ("float64", "all", 1.5, 0.02, True)])
def test_learned_ensemble_fused_equals_autodiff(dtype, orders, kappa, flat, nomargin):
    """An ensemble's members, their spread, the trust fade and the margin κ·min(s, FADE·level), in the kernel."""
    def make(cbf):
        torch.manual_seed(1)
        model = MLPResidual.for_hocbf(cbf, hidden=(16, 12), dtype=dtype, orders=orders, members=3)
        g = torch.Generator().manual_seed(1)
        x = 2 * torch.randn(64, 3, generator=g, dtype=torch.float64)
        res = 0.3 + 0.2 * torch.randn(64, 2, generator=g, dtype=torch.float64)
        model.set_standardization(x, torch.rand(64, generator=g, dtype=torch.float64),
                                  torch.randn(64, 1, generator=g, dtype=torch.float64), res)
        model.kappa.fill_(kappa)
        model.margin.fill_(flat)
        # a trust level between the states' spreads: some rows trusted, some faded, some fully off the data
        model.spread_floor.fill_(0.01)
        s = model.uncertainty(*states(45))
        model.trust_level.fill_(float(s.min() * s.max() / 2) ** 0.5)
        return model.without_margin() if nomargin else model
    filt = moving_filter(residual=make)
    fast = compile_filter(filt)
    assert fast._compiled.spec.networks and "fused into the kernel" in fast.describe()
    assert "r" not in fast._compiled.spec.arguments
    x, t = states(45)
    res = filt.residuals[0].model if nomargin else filt.residuals[0]
    lam = res.trust(res.uncertainty(x, t))
    assert bool((lam == 1).any() and (lam == 0).any() and ((lam > 0) & (lam < 1)).any())  # every branch is met
    assert_close(fast.filter(x, t), filt.filter(x, t), 1e-9 if dtype == "float64" else 1e-4)

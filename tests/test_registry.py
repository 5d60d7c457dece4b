"""Plugin look-up through entry points and `register`, and the `System` contract."""
from __future__ import annotations

import pytest
import torch

import hocbf
from hocbf import ConfigError, System, UnknownPluginError


def test_builtins_come_from_entry_points():
    for group, names in {"systems": ["unicycle", "double-integrator"],
                         "barriers": ["circle", "ellipse", "moving-circle"],
                         "controllers": ["go-to-goal"],
                         "solvers": ["closed-form", "piqp", "qpsolvers", "daqp"],
                         "class_k": ["linear", "cubic"]}.items():
        found = hocbf.plugins(group)
        for name in names:
            assert name in found, (group, name)
            assert found[name].entry_point is not None and "hocbf" in found[name].origin


def test_plants_and_accelerators_come_from_entry_points_like_every_group():
    from hocbf import registry
    from hocbf.fastpath import accelerate
    from hocbf.plant import ModelPlant

    assert set(registry.GROUPS) >= {"systems", "barriers", "controllers", "solvers", "plants", "accelerators"}
    for group, name in (("plants", "model"), ("plants", "mujoco-unicycle"), ("accelerators", "fast")):
        found = hocbf.plugins(group)[name]
        assert found.entry_point is not None and "register()" not in found.origin, (group, name, found.origin)
    assert registry.lookup("plants", "model") is ModelPlant
    assert registry.lookup("accelerators", "fast") is accelerate


def test_a_registered_accelerator_is_the_one_a_filter_uses():
    calls = []

    def slow(source, strict):  # an accelerator that always hands the call back to autodiff
        calls.append(strict)
        return None

    sys = hocbf.make_system("unicycle")
    cbf = hocbf.HOCBF.exponential(hocbf.make_barrier("circle", radius=1.0), sys, K=[1, 6])
    hocbf.register("accelerators", "fast", slow)
    try:
        filt = hocbf.SafetyFilter(sys, [cbf], hocbf.make_controller("go-to-goal", system=sys))
        assert filt.compiled() is None and calls == [False]
    finally:
        hocbf.registry.unregister("accelerators", "fast")
    assert hocbf.SafetyFilter(sys, [cbf], filt.controller).compiled() is not None  # the entry point's again


def test_unknown_name_lists_registered_ones():
    with pytest.raises(UnknownPluginError) as err:
        hocbf.make_system("unicylce")
    msg = str(err.value)
    assert "did you mean 'unicycle'" in msg and "double-integrator" in msg


def test_programmatic_plugin_found_by_name():
    class Scalar(System):
        state_dim, control_dim, defaults = 1, 1, {"a": -1.0}

        def f(self, x, t):
            return self.a * x

        def g(self, x, t):
            return torch.ones(x.shape[0], 1, 1, dtype=x.dtype)

    hocbf.register("systems", "scalar-test", Scalar)
    try:
        sys = hocbf.make_system("scalar-test", a=-2.0)
        assert isinstance(sys, Scalar) and sys.a == -2.0 and sys.name == "scalar-test"
        assert "register()" in hocbf.plugins("systems")["scalar-test"].origin
    finally:
        hocbf.registry.unregister("systems", "scalar-test")


def test_system_parameters():
    sys = hocbf.make_system("unicycle", L=0.13)
    assert sys.params == {"r": 0.1, "L": 0.13, "u": 1.0}
    real = sys.with_params(u=0.7)
    assert real.params["u"] == 0.7 and sys.params["u"] == 1.0 and real.L == 0.13
    assert real.control_bounds == sys.control_bounds == ((-1.0,), (1.0,))
    with pytest.raises(ConfigError, match=r"no parameter\(s\) \['speed'\].*\['L', 'r', 'u'\]"):
        hocbf.make_system("unicycle", speed=1.0)
    with pytest.raises(ConfigError, match="must be a number"):
        hocbf.make_system("unicycle", r="fast")
    with pytest.raises(ConfigError, match="need 1 entries per side"):
        hocbf.make_system("unicycle", control_bounds=((-1, -1), (1, 1)))


def test_dynamics_of_builtin_systems():
    x = torch.tensor([[1.0, 2.0, 0.3]], dtype=torch.float64)
    uni = hocbf.make_system("unicycle", r=0.2, L=0.5, u=2.0)
    xd = uni.dynamics(x, torch.zeros(1, dtype=torch.float64), torch.tensor([[0.5]], dtype=torch.float64))
    torch.testing.assert_close(xd, torch.tensor([[0.4 * torch.cos(torch.tensor(0.3)), 0.4 * torch.sin(torch.tensor(0.3)),
                                                  0.2]], dtype=torch.float64))
    di = hocbf.make_system("double-integrator", mass=2.0, drag=1.0)
    x = torch.tensor([[0.0, 0.0, 1.0, -1.0]], dtype=torch.float64)
    xd = di.dynamics(x, torch.zeros(1, dtype=torch.float64), torch.tensor([[2.0, 0.0]], dtype=torch.float64))
    torch.testing.assert_close(xd, torch.tensor([[1.0, -1.0, 0.5, 0.5]], dtype=torch.float64))


def test_ellipse_forms_agree_with_the_paper():
    x = torch.randn(20, 3, dtype=torch.float64)
    want = (x[:, 0] + 1) ** 2 + 4 * (x[:, 1] + 1) ** 2 - 1
    for kwargs in ({"axes": (1.0, 0.5)}, {"matrix": [[1, 0], [0, 4]], "level": 1.0}):
        e = hocbf.make_barrier("ellipse", center=(-1, -1), **kwargs)
        torch.testing.assert_close(e.h(x, torch.zeros(20, dtype=torch.float64)), want)
    with pytest.raises(ConfigError, match="exactly one of axes"):
        hocbf.make_barrier("ellipse", center=(0, 0))


def test_bad_barrier_arguments_named():
    with pytest.raises(ConfigError, match="radius must be > 0"):
        hocbf.make_barrier("circle", radius=-1)
    with pytest.raises(ConfigError, match="center must have 2 entries"):
        hocbf.make_barrier("circle", center=(0, 0, 0))
    with pytest.raises(ConfigError, match="barriers plugin 'circle'.*unexpected keyword"):
        hocbf.make_barrier("circle", raduis=1.0)


def test_parameter_names_may_not_shadow_methods():
    with pytest.raises(ConfigError, match=r"\['g'\] shadow System attributes"):
        class Bad(System):
            state_dim, control_dim, defaults = 1, 1, {"g": 9.81}


def test_two_packages_registering_one_name_warn_naming_both(monkeypatch):
    from types import SimpleNamespace

    from hocbf import registry

    def ep(dist: str, value: str) -> SimpleNamespace:
        return SimpleNamespace(name="twin", value=value, dist=SimpleNamespace(name=dist, version="1.0"),
                               load=lambda: (lambda **kw: value))

    eps = [ep("first-pkg", "first_pkg:Twin"), ep("second-pkg", "second_pkg:Twin")]
    monkeypatch.setattr(registry.metadata, "entry_points", lambda group: eps if group == "hocbf.systems" else [])
    monkeypatch.setattr(registry, "_entry_points", {})
    with pytest.warns(registry.PluginConflictWarning,
                      match=r"'twin': first-pkg 1.0: first_pkg:Twin and second-pkg 1.0: second_pkg:Twin; using the first"):
        found = registry.plugins("systems")
    assert found["twin"].origin == "first-pkg 1.0: first_pkg:Twin"
    assert registry.lookup("systems", "twin")() == "first_pkg:Twin"

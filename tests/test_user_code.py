"""User-style f, g, h: a catalogue against hand-derived closed forms, and the named error of each bad pattern.

Each catalogue entry is written the way users write models (in-place buffers, masks, torch.where,
torch.linalg.norm, logsumexp, x[:, i:i+1] slices, a g that depends on speed); its ECBF row
``a·u >= b`` must equal the closed form to 1e-10, and the fast path must agree with autodiff or
fall back with a `FastPathWarning`.
"""
from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

import hocbf
from hocbf import HOCBF, Barrier, Controller, SafetyFilter, System
from hocbf.errors import CastWarning, ConfigError, UserCodeError
from hocbf.fastpath import FastPathWarning, compile_filter

F64 = torch.float64
K = [2.0, 3.0]  # ECBF: b = -(drift + 3 ḣ + 2 h)
#: fragments of raw torch messages that a user must never see instead of a named error
RAW = ("vmap", "data pointer", "Can't call numpy", "expected scalar type", "leaf Variable", "RuntimeError",
       "same dtype", "_local_scalar_dense")


@pytest.fixture(autouse=True)
def kernel_cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("HOCBF_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "kernels"))


# --- the catalogue: systems and barriers as users write them ------------------------------------------

class Car(System):
    """``(px, py, θ, v)``, ``u = (a, ω)``: f and g filled in place; the steering gain is ``sigmoid(v)``."""

    state_dim, control_dim = 4, 2
    defaults = {"k": 0.3}

    def f(self, x, t):
        out = torch.zeros_like(x)
        out[:, 0] = x[:, 3] * torch.cos(x[:, 2])
        out[:, 1] = x[:, 3] * torch.sin(x[:, 2])
        out[:, 3] = -self.k * x[:, 3]
        return out

    def g(self, x, t):
        G = torch.zeros(x.shape[0], 4, 2, dtype=x.dtype, device=x.device)
        G[:, 3, 0] = 1.0
        G[:, 2, 1] = torch.sigmoid(x[:, 3])
        return G


class Bicycle(System):
    """Kinematic bicycle ``(px, py, ψ, v)``, ``u = (a, tan δ)``: ``ψ̇ = (v / L) tan δ``, so g depends on speed."""

    state_dim, control_dim = 4, 2
    defaults = {"wheelbase": 2.5}

    def f(self, x, t):
        v, psi = x[:, 3], x[:, 2]
        return torch.stack([v * torch.cos(psi), v * torch.sin(psi), torch.zeros_like(v), torch.zeros_like(v)], -1)

    def g(self, x, t):
        v, zero = x[:, 3], torch.zeros_like(x[:, 3])
        rows = [[zero, zero], [zero, zero], [zero, v / self.wheelbase], [torch.ones_like(v), zero]]
        return torch.stack([torch.stack(r, -1) for r in rows], 1)


class Drag(System):
    """``(p, v)``, ``u = a``: drag ``c_fwd`` forward and ``c_back`` backward (a mask), gain by torch.where."""

    state_dim, control_dim = 2, 1
    defaults = {"c_fwd": 0.4, "c_back": 1.1}

    def f(self, x, t):
        out = torch.empty_like(x)
        out[:, 0] = x[:, 1]
        forward = x[:, 1] > 0
        out[forward, 1] = -self.c_fwd * x[forward, 1]
        out[~forward, 1] = -self.c_back * x[~forward, 1]
        return out

    def g(self, x, t):
        gain = torch.where(x[:, 0] > 0, torch.ones_like(x[:, 0]), 0.5 * torch.ones_like(x[:, 0]))
        return torch.stack([torch.zeros_like(gain), gain], -1).unsqueeze(-1)


class SlicedUnicycle(System):
    """The paper's unicycle written with ``x[:, i:i+1]`` slices and torch.cat."""

    state_dim, control_dim = 3, 1
    defaults = {"r": 0.1, "L": 0.1, "u": 1.0}

    def f(self, x, t):
        theta = x[:, 2:3]
        speed = self.r * self.u
        return torch.cat([speed * torch.cos(theta), speed * torch.sin(theta), 0 * theta], dim=1)

    def g(self, x, t):
        col = torch.cat([0 * x[:, 0:1], 0 * x[:, 1:2], torch.ones_like(x[:, 2:3]) * self.r / self.L], dim=1)
        return col[:, :, None]


class Disc(Barrier):
    """``h = px² + py² − R²`` written with slices."""

    def __init__(self, radius=1.5):
        super().__init__()
        self.radius = radius

    def h(self, x, t):
        return (x[:, 0:1] ** 2 + x[:, 1:2] ** 2 - self.radius**2)[:, 0]


class Distance(Barrier):
    """``h = ‖p − c‖ − R`` by torch.linalg.norm."""

    def __init__(self, center=(0.5, -0.5), radius=0.5):
        super().__init__()
        self.center, self.radius = torch.tensor(center, dtype=F64), radius

    def h(self, x, t):
        return torch.linalg.norm(x[:, :2] - self.center.to(x), dim=-1) - self.radius


class SmoothMin(Barrier):
    """Two discs avoided at once: ``h = −logsumexp(−h_1, −h_2)``, ``h_i = ‖p − c_i‖² − R_i²``."""

    centers = ((1.0, 0.0), (-1.0, 0.5))
    radii = (0.5, 0.7)

    def h(self, x, t):
        c = torch.tensor(self.centers, dtype=x.dtype, device=x.device)
        d = x[:, None, :2] - c  # (B, 2 obstacles, 2)
        hi = (d * d).sum(-1) - torch.tensor(self.radii, dtype=x.dtype) ** 2
        return -torch.logsumexp(-hi, dim=1)


class Wall(Barrier):
    """``h = 4 − p²`` (stay in ``|p| < 2``)."""

    def h(self, x, t):
        return 4 - x[:, 0] ** 2


def _car_like(x, gain_a, gain_w, drift_extra):
    """Closed form for a circle ``|p|² − 1.5²`` on ``(px, py, θ, v)`` with ``ṗ = v(cos θ, sin θ)``."""
    px, py, th, v = x.unbind(1)
    c, s = torch.cos(th), torch.sin(th)
    h = px**2 + py**2 - 1.5**2
    hd = 2 * v * (px * c + py * s)
    drift = 2 * v**2 + drift_extra * 2 * (px * c + py * s)
    a = torch.stack([2 * (px * c + py * s) * gain_a, 2 * v * (py * c - px * s) * gain_w], 1)
    return h, hd, drift, a


def car_form(x, sys):
    v = x[:, 3]
    return _car_like(x, 1.0, torch.sigmoid(v), -sys.k * v)


def bicycle_form(x, sys):
    return _car_like(x, 1.0, x[:, 3] / sys.wheelbase, 0.0)


def drag_form(x, sys):
    p, v = x.unbind(1)
    accel = torch.where(v > 0, -sys.c_fwd * v, -sys.c_back * v)
    gain = torch.where(p > 0, 1.0, 0.5)
    return 4 - p**2, -2 * p * v, -2 * v**2 - 2 * p * accel, (-2 * p * gain)[:, None]


def sliced_form(x, sys):
    X, Y, T = x.unbind(1)
    s = sys.r * sys.u
    h = X**2 + Y**2 - 1.5**2
    hd = 2 * s * (X * torch.cos(T) + Y * torch.sin(T))
    return h, hd, 2 * s**2 + 0 * X, (2 * s * (Y * torch.cos(T) - X * torch.sin(T)) * sys.r / sys.L)[:, None]


def distance_form(x, sys, center=(0.5, -0.5), radius=0.5):
    d, v = x[:, :2] - torch.tensor(center, dtype=F64), x[:, 2:]
    rho, dv, k = d.norm(dim=1), (d * v).sum(1), sys.drag / sys.mass
    drift = (v * v).sum(1) / rho - dv**2 / rho**3 - k * dv / rho
    return rho - radius, dv / rho, drift, d / (rho[:, None] * sys.mass)


def smooth_min_form(x, sys):
    p, v, k = x[:, :2], x[:, 2:], sys.drag / sys.mass
    d = [p - torch.tensor(c, dtype=F64) for c in SmoothMin.centers]
    hi = torch.stack([(di * di).sum(1) - r**2 for di, r in zip(d, SmoothMin.radii)], 1)
    hdi = torch.stack([2 * (di * v).sum(1) for di in d], 1)
    hddi = torch.stack([2 * (v * v).sum(1) - 2 * k * (di * v).sum(1) for di in d], 1)
    w = torch.softmax(-hi, dim=1)
    h = -torch.logsumexp(-hi, dim=1)
    hd = (w * hdi).sum(1)
    drift = -(w * (hdi - hd[:, None]) * hdi).sum(1) + (w * hddi).sum(1)
    gain = sum(w[:, i:i + 1] * 2 * d[i] for i in range(2)) / sys.mass
    return h, hd, drift, gain


def double_integrator():
    return hocbf.make_system("double-integrator", mass=2.0, drag=0.3)


CATALOGUE = {
    "in-place-car": (Car, lambda: hocbf.make_barrier("circle", center=(0.0, 0.0), radius=1.5), car_form),
    "bicycle": (Bicycle, lambda: hocbf.make_barrier("circle", center=(0.0, 0.0), radius=1.5), bicycle_form),
    "mask-where": (Drag, Wall, drag_form),
    "slices": (SlicedUnicycle, Disc, sliced_form),
    "norm": (double_integrator, Distance, distance_form),
    "logsumexp": (double_integrator, SmoothMin, smooth_min_form),
}


def samples(n, B=100, seed=0, dtype=F64):
    g = torch.Generator().manual_seed(seed)
    x = 1.5 * torch.randn(B, n, generator=g, dtype=F64) + 0.1
    return x.to(dtype), torch.zeros(B, dtype=dtype)


def build(entry):
    make_system, make_barrier, form = CATALOGUE[entry]
    system = make_system()
    return system, HOCBF.exponential(make_barrier(), system, K=K), form


@pytest.mark.parametrize("entry", sorted(CATALOGUE))
def test_catalogue_matches_closed_form(entry):
    system, cbf, form = build(entry)
    assert cbf.relative_degree == 2
    x, t = samples(system.state_dim)
    h, hd, drift, gain = form(x, system)
    jet = cbf.jet(x, t)
    for got, want in ((jet.values[:, 0], h), (jet.values[:, 1], hd), (jet.drift, drift), (jet.gain, gain)):
        torch.testing.assert_close(got, want, atol=1e-10, rtol=1e-10)
    a, b = cbf.constraint(x, t)
    torch.testing.assert_close(a, gain, atol=1e-10, rtol=1e-10)
    torch.testing.assert_close(b, -(drift + K[1] * hd + K[0] * h), atol=1e-10, rtol=1e-10)


@pytest.mark.parametrize("entry", sorted(CATALOGUE))
def test_catalogue_in_float32(entry):
    """float32 states go through the jet and the filter in float32, close to the float64 closed form."""
    system, cbf, form = build(entry)
    x, t = samples(system.state_dim, dtype=torch.float32)
    filt = SafetyFilter(system, [cbf], Gains(system.control_dim))
    out = filt.filter(x, t)
    assert out.u.dtype == out.a.dtype == out.b.dtype == torch.float32
    h, hd, drift, gain = form(x.double(), system)
    torch.testing.assert_close(out.a[:, 0].double(), gain, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(out.b[:, 0].double(), -(drift + K[1] * hd + K[0] * h), atol=1e-4, rtol=1e-4)


class Gains(Controller):
    """A smooth nominal controller for any system: ``u = tanh(x[:, :m])``."""

    def __init__(self, m):
        self.m = m

    def __call__(self, x, t):
        return torch.tanh(x[:, : self.m])


#: catalogue entries the fast path cannot trace yet, and a word of its warning (they run on the autodiff filter):
#: the gradient of an in-place write into a slice is an ``aten.as_strided`` (no scalar rule), a boolean mask
#: is an index computed from the state
FAST_FALLBACK = {"in-place-car": "aten.as_strided", "mask-where": "data-dependent"}


@pytest.mark.parametrize("entry", sorted(CATALOGUE))
def test_catalogue_fast_path_agrees_or_falls_back(entry):
    system, cbf, _ = build(entry)
    filt = SafetyFilter(system, [cbf], Gains(system.control_dim))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fast = compile_filter(filt)
    fell_back = [w for w in caught if issubclass(w.category, FastPathWarning)]
    assert fast.active == (not fell_back), [str(w.message) for w in fell_back]
    if fell_back:  # only the known cases, for the known reason (a fast path that learns them may trace them)
        assert entry in FAST_FALLBACK and FAST_FALLBACK[entry] in str(fell_back[0].message), str(fell_back[0].message)
    for B in (1, 30):
        x, t = samples(system.state_dim, B, seed=3)
        got, want = fast.filter(x, t), filt.filter(x, t)
        for name in ("u", "a", "b", "h"):
            torch.testing.assert_close(getattr(got, name), getattr(want, name), atol=1e-10, rtol=1e-10, msg=name)


def test_batched_jet_equals_one_state_at_a_time():
    system, cbf, _ = build("in-place-car")
    x, t = samples(4, 20)
    jet = cbf.jet(x, t)
    rows = [cbf.jet(x[i:i + 1], t[i:i + 1]) for i in range(20)]
    torch.testing.assert_close(jet.gain, torch.cat([r.gain for r in rows]), atol=1e-13, rtol=0)
    torch.testing.assert_close(jet.drift, torch.cat([r.drift for r in rows]), atol=1e-13, rtol=0)


def test_order_three_with_a_time_varying_where_barrier():
    """``h = p + 1 + 0.1 t`` behind torch.where, on a triple integrator filled in place: r = 3."""

    class Triple(System):
        state_dim, control_dim = 3, 1

        def f(self, x, t):
            out = torch.zeros_like(x)
            out[:, :2] = x[:, 1:]
            return out

        def g(self, x, t):
            G = torch.zeros(x.shape[0], 3, 1, dtype=x.dtype)
            G[:, 2, 0] = 2.0
            return G

    class Ramp(Barrier):
        def h(self, x, t):
            return torch.where(x[:, 0] > -50, x[:, 0] + 1 + 0.1 * t, x[:, 0])

    cbf = HOCBF.exponential(Ramp(), Triple(), K=[1.0, 3.0, 3.0])
    x, _ = samples(3)
    t = torch.linspace(0, 4, len(x), dtype=F64)
    jet = cbf.jet(x, t)
    p, v, acc = x.unbind(1)
    torch.testing.assert_close(jet.values, torch.stack([p + 1 + 0.1 * t, v + 0.1, acc], 1), atol=1e-12, rtol=0)
    torch.testing.assert_close(jet.drift, torch.zeros_like(p), atol=1e-12, rtol=0)
    torch.testing.assert_close(jet.gain[:, 0], torch.full_like(p, 2.0), atol=1e-12, rtol=0)


# --- dtype and device ----------------------------------------------------------------------------------

class Float32Drift(Car):
    def f(self, x, t):
        return super().f(x.float(), t.float())  # computes in float32 on float64 states


def test_float32_f_on_float64_states_works_and_warns():
    bar = hocbf.make_barrier("circle", center=(0.0, 0.0), radius=1.5)
    with pytest.warns(CastWarning, match=r"Float32Drift.f\(x, t\) returns torch.float32.*dtype=x.dtype"):
        cbf = HOCBF.exponential(bar, Float32Drift(), K=K)
    x, t = samples(4)
    jet = cbf.jet(x, t)
    assert jet.values.dtype == jet.drift.dtype == jet.gain.dtype == F64
    h, hd, drift, gain = car_form(x, cbf.system)
    torch.testing.assert_close(jet.values[:, 1], hd, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(jet.drift, drift, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(jet.gain, gain, atol=1e-5, rtol=1e-5)


def test_float64_constant_on_float32_states_is_cast_silently():
    class Distance64(Distance):
        def h(self, x, t):  # x - center promotes float32 states to float64
            return torch.linalg.norm(x[:, :2] - self.center, dim=-1) - self.radius

    system = double_integrator()
    cbf = HOCBF.exponential(Distance64(), system, K=K)
    x, t = samples(4, dtype=torch.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        jet = cbf.jet(x, t)
    assert jet.values.dtype == jet.drift.dtype == jet.gain.dtype == torch.float32
    h, hd, drift, gain = distance_form(x.double(), system)
    torch.testing.assert_close(jet.gain.double(), gain, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(jet.drift.double(), drift, atol=1e-4, rtol=1e-4)


def test_learned_residual_takes_float32_states():
    from hocbf.learning.mlp import MLPResidual

    system, cbf, _ = build("in-place-car")
    torch.manual_seed(0)
    model = MLPResidual.for_hocbf(cbf, hidden=(16,))
    filt = SafetyFilter(system, [cbf], Gains(2), residuals=[model])
    x, t = samples(4, 20, dtype=torch.float32)
    out = filt.filter(x, t)
    ref = filt.filter(x.double(), t.double())
    assert out.u.dtype == torch.float32
    torch.testing.assert_close(out.b.double(), ref.b, atol=1e-4, rtol=1e-4)


# --- bad patterns: each gets its named error -----------------------------------------------------------

def _car(name, **methods):
    return type(name, (Car,), methods)()


def _circle():
    return hocbf.make_barrier("circle", center=(0.0, 0.0), radius=1.5)


BAD = {
    "numpy in f": (lambda: _car("NumpyCar", f=lambda self, x, t: Car.f(self, x, t) * torch.as_tensor(np.cos(x[:, :1]))),
                   "NumpyCar.f", ["numpy", "np.sin(x)", "torch function"]),
    "x.numpy() in g": (lambda: _car("NumpyG", g=lambda self, x, t: Car.g(self, x, t) * float(x.detach().numpy()[0, 0])),
                       "NumpyG.g", ["numpy", ".numpy()", "torch function"]),
    ".item() in g": (lambda: _car("ItemCar", g=lambda self, x, t: Car.g(self, x, t) * x[0, 3].item()),
                     "ItemCar.g", ["Python number", ".item()", "torch.where"]),
    "float() branch in f": (lambda: _car("BranchCar", f=lambda self, x, t: Car.f(self, x, t) * (2.0 if float(x[0, 0]) > 0 else 1.0)),
                            "BranchCar.f", ["Python number", "float(...)", "torch.where", "mask"]),
    "if on a tensor in f": (lambda: _car("IfCar", f=lambda self, x, t: Car.f(self, x, t) if (x[:, 3] > 0).all() else -Car.f(self, x, t)),
                            "IfCar.f", ["Python number", "an `if`", "torch.where"]),
    "writes into x": (lambda: _car("WrapCar", f=lambda self, x, t: (x.__setitem__((slice(None), 2), x[:, 2] % 6.0), Car.f(self, x, t))[1]),
                      "WrapCar.f", ["writes into its input x", "x[...] = ...", "x.clone()"]),
    "x.mul_ on a view": (lambda: _car("ScaleCar", g=lambda self, x, t: (x[:, 3].mul_(1.0), Car.g(self, x, t))[1]),
                         "ScaleCar.g", ["writes into its input x", "x.mul_(...)", "clone"]),
    "writes into t": (lambda: _car("ClockCar", f=lambda self, x, t: (t.add_(1.0), Car.f(self, x, t))[1]),
                      "ClockCar.f", ["writes into its input t", "t.add_(...)"]),
    "float32 matmul in g": (lambda: _car("MatCar", g=lambda self, x, t: Car.g(self, x, t) @ torch.eye(2)),
                            "MatCar.g", ["mixes dtypes", "torch.float64", "dtype=x.dtype"]),
    "a tensor on another device in g": (lambda: _car("MetaCar", g=lambda self, x, t: Car.g(self, x, t) + torch.ones(
        x.shape[0], 4, 2, dtype=x.dtype, device="meta")), "MetaCar.g", ["another device", "(cpu)", "device=x.device"]),
    "batch mean in f": (lambda: _car("MeanCar", f=lambda self, x, t: Car.f(self, x - x.mean(0), t)),
                        "MeanCar.f", ["mixes rows of the batch", "dim=0", "dim=-1"]),
    "cumsum over the batch in g": (lambda: _car("SumCar", g=lambda self, x, t: Car.g(self, x.cumsum(0), t)),
                                   "SumCar.g", ["mixes rows of the batch"]),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_pattern_gets_its_named_error(case):
    make, name, needles = BAD[case]
    x, t = samples(4, 64, seed=5)
    before = x.clone()
    with pytest.raises(UserCodeError) as info:
        HOCBF.exponential(_circle(), make(), K=K, samples=(x, t))
    message = str(info.value)
    assert message.startswith(name), message
    for needle in needles:
        assert needle in message, (needle, message)
    for raw in RAW:
        assert raw not in message, (raw, message)
    assert torch.equal(x, before) and torch.equal(t, torch.zeros_like(t))  # the samples are untouched


def test_sort_across_the_batch_in_h_is_named():
    class Ranked(Barrier):
        def h(self, x, t):
            return x[:, 0].sort().values - 1.0

    with pytest.raises(UserCodeError, match=r"^Ranked.h mixes rows of the batch: changing sample state 32 alone"):
        HOCBF(Ranked(), hocbf.make_system("double-integrator"))


def test_user_code_error_is_a_config_error():
    assert issubclass(UserCodeError, ConfigError)


def test_an_autograd_function_without_forward_mode_is_named():
    class Clip(torch.autograd.Function):  # reverse mode only: the jet's jvp cannot pass
        @staticmethod
        def forward(ctx, v):
            return v.clamp(-5, 5)

        @staticmethod
        def backward(ctx, grad):
            return grad

    car = _car("ClipCar", f=lambda self, x, t: Car.f(self, Clip.apply(x), t))
    with pytest.raises(UserCodeError, match=r"^ClipCar.f\(x, t\) cannot be differentiated by hocbf's autodiff"):
        HOCBF.exponential(_circle(), car, K=K)


def test_failure_of_the_jet_after_set_up_names_the_function():
    """Fine on the float64 samples, but a float64 matrix meets float32 states at run time: named then."""

    class Mixed(Car):
        def g(self, x, t):
            return super().g(x, t) @ torch.eye(2, dtype=F64)

    cbf = HOCBF.exponential(_circle(), Mixed(), K=K)
    x, t = samples(4, 8, dtype=torch.float32)
    with pytest.raises(UserCodeError, match=r"^Mixed.g mixes dtypes: the states are torch.float32") as info:
        cbf.jet(x, t)
    assert not any(raw in str(info.value) for raw in RAW)


def test_a_function_nan_at_the_perturbed_state_does_not_mix_rows():
    class Bounded(Barrier):
        def h(self, x, t):
            return torch.sqrt(5.0 - x[:, 0]) - 1.0  # NaN for p > 5: the perturbed state (1.5 p + 0.5 = 6.5)

    x, t = samples(4, 64)
    x[:, 0] = x[:, 0].clamp(-3, 3)
    x[32, 0] = 4.0
    cbf = HOCBF(Bounded(), hocbf.make_system("double-integrator"), relative_degree=2, samples=(x, t))
    p, v = x[:, 0], x[:, 2]
    torch.testing.assert_close(cbf.jet(x, t).values[:, 1], -v / (2 * torch.sqrt(5 - p)), atol=1e-12, rtol=0)


def test_a_copy_between_devices_warns_once_naming_the_function():
    """The jet casts a g returning another device's tensor to the states' device, and says so once."""

    class Elsewhere(Car):
        def g(self, x, t):
            return super().g(x, t).to("meta")

    from hocbf.jet import like_state

    g = like_state(Elsewhere().g, "Elsewhere.g")
    x, t = samples(4, 3)
    with pytest.warns(CastWarning, match=r"Elsewhere.g\(x, t\) returns a tensor on meta for states on cpu"):
        with pytest.raises(NotImplementedError):  # a meta tensor has no data to copy back (a real device has)
            g(x, t)

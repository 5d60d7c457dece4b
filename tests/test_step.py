"""`SafetyFilter.step`: one numpy state per call (a control loop's tick) equals `filter` on every path, and
code traced from a component retraces after one of its attributes is assigned (`hocbf.edits`)."""
from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

import hocbf
from hocbf import HOCBF, InfeasibleError, NonFiniteError, SafetyFilter, ShapeError
from hocbf.errors import FastPathWarning

from conftest import paper_starts

K = [1.0, 6.0]


def paper_filter(**kwargs) -> SafetyFilter:
    """Experiment 1 as a user writes it (``kwargs`` go to `SafetyFilter`)."""
    system = hocbf.make_system("unicycle")
    circle = hocbf.make_barrier("circle", center=(0.0, 0.0), radius=1.5)
    ctrl = hocbf.make_controller("go-to-goal", system=system, goal=(2.5, 2.5))
    return SafetyFilter(system, [HOCBF.exponential(circle, system, K=K)], ctrl, **kwargs)


def three_barriers(**kwargs) -> SafetyFilter:
    """Experiment 2: two circles and an ellipse (three rows, one input)."""
    system = hocbf.make_system("unicycle")
    barriers = [hocbf.make_barrier("circle", center=(-2.0, 1.0), radius=0.5),
                hocbf.make_barrier("circle", center=(1.0, 1.0), radius=1.0),
                hocbf.make_barrier("ellipse", center=(-1.0, -1.0), axes=(1.0, 0.5))]
    ctrl = hocbf.make_controller("go-to-goal", system=system, goal=(2.5, 2.5))
    return SafetyFilter(system, [HOCBF.exponential(b, system, K=K) for b in barriers], ctrl, **kwargs)


def near_states(n: int, seed: int = 0) -> torch.Tensor:
    """States around the obstacles, any heading (many with a binding row, some inside: relaxed)."""
    g = torch.Generator().manual_seed(seed)
    p = -2.6 + 5.2 * torch.rand(n, 2, generator=g, dtype=torch.float64)
    theta = -np.pi + 2 * np.pi * torch.rand(n, 1, generator=g, dtype=torch.float64)
    return torch.cat([torch.cat([paper_starts(n // 4, seed)[:, :2], p[: n - n // 4]]),
                      torch.cat([paper_starts(n // 4, seed)[:, 2:], theta[: n - n // 4]])], 1)


def steps(filt: SafetyFilter, x: torch.Tensor, t: float = 0.0, u_nominal=None) -> np.ndarray:
    return np.stack([filt.step(x[i].numpy(), t, None if u_nominal is None else u_nominal[i].numpy())
                     for i in range(len(x))])


@pytest.mark.parametrize("build", [paper_filter, three_barriers], ids=["one-row", "three-rows"])
def test_step_equals_filter_on_the_generated_path(build):
    filt, x = build(), near_states(300)
    t = torch.zeros(len(x), dtype=torch.float64)
    want = filt.filter(x, t)
    got = steps(filt, x)
    assert filt.compiled()._ticks, "the tick did not run: the test would compare filter with itself"
    scale = 1.0 + float(want.u.abs().max())
    assert np.abs(got - want.u.numpy()).max() <= 1e-12 * scale
    relaxed = int((want.status != 0).sum())
    assert 0 < relaxed < len(x), "the sample must hold relaxed and optimal states"
    assert filt.relaxed_steps == relaxed


@pytest.mark.parametrize("kwargs", [{"fast": False}, {"solver": "daqp"}, {"solver": "active-set"}],
                         ids=["autodiff", "daqp-not-fused", "active-set"])
def test_step_equals_filter_on_the_other_paths(kwargs):
    filt, x = three_barriers(**kwargs), near_states(60, seed=1)
    want = filt.filter(x, torch.zeros(len(x), dtype=torch.float64)).u.numpy()
    got = steps(filt, x)
    assert np.abs(got - want).max() <= 1e-12 * (1.0 + np.abs(want).max())


def test_step_with_a_given_nominal_input_and_no_controller():
    source = paper_filter()
    filt = SafetyFilter(source.system, source.cbfs, None)
    x = near_states(80, seed=2)
    k = torch.linspace(-1.5, 1.5, len(x), dtype=torch.float64)[:, None]
    want = filt.filter(x, torch.zeros(len(x), dtype=torch.float64), k).u.numpy()
    assert np.abs(steps(filt, x, 0.0, k) - want).max() <= 1e-12
    assert filt.compiled()._ticks.get(True) is not None
    with pytest.raises(hocbf.ConfigError, match="u_nominal"):
        filt.step(x[0].numpy())


def test_step_writes_into_out_and_takes_lists_and_tensors():
    filt, x = paper_filter(), near_states(4, seed=3)
    out = np.full(1, np.nan)
    got = filt.step(x[0].tolist(), 0.0, out=out)
    assert got is out and out[0] == filt.step(x[0], 0.0)[0] == float(filt(x[:1], torch.zeros(1, dtype=torch.float64)))
    first = filt.step(x[1].numpy())
    filt.step(x[2].numpy())
    assert first[0] == float(filt(x[1:2], torch.zeros(1, dtype=torch.float64))), "step returned a buffer it reuses"


def test_step_counts_and_raises_on_relaxed_states():
    x = torch.tensor([[0.5, 0.0, np.pi]], dtype=torch.float64)  # inside the circle, heading further in
    filt = paper_filter()
    filt.step(x[0].numpy())
    assert filt.last_status == hocbf.RELAXED and filt.relaxed_steps == 1
    with pytest.raises(InfeasibleError):
        paper_filter(policy="raise").step(x[0].numpy())


def test_step_bad_input_is_named():
    filt = paper_filter()
    with pytest.raises(ShapeError, match="x of 3 numbers"):
        filt.step(np.zeros(4))
    with pytest.raises(NonFiniteError):
        filt.step(np.array([np.nan, 0.0, 0.0]))
    given = SafetyFilter(filt.system, filt.cbfs, None)
    with pytest.raises(NonFiniteError, match="u_nominal"):
        given.step(np.array([-2.0, -2.0, 0.7]), 0.0, np.array([np.nan]))
    with pytest.raises(ShapeError, match="u_nominal of 1"):
        given.step(np.array([-2.0, -2.0, 0.7]), 0.0, np.zeros(2))
    with pytest.raises(ShapeError, match="x as 3 numbers"):
        filt.step("abc")


def test_step_takes_a_tensor_that_requires_grad_and_float32_without_a_graph():
    filt = paper_filter()
    x = torch.tensor([-2.0, -1.0, 0.7], dtype=torch.float64, requires_grad=True)
    want = filt.step(x.detach().numpy())
    assert np.array_equal(filt.step(x), want)
    assert np.abs(filt.step(x.detach().float()) - want).max() <= 1e-6


def test_step_reads_run_time_parameters_at_each_call():
    filt, x = paper_filter(), near_states(40, seed=4)
    steps(filt, x)
    for center in [(0.4, -0.3), (-1.0, 0.8)]:
        filt.update({"circle.center": center})
        want = filt.filter(x, torch.zeros(len(x), dtype=torch.float64)).u.numpy()
        assert np.abs(steps(filt, x) - want).max() <= 1e-12
    assert filt.compiled().traces == 1, "a run-time parameter must not retrace"


def test_step_from_threads_equals_one_thread():
    filt, x = three_barriers(), near_states(200, seed=5)
    want = steps(filt, x)
    got = np.full_like(want, np.nan)

    def work(rows):
        for _ in range(5):
            for i in rows:
                got[i] = filt.step(x[i].numpy())

    threads = [threading.Thread(target=work, args=(range(k, len(x), 4),)) for k in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert np.array_equal(got, want)


@pytest.mark.parametrize("change", ["barrier", "constants", "constants-in-place", "system", "controller"])
def test_an_assigned_attribute_retraces(change):
    """The generated code bakes the components' attributes in: after an assignment it must retrace, not answer
    with the old value (before `hocbf.edits`, the radius and the controller's gain were silently stale)."""
    edit = {"barrier": lambda f: setattr(f.cbfs[0].barrier, "radius", 2.5),
            "constants": lambda f: setattr(f.cbfs[0], "c", [3.0, 2.0]),
            "constants-in-place": lambda f: f.cbfs[0].c.__setitem__(0, 3.0),
            "system": lambda f: setattr(f.system, "u", 2.0),
            "controller": lambda f: setattr(f.controller, "gain", 3.0)}[change]
    x = near_states(60, seed=6)
    t = torch.zeros(len(x), dtype=torch.float64)
    fast, exact = paper_filter(), paper_filter(fast=False)
    before = fast(x, t)
    edit(fast), edit(exact)
    want = exact(x, t)
    assert float((want - before).abs().max()) > 1e-3, "the edit must change the answer, else the test is empty"
    assert float((fast(x, t) - want).abs().max()) <= 1e-9
    assert np.abs(steps(fast, x) - want.numpy()).max() <= 1e-9
    assert fast.compiled().traces == 2


def test_a_system_parameter_assignment_is_checked():
    system = hocbf.make_system("unicycle")
    system.u = 0.5
    assert system.params["u"] == 0.5 and "u" not in vars(system)
    with pytest.raises(hocbf.ConfigError, match="'u' must be a finite number"):
        system.u = float("nan")


class Counting(hocbf.Controller):
    """A stateful nominal controller: ``k = gain·(heading error) + 0.1·calls`` (``calls`` counts its calls)."""

    def __init__(self) -> None:
        self.calls = 0

    def __call__(self, x, t):
        self.calls += 1
        return (0.5 * torch.sin(x[:, 2:3]) + 0.1 * self.calls).clamp(-2.0, 2.0)


def test_a_stateful_controller_runs_in_torch_and_keeps_its_state():
    source = paper_filter()
    fast = SafetyFilter(source.system, source.cbfs, Counting())
    exact = SafetyFilter(source.system, source.cbfs, Counting(), fast=False)
    x, t = near_states(20, seed=7), torch.zeros(20, dtype=torch.float64)
    fast(x, t)
    exact.controller.calls = fast.controller.calls  # the trace and its validation called it too
    for _ in range(3):
        assert float((fast(x, t) - exact(x, t)).abs().max()) <= 1e-12
    assert fast.compiled()._kernels[False].torch_controller


def test_moving_the_goal_at_each_call_stops_retracing():
    filt, x = paper_filter(), near_states(20, seed=8)
    t = torch.zeros(len(x), dtype=torch.float64)
    exact = paper_filter(fast=False)
    with pytest.warns(FastPathWarning, match="stateful"):
        for i in range(6):
            filt.controller.gain = 1.0 + 0.1 * i
            exact.controller.gain = 1.0 + 0.1 * i
            assert float((filt(x, t) - exact(x, t)).abs().max()) <= 1e-12
    assert filt.compiled().traces <= 4

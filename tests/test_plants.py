"""Real plants (hocbf.plant): the model plant is today's simulate bit for bit; noise, delay, lag and disturbance
do what they say; a seeded plant repeats; a plant study resumes; bad input names the field."""
from __future__ import annotations

import copy
import math

import pandas as pd
import pytest
import torch
from conftest import interrupt_at_cell
from hocbf_plugins.unicycle import Unicycle

from hocbf import ConfigError, make_barrier, make_controller, make_plant, make_system, simulate, simulate_plant
from hocbf.chain import HOCBF
from hocbf.plant import (ActuatorLag, DelayPredictor, Disturbance, MeasurementDelay, MeasurementNoise, ModelPlant, Plant, check_dims,
                         wrap)
from hocbf.registry import make_solver, register, unregister
from hocbf.safety_filter import SafetyFilter
from hocbf.study import Study, parse_study, reproducible
from hocbf.study import runner

DT = 0.2
pytestmark = pytest.mark.filterwarnings("ignore::hocbf.learning.margin.CoverageWarning")


def unicycle_filter(system, fast: bool = False):
    bar = make_barrier("moving-circle", center=(-2.0, 0.0), velocity=(0.06, 0.0), radius=0.5)
    cbf = HOCBF.exponential(bar, system, (1.0, 6.0))
    ctrl = make_controller("go-to-goal", system=system, goal=(2.5, 2.5), k=0.5)
    return SafetyFilter(system, [cbf], ctrl, make_solver("closed-form"), **({"fast": True} if fast else {}))


def starts(n: int = 8) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    xy = -2.5 + torch.rand(n, 2, generator=g, dtype=torch.float64)
    return torch.cat([xy, torch.full((n, 1), math.pi / 4, dtype=torch.float64)], 1)


def step_loop(monkeypatch) -> None:
    """Take the model plant's fused rollout away: `simulate_plant` steps it, the filter called step by step."""
    monkeypatch.setattr(ModelPlant, "fused_rollout", Plant.fused_rollout)


def test_model_plant_is_simulate_bit_for_bit(monkeypatch):
    nominal = make_system("unicycle")
    real = nominal.with_params(u=0.7)
    filt = unicycle_filter(nominal)
    goal = lambda x: (x[:, :2] - torch.tensor([2.5, 2.5], dtype=x.dtype)).abs().max(1).values <= 0.25  # noqa: E731
    ref = simulate(real, filt, starts(), DT, 300, goal=goal, stop_on_goal=True, tol=0.01)
    assert [step for step in filt.compiled()._rollouts.values() if step is not None]  # the fused C rollout ran
    step_loop(monkeypatch)
    got = simulate_plant(ModelPlant(real), filt, starts(), DT, 300, goal=goal, stop_on_goal=True, tol=0.01)
    for name in ("t", "x", "u", "h", "min_h", "safe", "steps", "infeasible", "reached_goal"):
        assert torch.equal(getattr(got, name), getattr(ref, name)), name
    assert torch.equal(got.y, ref.x) and not bool(got.nonfinite.any())
    assert float(ref.min_h.min()) < 0.3  # the rollouts meet the obstacle: the comparison covers the filter


class DriftingUnicycle(Unicycle):
    """The unicycle in a current that turns with time, ``ẋ += w·cos t``, ``ẏ += w·sin t``: a time-varying ``f``."""

    defaults = {**Unicycle.defaults, "w": 0.05}

    def f(self, x, t):
        return super().f(x, t) + self.w * torch.stack([torch.cos(t), torch.sin(t), torch.zeros_like(t)], -1)


def test_model_plant_of_a_time_varying_system_is_simulate_bit_for_bit(monkeypatch):
    """``f`` depends on ``t``: a plant whose clock stood still (or ran off) would integrate another current."""
    real = DriftingUnicycle(u=0.7)
    filt = unicycle_filter(DriftingUnicycle())
    ref = simulate(real, filt, starts(), DT, 120, t0=0.4, tol=0.01)
    step_loop(monkeypatch)  # ModelPlant.step, clock and all
    plant = ModelPlant(real)
    got = simulate_plant(plant, filt, starts(), DT, 120, t0=0.4, tol=0.01)
    for name in ("t", "x", "u", "h", "min_h", "safe", "steps", "infeasible"):
        assert torch.equal(getattr(got, name), getattr(ref, name)), name
    assert plant.t.tolist() == pytest.approx([0.4 + 120 * DT] * 8, rel=1e-12)  # the plant's clock ran with it
    still = simulate(real.with_params(w=0.0), filt, starts(), DT, 120, t0=0.4, tol=0.01)
    assert float((ref.x[:, -1, :2] - still.x[:, -1, :2]).norm(dim=1).min()) > 0.02  # the current moved them


def test_rk4_evaluates_a_time_varying_f_at_its_stage_times():
    """``ẋ = w cos t`` (the robot standing, ``u = 0``): one step is Simpson's rule, exact to ``dt⁵``, not ``dt²``."""
    plant = ModelPlant(DriftingUnicycle(u=0.0, w=1.0))
    x0 = torch.zeros(2, 3, dtype=torch.float64)
    plant.reset(x0, t0=0.4)
    x = plant.step(torch.zeros(2, 1, dtype=torch.float64), DT)
    assert x[:, 0].tolist() == pytest.approx([math.sin(0.4 + DT) - math.sin(0.4)] * 2, abs=1e-7)
    assert x[:, 1].tolist() == pytest.approx([math.cos(0.4) - math.cos(0.4 + DT)] * 2, abs=1e-7)


def zero_policy(y, t):
    return torch.zeros(y.shape[0], 1, dtype=y.dtype)


def test_noise_has_the_stated_std_per_entry_and_is_fresh_each_step():
    std = (0.05, 0.2, 0.0)
    plant = MeasurementNoise(ModelPlant(make_system("unicycle")), std)
    x0 = starts(4000)
    ys = [plant.reset(x0) - plant.state]
    for _ in range(3):
        ys.append(plant.step(torch.zeros(4000, 1, dtype=torch.float64), DT) - plant.state)
    err = torch.stack(ys)  # (steps, B, n)
    got = err.std(dim=(0, 1))
    assert got[0] == pytest.approx(0.05, rel=0.04) and got[1] == pytest.approx(0.2, rel=0.04) and got[2] == 0
    assert err.mean(dim=(0, 1)).abs().max() < 0.01
    corr = torch.corrcoef(torch.stack([err[0, :, 1], err[1, :, 1]]))[0, 1]
    assert abs(float(corr)) < 0.06  # a new draw each measurement, not a fixed offset


def test_noise_is_one_seeded_randn_per_measurement_bit_for_bit():
    # the stream every noisy run so far was drawn from (results stay reproducible across versions)
    std = torch.tensor([0.05, 0.2, 0.01], dtype=torch.float64)
    plant = MeasurementNoise(ModelPlant(make_system("unicycle"), seed=3), std.tolist())
    x0, u = starts(5), torch.full((5, 1), 0.4, dtype=torch.float64)
    got = [plant.reset(x0) - plant.state]
    for _ in range(4):
        y = plant.step(u, DT)
        got.append(y - plant.state)
    g = torch.Generator().manual_seed(3 * 7919 + 1)
    want = [torch.randn((5, 3), generator=g, dtype=torch.float64) * std for _ in range(5)]
    for k, (a, b) in enumerate(zip(got, want)):
        assert torch.allclose(a, b, rtol=0, atol=1e-15), k  # y - x: the draw, up to the rounding of x + ε


def test_delay_shifts_the_measurement_by_k_steps():
    real = make_system("unicycle")
    u = torch.linspace(-1, 1, 6, dtype=torch.float64)[:, None]
    exact = simulate_plant(ModelPlant(real), lambda y, t: u, starts(6), DT, 20)
    delayed = simulate_plant(MeasurementDelay(ModelPlant(real), 3), lambda y, t: u, starts(6), DT, 20)
    assert torch.equal(delayed.x, exact.x)  # the plant is the same, only what is measured moves
    assert torch.equal(delayed.y[:, 3:], exact.x[:, :-3])
    assert torch.equal(delayed.y[:, :3], exact.x[:, :1].expand(-1, 3, -1))  # before k steps: the first measurement


def test_delay_predictor_with_the_true_model_measures_the_state():
    real = DriftingUnicycle(w=0.5)  # f depends on t: the prediction must start at the measurement's time
    u = torch.linspace(-1, 1, 6, dtype=torch.float64)[:, None]
    policy = lambda y, t: u * torch.cos(3 * t)[:, None]  # noqa: E731 - commands that change every step
    exact = simulate_plant(ModelPlant(real), policy, starts(6), DT, 20, t0=0.4)
    predicted = simulate_plant(wrap(ModelPlant(real), delay=3, predictor=real), policy, starts(6), DT, 20, t0=0.4)
    assert torch.equal(predicted.x, exact.x)
    torch.testing.assert_close(predicted.y, exact.x, rtol=0, atol=1e-12)  # RK4 from y_{j-3} by u_{j-3..j-1}
    late = simulate_plant(wrap(ModelPlant(real), delay=3), policy, starts(6), DT, 20, t0=0.4)
    assert (late.y - exact.x).abs().max() > 0.1  # without the predictor the measurement is 3 steps old


def test_delay_predictor_with_a_wrong_model_errs_by_k_steps_of_it():
    real, nominal = make_system("double-integrator", mass=1.3), make_system("double-integrator", mass=1.0)
    u = torch.tensor([[1.0, -0.5]], dtype=torch.float64).expand(4, -1)
    x0 = torch.zeros(4, 4, dtype=torch.float64)
    for k in (1, 4):
        traj = simulate_plant(DelayPredictor(ModelPlant(real), k, nominal), lambda y, t: u, x0, 0.1, 12)
        # the velocity predicted k steps ahead with the wrong mass: off by k·dt·|u|·(1/1.0 − 1/1.3) once k steps ran
        err = (traj.y[:, -1, 2:] - traj.x[:, -1, 2:]).abs()
        torch.testing.assert_close(err[0], k * 0.1 * u[0].abs() * (1 - 1 / 1.3), rtol=1e-9, atol=0)
    with pytest.raises(ConfigError, match="predictor's model"):
        DelayPredictor(ModelPlant(real), 2, make_system("unicycle"))


def test_lag_filters_the_input_with_its_time_constant():
    real = make_system("unicycle", u=0.0)  # θ̇ = (r/L) u_a alone
    plant = ActuatorLag(ModelPlant(real), tau=0.5)
    plant.reset(starts(1))
    theta0 = float(plant.state[0, 2])
    plant.step(torch.ones(1, 1, dtype=torch.float64), DT)
    assert float(plant.state[0, 2]) - theta0 == pytest.approx((1 - math.exp(-DT / 0.5)) * DT, rel=1e-12)


def test_disturbance_adds_its_bias_per_unit_time():
    plant = Disturbance(ModelPlant(make_system("unicycle", u=0.0)), bias=(0.1, -0.2, 0.0))
    x0 = starts(3)
    plant.reset(x0)
    for _ in range(10):
        plant.step(torch.zeros(3, 1, dtype=torch.float64), DT)
    assert torch.allclose(plant.state - x0, torch.tensor([0.2, -0.4, 0.0], dtype=torch.float64).expand(3, 3),
                          atol=1e-12)
    # the oracle's model is the drifted one: ẋ = f + bias + g u, which the plant follows exactly here (f = 0)
    model = plant.model
    bias = torch.tensor([0.1, -0.2, 0.0], dtype=torch.float64)
    x, t = 3 * torch.randn(5, 3, dtype=torch.float64), torch.zeros(5, dtype=torch.float64)
    u = torch.randn(5, 1, dtype=torch.float64)
    inner = make_system("unicycle", u=0.0)
    torch.testing.assert_close(model.dynamics(x, t, u), inner.dynamics(x, t, u) + bias, rtol=1e-15, atol=0)
    assert model.with_params(u=0.3).u == 0.3 and torch.equal(model.with_params(u=0.3).bias, model.bias)
    assert model.name == inner.name and model.control_bounds == inner.control_bounds
    traj = simulate(model, lambda x, t: torch.zeros(3, 1, dtype=x.dtype), x0, DT, 10)
    torch.testing.assert_close(traj.x[:, -1], plant.state, rtol=1e-12, atol=1e-12)
    assert Disturbance(ModelPlant(inner), process_std=0.1).model is inner  # noise alone: the model is kept


def test_seeded_plant_is_deterministic_and_the_seed_matters():
    def run(seed):
        base = ModelPlant(make_system("unicycle"), seed=seed)
        plant = wrap(base, noise_std=0.05, process_std=0.01, delay=1, lag=0.3)
        return simulate_plant(plant, unicycle_filter(make_system("unicycle")), starts(), DT, 50)
    a, b, c = run(4), run(4), run(5)
    assert torch.equal(a.x, b.x) and torch.equal(a.y, b.y) and torch.equal(a.u, b.u)
    assert not torch.equal(a.y, c.y)


def test_bad_plant_input_names_the_field():
    uni = ModelPlant(make_system("unicycle"))
    with pytest.raises(ConfigError, match="noise_std"):
        MeasurementNoise(uni, -0.1)
    with pytest.raises(ConfigError, match="noise_std.*3 numbers"):
        MeasurementNoise(uni, (0.1, 0.1))
    with pytest.raises(ConfigError, match="delay"):
        MeasurementDelay(uni, -1)
    with pytest.raises(ConfigError, match="lag"):
        wrap(uni, lag=-0.5)
    with pytest.raises(ConfigError, match=r"state_dim=4, control_dim=2.*'unicycle' has state_dim=3, control_dim=1"):
        check_dims(make_plant("model", system="double-integrator"), make_system("unicycle"))


class LosesRowZero(ModelPlant):
    """A model plant whose first system turns NaN at its fourth step."""

    def step(self, u, dt):
        x = super().step(u, dt)
        if float(self._t[0]) > 3.5 * dt:
            self._x = x.clone()
            self._x[0] = float("nan")
        return self._x


def test_a_plant_that_goes_nan_marks_the_rollout_and_the_others_go_on():
    traj = simulate_plant(LosesRowZero(make_system("unicycle")), zero_policy, starts(3), DT, 20)
    assert traj.nonfinite.tolist() == [True, False, False]
    assert traj.steps.tolist() == [3, 20, 20]
    assert bool(torch.isfinite(traj.x).all())  # frozen at its last finite state


STUDY = {
    "study": {"name": "plants", "seed": 3},
    "system": {"name": "unicycle", "params": {"r": 0.1, "L": 0.1, "u": 1.0}},
    "barriers": [{"name": "moving-circle", "params": {"center": [-1.6, -0.8], "velocity": [0.06, 0.0],
                                                      "radius": 0.5}, "K": [1.0, 6.0]}],
    "controller": {"name": "go-to-goal", "params": {"goal": [2.5, 2.5], "k": 0.5}},
    "goal": {"center": [2.5, 2.5], "half_width": 0.25},
    "sampler": {"low": [-2.5, -2.5], "high": [-1.5, -1.5], "heading": "goal", "heading_std": 0.1},
    "integration": {"dt": 0.2, "steps": 120},
    "train": {"trajectories": 3, "rounds": 1, "epochs": 1, "min_steps": 5, "hidden": [16, 16], "steps": 40},
    "evaluation": {"starts": 4, "seed": 1, "tolerance": 0.01},
    "sweep": {"cells": [{"u": 0.7}]},
}


def study(**changes) -> Study:
    raw = copy.deepcopy(STUDY)
    raw.update(copy.deepcopy(changes))
    raw = {k: v for k, v in raw.items() if v is not None}
    return Study(parse_study(raw, "plants.toml"))


@pytest.mark.slow
def test_model_plant_study_gives_todays_table_through_the_plant_loop(tmp_path, monkeypatch):
    today = study().run(tmp_path / "a", progress=False)
    step_loop(monkeypatch)  # the [plant] study steps its plant: filter, RK4 and bookkeeping call by call
    plant = study(plant={"name": "model"}).run(tmp_path / "b", progress=False)
    cols = [c for c in today.columns if not c.endswith("_seconds")]
    pd.testing.assert_frame_equal(plant[cols], today[cols])
    assert (plant["nonfinite"] == 0).all() and (plant["note"] == "").all()
    assert today["min_h"].min() < 0.5  # the rollouts meet the obstacle


def test_oracle_row_says_why_without_a_model_and_resume_continues(tmp_path, monkeypatch):
    sweep = {"grid": {"plant.noise_std": [0.0, 0.02]}}
    s = study(plant={"name": "model", "lag": 0.4}, sweep=sweep,
              evaluation={**STUDY["evaluation"], "methods": ["nominal", "learned", "oracle"]})
    calls, real_run_cell = interrupt_at_cell(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        s.run(tmp_path, progress=False)
    monkeypatch.setattr(runner, "run_cell", real_run_cell)
    calls.clear()
    resumed = study(plant={"name": "model", "lag": 0.4}, sweep=sweep,
                    evaluation={**STUDY["evaluation"], "methods": ["nominal", "learned", "oracle"]}
                    ).run(tmp_path, resume=True, progress=False)
    whole = s.run(tmp_path / "whole", progress=False)
    pd.testing.assert_frame_equal(reproducible(resumed), reproducible(whole))
    assert list(resumed["plant.noise_std"]) == [0.0] * 3 + [0.02] * 3
    oracle = resumed[resumed["method"] == "oracle"]
    assert oracle["note"].str.contains("has no model").all() and oracle["safe_rate"].isna().all()
    nominal = resumed[resumed["method"] == "nominal"]
    assert (nominal["note"] == "").all() and nominal["safe_rate"].notna().all()
    assert nominal["min_h"].iloc[0] != nominal["min_h"].iloc[1]  # the noise axis reached the plant


def test_a_study_whose_plant_loses_a_rollout_marks_it_names_it_and_goes_on(tmp_path):
    from hocbf.study import results as results_io

    register("plants", "test-loses-row-0", lambda seed=0, u=0.7: LosesRowZero(make_system("unicycle", u=u), seed=seed))
    try:
        s = study(plant={"name": "test-loses-row-0"}, sweep={"cells": [{"plant.u": 0.7}, {"plant.u": 0.9}]},
                  evaluation={**STUDY["evaluation"], "methods": ["none", "nominal"]})
        with pytest.warns(runner.PlantLostWarning, match=r"cell 'plant.u=0.7', method 'none': plant "
                                                          r"'test-loses-row-0' lost 1 of 4 rollouts.*starts \[0\]"):
            table = s.run(tmp_path, progress=False)
    finally:
        unregister("plants", "test-loses-row-0")
    assert (table["status"] == "ok").all() and len(table) == 4  # both cells finished
    assert table["nonfinite"].tolist() == [1, 1, 1, 1]
    assert table["note"].str.contains(r"lost 1 of 4 rollouts partway.*at starts \[0\]").all()
    assert table["mean_steps"].lt(120).all()  # start 0 stopped at its fourth step, the others ran on
    arrays = results_io.load_trajectories(tmp_path, 0)
    assert arrays["nominal"]["nonfinite"].tolist() == [True, False, False, False]
    assert int(arrays["nominal"]["steps"][0]) == 3


def test_study_plant_fields_are_checked_and_named():
    with pytest.raises(ConfigError, match="noise_std"):
        study(plant={"noise_std": -0.1})
    with pytest.raises(ConfigError, match="delay"):
        study(plant={"delay": -2})
    with pytest.raises(ConfigError, match="predict"):
        study(plant={"delay": 2, "predict": "yes"})
    register("plants", "test-di", lambda seed=0: ModelPlant(make_system("double-integrator"), seed=seed))
    try:
        with pytest.raises(ConfigError, match=r"plant.*'test-di' has state_dim=4.*nominal system 'unicycle' has "
                                              r"state_dim=3"):
            study(plant={"name": "test-di"}, sweep=None).check()
    finally:
        unregister("plants", "test-di")
    with pytest.raises(ConfigError, match="noise_std"):
        study(sweep={"grid": {"plant.noise_std": [-0.5]}}).check()
    with pytest.raises(ConfigError, match="plant.u"):
        study(plant={"name": "other"}, sweep={"cells": [{"u": 0.7}]})


def test_train_fields_are_sweep_axes_with_string_values():
    s = study(sweep={"grid": {"plant.noise_std": [0.01], "train.diff_method": ["central", "savgol"]}})
    assert [c.name for c in s.cells] == ["plant.noise_std=0.01,train.diff_method=central",
                                         "plant.noise_std=0.01,train.diff_method=savgol"]
    from hocbf.study.methods import ALL_ORDERS
    from hocbf.study.scene import build_scene
    from hocbf.study.training import train_config
    cfgs = [train_config(build_scene(s.config, cell), ALL_ORDERS) for cell in s.cells]
    assert [c.diff_method for c in cfgs] == ["central", "savgol"]
    with pytest.raises(ConfigError, match="train.orders"):
        study(sweep={"cells": [{"train.orders": "top"}]})
    with pytest.raises(ConfigError, match=r"sweep.cells\[0\].u: must be a number"):
        study(sweep={"cells": [{"u": "fast"}]})


def test_a_delay_longer_than_the_run_warns_and_costs_no_memory():
    from hocbf.study.plants import build_plant

    config = study(plant={"delay": 10_000}).config
    uni = make_system("unicycle")
    with pytest.warns(UserWarning, match=r"plant.delay = 10000 steps is not shorter than the rollout"):
        build_plant(config, config.cells[0], uni, uni)
    plant = wrap(ModelPlant(uni), delay=2_000_000_000)  # a ring filled as measurements come, not preallocated
    y0 = plant.reset(starts(2))
    for _ in range(3):
        assert torch.equal(plant.step(torch.ones(2, 1, dtype=torch.float64), DT), y0)

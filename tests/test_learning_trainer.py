"""train_residuals (Algorithm 1 in rounds): accuracy against the exact real model, MIMO, determinism."""
from __future__ import annotations

from inspect import signature

import numpy as np
import pytest
import torch

import hocbf
from hocbf import HOCBF, BoxGoal, ConfigError, SafetyFilter
from hocbf.learning import TrainConfig, train_residuals

FAST = {"fast": True} if "fast" in signature(SafetyFilter).parameters else {}
GOAL = BoxGoal((2.5, 2.5), 0.25)
SMALL = dict(trajectories=20, rounds=2)  # the paper's 40 in 4 rounds: 33x (L), 34x (u), 35x (double integrator)


def unicycle_starts(n: int, gen: torch.Generator) -> torch.Tensor:
    """Uniform in [-2.5, -1.5]², heading to the goal + N(0, 0.1²)."""
    p = -2.5 + torch.rand(n, 2, generator=gen, dtype=torch.float64)
    th = torch.atan2(2.5 - p[:, 1], 2.5 - p[:, 0]) + 0.1 * torch.randn(n, generator=gen, dtype=torch.float64)
    return torch.cat([p, th[:, None]], 1)


def rest_starts(n: int, gen: torch.Generator) -> torch.Tensor:
    p = -2.5 + torch.rand(n, 2, generator=gen, dtype=torch.float64)
    return torch.cat([p, torch.zeros(n, 2, dtype=torch.float64)], 1)


def heldout_errors(result, cbf, oracle):
    """RMSE of the learned and of the nominal h^(r) against the exact real one on the held-out rows, and Σ errors."""
    rows = result.buffer.rows(0, result.calibration)
    x, t, u = rows["x"], rows["t"], rows["u"]
    with torch.no_grad():
        rem = result.residuals[0](x, t)
    nominal, exact = cbf.jet(x, t), oracle.jet(x, t)
    learned = nominal.corrected(rem.delta, rem.sigma)
    rms = lambda e: float(e.pow(2).mean().sqrt())  # noqa: E731
    return (rms(learned.top(u) - exact.top(u)), rms(nominal.top(u) - exact.top(u)),
            rms(learned.gain - exact.gain), rms(nominal.gain - exact.gain), rem.sigma.shape)


@pytest.mark.slow
@pytest.mark.parametrize("change", [{"L": 0.13}, {"u": 0.7}], ids=["L=0.13", "u=0.7"])
def test_learned_top_derivative_beats_nominal_tenfold(change):
    """Experiment 1's static obstacle, held-out states vs the exact real h'': measured 29x (L) and 34x (u) here."""
    nominal = hocbf.make_system("unicycle")
    real = nominal.with_params(**change)
    bar = hocbf.make_barrier("circle", center=(0, 0), radius=1.5)
    cbf, oracle = HOCBF.exponential(bar, nominal, K=[1, 6]), HOCBF.exponential(bar, real, K=[1, 6])
    filt = SafetyFilter(nominal, [cbf], hocbf.make_controller("go-to-goal", system=nominal), **FAST)
    result = train_residuals(real, filt, unicycle_starts, TrainConfig(**SMALL), goal=GOAL)
    learned, nominal_err, *_ = heldout_errors(result, cbf, oracle)
    assert nominal_err > 10 * learned, (learned, nominal_err)
    assert result.rmse[0]["nominal"] > 5 * result.rmse[0]["learned"]  # against the measured targets too
    assert result.rmse[0]["rows"] > 500 and result.seconds > 0


@pytest.mark.slow
def test_multi_input_sigma_is_learned():
    """Double integrator, real mass 1.5 (nominal 1): Σ is (B, 2) and within 6% (RMS) of the exact L_A L_f h."""
    nominal = hocbf.make_system("double-integrator")
    real = nominal.with_params(mass=1.5)
    bar = hocbf.make_barrier("circle", center=(0, 0), radius=1.0)
    cbf, oracle = HOCBF.exponential(bar, nominal, K=[1, 6]), HOCBF.exponential(bar, real, K=[1, 6])
    filt = SafetyFilter(nominal, [cbf], hocbf.make_controller("go-to-goal", system=nominal), **FAST)
    result = train_residuals(real, filt, rest_starts, TrainConfig(**SMALL), goal=GOAL)
    learned, nominal_err, sigma_err, sigma_true, shape = heldout_errors(result, cbf, oracle)
    assert shape[1] == 2
    assert sigma_err < 0.1 * sigma_true, (sigma_err, sigma_true)
    assert nominal_err > 10 * learned


@pytest.mark.slow
def test_deterministic_under_the_seed():
    nominal = hocbf.make_system("unicycle")
    real = nominal.with_params(u=0.7)
    cbf = HOCBF.exponential(hocbf.make_barrier("circle", radius=1.5), nominal, K=[1, 6])
    filt = SafetyFilter(nominal, [cbf], hocbf.make_controller("go-to-goal", system=nominal), **FAST)
    cfg = TrainConfig(trajectories=4, rounds=2, steps=150, epochs=3, min_steps=10, hidden=(32, 32))
    a, b = (train_residuals(real, filt, unicycle_starts, cfg, goal=GOAL) for _ in range(2))
    for pa, pb in zip(a.residuals[0].state_dict().values(), b.residuals[0].state_dict().values()):
        assert torch.equal(pa, pb)
    assert a.margins == b.margins and a.rmse == b.rmse
    assert np.array_equal(a.buffer.rows()["x"].numpy(), b.buffer.rows()["x"].numpy())
    c = train_residuals(real, filt, unicycle_starts, cfg.model_copy(update={"seed": 1}), goal=GOAL)
    assert not torch.equal(next(c.residuals[0].net.parameters()), next(a.residuals[0].net.parameters()))
    assert torch.get_num_threads() >= 1 and not torch.are_deterministic_algorithms_enabled()  # restored


def test_config_errors_name_the_field():
    for bad, field in [({"trajectories": 0}, "trajectories"), ({"orders": "some"}, "orders"),
                       ({"margin": "ensemble"}, "margin"), ({"margin_quantile": 1.5}, "margin_quantile"),
                       ({"rounds": 50}, "rounds"), ({"diff_method": "spline"}, "diff_method"),
                       ({"calib_fraction": 0.0}, "calib_fraction")]:
        with pytest.raises(ConfigError, match=rf"^\[train\] {field} \(TrainConfig\.{field}\) "):
            TrainConfig(**bad)
    assert TrainConfig(**TrainConfig(hidden=[64]).model_dump(mode="json")) == TrainConfig(hidden=(64,))


def test_train_config_is_a_pydantic_model():
    """Keywords build it (a whole float, as a sweep gives, is an integer); it is frozen; a misspelt keyword is a
    named error; the plain dict a checkpoint keeps rebuilds it."""
    cfg = TrainConfig(epochs=2.0, seed=np.int64(3), lr=1)
    assert (cfg.epochs, cfg.seed, cfg.lr) == (2, 3, 1.0) and type(cfg.epochs) is int and type(cfg.lr) is float
    with pytest.raises(ValueError):
        cfg.epochs = 5
    assert cfg.model_copy(update={"epochs": 5}).epochs == 5 and cfg.epochs == 2
    with pytest.raises(ConfigError, match="unknown setting 'epoch' \\(did you mean 'epochs'\\?\\)"):
        TrainConfig(epoch=3)
    for bad in ("3", True, 1.5, None):
        with pytest.raises(ConfigError, match="TrainConfig.trajectories"):
            TrainConfig(trajectories=bad)
    stored = {**TrainConfig().model_dump(mode="json"), "hidden": [32, 32]}  # as fit_log's checkpoint extra holds it
    assert TrainConfig(**stored).hidden == (32, 32)
    from hocbf.learning.trainer import TrainConfig as FromTrainer

    assert hocbf.TrainConfig is TrainConfig is FromTrainer


def test_margin_policy_is_checked():
    with pytest.raises(ConfigError, match=r"\(TrainConfig.margin_policy\) must be one of \('warn', 'raise'\)"):
        TrainConfig(margin_policy="ignore")
    assert TrainConfig(margin_policy="raise").model_dump()["margin_policy"] == "raise"

"""History features ([train] history = k): the rows' past states and inputs, the rollout's memory, and a lag."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import hocbf
from hocbf import HOCBF, BoxGoal, ConfigError, SafetyFilter, simulate
from hocbf.learning import TrainConfig, train_residuals
from hocbf.learning.history import HistoryResidual, history_rows
from hocbf.plant import ModelPlant, simulate_plant
from hocbf.plant.wrappers import ActuatorLag

NOMINAL = hocbf.make_system("unicycle")
BAR = hocbf.make_barrier("moving-circle", center=(-2, 0), velocity=(0.06, 0), radius=0.5)
CBF = HOCBF.exponential(BAR, NOMINAL, K=[1, 6])
CTRL = hocbf.make_controller("go-to-goal", system=NOMINAL, goal=(2.5, 2.5))


def _starts(n: int, gen: torch.Generator) -> torch.Tensor:
    p = -2.5 + torch.rand(n, 2, generator=gen, dtype=torch.float64)
    return torch.cat([p, torch.atan2(2.5 - p[:, 1:], 2.5 - p[:, :1])], 1)


def test_history_rows_pad_with_the_first_state_and_zero_inputs():
    x = np.arange(2 * 5 * 3, dtype=float).reshape(2, 5, 3)
    u = 100 + np.arange(2 * 4, dtype=float).reshape(2, 4, 1)
    hist = history_rows(x, u, np.array([0, 1]), np.array([1, 3]), 2)
    assert hist.shape == (2, 2, 4)
    np.testing.assert_array_equal(hist[0, 0], [*x[0, 0], u[0, 0, 0]])  # step 1: x_0, u_0 …
    np.testing.assert_array_equal(hist[0, 1], [*x[0, 0], 0.0])  # … then before the start: x_0 again, u = 0
    np.testing.assert_array_equal(hist[1], [[*x[1, 2], u[1, 2, 0]], [*x[1, 1], u[1, 1, 0]]])  # newest first


@pytest.mark.parametrize("plant", [True, False])
def test_a_rollout_keeps_each_states_history(plant):
    """The model's memory after a rollout is the history of its last step, per state (simulate and plants)."""
    model = HistoryResidual.for_hocbf(CBF, history=3, hidden=(8,))
    filt = SafetyFilter(NOMINAL, [CBF], CTRL, solver="closed-form", residuals=[model.without_margin()], fast=True)
    x0 = _starts(4, torch.Generator().manual_seed(0))
    with torch.no_grad():
        if plant:
            traj = simulate_plant(ActuatorLag(ModelPlant(NOMINAL), 0.5), filt, x0, 0.2, 7, check_start=False)
            traj = traj.measured()
        else:
            traj = simulate(NOMINAL, filt, x0, 0.2, 7, check_start=False)
    want = history_rows(traj.x.numpy(), traj.u.numpy(), np.arange(4), np.full(4, 7), 3)
    np.testing.assert_allclose(model._memory.numpy(), want, atol=0)
    z = model.featurize(traj.x[:, -1], traj.t[-1].expand(4))
    assert z.shape == (4, model.in_dim) and model.in_dim == 4 + 3 * (3 + 1)


def _train(history: int):
    plant = ActuatorLag(ModelPlant(NOMINAL), 0.6)
    filt = SafetyFilter(NOMINAL, [CBF], CTRL, solver="closed-form", fast=True)
    cfg = TrainConfig(trajectories=12, rounds=1, steps=150, hidden=(32, 32), epochs=20, min_steps=400,
                      history=history, seed=0, margin_policy="warn", calib_rollouts=0)  # RMSE on the same rollouts
    with pytest.warns(UserWarning):
        return train_residuals(plant, filt, _starts, cfg, goal=BoxGoal((2.5, 2.5), 0.25))


@pytest.mark.slow
def test_history_learns_an_actuator_lag_better():
    """Lag τ = 0.6 s: the remainder depends on the lagged input; 2 past steps cut the held-out RMSE 4x
    (measured 0.0117 without history, 0.0030 with 2 steps, against 0.026 for the nominal model)."""
    plain, past = _train(0), _train(2)
    assert isinstance(past.residuals[0], HistoryResidual) and past.buffer.rows(0)["history"].shape[1:] == (2, 4)
    assert plain.rmse[0]["nominal"] == pytest.approx(past.rmse[0]["nominal"])  # the same rollouts
    assert past.rmse[0]["learned"] < 0.5 * plain.rmse[0]["learned"] < 0.5 * plain.rmse[0]["nominal"]


@pytest.mark.parametrize("bad", [-1, 1.5, True, "2", -2.0])
def test_history_must_be_a_count(bad):
    with pytest.raises(ConfigError, match=r"\[train\] history.*integer >= 0"):
        TrainConfig(history=bad)


def test_fast_filter_runs_a_history_residual_in_torch_and_checkpoints_keep_it(tmp_path):
    from hocbf.learning import load_residuals, save_residuals

    model = HistoryResidual.for_hocbf(CBF, history=2, hidden=(8,))
    filt = SafetyFilter(NOMINAL, [CBF], CTRL, solver="closed-form", residuals=[model], fast=True)
    x, t = torch.tensor([[-2.0, -2.0, 0.7]], dtype=torch.float64), torch.zeros(1, dtype=torch.float64)
    filt.filter(x, t)
    if hasattr(filt, "describe"):
        assert "learned residual in torch (residual HistoryResidual" in filt.describe()
    back = load_residuals(save_residuals(tmp_path / "h.pt", [model]), [CBF])[0]
    assert isinstance(back, HistoryResidual) and back.history == 2
    past = torch.randn(1, 2, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    assert torch.equal(back(x, t, past).delta, model(x, t, past).delta)
    assert not torch.equal(model(x, t, past).delta, model(x, t).delta)  # the history enters the remainder


@pytest.mark.parametrize("bad", ["-1", "1.5"])
def test_a_study_names_its_file_and_train_history(tmp_path, bad):
    from pathlib import Path

    from hocbf.study import load_study
    from hocbf.study.methods import ALL_ORDERS
    from hocbf.study.scene import build_scene
    from hocbf.study.training import train_config

    text = (Path(__file__).parents[1] / "studies" / "noise-sweep.toml").read_text()
    path = tmp_path / "lagged.toml"
    path.write_text(text.replace("rounds = 2\n", f"rounds = 2\nhistory = {bad}\n"))
    with pytest.raises(ConfigError, match=rf"lagged.toml.*history.*(integer >= 0|must be int).*got {bad}"):
        config = load_study(path)
        train_config(build_scene(config, config.cells[0]), ALL_ORDERS)


def test_history_rows_of_a_log_restart_at_each_run():
    x = np.arange(6 * 2, dtype=float).reshape(1, 6, 2)
    u = 10 + np.arange(6, dtype=float).reshape(1, 6, 1)  # two runs: rows 0-2 and 3-5
    hist = history_rows(x, u, np.zeros(2, dtype=int), np.array([2, 4]), 2, start=np.array([0, 3]))
    np.testing.assert_array_equal(hist[0], [[*x[0, 1], 11.0], [*x[0, 0], 10.0]])
    np.testing.assert_array_equal(hist[1], [[*x[0, 3], 13.0], [*x[0, 3], 0.0]])  # not back into run 0


def test_a_logs_rows_carry_their_runs_history():
    from hocbf.learning.fit import Log, log_buffer

    rng = np.random.default_rng(0)
    lengths = np.array([40, 30, 50])
    run = np.repeat(np.arange(3), lengths)
    t = np.concatenate([np.arange(n) * 0.1 for n in lengths])
    log = Log(t, rng.normal(size=(len(run), 3)) + 2.0, rng.normal(size=(len(run), 1)), run)
    rows = log_buffer(log, [CBF], TrainConfig(history=2, diff_window=3, diff_method="savgol")).rows(0)
    first = np.r_[0, np.cumsum(lengths)[:-1]]
    x, hist = rows["x"].numpy(), rows["history"].numpy()
    where = np.array([int(np.flatnonzero((log.x == row).all(1))[0]) for row in x])
    start = first[run[where]]
    want = history_rows(log.x[None], log.u[None], np.zeros_like(where), where, 2, start)
    np.testing.assert_array_equal(hist, want)
    assert hist.shape == (len(x), 2, 4) and (where - start >= 3).all()  # a window of 3 reaches 3 rows back

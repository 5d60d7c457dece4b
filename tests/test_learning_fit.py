"""fit_log: residuals from a robot's log (no simulator in the loop), and malformed logs named by row and column."""
from __future__ import annotations

import os

import numpy as np
import pandas as pd
import pytest
import torch

import hocbf
from hocbf import HOCBF, BoxGoal, LogError, SafetyFilter, simulate
from hocbf.learning import ExplorationNoise, TrainConfig, fit_log, load_residuals, read_log
from hocbf.learning.checkpoint import read_checkpoint


def _scene():
    nominal = hocbf.make_system("unicycle")
    bar = hocbf.make_barrier("circle", center=(0, 0), radius=1.5)
    return nominal, nominal.with_params(u=0.7), bar, HOCBF.exponential(bar, nominal, K=[1, 6])


def robot_log(runs: int = 6, steps: int = 300, seed: int = 0) -> pd.DataFrame:
    """What a robot would record: t, x0..x2, u0 per sample and a run id (the real u = 0.7 unicycle)."""
    nominal, real, bar, cbf = _scene()
    ctrl = ExplorationNoise(hocbf.make_controller("go-to-goal", system=nominal), 0.3,
                            torch.Generator().manual_seed(seed))
    gen = torch.Generator().manual_seed(seed)
    p = -2.5 + torch.rand(runs, 2, generator=gen, dtype=torch.float64)
    x0 = torch.cat([p, torch.atan2(2.5 - p[:, 1:], 2.5 - p[:, :1])], 1)
    with torch.no_grad():
        traj = simulate(real, SafetyFilter(nominal, [cbf], ctrl), x0, 0.2, steps,
                        goal=BoxGoal((2.5, 2.5), 0.25), stop_on_goal=True, check_start=False)
    frames = []
    for b in range(runs):
        n = int(traj.steps[b]) + 1
        u = torch.cat([traj.u[b, : n - 1, 0], torch.zeros(1, dtype=torch.float64)])
        frames.append(pd.DataFrame({"run": f"run{b}", "t": traj.t[:n].numpy(), "x0": traj.x[b, :n, 0].numpy(),
                                    "x1": traj.x[b, :n, 1].numpy(), "x2": traj.x[b, :n, 2].numpy(),
                                    "u0": u.numpy()}))
    return pd.concat(frames, ignore_index=True)


@pytest.mark.slow
def test_fit_log_writes_a_checkpoint_that_learned_the_real_model(tmp_path):
    nominal, real, bar, cbf = _scene()
    log = robot_log()
    log.to_csv(tmp_path / "log.csv", index=False)
    cfg = TrainConfig(epochs=20, rounds=1)
    path = fit_log(tmp_path / "log.csv", nominal, bar, K=[1, 6], config=cfg, out=tmp_path / "ck.pt")
    (model,) = load_residuals(path, [cbf])
    extra = read_checkpoint(path)[1]
    assert extra["source"] == "fit_log" and extra["rmse"][0]["nominal"] > 5 * extra["rmse"][0]["learned"]
    oracle = HOCBF.exponential(bar, real, K=[1, 6])
    x = torch.tensor(log[["x0", "x1", "x2"]].to_numpy()[::7])
    t, u = torch.tensor(log["t"].to_numpy()[::7]), torch.tensor(log[["u0"]].to_numpy()[::7])
    with torch.no_grad():
        rem = model(x, t)
    learned = cbf.jet(x, t).corrected(rem.delta, rem.sigma).top(u)
    err = (learned - oracle.jet(x, t).top(u)).pow(2).mean().sqrt()
    nominal_err = (cbf.jet(x, t).top(u) - oracle.jet(x, t).top(u)).pow(2).mean().sqrt()
    assert nominal_err > 5 * err
    # the filter form the CLI uses: fit_log(log, nominal_filter, config)
    filt = SafetyFilter(nominal, [cbf], hocbf.make_controller("go-to-goal", system=nominal))
    again = fit_log(log, filt, TrainConfig(epochs=2, rounds=1), out=tmp_path / "again.pt")
    assert len(load_residuals(again, [cbf])) == 1


def test_single_run_with_jittered_time_uses_segments(tmp_path):
    nominal, real, bar, cbf = _scene()
    log = robot_log(runs=1, steps=400)
    log = log.assign(t=log["t"] + np.random.default_rng(0).uniform(-0.01, 0.01, len(log)))
    path = fit_log(log.drop(columns="run"), nominal, cbf, config=TrainConfig(epochs=2, rounds=1), out=tmp_path / "a.pt")
    assert read_checkpoint(path)[1]["rows"] > 300


def test_custom_column_names():
    nominal, *_ = _scene()
    log = robot_log(runs=1, steps=30).rename(columns={"t": "time", "x0": "px", "x1": "py", "x2": "yaw", "u0": "w"})
    parsed = read_log(log, nominal, time="time", state=["px", "py", "yaw"], control=["w"])
    assert parsed.x.shape == (len(log), 3) and parsed.u.shape == (len(log), 1)


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.drop(columns="x2"), r"lacks column\(s\) \['x2'\]"),
    (lambda d: d.assign(x1=d["x1"].where(d.index != 7)), r"row 7 column 'x1' is nan"),
    (lambda d: d.assign(u0=d["u0"].astype(object).where(d.index != 4, "fast")), r"row 4 column 'u0' is 'fast'"),
    (lambda d: d.assign(t=d["t"].where(d.index != 5, d["t"][4])), r"row 5 column 't': time .* repeats"),
    (lambda d: d.assign(t=d["t"].where(d.index != 9, 0.1)), r"row 9 column 't': time .* goes back"),
    (lambda d: pd.concat([d.iloc[:5], d.iloc[5:10].assign(run="b"), d.iloc[10:15]], ignore_index=True),
     r"row 10 column 'run': run 'run0' appears again"),
])
def test_malformed_logs_name_the_row_and_column(edit, message):
    nominal, _, bar, cbf = _scene()
    log = edit(robot_log(runs=1, steps=30))
    with pytest.raises(LogError, match=message):
        read_log(log, nominal)


def test_too_short_and_missing_logs(tmp_path):
    nominal, _, bar, cbf = _scene()
    with pytest.raises(LogError, match="no log file"):
        fit_log(tmp_path / "nope.csv", nominal, cbf)
    with pytest.raises(LogError, match="too short"):
        fit_log(robot_log(runs=1, steps=30).iloc[:2], nominal, cbf, config=TrainConfig(epochs=1))


def test_short_log_says_what_it_trained_and_calibrated_on(tmp_path):
    """A 5-row log: 3 rows have targets, 2 train and 1 calibrates; that was silent, with a margin of 1 row."""
    from hocbf import ConfigError
    from hocbf.learning.margin import CoverageWarning

    nominal, real, bar, cbf = _scene()
    log = pd.DataFrame({"t": np.arange(5) * 0.2, "x0": np.linspace(2.0, 3.0, 5), "x1": np.ones(5),
                        "x2": np.zeros(5), "u0": np.zeros(5)})
    config = TrainConfig(epochs=1, min_steps=1, hidden=(4,))
    with pytest.warns(CoverageWarning, match="circle.*1 held-out score.*probability 0.5 only"):
        path = fit_log(log, nominal, [cbf], config=config, out=tmp_path / "res.pt")
    (entry,), extra = read_checkpoint(path)
    cal = entry["config"]["margin_calibration"]
    assert (cal["n"], cal["rows"], cal["rank"], cal["nominal"], cal["achieved"]) == (1, 1, 1, 0.95, 0.5)
    assert entry["config"]["training_rows"] == 2 and extra["rows"] == 3
    (model,) = load_residuals(path, [cbf])
    assert model.margin_calibration == cal and model.training_rows == 2
    strict = TrainConfig(epochs=1, min_steps=1, hidden=(4,), margin_policy="raise")
    with pytest.raises(ConfigError, match="too few.*margin_policy = 'raise'"):
        fit_log(log, nominal, [cbf], config=strict, out=tmp_path / "strict.pt")
    assert not (tmp_path / "strict.pt").exists()


def test_out_is_checked_before_training(tmp_path, monkeypatch):
    from hocbf.errors import ConfigError
    from hocbf.learning import fit as fit_module

    assert fit_module.checkpoint_path(str(tmp_path / "ck") + "/") == tmp_path / "ck" / "residuals.pt"
    assert fit_module.checkpoint_path(tmp_path) == tmp_path / "residuals.pt"  # an existing folder
    assert not (tmp_path / "ck").exists()  # made only when the checkpoint is written
    (tmp_path / "file").write_text("x")
    monkeypatch.setattr(fit_module, "read_log", lambda *a, **k: pytest.fail("trained before checking --out"))
    nominal = hocbf.make_system("unicycle")
    bar = hocbf.make_barrier("circle", center=(0.0, 0.0), radius=1.0)
    for out, match in [(tmp_path / "file" / "ck.pt", "cannot be written"), ("", "is empty")]:
        with pytest.raises(ConfigError, match=match):
            fit_log(tmp_path / "log.csv", nominal, bar, K=[1, 6], out=out)
    locked = tmp_path / "ro"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        if not os.access(locked, os.W_OK):  # root writes anywhere
            with pytest.raises(ConfigError, match="cannot be written"):
                fit_log(tmp_path / "log.csv", nominal, bar, K=[1, 6], out=locked / "ck.pt")
    finally:
        locked.chmod(0o700)


def test_log_rows_pad_to_twice_the_log_at_most_and_match_one_run_at_a_time(monkeypatch):
    from hocbf import HOCBF
    from hocbf.learning import fit as fit_module
    from hocbf.learning.fit import Log, log_buffer
    from hocbf.learning.targets import differentiate

    rng = np.random.default_rng(0)
    lengths = np.r_[400, rng.integers(8, 12, 300)]  # one long run and many short ones
    run = np.repeat(np.arange(len(lengths)), lengths)
    t = np.concatenate([np.arange(n) * 0.1 for n in lengths])
    log = Log(t, rng.normal(size=(len(run), 3)) + 2.0, rng.normal(size=(len(run), 2)), run)
    cbf = HOCBF.exponential(hocbf.make_barrier("circle", center=(0.0, 0.0), radius=1.0),
                            hocbf.make_system("unicycle"), [1.0, 6.0])
    padded = []
    monkeypatch.setattr(fit_module, "differentiate", lambda h, *a, **k: (padded.append(h.size), differentiate(h, *a, **k))[1])
    buffer = log_buffer(log, [cbf], TrainConfig())
    assert sum(padded) <= 2 * len(run)  # not runs x the longest run (301 x 400)
    # the reference: each run differentiated alone, in log order
    diff = TrainConfig().differentiator()
    ref = []
    for r, n in enumerate(lengths):
        sel = run == r
        h = cbf.barrier.h(torch.from_numpy(log.x[sel]), torch.from_numpy(log.t[sel])).numpy()[None]
        ref.append(differentiate(h, log.t[sel][None], log.u[sel][None, :-1], np.array([n - 1]), 2, diff).derivs)
    ref = np.concatenate(ref)
    assert len(buffer) == len(ref)
    assert np.allclose(buffer._data["targets"][: len(ref)], ref, rtol=0, atol=1e-12)

"""hocbf.envs: the gymnasium env of a study, hocbf/Unicycle-v0, and SafetyFilterWrapper (single and vector)."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

import hocbf
from hocbf import ConfigError


@pytest.fixture
def envs():
    pytest.importorskip("gymnasium")
    import hocbf.envs

    return hocbf.envs


def test_core_imports_without_the_rl_extra_and_envs_names_it():
    code = ("import sys; sys.modules.update(gymnasium=None, stable_baselines3=None, sb3_contrib=None)\n"
            "import hocbf, hocbf.cli, hocbf_plugins.policy_controller\n"
            "try:\n    import hocbf.envs\nexcept ModuleNotFoundError as exc:\n    print(exc)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert 'pip install -e ".[rl]"' in out and "gymnasium" in out


def test_env_checker_passes_on_study_and_registered_envs(envs):
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    study = envs.from_study("studies/experiment1.toml")
    check_env(study, skip_render_check=True)
    assert study.observation_space.shape == (3,) and not study.with_time
    for moving in (False, True):
        env = gym.make(envs.UNICYCLE_ID, moving_obstacle=moving)
        check_env(env.unwrapped, skip_render_check=True)
        assert env.observation_space.shape == ((4,) if moving else (3,))  # time where the obstacle moves
    plant = envs.from_study("studies/experiment1.toml", cell="L=0.13")
    assert plant.system.L == pytest.approx(0.13)  # the cell's plant, not the nominal model
    with pytest.raises(ConfigError, match="no sweep cell 'nope'"):
        envs.from_study("studies/experiment1.toml", cell="nope")


def test_step_reward_info_terminated_and_truncated(envs):
    from hocbf.study.sampler import ListSampler

    base = envs.from_study("studies/experiment1.toml")
    reward = envs.Reward(progress=2.0, effort=0.5, goal_bonus=3.0)
    env = envs.HocbfEnv(base.system, base.barriers, base.goal, ListSampler([[2.0, 2.5, 0.0]]), 0.2, 20, reward)
    obs, info = env.reset(seed=0)
    assert np.allclose(obs, [2.0, 2.5, 0.0]) and info["h"] == pytest.approx([2.0**2 + 2.5**2 - 1.5**2])
    obs, r, terminated, truncated, info = env.step(np.array([0.5]))
    x1 = hocbf.rk4_step(base.system, torch.tensor([[2.0, 2.5, 0.0]], dtype=torch.float64),
                        torch.zeros(1, dtype=torch.float64), torch.tensor([[0.5]], dtype=torch.float64), 0.2)
    assert np.allclose(obs, x1[0].numpy(), atol=1e-14)
    d0, d1 = 0.5, float(torch.linalg.vector_norm(x1[0, :2] - torch.tensor([2.5, 2.5], dtype=torch.float64)))
    assert r == pytest.approx(2.0 * (d0 - d1) - 0.5 * 0.25) and not terminated and not truncated
    done = [env.step(np.array([0.0]))[2] for _ in range(12)]  # x grows 0.02 a step: in the box x >= 2.25 at 13
    assert done == [False] * 11 + [True]
    env = envs.HocbfEnv(base.system, base.barriers, base.goal, ListSampler([[-2.0, -2.0, 3.0]]), 0.2, 5)
    env.reset(seed=0)
    flags = [env.step(np.array([0.0]))[2:4] for _ in range(5)]
    assert flags == [(False, False)] * 4 + [(False, True)]


def test_time_is_observed_over_the_horizon(envs):
    moving = envs.from_study("studies/experiment3.toml")  # dt = 0.2, steps = 1000: t / 200 in [0, 1]
    assert moving.with_time and moving.time_scale == pytest.approx(200.0)
    obs, _ = moving.reset(seed=0)
    for _ in range(25):
        obs, *_ = moving.step(np.array([0.0]))
    assert obs[3] == pytest.approx(25 * 0.2 / 200.0, rel=1e-12) and moving.time == pytest.approx(5.0)
    own = envs.HocbfEnv(moving.system, moving.barriers, moving.goal, moving.sampler, 0.2, 1000, time_scale=5.0)
    own.reset(seed=0)
    assert own.step(np.array([0.0]))[0][3] == pytest.approx(0.2 / 5.0)
    for bad in (0.0, -1.0, float("inf"), True):
        with pytest.raises(ConfigError, match="time_scale must be a finite number > 0"):
            envs.HocbfEnv(moving.system, moving.barriers, moving.goal, moving.sampler, 0.2, 10, time_scale=bad)


def test_violation_reported_in_info(envs):
    from hocbf.study.sampler import ListSampler

    base = envs.from_study("studies/experiment1.toml")
    env = envs.HocbfEnv(base.system, base.barriers, base.goal, ListSampler([[-1.51, 0.0, 0.0]]), 0.2, 10)
    _, info = env.reset(seed=0)
    assert not info["violation"]
    _, _, _, _, info = env.step(np.array([0.0]))  # moves +0.02 in x: into the circle of radius 1.5
    assert info["violation"] and info["h"][0] == pytest.approx(1.49**2 - 1.5**2, abs=1e-12)


def _nominal_filter(env, controller=None):
    cbf = hocbf.HOCBF.exponential(env.barriers[0], env.system, [1.0, 6.0])
    return hocbf.SafetyFilter(env.system, [cbf], controller, "closed-form", fast=False)


def test_wrapper_equals_the_filter_applied_by_hand(envs):
    import gymnasium as gym

    env = gym.make(envs.UNICYCLE_ID)
    safety = _nominal_filter(env.unwrapped)
    wrapped = envs.SafetyFilterWrapper(env, safety)
    bare = gym.make(envs.UNICYCLE_ID)
    obs, _ = wrapped.reset(seed=3)
    obs_b, _ = bare.reset(seed=3)
    rng = np.random.default_rng(0)
    changed = 0
    for k in range(150):
        action = rng.uniform(-1, 1, 1)
        x = torch.as_tensor(obs_b).reshape(1, -1)
        t = torch.full((1,), 0.2 * k, dtype=torch.float64)
        by_hand = safety.filter(x, t, u_nominal=torch.as_tensor(action).reshape(1, 1))
        obs, r, term, trunc, info = wrapped.step(action)
        obs_b, r_b, *_ = bare.step(by_hand.u[0].numpy())
        assert np.array_equal(obs, obs_b) and r == r_b
        assert np.array_equal(info["u_filtered"], by_hand.u[0].numpy())
        assert np.array_equal(info["u_nominal"], action) and info["qp_status"] == int(by_hand.status[0])
        changed += int(info["intervened"])
    assert 0 < changed == wrapped.get_wrapper_attr("interventions")  # the filter acted on some steps


def test_vector_wrapper_equals_per_env_wrappers(envs):
    import gymnasium as gym

    make = lambda: gym.make(envs.UNICYCLE_ID, moving_obstacle=True, steps=60)  # noqa: E731
    safety = _nominal_filter(make().unwrapped)
    batched = envs.SafetyFilterWrapper(gym.vector.SyncVectorEnv([make for _ in range(3)]), safety)
    assert isinstance(batched, envs.VectorSafetyFilterWrapper)
    per_env = gym.vector.SyncVectorEnv([lambda: envs.SafetyFilterWrapper(make(), safety) for _ in range(3)])
    calls = []
    original = safety.filter
    safety.filter = lambda x, t, u_nominal=None: calls.append(x.shape[0]) or original(x, t, u_nominal)
    obs_a, _ = batched.reset(seed=7)
    obs_b, _ = per_env.reset(seed=7)
    rng = np.random.default_rng(1)
    for _ in range(80):  # past one truncation at 60 steps: the autoreset too
        actions = rng.uniform(-1, 1, (3, 1))
        calls.clear()
        obs_a, r_a, te_a, tr_a, info = batched.step(actions)
        assert calls == [3]  # one batched call for the three sub-envs
        obs_b, r_b, te_b, tr_b, _ = per_env.step(actions)
        assert np.allclose(obs_a, obs_b, rtol=0, atol=1e-12) and np.allclose(r_a, r_b, rtol=0, atol=1e-12)
        assert np.array_equal(tr_a, tr_b) and info["u_filtered"].shape == (3, 1)
    assert batched.interventions > 0


def test_wrapper_refuses_a_filter_of_another_system(envs):
    import gymnasium as gym

    di = hocbf.make_system("double-integrator")
    cbf = hocbf.HOCBF.exponential(hocbf.make_barrier("circle", radius=1.0), di, [1.0, 2.0])
    other = hocbf.SafetyFilter(di, [cbf])
    with pytest.raises(ConfigError, match="built on DoubleIntegrator.*env's system is Unicycle"):
        envs.SafetyFilterWrapper(gym.make(envs.UNICYCLE_ID), other)
    with pytest.raises(ConfigError, match="built on DoubleIntegrator"):
        envs.SafetyFilterWrapper(gym.vector.SyncVectorEnv([lambda: gym.make(envs.UNICYCLE_ID)]), other)


def test_workspace_starts_cover_the_window_with_any_heading_outside_the_obstacle(envs):
    env = envs.from_study("studies/experiment1.toml", starts="workspace", margin=0.0)
    x = np.array([env.reset(seed=i)[0] for i in range(1500)])
    assert x.shape == (1500, 3) and np.array_equal(x[7], env.reset(seed=7)[0])  # seeded by reset
    assert (np.abs(x[:, :2]) <= 3.0).all()  # [plot] xlim = ylim = [-3, 3]
    cells, _, _ = np.histogram2d(x[:, 0], x[:, 1], bins=6, range=[[-3, 3], [-3, 3]])
    assert (cells[[0, 0, 5, 5], [0, 5, 0, 5]] > 10).all()  # every corner of the window, not the study's box
    assert (cells > 0).sum() >= 6 * 6 - 4  # all but the cells inside the obstacle of radius 1.5
    wide = envs.from_study("studies/experiment1.toml", starts="workspace")  # the default margin: half a width
    assert envs.WORKSPACE_MARGIN == 0.5
    w = np.array([wide.reset(seed=i)[0][:2] for i in range(1500)])
    assert (np.abs(w) <= 6.0).all() and (np.abs(w) > 5.0).any(1).sum() > 100  # [-6, 6]²: past the window too
    inside = (np.abs(w) <= 3.0).all(1).mean()
    assert 0.15 < inside < 0.3  # the window's share of the area, less its obstacle: (36 - 7.07) / 144 = 0.2
    assert (np.hypot(x[:, 0], x[:, 1]) >= 1.5).all()  # every start has h >= 0
    heading, _ = np.histogram(x[:, 2], bins=8, range=(-np.pi, np.pi))
    assert (heading > 100).all()  # any heading, not toward the goal
    study = envs.from_study("studies/experiment1.toml")
    assert (np.array([study.reset(seed=i)[0][:2] for i in range(50)]) <= -1.5).all()  # the default is unchanged
    moving = envs.from_study("studies/experiment3.toml", starts="workspace")  # time-varying: h at t = 0
    y = np.array([moving.reset(seed=i)[0] for i in range(300)])
    assert y.shape == (300, 4) and (np.hypot(y[:, 0] + 2.0, y[:, 1]) >= 0.5).all() and (y[:, 3] == 0).all()


def test_a_bad_starts_value_or_a_study_without_a_window_is_a_named_error(envs, tmp_path):
    with pytest.raises(ConfigError, match=r"--starts must be one of \['study', 'workspace'\], got 'everywhere'"):
        envs.from_study("studies/experiment1.toml", starts="everywhere")
    text = open("studies/experiment1.toml").read()
    no_plot = tmp_path / "noplot.toml"
    no_plot.write_text(text.replace("xlim = [-3.0, 3.0]\n", ""))
    with pytest.raises(ConfigError, match=r"--starts workspace draws positions from the \[plot\] window: give xlim"):
        envs.from_study(no_plot, starts="workspace")
    envs.from_study(no_plot)  # the study's own starts need no window
    base = envs.from_study("studies/experiment1.toml")
    sampler = envs.WorkspaceSampler(3, (-1.0, -1.0), (1.0, 1.0), (0, 1), 2, None, base.barriers)  # all obstacle
    with pytest.raises(ConfigError, match="found no state with every h >= 0: widen"):
        sampler(4, torch.Generator().manual_seed(0))
    for bad in (-0.1, float("nan"), True):
        with pytest.raises(ConfigError, match="--workspace-margin must be a finite number >= 0"):
            envs.from_study("studies/experiment1.toml", starts="workspace", margin=bad)
    with pytest.raises(ConfigError, match="Reward.intervention must be >= 0"):
        envs.Reward(intervention=-1.0)
    with pytest.raises(ConfigError, match="Reward.goal_bonus must be a finite number"):
        envs.Reward(goal_bonus=float("nan"))


def test_intervention_penalty_is_in_the_reward_exactly_when_the_filter_intervenes(envs):
    import gymnasium as gym

    def make(weight):
        env = gym.make(envs.UNICYCLE_ID, moving_obstacle=True, steps=200)
        env.unwrapped.reward_spec = envs.Reward(intervention=weight)
        return envs.SafetyFilterWrapper(env, _nominal_filter(env.unwrapped))

    plain, penalised = make(0.0), make(2.5)
    plain.reset(seed=4)
    penalised.reset(seed=4)
    rng = np.random.default_rng(2)
    seen = set()
    for _ in range(200):
        action = rng.uniform(-1, 1, 1)
        _, r0, *_, info0 = plain.step(action)
        _, r1, term, trunc, info = penalised.step(action)
        du = float(info["u_filtered"][0] - info["u_nominal"][0])
        assert np.array_equal(info["u_filtered"], info0["u_filtered"])  # the penalty changes no dynamics
        assert r1 == pytest.approx(r0 - 2.5 * du**2, rel=0, abs=1e-12)
        assert info["intervention_penalty"] == pytest.approx(2.5 * du**2, rel=0, abs=1e-15)
        assert (r1 != r0) == bool(info["intervened"]) and info0["intervention_penalty"] == 0.0
        seen.add(bool(info["intervened"]))
        if term or trunc:
            break
    assert seen == {True, False}  # both kinds of step were checked
    make3 = lambda: make(2.5).env  # noqa: E731 - the bare envs, with the penalty in their reward_spec
    batched = envs.SafetyFilterWrapper(gym.vector.SyncVectorEnv([make3 for _ in range(3)]),
                                       _nominal_filter(make3().unwrapped))
    bare = gym.vector.SyncVectorEnv([make3 for _ in range(3)])
    batched.reset(seed=4)
    bare.reset(seed=4)
    for _ in range(60):
        actions = rng.uniform(-1, 1, (3, 1))
        _, r, _, _, info = batched.step(actions)
        _, r_bare, *_ = bare.step(info["u_filtered"])
        du = (info["u_filtered"] - info["u_nominal"])[:, 0]
        assert np.allclose(r, r_bare - 2.5 * du**2, rtol=0, atol=1e-12)
        assert np.array_equal(r != r_bare, info["intervened"])

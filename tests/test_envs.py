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

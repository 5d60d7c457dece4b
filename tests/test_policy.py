"""The `policy` controller plugin (a saved SB3 / sb3-contrib zip) and `hocbf train-policy` (TRPO, PPO)."""
from __future__ import annotations

import zipfile

import numpy as np
import pytest
import torch

import hocbf
from hocbf import ConfigError

SHIPPED = "studies/policies/unicycle-trpo.zip"
RECOVER = "studies/policies/unicycle-trpo-recover.zip"  # from workspace starts: the TRPO studies' policy


@pytest.fixture
def rl():
    pytest.importorskip("gymnasium")
    pytest.importorskip("sb3_contrib")
    from hocbf.envs import train

    return train


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    pytest.importorskip("gymnasium")
    pytest.importorskip("sb3_contrib")
    from hocbf.envs.train import train_policy

    out = tmp_path_factory.mktemp("policy") / "smoke.zip"
    return train_policy("studies/experiment1.toml", out=out, steps=256, seed=5, progress=False)


def test_trpo_smoke_training_saves_a_seeded_reproducible_policy(smoke, rl, tmp_path):
    from sb3_contrib import TRPO

    assert smoke.path.is_file() and smoke.steps == 256 and smoke.cpu_s > 0  # one rollout of n_steps = 256
    assert len(smoke.returns) == 0 and 0 < smoke.violations <= 256  # 256 steps: no episode ends, the robot
    # drives into the obstacle (185 steps with h < 0 at seed 5)
    again = rl.train_policy("studies/experiment1.toml", out=tmp_path / "again.zip", steps=256, seed=5, progress=False)
    a, b = TRPO.load(smoke.path).policy.state_dict(), TRPO.load(again.path).policy.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    other = rl.train_policy("studies/experiment1.toml", out=tmp_path / "other.zip", steps=256, seed=6, progress=False)
    c = TRPO.load(other.path).policy.state_dict()
    assert not all(torch.equal(a[k], c[k]) for k in a)


def test_shielded_training_sees_no_violation_and_ppo_trains(smoke, rl, tmp_path):
    shielded = rl.train_policy("studies/experiment1.toml", out=tmp_path / "s.zip", steps=256, seed=5,
                               progress=False, shield=True)
    assert smoke.violations > 0 and shielded.shielded
    assert shielded.violations == 0 < shielded.interventions  # the same exploration, filtered
    ppo = rl.train_policy("studies/experiment1.toml", out=tmp_path / "ppo.zip", algo="PPO", steps=128, seed=0,
                          progress=False)
    assert ppo.path.is_file() and ppo.algo == "PPO"
    with pytest.raises(ConfigError, match="--algo must be one of"):
        rl.train_policy("studies/experiment1.toml", out=tmp_path / "x.zip", algo="DQN", steps=8)


def test_policy_plugin_reproduces_the_saved_policy(smoke):
    from hocbf_plugins.policy_controller import PolicyController
    from sb3_contrib import TRPO

    controller = PolicyController(hocbf.make_system("unicycle"), str(smoke.path), algo="TRPO")
    x = 3 * torch.rand(64, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64) - 1.5
    u = controller(x, torch.zeros(64, dtype=torch.float64))
    expected, _ = TRPO.load(smoke.path).predict(x.numpy(), deterministic=True)
    assert u.shape == (64, 1) and u.dtype == torch.float64
    assert np.allclose(u.numpy(), expected, rtol=0, atol=1e-6)
    assert u.abs().max() <= 1.0


def test_policy_plugin_bad_files_and_spaces(smoke, tmp_path):
    from hocbf_plugins.policy_controller import PolicyController

    uni, di = hocbf.make_system("unicycle"), hocbf.make_system("double-integrator")
    with pytest.raises(ConfigError, match="nope.zip' does not exist"):
        PolicyController(uni, str(tmp_path / "nope.zip"))
    (tmp_path / "text.zip").write_text("not a zip")
    with pytest.raises(ConfigError, match="text.zip' is not a Stable-Baselines3 policy"):
        PolicyController(uni, str(tmp_path / "text.zip"))
    with zipfile.ZipFile(tmp_path / "other.zip", "w") as z:
        z.writestr("hello.txt", "hi")
    with pytest.raises(ConfigError, match="other.zip' is not a TRPO policy saved by Stable-Baselines3"):
        PolicyController(uni, str(tmp_path / "other.zip"))
    with pytest.raises(ConfigError, match=r"observes shape \(3,\), system .* has 4 states"):
        PolicyController(di, str(smoke.path))
    with pytest.raises(ConfigError, match="algo must be one of"):
        PolicyController(uni, str(smoke.path), algo="nope")


def test_a_time_observing_policy_gets_the_time_it_was_trained_on(rl, tmp_path):
    import json

    from hocbf_plugins.policy_controller import PolicyController
    from sb3_contrib import TRPO

    report = rl.train_policy("studies/experiment3.toml", out=tmp_path / "m.zip", steps=64, seed=0, progress=False)
    with zipfile.ZipFile(report.path) as archive:
        entry = json.loads(archive.read(rl.OBSERVATION_ENTRY))
    assert entry == {"with_time": True, "time_scale": pytest.approx(200.0)}  # dt·steps of experiment 3
    controller = PolicyController(hocbf.make_system("unicycle"), str(report.path))
    assert controller.with_time and controller.time_scale == pytest.approx(200.0)
    x = 3 * torch.rand(32, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64) - 1.5
    t = torch.linspace(0.0, 200.0, 32, dtype=torch.float64)
    expected, _ = TRPO.load(report.path).predict(np.c_[x.numpy(), t.numpy() / 200.0], deterministic=True)
    raw, _ = TRPO.load(report.path).predict(np.c_[x.numpy(), t.numpy()], deterministic=True)
    u = controller(x, t).numpy()
    assert np.allclose(u, np.clip(expected, -1, 1), rtol=0, atol=1e-6) and not np.allclose(u, np.clip(raw, -1, 1))
    bad = tmp_path / "bad.zip"
    bad.write_bytes(report.path.read_bytes())
    with zipfile.ZipFile(bad, "a") as archive:
        archive.writestr(rl.OBSERVATION_ENTRY + "x", "")  # another name: ignored
    assert PolicyController(hocbf.make_system("unicycle"), str(bad)).time_scale == pytest.approx(200.0)
    for text, match in (("[1, 2]", "is not a JSON object"), ('{"time_scale": -3}', "time_scale = -3, not a finite")):
        other = tmp_path / f"other{len(text)}.zip"
        with zipfile.ZipFile(report.path) as src, zipfile.ZipFile(other, "w") as dst:
            for name in src.namelist():
                dst.writestr(name, text if name == rl.OBSERVATION_ENTRY else src.read(name))
        with pytest.raises(ConfigError, match=match):
            PolicyController(hocbf.make_system("unicycle"), str(other))


def test_shipped_policy_reaches_the_goal_from_the_paper_starts(rl):
    for policy in (SHIPPED, RECOVER):
        reached, _ = rl.goal_rate("studies/experiment1.toml", policy)
        assert reached >= 0.9


def test_trpo_studies_name_the_shipped_policy():
    from hocbf.study import load_study

    for name in ("experiment1", "experiment3"):
        config = load_study(f"studies/{name}-trpo.toml")
        assert config.controller.name == "policy" and config.controller.params["path"] == RECOVER
        assert config.controller.params["algo"] == "TRPO"
        base = load_study(f"studies/{name}.toml")
        assert config.barriers == base.barriers and config.cells == base.cells  # only the controller differs


@pytest.mark.slow
def test_default_budget_trains_a_policy_that_reaches_the_goal(rl, tmp_path):
    report = rl.train_policy("studies/experiment1.toml", out=tmp_path / "p.zip", progress=False)
    assert report.steps >= rl.DEFAULT_STEPS
    reached, _ = rl.goal_rate("studies/experiment1.toml", report.path)
    assert reached >= 0.9


def test_trpo_study_builds_the_policy_controller(rl):
    from hocbf_plugins.policy_controller import PolicyController

    from hocbf.study import load_study
    from hocbf.study.scene import build_scene

    if "policy" not in hocbf.plugins("controllers"):
        pytest.skip("the policy entry point is not installed yet: pip install -e .")
    config = load_study("studies/experiment3-trpo.toml")
    scene = build_scene(config, config.cells[0])
    assert isinstance(scene.controller, PolicyController) and not scene.controller.with_time
    x = scene.eval_sampler(4, torch.Generator().manual_seed(0))
    assert scene.nominal_filter(x, torch.zeros(4, dtype=torch.float64)).shape == (4, 1)

"""The study's ``[train]`` table reaches Lightning: accelerator, devices and strategy, and the launch check."""
from __future__ import annotations

import copy

import pytest

from hocbf import ConfigError
from hocbf.study import Study, parse_study
from hocbf.study.methods import ALL_ORDERS
from hocbf.study.scene import build_scene
from hocbf.study.training import train_config
from hocbf.learning.trainer import make_trainer  # noqa: E402

BASE = {
    "study": {"name": "devices"},
    "system": {"name": "unicycle"},
    "barriers": [{"name": "circle", "params": {"center": [0.0, 0.0], "radius": 1.5}, "K": [1.0, 6.0]}],
    "controller": {"name": "go-to-goal", "params": {"goal": [2.5, 2.5]}},
    "sampler": {"low": [-2.5, -2.5], "high": [-1.5, -1.5]},
    "integration": {"dt": 0.2, "steps": 20},
    "evaluation": {"starts": 2},
}


def study(**train) -> Study:
    raw = copy.deepcopy(BASE)
    raw["train"] = train
    return Study(parse_study(raw, "devices.toml"))


def test_train_table_reaches_the_lightning_trainer():
    s = study(accelerator="cpu", devices=2, strategy="ddp_spawn")
    s.check()
    cfg = train_config(build_scene(s.config, s.cells[0]), ALL_ORDERS)
    assert (cfg.accelerator, cfg.devices, cfg.strategy) == ("cpu", 2, "ddp_spawn")
    trainer = make_trainer(cfg)
    assert trainer.num_devices == 2 and type(trainer.strategy).__name__ == "DDPStrategy"
    assert type(trainer.strategy.launcher).__name__ == "_MultiProcessingLauncher"  # ranks spawned, not re-run
    single = make_trainer(train_config(build_scene(study().config, s.cells[0]), ALL_ORDERS))
    assert single.num_devices == 1 and type(single.strategy).__name__ == "SingleDeviceStrategy"


@pytest.mark.parametrize("train", [{"accelerator": "gpu"}, {"accelerator": "gpu", "devices": "0,"},
                                   {"accelerator": "cuda", "devices": 4, "strategy": "ddp_spawn"},
                                   {"devices": "1"}, {"devices": 2, "strategy": "ddp_fork"}])
def test_one_device_or_a_spawning_strategy_is_accepted(train):
    study(**train).check()  # no GPU needed to check: the trainer is built in the cell's process


@pytest.mark.parametrize("train", [{"devices": 2}, {"devices": "auto", "accelerator": "gpu"},
                                   {"devices": -1, "strategy": "ddp"}, {"devices": "0,1", "strategy": "fsdp"}])
def test_several_devices_that_would_rerun_the_study_are_refused(train):
    with pytest.raises(ConfigError, match=r"devices.toml: \[train\]: devices = .* re-running this command .* "
                                          r'strategy = "ddp_spawn"'):
        study(**train).check()


def test_train_device_keys_are_typed():
    with pytest.raises(ConfigError, match=r'devices.toml: train.devices: must be an integer, "auto" or a list such '
                                          r'as "0,1", got \[0, 1\]'):
        study(devices=[0, 1])

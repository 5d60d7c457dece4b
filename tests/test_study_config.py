"""Study-file validation: every unknown key, wrong type or bad plugin names the key path and the file."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from hocbf import ConfigError
from hocbf.study import load_study, parse_study
from hocbf.study.scene import build_scene

STUDIES = sorted((Path(__file__).resolve().parents[1] / "studies").glob("*.toml"))

BASE = """
[study]
name = "tiny"
seed = 0

[system]
name = "unicycle"
params = { r = 0.1, L = 0.1, u = 1.0 }

[[barriers]]
name = "circle"
params = { center = [0.0, 0.0], radius = 1.5 }
K = [1.0, 6.0]

[controller]
name = "go-to-goal"
params = { goal = [2.5, 2.5] }

[goal]
center = [2.5, 2.5]
half_width = 0.25

[sampler]
low = [-2.5, -2.5]
high = [-1.5, -1.5]
heading = "goal"
heading_std = 0.1

[integration]
dt = 0.2
steps = 10

[evaluation]
starts = 3
tolerance = 0.01

[sweep]
cells = [{ name = "slow", u = 0.7 }]
"""


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "study.toml"
    path.write_text(text)
    return path


def error_of(tmp_path: Path, text: str, quick: bool = False) -> str:
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        config = load_study(path, quick=quick)
        build_scene(config, config.cells[0])
    message = str(info.value)
    assert str(path) in message, message
    return message


def test_base_study_loads(tmp_path):
    config = load_study(write(tmp_path, BASE))
    assert config.name == "tiny" and [c.name for c in config.cells] == ["slow"]
    assert config.cells[0].params == {"u": 0.7} and config.axes == ("u",)
    assert config.barriers[0].K == (1.0, 6.0)
    scene = build_scene(config, config.cells[0])
    assert scene.real.params["u"] == 0.7 and scene.nominal.params["u"] == 1.0


@pytest.mark.engine_free
@pytest.mark.parametrize("path", STUDIES, ids=lambda p: p.stem)
def test_shipped_studies_validate(path):
    for quick in (False, True):
        config = load_study(path, quick=quick)
        assert config.evaluation.starts >= 1 and config.cells


@pytest.mark.parametrize("path", STUDIES, ids=lambda p: p.stem)
def test_shipped_studies_build_their_scene(path):
    if 'name = "policy"' in path.read_text():
        pytest.importorskip("sb3_contrib", reason="the policy controller needs the rl extra")
    for quick in (False, True):
        config = load_study(path, quick=quick)
        build_scene(config, config.cells[0])


@pytest.mark.parametrize("text, key", [
    (BASE + "\n[extra]\nx = 1\n", "extra"),
    (BASE.replace("steps = 10", "steps = 10\nstpes = 3"), "integration.stpes"),
    (BASE.replace("K = [1.0, 6.0]", "K = [1.0, 6.0]\nKk = 2"), "barriers[0].Kk"),
    (BASE.replace('{ name = "slow", u = 0.7 }', '{ name = "slow", q = 0.7 }'), "sweep.cells[0].q"),
    (BASE.replace("tolerance = 0.01", "tolerance = 0.01\nmethod = []"), "evaluation.method"),
    (BASE + "\n[quick]\nstarts = 1\n", "quick.starts"),
])
def test_unknown_key_names_key_and_file(tmp_path, text, key):
    message = error_of(tmp_path, text)
    assert re.search(rf"(^|\s){re.escape(key)}:", message), message
    assert "unknown key" in message or "not a parameter" in message


def test_unknown_key_suggests_the_near_name(tmp_path):
    message = error_of(tmp_path, BASE.replace("steps = 10", "steps = 10\nstpes = 3"))
    assert "did you mean 'steps'" in message


@pytest.mark.parametrize("old, new, key", [
    ("dt = 0.2", 'dt = "fast"', "integration.dt"),
    ("steps = 10", "steps = 10.5", "integration.steps"),
    ("starts = 3", "starts = true", "evaluation.starts"),
    ("half_width = 0.25", "half_width = [0.25]", "goal.half_width"),
    ('name = "tiny"', "name = 3", "study.name"),
    ("K = [1.0, 6.0]", 'K = ["one", 6.0]', "barriers[0].K"),
    ("params = { r = 0.1, L = 0.1, u = 1.0 }", 'params = { r = "big" }', "system.params.r"),
])
def test_wrong_type_names_key_and_file(tmp_path, old, new, key):
    assert old in BASE
    message = error_of(tmp_path, BASE.replace(old, new, 1))
    assert f" {key}: must be" in message, message


@pytest.mark.parametrize("old, new, key", [
    ("dt = 0.2", "dt = -0.2", "integration.dt"),
    ("tolerance = 0.01", "tolerance = -1.0", "evaluation.tolerance"),
    ("low = [-2.5, -2.5]", "low = [-1.0, -1.0, 0.0]", "sampler.low"),  # the key the user changed (issue 13)
    ("tolerance = 0.01", 'tolerance = 0.01\nmethods = ["nominal", "magic"]', "evaluation.methods"),
])
def test_bad_value_names_key_and_file(tmp_path, old, new, key):
    message = error_of(tmp_path, BASE.replace(old, new, 1))
    assert f" {key}: " in message, message


def test_missing_table_and_key(tmp_path):
    assert " integration: missing" in error_of(tmp_path, BASE.replace("[integration]\ndt = 0.2\nsteps = 10\n", ""))
    assert " integration.dt: missing" in error_of(tmp_path, BASE.replace("dt = 0.2\n", ""))


def test_chain_needs_K_or_c(tmp_path):
    assert "barriers[0]" in error_of(tmp_path, BASE.replace("K = [1.0, 6.0]", ""))
    assert "barriers[0].K" in error_of(tmp_path, BASE.replace("K = [1.0, 6.0]", "K = [1.0, 6.0]\nc = [1.0, 1.0]"))


@pytest.mark.parametrize("old, new, where", [
    ('name = "circle"', 'name = "cirle"', "barriers[0]"),
    ('name = "go-to-goal"', 'name = "go-to-gaol"', "controller"),
    ("radius = 1.5", "radius = -1.5", "barriers[0]"),
    ("K = [1.0, 6.0]", "K = [1.0, -6.0]", "barriers[0]"),
    ("K = [1.0, 6.0]", "K = [1.0, 6.0, 3.0]", "barriers[0]"),
    ('params = { goal = [2.5, 2.5] }', 'params = { goal = [2.5, 2.5], gain = 2 }', "controller"),
])
def test_plugin_errors_name_the_table_and_file(tmp_path, old, new, where):
    message = error_of(tmp_path, BASE.replace(old, new, 1))
    assert f": {where}: " in message, message


def test_unknown_system_names_file(tmp_path):
    message = error_of(tmp_path, BASE.replace('name = "unicycle"', 'name = "unicycel"'))
    assert "system.name" in message and "unicycle" in message


def test_train_keys_follow_train_config(tmp_path):
    message = error_of(tmp_path, BASE + "\n[train]\nepoch = 3\n")
    assert " train.epoch: unknown key (did you mean 'epochs'?); [train] takes trajectories, " in message
    assert "orders" not in message and "margin," not in message  # set per method
    message = error_of(tmp_path, BASE + '\n[train]\nepochs = "many"\n')
    assert " train.epochs: must be an integer >= 1, got 'many'" in message
    message = error_of(tmp_path, BASE + '\n[train]\norders = "top"\n')
    assert " train.orders: is set per method" in message
    config = load_study(write(tmp_path, BASE + "\n[train]\nhidden = [8, 8]\nlr = 1\n"))
    assert config.train == {"hidden": (8, 8), "lr": 1.0}


@pytest.mark.parametrize("line, blamed", [
    ("ensemble = 0", "train.ensemble: must be an integer >= 1 (the ensemble size), got 0"),
    ("margin_kappa = 0.0", "train.margin_kappa: must be a number > 0"),
    ("calib_rollouts = -1", "train.calib_rollouts: must be an integer >= 0"),
    ("history = 1.5", "train.history: must be an integer >= 0"),
    ('margin_policy = "ignore"', "train.margin_policy: must be one of ('warn', 'raise'), got 'ignore'"),
    ("hidden = []", "train.hidden: must be a non-empty list of widths >= 1"),
    ("progress = 1", "train.progress: must be true or false"),
    ('margin = "off"', "train.margin: is set per method"),
])
def test_train_values_are_trainconfig_errors_at_their_line(tmp_path, line, blamed):
    """[train] is `TrainConfig` in the schema: its checks run at load and name the file, the line and the key."""
    text = BASE + f"\n[train]\nepochs = 2\n{line}\n"
    message = error_of(tmp_path, text)
    assert f"study.toml:{len(text.splitlines())}: {blamed}" in message, message
    with pytest.raises(ConfigError, match="\\[quick\\]|--quick"):  # [quick] train is checked the same way
        load_study(write(tmp_path, BASE + f"\n[quick]\ntrain = {{ {line} }}\n"))


def test_the_train_table_is_trainconfig():
    from hocbf.learning import TrainConfig
    from hocbf.study.schema import TrainTable, json_schema

    assert issubclass(TrainTable, TrainConfig)
    shown = json_schema()["$defs"]["TrainTable"]["properties"]
    assert set(shown) == set(TrainConfig.model_fields) - {"orders", "margin"}
    assert shown["ensemble"]["minimum"] == 1 and shown["activation"]["enum"]


def test_quick_overrides_and_errors(tmp_path):
    text = BASE + "\n[quick]\nevaluation = { starts = 1 }\nintegration = { steps = 2 }\n"
    quick = load_study(write(tmp_path, text), quick=True)
    assert quick.evaluation.starts == 1 and quick.integration.steps == 2 and quick.quick
    assert load_study(write(tmp_path, text)).evaluation.starts == 3
    message = error_of(tmp_path, BASE + "\n[quick]\nintegration = { dt = \"x\" }\n", quick=True)
    assert "--quick" in message and "integration.dt" in message


def test_grid_and_scenarios_make_cells(tmp_path):
    text = BASE.replace('[sweep]\ncells = [{ name = "slow", u = 0.7 }]', """
[sweep.grid]
u = [1.0, 0.8]
L = [0.1, 0.13]

[[sweep.scenarios]]
name = "a"
[[sweep.scenarios.barriers]]
name = "circle"
params = { center = [0.0, 0.0], radius = 1.0 }
K = [1.0, 6.0]

[[sweep.scenarios]]
name = "b"
[[sweep.scenarios.barriers]]
name = "circle"
params = { center = [0.0, 0.0], radius = 1.2 }
c = [1.0, 2.0]
alphas = "linear"
""")
    config = load_study(write(tmp_path, text))
    assert [c.name for c in config.cells] == ["a/u=1,L=0.1", "a/u=1,L=0.13", "a/u=0.8,L=0.1", "a/u=0.8,L=0.13",
                                              "b/u=1,L=0.1", "b/u=1,L=0.13", "b/u=0.8,L=0.1", "b/u=0.8,L=0.13"]
    assert config.axes == ("u", "L")
    scene = build_scene(config, config.cells[5])
    assert scene.barriers[0].radius == 1.2 and scene.cbfs[0].c == [1.0, 2.0]
    assert scene.real.params == {"r": 0.1, "L": 0.13, "u": 1.0}


def test_invalid_toml_names_file(tmp_path):
    path = write(tmp_path, "[study\nname=")
    with pytest.raises(ConfigError, match=re.escape(str(path))):
        load_study(path)


def test_parse_study_from_dict_names_source():
    with pytest.raises(ConfigError, match="my-dict: study: missing"):
        parse_study({}, "my-dict")


def test_study_checks_train_settings_before_running(tmp_path):
    from hocbf.study import Study

    text = BASE + "\n[train]\ntrajectories = 2\nrounds = 3\n"
    path = write(tmp_path, text)
    with pytest.raises(ConfigError, match=rf"{re.escape(str(path))}:{len(text.splitlines())}: train.rounds: "
                                          r"cannot exceed trajectories \(2\), got 3"):
        Study.from_file(path)

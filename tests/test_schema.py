"""The declared study schema: JSON Schema and docs from it, errors that blame the key written (file and line),
the items of issue 14 it refuses, plugins imported by the study, and no import cycle in hocbf/study."""
from __future__ import annotations

import ast
import json
import re
import sys
import tomllib
from pathlib import Path

import pytest

import hocbf
import hocbf.registry
from hocbf import ConfigError
from hocbf.cli import main
from hocbf.study import Study, load_study
from hocbf.study.scene import build_scene
from hocbf.study.schema import json_schema, reference_markdown

ROOT = Path(__file__).resolve().parents[1]
STUDIES = sorted((ROOT / "studies").glob("*.toml"))
sys.path.insert(0, str(Path(__file__).parent))
from test_study_config import BASE  # noqa: E402

#: a module of user plugins: a 2-state single integrator and a proportional controller for it
PLUGINS = '''
import torch
import hocbf
from hocbf import Controller, System


class Point(System):
    state_dim = 2
    control_dim = 2
    defaults = {"gain": 1.0}
    control_bounds = ((-1.0, -1.0), (1.0, 1.0))

    def f(self, x, t):
        return torch.zeros_like(x)

    def g(self, x, t):
        return self.gain * torch.eye(2, dtype=x.dtype).expand(x.shape[0], 2, 2)


class ToGoal(Controller):
    def __init__(self, system, goal=(2.5, 2.5)):
        self.goal = torch.tensor(goal, dtype=torch.float64)

    def __call__(self, x, t):
        return self.goal.to(x.dtype) - x


hocbf.register("systems", "test-point", Point)
hocbf.register("controllers", "test-to-goal", ToGoal)
'''

POINT = """
[study]
name = "point"
{imports}

[system]
name = "test-point"

[[barriers]]
name = "circle"
params = {{ center = [0.0, 0.0], radius = 0.5 }}
c = 1.0

[controller]
name = "test-to-goal"

[goal]
center = [2.5, 2.5]
half_width = 0.25

[sampler]
low = {low}
high = {high}

[integration]
dt = 0.1
steps = 5

[evaluation]
starts = 2
methods = ["none", "nominal"]
"""


@pytest.fixture
def plugin_dir(tmp_path, monkeypatch):
    """``tmp_path`` holds ``my_plugins.py``, is the working folder, and the plugins are unregistered after."""
    (tmp_path / "my_plugins.py").write_text(PLUGINS)
    monkeypatch.chdir(tmp_path)
    yield tmp_path
    hocbf.registry.unregister("systems", "test-point")
    hocbf.registry.unregister("controllers", "test-to-goal")
    sys.modules.pop("my_plugins", None)


def point_study(folder: Path, imports: str = "", low="[-2.5, -2.5]", high="[-1.5, -1.5]") -> Path:
    path = folder / "point.toml"
    path.write_text(POINT.format(imports=imports, low=low, high=high))
    return path


def error_of(tmp_path: Path, text: str) -> str:
    path = tmp_path / "study.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        Study.from_file(path)
    message = str(info.value)
    assert str(path) in message, message
    return message


def expected_line(text: str, old: str, new: str, key: str) -> int:
    """The line where ``key`` is written: a changed line naming it, else its line under its table's header."""
    parts = re.findall(r"[A-Za-z_]\w*", key)
    leaf, table = parts[-1], parts[0]
    lines = text.splitlines()
    changed = [ln for ln in new.splitlines() if ln not in old.splitlines()] or new.splitlines()
    for i, line in enumerate(lines, 1):
        if any(c in line for c in changed) and (leaf in line):
            return i
    start = line_of(text, f"[{table}]") if len(parts) > 1 else 0
    return next(i for i, line in enumerate(lines, 1) if i > start and re.match(rf"\s*{leaf}\s*=", line))


def line_of(text: str, needle: str) -> int:
    return next(i for i, line in enumerate(text.splitlines(), 1) if needle in line)


# --- the schema and what is generated from it -------------------------------------------------------------

def test_docs_table_is_the_schemas():
    docs = (ROOT / "docs" / "studies.md").read_text()
    block = re.search(r"<!-- schema:begin[^>]*-->\n(.*?)<!-- schema:end -->", docs, re.S)
    assert block is not None, "docs/studies.md lost its generated schema table"
    assert block.group(1) == reference_markdown(), "regenerate it: hocbf schema --markdown"
    for key in ("`[integration] steps` | an integer | required", "`[study] imports` | a list of strings"):
        assert key in block.group(1)


def test_hocbf_schema_prints_the_json_schema(capsys):
    assert main(["schema"]) == 0
    schema = json.loads(capsys.readouterr().out)
    assert schema == json.loads(json.dumps(json_schema()))
    assert set(schema["required"]) == {"study", "system", "barriers", "controller", "sampler", "integration",
                                       "evaluation"}
    assert "__max_cells__" not in json.dumps(schema) and "max_cells" not in schema["properties"]
    assert main(["schema", "--markdown"]) == 0
    assert capsys.readouterr().out == reference_markdown()


@pytest.mark.engine_free
@pytest.mark.parametrize("path", STUDIES, ids=lambda p: p.stem)
def test_shipped_studies_validate_against_the_json_schema(path):
    jsonschema = pytest.importorskip("jsonschema")
    jsonschema.validate(tomllib.loads(path.read_text()), json_schema())


#: bad study files: (the change to BASE, the key path blamed); the schema and the loader both refuse them
CORPUS = [
    (("steps = 10", "stpes = 10"), "integration.stpes"),
    (("dt = 0.2", "dt = nan"), "integration.dt"),
    (("dt = 0.2", "dt = 0.2\nt0 = nan"), "integration.t0"),
    (("dt = 0.2", "dt = 0.2\nt0 = -inf"), "integration.t0"),
    (("heading_std = 0.1", "heading_std = inf"), "sampler.heading_std"),
    (('heading = "goal"', "heading = nan"), "sampler.heading"),
    (("low = [-2.5, -2.5]", "low = [-2.5, nan]"), "sampler.low"),
    (("high = [-1.5, -1.5]", "high = [inf, -1.5]"), "sampler.high"),
    (("center = [2.5, 2.5]\nhalf", "center = [2.5, nan]\nhalf"), "goal.center"),
    (("half_width = 0.25", "half_width = inf"), "goal.half_width"),
    (("params = { goal = [2.5, 2.5] }", "params = { goal = [2.5, nan] }"), "controller.params.goal"),
    (("params = { goal = [2.5, 2.5] }", "params = { goal = [2.5, 2.5], k = inf }"), "controller.params.k"),
    (("radius = 1.5", "radius = nan"), "barriers[0].params.radius"),
    (("{ r = 0.1, L = 0.1, u = 1.0 }", "{ r = 0.1, L = inf, u = 1.0 }"), "system.params.L"),
    (('{ name = "slow", u = 0.7 }', '{ name = "slow", u = nan }'), "sweep.cells[0].u"),
    (("half_width = 0.25", "half_width = 0.25\nposition = [0, 0]"), "goal.position"),
    (("half_width = 0.25", "half_width = 0.25\nposition = [-1, 0]"), "goal.position"),
    (("half_width = 0.25", "half_width = 0.25\nposition = [0, 1, 2]"), "goal.position"),
    (("heading_std = 0.1", "heading_std = 0.1\nposition = [1, 1]"), "sampler.position"),
    (("heading_std = 0.1", "heading_std = 0.1\nposition = [0, -1]"), "sampler.position"),
    (("heading_std = 0.1", "heading_std = 0.1\nheading_index = 1"), "sampler.heading_index"),
    (("heading_std = 0.1", "heading_std = 0.1\nheading_index = -2"), "sampler.heading_index"),
    (("K = [1.0, 6.0]", 'K = "16"'), "barriers[0].K"),
    (("tolerance = 0.01", "tolerance = 0.01\nmethods = []"), "evaluation.methods"),
    (("tolerance = 0.01", 'tolerance = 0.01\nmethods = ["none", "none"]'), "evaluation.methods"),
    (('cells = [{ name = "slow", u = 0.7 }]', "cells = []"), "sweep.cells"),
    (("low = [-2.5, -2.5]", "low = [-2.5]"), "sampler.low"),
    (("high = [-1.5, -1.5]", "high = [-1.5]"), "sampler.low"),
    (('name = "tiny"', 'nme = "tiny"'), "study.nme"),
    (("[evaluation]", "[evalution]"), "evalution"),
    (("heading_std = 0.1", 'heading_std = 0.1\nstate = [0.0, 0.0, 0.0]'), "sampler.state"),
    (("[sampler]", '[sampler]\nkind = "fixed"'), "sampler.low"),
    (("starts = 3", "starts = 0"), "evaluation.starts"),
    (("steps = 10", "steps = true"), "integration.steps"),
    (("steps = 10", 'steps = "10"'), "integration.steps"),
    (("dt = 0.2", "dt = 0"), "integration.dt"),
]


@pytest.mark.parametrize("change, key", CORPUS, ids=[k for _, k in CORPUS])
def test_the_fuzz_corpus_is_refused_naming_the_key_and_line(tmp_path, change, key):
    old, new = change
    assert old in BASE
    text = BASE.replace(old, new, 1)
    message = error_of(tmp_path, text)
    assert re.search(rf":\d+: {re.escape(key)}: ", message), message
    assert f"study.toml:{expected_line(text, old, new, key)}: " in message, message


#: the corpus entries that the JSON Schema alone refuses (the others need two keys, a plugin, or nan/inf)
JSON_REFUSED = ["integration.stpes", "evaluation.starts", "integration.steps", "integration.dt", "barriers[0].K",
                "study.nme", "evalution"]


def test_the_json_schema_refuses_the_corpus_it_can_express():
    jsonschema = pytest.importorskip("jsonschema")
    schema = json_schema()
    refused = []
    for (old, new), key in CORPUS:
        if "nan" in new or "inf" in new:
            continue
        try:
            jsonschema.validate(tomllib.loads(BASE.replace(old, new, 1)), schema)
        except jsonschema.ValidationError:
            refused.append(key)
    assert set(JSON_REFUSED) <= set(refused), refused
    assert len(refused) >= 10, refused


def test_misspelt_required_key_says_did_you_mean(tmp_path):
    message = error_of(tmp_path, BASE.replace("steps = 10", "stpes = 10"))
    assert "integration.stpes: unknown key (did you mean 'steps'?)" in message
    assert "integration.steps: missing" not in message
    message = error_of(tmp_path, BASE.replace("[integration]", "[integraton]"))
    assert "integraton: unknown key (did you mean 'integration'?)" in message


def test_a_short_low_blames_low(tmp_path):
    text = BASE.replace("low = [-2.5, -2.5]", "low = [-2.5]")
    message = error_of(tmp_path, text)
    assert f"study.toml:{line_of(text, 'low =')}: sampler.low: low has 1 entries and high 2" in message
    text = BASE.replace("low = [-2.5, -2.5]", "low = [-2.5]\nposition = [0]")
    assert " sampler.high: " in error_of(tmp_path, text)  # position says one entry: high is the odd one


def test_a_box_too_big_for_the_system_names_the_key_the_user_set(plugin_dir):
    text = f'imports = ["my_plugins"]'
    path = point_study(plugin_dir, text, low="[-2.5, -2.5, 0.0]", high="[-1.5, -1.5, 1.0]")
    with pytest.raises(ConfigError) as info:
        Study.from_file(path)
    message = str(info.value)
    assert " sampler.low: " in message and "2 states" in message and "position/heading_index" not in message
    path.write_text(path.read_text().replace("high = [-1.5, -1.5, 1.0]", 'high = [-1.5, -1.5]\nheading = 0.5')
                    .replace("low = [-2.5, -2.5, 0.0]", "low = [-2.5, -2.5]\nposition = [0, 1]"))
    with pytest.raises(ConfigError, match=r"point.toml: sampler.heading: the heading entry is 2 \(heading_index, "
                                          r"default 2\), but the system has 2 states"):
        Study.from_file(path)


def test_goal_position_beyond_the_state_is_refused_at_load(tmp_path):
    text = BASE.replace("half_width = 0.25", "half_width = 0.25\nposition = [0, 7]")
    message = error_of(tmp_path, text)
    assert f"study.toml:{line_of(text, 'position = [0, 7]')}: goal.position: " in message and "3 states" in message


def test_a_utf8_byte_order_mark_is_accepted(tmp_path):
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + BASE.encode())
    assert load_study(path).name == "tiny"


def test_a_study_without_goal_says_so(tmp_path):
    text = BASE.replace("[goal]\ncenter = [2.5, 2.5]\nhalf_width = 0.25\n", "").replace('heading = "goal"\n', "")
    path = tmp_path / "nogoal.toml"
    path.write_text(text)
    config = load_study(path)
    assert config.goal is None and not config.has_goal
    assert build_scene(config, config.cells[0]).goal is None


@pytest.mark.parametrize("train, key", [
    ({"accelerator": "gpux"}, "train.accelerator: unknown accelerator 'gpux' (did you mean 'gpu'?)"),
    ({"strategy": "ddpp"}, "train.strategy: unknown Lightning strategy 'ddpp' (did you mean 'ddp'?)"),
    ({"devices": 0}, "train.devices: must be an integer >= 1"),
    ({"devices": "two"}, "train.devices: must be an integer >= 1"),
    ({"lr": float("nan")}, "train.lr: must be finite"),
    ({"hidden": [10 ** 6, 10 ** 6]}, "train.hidden: the residual networks"),
    ({"trajectories": 10 ** 9, "steps": 10 ** 6, "capacity": 10 ** 15}, "train.trajectories: the training buffer"),
])
def test_train_settings_are_checked_at_load(tmp_path, train, key):
    lines = "\n".join(f"{k} = {json.dumps(v) if v == v else 'nan'}" for k, v in train.items())
    message = error_of(tmp_path, BASE + f"\n[train]\n{lines}\n")
    assert key in message, message
    assert re.search(r"study.toml:\d+: train\.", message), message


@pytest.mark.parametrize("old, new, key", [
    ("steps = 10", "steps = 100000000000", "integration.steps"),
    ("starts = 3", "starts = 10000000000", "evaluation.starts"),
])
def test_huge_rollouts_are_refused_before_allocating(tmp_path, old, new, key):
    message = error_of(tmp_path, BASE.replace(old, new))
    assert f" {key}: the evaluation rollouts of one method would need about" in message, message


# --- plugins that a study imports ---------------------------------------------------------------------------

def test_run_import_finds_a_registered_plugin(plugin_dir, capsys):
    path = point_study(plugin_dir)
    assert main(["run", str(path), "--no-progress", "--out", "out"]) == 2
    err = capsys.readouterr().err
    assert "no systems plugin named 'test-point'" in err and "--import" in err and "hocbf.register" in err
    assert main(["run", str(path), "--import", "my_plugins", "--no-progress", "--out", "out"]) == 0
    out = capsys.readouterr().out
    assert "point: 1 cell(s) x 2 method(s)" in out
    table = (plugin_dir / "out" / "results.csv").read_text()
    assert table.count("\n") == 3 and "nominal" in table


def test_study_imports_a_file_next_to_it(plugin_dir, tmp_path_factory, monkeypatch):
    monkeypatch.chdir(tmp_path_factory.mktemp("elsewhere"))  # the file is found beside the study, not here
    path = point_study(plugin_dir, 'imports = ["my_plugins"]')
    config = load_study(path)
    assert config.imports == (str(plugin_dir / "my_plugins.py"),)
    scene = build_scene(config, config.cells[0])
    assert scene.nominal.state_dim == 2 and type(scene.controller).__name__ == "ToGoal"


def test_a_missing_import_names_the_key(tmp_path):
    text = BASE.replace('seed = 0', 'seed = 0\nimports = ["no_such_plugins_xyz"]')
    message = error_of(tmp_path, text)
    assert "study.imports: cannot import 'no_such_plugins_xyz'" in message and "next to the study" in message


# --- layers -------------------------------------------------------------------------------------------------

def _imports(path: Path, package: str) -> set[str]:
    """The hocbf.study modules that ``path`` imports, at module level or inside functions."""
    tree = ast.parse(path.read_text())
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level:
            base = package.split(".")[: len(package.split(".")) - node.level + 1]
            mod = ".".join(base + ([node.module] if node.module else []))
            for alias in node.names:  # `from . import results` imports the submodule
                sub = f"{mod}.{alias.name}"
                found.add(sub if (ROOT / (sub.replace(".", "/") + ".py")).exists() else mod)
        elif isinstance(node, ast.ImportFrom) and node.module:
            found.add(node.module)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
    return {m for m in found if m.startswith("hocbf.study")}


def test_no_import_cycle_in_study():
    package = "hocbf.study"
    graph = {}
    for path in (ROOT / "hocbf" / "study").glob("*.py"):
        name = package if path.stem == "__init__" else f"{package}.{path.stem}"
        graph[name] = _imports(path, package)
    assert "hocbf.study.methods" not in graph["hocbf.study.config"]

    def visit(node, stack):
        if node in stack:
            raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(node):] + [node]))
        for nxt in graph.get(node, ()):
            visit(nxt, stack + [node])

    for node in graph:
        visit(node, [])


@pytest.mark.parametrize("old, new, header", [
    ('name = "circle"', 'name = "cirle"', "[[barriers]]"),
    ("radius = 1.5", "radius = -1.5", "[[barriers]]"),
    ('params = { goal = [2.5, 2.5] }', 'params = { goal = [2.5, 2.5], gain = 2 }', "[controller]"),
])
def test_plugin_errors_give_the_line_of_their_table(tmp_path, old, new, header):
    text = BASE.replace(old, new, 1)
    message = error_of(tmp_path, text)
    assert f"study.toml:{line_of(text, header)}: " in message, message

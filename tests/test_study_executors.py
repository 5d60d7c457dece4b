"""Executors: the ``[executor]`` table, the command-line flags over it, and the local executor (Ray: test_ray.py)."""
from __future__ import annotations

import copy

import pytest

from hocbf import ConfigError
from hocbf.cli import main
from hocbf.study import Study, parse_study
from hocbf.study.config import ExecutorSpec
from hocbf.study.executors import LocalExecutor, RayExecutor, make_executor, with_flags

TINY = {
    "study": {"name": "tiny", "seed": 3},
    "system": {"name": "unicycle", "params": {"r": 0.1, "L": 0.1, "u": 1.0}},
    "barriers": [{"name": "circle", "params": {"center": [-1.2, -1.2], "radius": 0.5}, "K": [1.0, 6.0]}],
    "controller": {"name": "go-to-goal", "params": {"goal": [2.5, 2.5]}},
    "goal": {"center": [2.5, 2.5], "half_width": 0.25},
    "sampler": {"low": [-2.5, -2.5], "high": [-1.5, -1.5], "heading": "goal"},
    "integration": {"dt": 0.2, "steps": 20},
    "evaluation": {"starts": 2, "seed": 1, "methods": ["none", "nominal"]},
    "sweep": {"cells": [{"u": 0.6}, {"L": 0.13}, {"u": 0.8}]},
}

STUDY_TOML = """
[study]
name = "tiny"
[system]
name = "unicycle"
params = { r = 0.1, L = 0.1, u = 1.0 }
[[barriers]]
name = "circle"
params = { center = [-1.2, -1.2], radius = 0.5 }
K = [1.0, 6.0]
[controller]
name = "go-to-goal"
params = { goal = [2.5, 2.5] }
[sampler]
low = [-2.5, -2.5]
high = [-1.5, -1.5]
[integration]
dt = 0.2
steps = 20
[evaluation]
starts = 2
methods = ["none", "nominal"]
[sweep]
cells = [{ u = 0.6 }, { u = 0.8 }]
"""


def config(executor: dict | None = None):
    raw = copy.deepcopy(TINY)
    if executor is not None:
        raw["executor"] = executor
    return parse_study(raw, "tiny.toml")


def test_executor_table_defaults_and_values():
    assert config().executor == ExecutorSpec("local", 1, None, 1.0, 0.0)
    spec = config({"kind": "ray", "address": "head:6379", "cpus_per_task": 2, "gpus_per_task": 0.5}).executor
    assert spec == ExecutorSpec("ray", 1, "head:6379", 2.0, 0.5)
    assert config({"workers": 3}).executor.workers == 3


@pytest.mark.parametrize("table, match", [
    ({"kind": "slurm"}, r"tiny.toml: executor.kind: must be one of \('local', 'ray'\) \(--executor\), got 'slurm'"),
    ({"workers": 0}, r"tiny.toml: executor.workers: must be an integer >= 1 \(--workers\), got 0"),
    ({"workers": 1.5}, r"tiny.toml: executor.workers: must be an integer"),
    ({"cpus_per_task": 0}, r"tiny.toml: executor.cpus_per_task: must be a number > 0 \(--ray-cpus-per-task\)"),
    ({"gpus_per_task": -1}, r"tiny.toml: executor.gpus_per_task: must be a number >= 0"),
    ({"address": ""}, r"tiny.toml: executor.address: must be a Ray address"),
    ({"adress": "x:1"}, r"tiny.toml: executor.adress: unknown key \(did you mean 'address'\?\)"),
])
def test_executor_table_errors_name_the_file_and_key(table, match):
    with pytest.raises(ConfigError, match=match):
        config(table)


def test_where_cells_run_is_not_in_the_fingerprint():
    # a run started with one executor resumes with another: the [executor] table does not change the fingerprint
    assert config().fingerprint == config({"kind": "ray", "address": "head:6379"}).fingerprint
    assert config().fingerprint != parse_study({**TINY, "study": {"name": "tiny", "seed": 4}}, "tiny.toml").fingerprint


def test_flags_override_the_table():
    spec = config({"kind": "ray", "address": "head:6379", "workers": 4}).executor
    assert with_flags(spec) == spec
    assert with_flags(spec, "ray", address="other:6379", cpus_per_task=2.0).address == "other:6379"
    assert with_flags(spec, "local") == ExecutorSpec("local", 4, "head:6379", 1.0, 0.0)  # the table's workers
    assert with_flags(spec, "local", workers=2).workers == 2
    local = make_executor(with_flags(spec, "local", workers=2))
    assert isinstance(local, LocalExecutor) and local.workers == 2


@pytest.mark.parametrize("kind, flags, match", [
    ("ray", {"workers": 2}, "--workers is for --executor local, but this run uses --executor ray"),
    (None, {"address": "head:6379"}, "--address is for --executor ray, but this run uses --executor local"),
    ("local", {"gpus_per_task": 1.0}, "--ray-gpus-per-task is for --executor ray"),
    ("ray", {"cpus_per_task": 0.0}, r"executor.cpus_per_task: must be a number > 0 \(--ray-cpus-per-task\)"),
])
def test_flag_errors_name_the_flag(kind, flags, match):
    with pytest.raises(ConfigError, match=match):
        make_executor(with_flags(ExecutorSpec(), kind, **flags))


def test_cli_refuses_a_flag_of_the_other_executor(tmp_path, capsys):
    study = tmp_path / "tiny.toml"
    study.write_text(STUDY_TOML)
    out = tmp_path / "out"
    assert main(["run", str(study), "--executor", "ray", "--workers", "2", "--out", str(out)]) == 2
    assert "--workers is for --executor local" in capsys.readouterr().err
    assert main(["run", str(study), "--address", "127.0.0.1:6379", "--out", str(out)]) == 2
    assert "--address is for --executor ray" in capsys.readouterr().err
    assert main(["run", str(study), "--workers", "0", "--out", str(out)]) == 2
    assert "executor.workers: must be an integer >= 1 (--workers), got 0" in capsys.readouterr().err
    assert not out.exists()  # refused before anything ran


def test_cli_uses_the_table(tmp_path, capsys):
    study = tmp_path / "tiny.toml"
    study.write_text(STUDY_TOML + '\n[executor]\nkind = "local"\nworkers = 1\naddress = "127.0.0.1:1"\n')
    assert main(["run", str(study), "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    assert "tiny: 2 cell(s) x 2 method(s)" in capsys.readouterr().out


def test_study_run_takes_workers_or_an_executor(tmp_path):
    study = Study(config())
    with pytest.raises(ConfigError, match="give workers or executor, not both"):
        study.run(tmp_path, workers=2, executor=LocalExecutor(2), progress=False)
    with pytest.raises(ConfigError, match=r"executor.workers: must be an integer >= 1 \(--workers\), got 0"):
        study.run(tmp_path, workers=0, progress=False)


def test_local_executor_yields_in_sweep_order():
    cfg = config()
    seen = list(LocalExecutor(1).run(lambda c, cell, progress: (cell.name, progress), cfg, cfg.cells, progress=True))
    assert seen == [("u=0.6", True), ("L=0.13", True), ("u=0.8", True)]
    assert list(LocalExecutor(3).run(lambda c, cell, progress: cell.name, cfg, cfg.cells[:1])) == ["u=0.6"]


def test_executor_reprs():
    assert repr(LocalExecutor(2)) == "LocalExecutor(workers=2)"
    with pytest.raises(ConfigError, match="workers: must be an integer >= 1"):
        LocalExecutor(0)
    pytest.importorskip("ray", reason="ray is not installed: pip install -e '.[ray]'")
    assert repr(RayExecutor("head:6379", 2, 0.5)) == "RayExecutor(address='head:6379', cpus_per_task=2, gpus_per_task=0.5)"

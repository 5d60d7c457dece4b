"""Provenance of every published number: a study's ``study.json`` and the benchmarks' JSON record the commit, the
code's hash and the library versions; ``make_results.py --check`` and ``make_performance.py --check`` say when a
page's numbers come from other code, and fail when they come from another mujoco (or torch, ...)."""
from __future__ import annotations

import copy
import importlib.util
import json
import sys
import tomllib
from pathlib import Path

import pytest

from hocbf.study import Study, parse_study
from hocbf.study import provenance as prov
from hocbf.study import results as results_io

ROOT = Path(__file__).resolve().parents[1]


def _load(name):
    sys.path.insert(0, str(ROOT / "docs"))
    spec = importlib.util.spec_from_file_location(name, ROOT / "docs" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def tiny_study() -> Study:
    """Experiment 1, one cell, one start, two steps, the unfiltered method only (well under a second)."""
    raw = tomllib.loads((ROOT / "studies" / "experiment1.toml").read_text())
    raw["evaluation"]["methods"] = ["none"]
    raw["quick"] = {"max_cells": 1, "evaluation": {"starts": 1}, "integration": {"steps": 2}}
    return Study(parse_study(raw, "experiment1.toml", quick=True))


def other(record: dict, **versions) -> dict:
    """``record`` as another checkout with ``versions`` would have written it."""
    changed = copy.deepcopy(record)
    changed["versions"].update(versions)
    return changed


def test_the_record_names_commit_code_and_versions():
    here = prov.provenance()
    assert set(here) == {"hocbf", "git_commit", "git_dirty", "git_describe", "code_hash", "versions"}
    assert here["hocbf"] == importlib.metadata.version("hocbf") and len(here["code_hash"]) == 64
    assert set(here["versions"]) == {"torch", "mujoco", "gymnasium", "stable-baselines3"}
    import torch

    assert here["versions"]["torch"] == torch.__version__
    if (ROOT / ".git").exists():
        assert len(here["git_commit"]) == 40 and isinstance(here["git_dirty"], bool)
    assert prov._version("no-such-distribution-hocbf") is None  # an absent library is None, not an error


def test_the_code_hash_follows_every_py_file_and_only_those(tmp_path):
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "a.py").write_text("x = 1\n")
    before = prov.code_hash([tmp_path / "pkg"])
    (tmp_path / "pkg" / "notes.txt").write_text("not code")
    assert prov.code_hash([tmp_path / "pkg"]) == before
    (tmp_path / "pkg" / "a.py").write_text("x = 2\n")
    changed = prov.code_hash([tmp_path / "pkg"])
    assert changed != before
    (tmp_path / "pkg" / "sub").mkdir()
    (tmp_path / "pkg" / "sub" / "b.py").write_text("")
    assert prov.code_hash([tmp_path / "pkg"]) != changed  # a new, even empty, module is other code
    folders = prov.code_folders()
    assert [f.name for f in folders] == ["hocbf", "plugins"]  # the package and the built-in plugins


def test_differences_say_other_code_and_another_mujoco():
    here = {"code_hash": "a" * 64, "git_commit": "1" * 40, "git_dirty": False,
            "versions": {"torch": "2.13.0", "mujoco": "4.1.0", "gymnasium": None, "stable-baselines3": None}}
    assert prov.differences(copy.deepcopy(here), here) == []
    there = other({**copy.deepcopy(here), "code_hash": "b" * 64, "git_commit": "2" * 40, "git_dirty": True},
                  mujoco="3.14.0")
    said = prov.differences(there, here)
    assert said[0].startswith("other code (commit 2222222222 with uncommitted changes, code hash bbbbbbbbbbbb; "
                              "here commit 1111111111, code hash aaaaaaaaaaaa)")
    assert said[1:] == ["another mujoco (3.14.0 there, 4.1.0 here)"]
    assert prov.differences(other(here, gymnasium="1.3.0"), here) == ["another gymnasium (1.3.0 there, absent here)"]
    assert prov.differences(None, here)[0].startswith("no provenance recorded")
    assert prov.differences({"study": "old manifest"}, here)[0].startswith("no provenance recorded")


def test_study_json_records_the_provenance_and_a_resume_keeps_the_earlier_one(tmp_path):
    study = tiny_study()
    study.run(tmp_path / "out", progress=False)
    manifest = results_io.read_manifest(tmp_path / "out")
    assert manifest["provenance"] == prov.provenance() and "provenance_earlier" not in manifest
    assert manifest["hocbf"] == manifest["provenance"]["hocbf"]
    # cells from another mujoco, then resumed here: both are on record
    old = other(manifest["provenance"], mujoco="3.14.0")
    (tmp_path / "out" / "study.json").write_text(json.dumps({**manifest, "provenance": old}))
    study.run(tmp_path / "out", resume=True, progress=False)
    resumed = results_io.read_manifest(tmp_path / "out")
    assert resumed["provenance"] == prov.provenance() and resumed["provenance_earlier"] == [old]
    # a fresh run in the same folder starts a new record
    study.run(tmp_path / "out", progress=False)
    assert "provenance_earlier" not in results_io.read_manifest(tmp_path / "out")


def test_make_results_check_says_other_code_and_fails_on_another_mujoco(tmp_path, monkeypatch, capsys):
    mr = _load("make_results")
    monkeypatch.setattr(mr, "DOCS", tmp_path)
    runs = tmp_path / "runs"
    tiny_study().run(runs / "experiment1", progress=False)
    page = tmp_path / "p.md"
    page.write_text("<!-- generated: cost:experiment1 -->\n<!-- /generated -->\n")

    def generate(keys, options, text):  # experiment1's current fingerprint is another study file's: load it raw
        run = mr.Run(results_io.read_results(runs / "experiment1"), results_io.read_manifest(runs / "experiment1"))
        mr.NOTES.extend(mr.provenance_notes({"runs/experiment1": run.manifest.get("provenance")}))
        return {k: "table\n" for k in keys}

    gens = {"p.md": generate}
    assert mr.regenerate(["p.md"], gens, mr.Options(runs=runs, figures=False), check=False) == ["p.md"]
    assert mr.regenerate(["p.md"], gens, mr.Options(runs=runs, figures=False), check=True) == []
    assert "the numbers of" not in capsys.readouterr().out  # this code, these versions: nothing to say
    path = runs / "experiment1" / "study.json"
    manifest = json.loads(path.read_text())
    manifest["provenance"]["code_hash"] = "0" * 64
    path.write_text(json.dumps(manifest))
    assert mr.regenerate(["p.md"], gens, mr.Options(runs=runs, figures=False), check=True) == []
    out = capsys.readouterr().out
    assert "p.md: the numbers of runs/experiment1: computed by other code (commit" in out
    manifest["provenance"]["versions"]["mujoco"] = "3.14.0-there"
    path.write_text(json.dumps(manifest))
    assert mr.regenerate(["p.md"], gens, mr.Options(runs=runs, figures=False), check=True) == ["p.md"]
    out = capsys.readouterr().out
    assert "computed by another mujoco (3.14.0-there there," in out and "from other library versions" in out


def test_results_blocks_report_the_runs_provenance(tmp_path, monkeypatch, capsys):
    """The real generator: a current run of a study file, its manifest from another mujoco."""
    mr = _load("make_results")
    monkeypatch.setattr(mr, "DOCS", tmp_path)
    monkeypatch.setattr(mr, "STUDIES", tmp_path / "studies")
    (tmp_path / "studies").mkdir()
    head = (ROOT / "studies" / "experiment1.toml").read_text().split("[evaluation]")[0]
    (tmp_path / "studies" / "tiny.toml").write_text(
        head.replace('name = "experiment1"', 'name = "tiny"').replace("steps = 1000", "steps = 2")
        + '[evaluation]\nstarts = 1\nmethods = ["none"]\n')
    from hocbf.study import load_study

    config = load_study(tmp_path / "studies" / "tiny.toml")
    Study(config).run(tmp_path / "runs" / "tiny", progress=False)
    (tmp_path / "p.md").write_text("<!-- generated: cost:tiny -->\n<!-- /generated -->\n")
    gens = {"p.md": mr.results_blocks}
    options = mr.Options(runs=tmp_path / "runs", figures=False)
    mr.regenerate(["p.md"], gens, options, check=False)
    assert mr.regenerate(["p.md"], gens, options, check=True) == []
    path = tmp_path / "runs" / "tiny" / "study.json"
    manifest = json.loads(path.read_text())
    manifest["provenance"]["versions"]["mujoco"] = "0.0-elsewhere"
    path.write_text(json.dumps(manifest))
    capsys.readouterr()
    assert mr.regenerate(["p.md"], gens, options, check=True) == ["p.md"]
    assert "p.md: the numbers of runs/tiny: computed by another mujoco (0.0-elsewhere there" in capsys.readouterr().out


def test_benchmark_json_records_the_provenance_and_make_performance_checks_it(tmp_path, monkeypatch, capsys):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    bench_conftest = importlib.util.module_from_spec(
        importlib.util.spec_from_file_location("bench_conftest", ROOT / "benchmarks" / "conftest.py"))
    bench_conftest.__spec__.loader.exec_module(bench_conftest)
    data = {"benchmarks": []}
    bench_conftest.pytest_benchmark_update_json(None, [], data)
    assert data["provenance"] == prov.provenance()

    mp = _load("make_performance")
    mr = sys.modules["make_results"]
    monkeypatch.setattr(mr, "DOCS", tmp_path)
    (tmp_path / "performance.md").write_text("<!-- generated: bench:machine -->\n<!-- /generated -->\n")
    path = tmp_path / "results.json"
    path.write_text(json.dumps(data))
    assert mp.main(["--json", str(path)]) == 0
    text = (tmp_path / "performance.md").read_text()
    here = data["provenance"]
    assert f"code hash `{here['code_hash'][:12]}`" in text and f"mujoco {here['versions']['mujoco'] or 'absent'}" in text
    assert mp.main(["--json", str(path), "--check"]) == 0
    assert "the numbers of" not in capsys.readouterr().out
    data["provenance"] = other(here, mujoco="3.14.0-there")
    path.write_text(json.dumps(data))
    mp.main(["--json", str(path)])  # the page now shows the JSON's versions
    capsys.readouterr()
    assert mp.main(["--json", str(path), "--check"]) == 1
    out = capsys.readouterr().out
    assert "the numbers of the benchmarks' JSON: computed by another mujoco (3.14.0-there there" in out
    del data["provenance"]
    path.write_text(json.dumps(data))
    mp.main(["--json", str(path)])
    assert "no provenance recorded" in capsys.readouterr().out
    assert mp.main(["--json", str(path), "--check"]) == 0  # an old JSON: said, not failed

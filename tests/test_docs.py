"""The docs site: it builds, its equations are typeset by a MathJax shipped with it (offline), and the API
page lists every public name."""
from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import hocbf

ROOT = Path(__file__).resolve().parents[1]


def test_api_page_lists_every_public_name():
    text = (ROOT / "docs" / "api.md").read_text()
    documented = set(re.findall(r"^::: hocbf\.(?:learning\.(?:\w+\.)?)?(\w+)$", text, flags=re.M))
    missing = [name for name in hocbf.__all__ if name not in documented and name != "registry"]
    assert not missing, f"docs/api.md lacks {missing}"
    for name in ("Study", "state_names", "control_names"):
        assert name in text


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    pytest.importorskip("mkdocs", reason="mkdocs is not installed (pip install -e '.[docs]')")
    pytest.importorskip("material", reason="mkdocs-material is not installed")
    pytest.importorskip("mathjax", reason="django-static-mathjax (the docs extra) is not installed")
    out = tmp_path_factory.mktemp("site")
    result = subprocess.run([sys.executable, "-m", "mkdocs", "build", "-q", "-d", str(out)], cwd=ROOT,
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    return out


def test_built_math_page_loads_a_local_mathjax(site):
    html = (site / "math" / "index.html").read_text()
    assert len(re.findall(r'class="arithmatex"', html)) > 10  # the equations, marked for MathJax
    assert r"\psi_j = \dot\psi_{j-1}" in html
    scripts = re.findall(r'<script src="([^"]+)"', html)
    local = [s for s in scripts if "mathjax" in s.lower()]
    assert local and not any(s.startswith(("http:", "https:", "//")) for s in local), scripts
    for src in local:  # every script the page loads for math is in the built site
        assert (site / "math" / src).resolve().exists(), src
    assert (site / "assets" / "mathjax" / "output" / "chtml" / "fonts" / "woff-v2").is_dir()


def test_code_blocks_wrap(site):
    css = (site / "stylesheets" / "extra.css").read_text()
    assert "pre-wrap" in css and "overflow-x: auto" in css
    assert "stylesheets/extra.css" in (site / "index.html").read_text()


def test_math_renders_in_a_headless_browser(site):
    browser = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
    if browser is None:
        pytest.skip("no headless chromium on this machine")
    result = subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=10000",
                             "--dump-dom", (site / "math" / "index.html").as_uri()],
                            capture_output=True, text=True, timeout=120)
    rendered = re.findall(r'<mjx-container[^>]*jax="CHTML"', result.stdout)
    assert len(rendered) > 10, result.stderr[-2000:]  # MathJax ran, from file://, without the network
    assert "<mjx-merror" not in result.stdout  # no TeX error boxes


def _load(name: str):
    """``docs/NAME.py`` as a module (registered, so that its dataclasses and its own imports resolve)."""
    import importlib.util

    if name in sys.modules:
        return sys.modules[name]
    sys.path.insert(0, str(ROOT / "docs"))
    spec = importlib.util.spec_from_file_location(name, ROOT / "docs" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def _make_results():
    return _load("make_results")


def _row(cell="u=0.7", method="nominal", unsafe=3, n=20, safe=0.85, tol=0.9, goal=float("nan"), min_h=-0.0853,
         **more):
    return {"cell": cell, "method": method, "unsafe": unsafe, "trajectories": n, "safe_rate": safe,
            "safe_rate_tol": tol, "goal_rate": goal, "min_h": min_h, "qp_infeasible": 4, "status": "ok",
            "error": "", **more}


def test_results_page_blocks_are_regenerated_from_runs(tmp_path):
    import pandas as pd

    mr = _make_results()
    table = pd.DataFrame([_row()])
    text = mr.results_table(table)
    assert "| u=0.7 | nominal | 3 / 20 | 85% | 90% | - | −0.0853 | 4 |" in text
    assert "note" not in text  # no row has one: no note column
    page = "a\n<!-- generated: results:x -->\nold\n<!-- /generated -->\nb <!-- generated: other -->\nkeep\n<!-- /generated -->"
    new = mr.fill(page, {"results:x": text})
    assert "old" not in new and text in new and "keep" in new and new.startswith("a\n")
    assert "<!-- generated: results:experiment3 -->" in (ROOT / "docs" / "results.md").read_text()


def test_results_table_notes_the_oracle_without_a_model():
    import pandas as pd

    mr = _make_results()
    oracle = _row(method="oracle", unsafe=float("nan"), n=0, safe=float("nan"), tol=float("nan"),
                  min_h=float("nan"), qp_infeasible=float("nan"),
                  note="not run: plant 'mujoco-unicycle' has no model (the oracle filter needs the real dynamics)")
    text = mr.results_table(pd.DataFrame([_row(note=""), oracle]))
    assert "| note |" in text.splitlines()[0]
    assert "| u=0.7 | oracle | - | - | - | - | - | - | no model |" in text
    assert "| u=0.7 | nominal | 3 / 20 | 85% | 90% | - | −0.0853 | 4 |  |" in text


def test_pivot_brackets_the_tolerant_rate_where_it_differs():
    import pandas as pd

    mr = _make_results()
    a = pd.DataFrame([_row(cell="r=0.07", method="none", unsafe=50, n=50, safe=0.0, tol=0.0, goal=1.0),
                      _row(cell="r=0.07", method="learned", unsafe=25, n=50, safe=0.5, tol=1.0, goal=0.26),
                      _row(cell="u=0.7", method="none", unsafe=50, n=50, safe=0.0, tol=0.0, goal=1.0),
                      _row(cell="u=0.7", method="learned", unsafe=1, n=50, safe=0.98, tol=0.98, goal=0.0)])
    text = mr.pivot_table({"x": a})
    assert text.splitlines()[0] == "| cell | none | learned |"
    assert "| r=0.07 | 0% | 50% (100%) |" in text and "| u=0.7 | 0% | 98% |" in text
    unsafe = mr.pivot_table({"x": a}, "unsafe")
    assert "| r=0.07 | 50 (100%) | 25 (26%) |" in unsafe and "| u=0.7 | 50 (100%) | 1 (0%) |" in unsafe
    nogoal = mr.pivot_table({"x": a.assign(goal_rate=float("nan"))}, "unsafe")
    assert "| r=0.07 | 50 | 25 |" in nogoal  # no goal: no brackets
    assert "| u=0.7 | −0.0853 | −0.0853 |" in mr.pivot_table({"x": a}, "min_h")
    b = a[a["cell"] == "u=0.7"].assign(method=["none", "oracle"])
    both = mr.pivot_table({"trpo": a, "heading": b})
    assert both.splitlines()[0] == "| study | cell | none | learned | oracle |"
    assert "| trpo | u=0.7 | 0% | 98% |  |" in both and "| heading | u=0.7 | 0% |  | 98% |" in both
    swept = pd.DataFrame([_row(cell="plant.noise_std=0.005,train.diff_method=savgol")])
    assert "| noise_std=0.005, diff_method=savgol | 85% (90%) |" in mr.pivot_table({"x": swept})


def test_cost_table_from_the_manifest():
    mr = _make_results()
    cost = {"wall_s": 547.4, "cpu_s": 43.2, "peak_rss_mib": 700.0, "load_start": [1.234, 1, 1],
            "load_end": [7.5, 2, 1], "cpus": 2, "cells": 18, "resumed": True}
    text = mr.cost_table({"sweep-speed": {"cost": cost}, "old": {}, "missing": None})
    assert ("| sweep-speed | `hocbf run studies/sweep-speed.toml` | 18 (resumed) | 9 min 7 s | 43 s | 0.68 GiB | "
            "1.2 → 7.5 (2 cores) |") in text
    assert "| old | `hocbf run studies/old.toml` | - | not recorded" in text
    assert "| missing | `hocbf run studies/missing.toml` | - | no current run |" in text
    assert mr.duration(3725) == "1 h 2 min" and mr.duration(59.6) == "1 min 0 s"


def test_a_study_run_records_its_cost(tmp_path):
    from hocbf.study import Study, parse_study
    from hocbf.study.results import read_manifest
    import tomllib

    raw = tomllib.loads((ROOT / "studies" / "experiment1.toml").read_text())
    raw["evaluation"]["methods"] = ["none"]
    raw["quick"] = {"max_cells": 1, "evaluation": {"starts": 1}, "integration": {"steps": 2}}
    Study(parse_study(raw, "experiment1.toml", quick=True)).run(tmp_path / "out", progress=False)
    cost = read_manifest(tmp_path / "out")["cost"]
    assert cost["cells"] == 1 and cost["resumed"] is False and cost["cpus"] >= 1
    assert 0 < cost["cpu_s"] and 0 < cost["wall_s"] and 50 < cost["peak_rss_mib"] < 1e5
    assert len(cost["load_start"]) == 3 and len(cost["load_end"]) == 3


def _generators():
    mr, mp = _make_results(), _load("make_performance")
    return {**{page: mr.key_problem for page in mr.PAGES}, mp.PAGE: mp.key_problem}


def test_every_generated_key_on_every_page_has_a_generator():
    problems = _generators()
    mr = _make_results()
    seen = set()
    for page in sorted((ROOT / "docs").glob("*.md")):
        text = page.read_text()
        keys = mr.keys_of(text)
        assert text.count("<!-- generated:") == len(keys) == text.count("<!-- /generated -->"), page.name
        if keys:
            assert page.name in problems, f"{page.name} has generated blocks but no generator"
            seen.add(page.name)
        for key in keys:
            assert problems[page.name](key) is None, f"{page.name}: {key}: {problems[page.name](key)}"
    assert seen == set(problems)
    assert mr.key_problem("pivot:experiment1,experiment3:min_h") is None
    assert "unknown kind" in mr.key_problem("pivto:experiment1")
    assert "no studies/experment1.toml" in mr.key_problem("results:experment1")
    assert "unknown key" in _load("make_performance").key_problem("bench:grups")


def test_check_flags_a_stale_page(tmp_path, monkeypatch, capsys):
    mr = _make_results()
    monkeypatch.setattr(mr, "DOCS", tmp_path)
    page = tmp_path / "p.md"
    page.write_text("x\n<!-- generated: k -->\nold\n<!-- /generated -->\n")
    gens = {"p.md": lambda keys, options, text: {k: "new\n" for k in keys}}
    assert mr.regenerate(["p.md"], gens, mr.Options(), check=True) == ["p.md"]
    assert "p.md: 1 block(s) out of date" in capsys.readouterr().out and "old" in page.read_text()
    assert mr.regenerate(["p.md"], gens, mr.Options(), check=False) == ["p.md"]
    assert page.read_text() == "x\n<!-- generated: k -->\nnew\n<!-- /generated -->\n"
    assert mr.regenerate(["p.md"], gens, mr.Options(), check=True) == []


def test_check_refuses_a_missing_run_unless_kept(tmp_path, monkeypatch):
    mr = _make_results()
    monkeypatch.setattr(mr, "DOCS", tmp_path)
    (tmp_path / "p.md").write_text("<!-- generated: pivot:experiment2 -->\n<!-- /generated -->\n"
                                   "<!-- generated: results:experiment3 -->\nkept\n<!-- /generated -->\n")
    gens = {"p.md": mr.results_blocks}
    with pytest.raises(hocbf.ConfigError, match="no run in .*experiment2"):
        mr.regenerate(["p.md"], gens, mr.Options(runs=tmp_path / "runs", figures=False), check=True)
    mr.regenerate(["p.md"], gens, mr.Options(runs=tmp_path / "runs", figures=False, keep=True), check=False)
    text = (tmp_path / "p.md").read_text()
    assert "*Not generated yet: no current run of experiment2 (`hocbf run studies/experiment2.toml" in text
    assert "kept\n" in text  # a block with a body keeps it


def _bench(group, name, median, states=1, **info):
    return {"group": group, "name": name, "stats": {"median": median}, "extra_info": {"states": states, **info}}


BENCH = {
    "datetime": "2026-12-16T06:00:00", "version": "5.2.3",
    "machine_info": {"cpu": {"brand_raw": "Xeon", "count": 2, "hz_actual_friendly": "2.6 GHz"},
                     "python_implementation": "CPython", "python_version": "3.11.7", "system": "Linux",
                     "release": "6.1", "load_start": [0.5, 0.6, 0.7], "load_end": [3.25, 1.0, 0.8],
                     "torch": "2.13.0+cpu", "torch_threads": 1, "cc": "gcc 12.2"},
    "commit_info": {"id": "0123456789abcdef", "dirty": True, "branch": "pages", "time": "2026-12-16T05:00:00"},
    "benchmarks": [
        _bench("1-single-state", "test_single_autodiff", 2.4e-3, baseline=True, us_per_state=2400.0, rate=416.7,
               speedup=1.0, target_met=None),
        _bench("1-single-state", "test_single_fast[c]", 8e-6, target={"max_us_per_state": 25}, us_per_state=8.0,
               rate=1.25e5, speedup=300.0, target_met=True, max_error_vs_autodiff=0.0, describe="a\nlong text"),
        _bench("2-batched-B1e+04", "test_batched_autodiff[10000]", 6.2e-3, states=10000, baseline=True,
               target={"min_rate": 2e6}, us_per_state=0.62, rate=1.613e6, speedup=1.0, target_met=False),
        _bench("new-group", "test_new", 0.5, peer="a | b"),
    ]}


def test_performance_blocks_from_a_small_results_json():
    mp = _load("make_performance")
    groups = mp.groups_block(BENCH)
    assert groups.index("#### `1-single-state`") < groups.index("#### `2-batched-B1e+04`") < \
        groups.index("#### `new-group`")
    assert mp.GROUPS["1-single-state"] in groups
    # one state per call: the median is the time per state, no per-state columns
    assert "| benchmark | median | speed-up | target | met | notes |" in groups
    assert "| single_fast[c] | 8 us | 300x | <= 25 us/state | yes | max_error_vs_autodiff: 0 |" in groups  # no describe
    assert "| single_autodiff | 2.4 ms | baseline |  |  |  |" in groups
    assert "| benchmark | median | us / state | state-steps/s | speed-up | target | met | notes |" in groups
    assert "| batched_autodiff[10000] | 6.2 ms | 0.62 | 1.61e6 | baseline | >= 2e6/s | **no** |" in groups
    # an unknown group: the same table under its name
    assert "| new | 500 ms | - |  |  | peer: a \\| b |" in groups
    targets = mp.targets_block(BENCH)
    assert "| `1-single-state` | single_fast[c] | <= 25 us/state | 8 us/state | yes |" in targets
    assert "| `2-batched-B1e+04` | batched_autodiff[10000] | >= 2e6/s | 1.61e6/s | **no** |" in targets
    assert "test_new" not in targets and "test_single_autodiff" not in targets
    machine = mp.machine_block(BENCH)
    for row in ("| CPU | Xeon, 2.6 GHz |", "| cores | 2 |", "| load average (1 / 5 / 15 min) at the end | 3.25 / "
                "1.00 / 0.80 |", "| torch | 2.13.0+cpu, 1 thread(s) |",
                "| commit | `0123456789 (with uncommitted changes)` on pages, 2026-12-16T05:00:00 |"):
        assert row in machine
    assert "not recorded" in mp.machine_block({"benchmarks": []})


def test_performance_page_regenerates_from_a_results_json(tmp_path, monkeypatch):
    import json

    mp = _load("make_performance")
    mr = _make_results()
    path = tmp_path / "results.json"
    path.write_text(json.dumps(BENCH))
    monkeypatch.setattr(mr, "DOCS", tmp_path)
    (tmp_path / "performance.md").write_text((ROOT / "docs" / "performance.md").read_text())
    assert mp.main(["--json", str(path), "--check"]) == 1  # the real page holds another run's figures
    assert mp.main(["--json", str(path)]) == 0
    text = (tmp_path / "performance.md").read_text()
    assert "| single_fast[c] | 8 us |" in text and "#### `new-group`" in text
    assert mp.main(["--json", str(path), "--check"]) == 0


def test_results_of_another_study_version_are_refused(tmp_path):
    from hocbf.study import Study, parse_study

    mr = _make_results()
    import tomllib

    raw = tomllib.loads((ROOT / "studies" / "experiment1.toml").read_text())
    raw["evaluation"]["methods"] = ["none"]
    raw["quick"] = {"max_cells": 1, "evaluation": {"starts": 1}, "integration": {"steps": 2}}
    Study(parse_study(raw, "experiment1.toml", quick=True)).run(tmp_path / "experiment1", progress=False)
    with pytest.raises(hocbf.ConfigError, match="another version of studies/experiment1.toml"):
        mr.study_run("experiment1", tmp_path, run=False)
    with pytest.raises(hocbf.ConfigError, match="no run in"):
        mr.study_run("experiment2", tmp_path, run=False)

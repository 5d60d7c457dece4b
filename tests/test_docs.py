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


def _make_results():
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_results", ROOT / "docs" / "make_results.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_results_page_blocks_are_regenerated_from_runs(tmp_path):
    import pandas as pd

    mr = _make_results()
    table = pd.DataFrame([{"cell": "u=0.7", "method": "nominal", "unsafe": 3, "trajectories": 20, "safe_rate": 0.85,
                           "safe_rate_tol": 0.9, "goal_rate": float("nan"), "min_h": -0.0853}])
    text = mr.results_table(table)
    assert "| u=0.7 | nominal | 3 / 20 | 85% | 90% | - | −0.0853 |" in text
    page = "a\n<!-- generated: results:x -->\nold\n<!-- /generated -->\nb <!-- generated: other -->\nkeep\n<!-- /generated -->"
    new = mr.fill(page, {"results:x": text})
    assert "old" not in new and text in new and "keep" in new and new.startswith("a\n")
    assert "<!-- generated: results:experiment3 -->" in (ROOT / "docs" / "results.md").read_text()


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

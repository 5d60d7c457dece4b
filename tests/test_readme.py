"""The Python examples of the README and the docs run as written (a page's blocks in order)."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

import hocbf

ROOT = Path(__file__).resolve().parents[1]
PAGES = [p for p in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))] if "```python" in p.read_text()]


@pytest.mark.parametrize("page", PAGES, ids=[p.name for p in PAGES])
def test_documented_python_runs(page):
    namespace = {"__name__": "docs"}
    try:
        for code in re.findall(r"```python\n(.*?)```", page.read_text(), flags=re.S):
            exec(compile(code, str(page), "exec"), namespace)
    finally:
        for name in ("pendulum", "cart"):
            hocbf.registry.unregister("systems", name)

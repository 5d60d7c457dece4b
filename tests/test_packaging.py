"""Every subpackage ships in a regular (non-editable) install."""
from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_subpackage_is_listed_in_pyproject():
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "hocbf").rglob("__init__.py")}
    assert found <= listed, f"add {sorted(found - listed)} to [tool.setuptools] packages"
    assert "hocbf_plugins" in listed


def test_the_hand_written_c_ships_as_package_data():
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    sources = sorted((ROOT / "hocbf" / "fastpath" / "c").glob("*.c"))
    assert sources, "hocbf/fastpath/c holds the kernels' C"
    globs = data["hocbf.fastpath"]
    assert all(any(p.relative_to(ROOT / "hocbf" / "fastpath").match(g) for g in globs) for p in sources)

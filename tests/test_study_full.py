"""End-to-end full studies (minutes each; ``pytest -m slow``): the numbers the issue's "done when" names."""
from __future__ import annotations

from pathlib import Path

import pytest

from hocbf.study import Study

STUDIES = Path(__file__).resolve().parents[1] / "studies"

pytestmark = pytest.mark.slow


def rows(table, cell):
    return table[table["cell"] == cell].set_index("method")


def test_experiment3_learned_is_safe_where_nominal_is_not(tmp_path):
    table = Study.from_file(STUDIES / "experiment3.toml").run(tmp_path, workers=2, progress=False)
    r = rows(table, "u=0.7")
    assert r.loc["nominal", "safe_rate"] <= 0.5  # clearly unsafe
    assert r.loc["learned", "safe_rate"] >= 0.96
    assert r.loc["learned", "safe_rate_tol"] >= r.loc["oracle", "safe_rate_tol"] - 0.04
    assert {"learned-nomargin", "learned-top"} <= set(r.index)


def test_experiment1_speed_error_in_r_alone_cannot_make_it_unsafe(tmp_path):
    """With a static obstacle and state feedback, an error in r scales f and g alike: the real closed
    loop follows the nominal path more slowly, so the nominal filter stays as safe as on the nominal model."""
    table = Study.from_file(STUDIES / "experiment1.toml").run(tmp_path, workers=2, progress=False)
    r = rows(table, "r=0.07")
    assert r.loc["nominal", "unsafe"] == 0 and r.loc["oracle", "unsafe"] == 0

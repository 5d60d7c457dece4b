"""Issue 21, third round: `hocbf fit` refuses boolean columns and values whose products overflow (naming the
column and row), warns when the time column's units look wrong, and `hocbf render --to` writes, prints and records
exactly one resolved file (a folder: the default name in it; no suffix: the format's)."""
from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from hocbf import ConfigError, LogError
from hocbf.cli import main
from hocbf.learning import LearningWarning, TrainConfig, fit_log, read_log
from hocbf.learning.fit import check_time_units
from hocbf.study import results
from hocbf.study.render import render_run

from test_learning_fit import _scene, robot_log
from test_output_folder import small

pytestmark = pytest.mark.filterwarnings("ignore::hocbf.learning.margin.CoverageWarning")
TINY = TrainConfig(epochs=1, rounds=1, hidden=(4,))


# --- hocbf fit: the log's columns ------------------------------------------------------------------------

@pytest.mark.parametrize("edit", [
    lambda d: d.assign(u0=d["u0"] > 0),  # a boolean column
    lambda d: d.assign(u0=pd.array(d["u0"] > 0, dtype="boolean")),  # pandas' nullable booleans
    lambda d: d.assign(x1=pd.to_datetime(d["x1"] * 1e9)),  # not numbers at all
])
def test_a_boolean_or_non_numeric_column_is_refused_by_name_and_dtype(edit):
    nominal, *_ = _scene()
    log = edit(robot_log(runs=1, steps=20))
    name = next(c for c in ("u0", "x1") if not pd.api.types.is_float_dtype(log[c].dtype))
    with pytest.raises(LogError, match=rf"column '{name}' has dtype {re.escape(str(log[name].dtype))}"):
        read_log(log, nominal)


def test_boolean_cells_in_a_mixed_column_are_refused():
    nominal, *_ = _scene()
    log = robot_log(runs=1, steps=20)
    log["u0"] = log["u0"].astype(object).where(log.index != 3, True)
    with pytest.raises(LogError, match=r"row 3 column 'u0' .* boolean True"):
        read_log(log, nominal)


@pytest.mark.parametrize("column, kind", [("u0", "input"), ("x1", "state")])
def test_a_huge_value_is_blamed_on_its_column_and_row_not_on_the_model(tmp_path, column, kind):
    nominal, _, _, cbf = _scene()
    log = robot_log(runs=3, steps=60)
    log.loc[5, column] = 1e300
    with pytest.raises(LogError, match=rf"row 5 column '{column}' \({kind}\) is 1e\+300") as caught:
        fit_log(log, nominal, [cbf], config=TINY, out=tmp_path / "huge.pt")
    assert "Lie derivatives" not in str(caught.value)


@pytest.mark.filterwarnings("ignore:.*cannot be trusted:hocbf.learning.LearningWarning")
def test_time_in_picoseconds_warns_with_the_factor(tmp_path):
    nominal, _, _, cbf = _scene()
    log = robot_log(runs=3, steps=60)
    with pytest.warns(LearningWarning, match=r"time column 't' looks off by a factor of about 1\.\d+e\+12.*divide"):
        fit_log(log.assign(t=log["t"] * 1e12), nominal, [cbf], config=TINY, out=tmp_path / "ps.pt")
    with pytest.warns(LearningWarning, match=r"factor of about \d{3,4}:.*multiply it by"):
        check_time_units(read_log(log.assign(t=log["t"] * 1e-3), nominal), nominal)


@pytest.mark.parametrize("runs, steps", [(6, 300), (1, 30), (3, 60)])
def test_the_test_logs_in_seconds_do_not_warn(runs, steps):
    nominal, *_ = _scene()
    parsed = read_log(robot_log(runs=runs, steps=steps), nominal)
    with warnings.catch_warnings():
        warnings.simplefilter("error", LearningWarning)
        ratio = check_time_units(parsed, nominal)
    assert ratio is not None and 0.1 < ratio < 10
    still = read_log(pd.DataFrame({"t": np.arange(5.0), "x0": 0.0, "x1": 0.0, "x2": 0.0, "u0": 0.0}), nominal)
    assert check_time_units(still, nominal) is None  # a robot at rest: nothing to compare


# --- hocbf render --to -----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("render") / "run"
    small().run(out, progress=False)
    return out


def _render(out: Path, to: str, capsys, *extra: str) -> Path:
    assert main(["render", str(out), "--frames", "2", "--to", to, *extra]) == 0
    printed = Path(capsys.readouterr().out.strip().splitlines()[-1])
    assert printed.is_file()
    return printed


def test_render_to_a_folder_writes_the_default_name_inside_it(run, tmp_path, capsys):
    folder = tmp_path / "pictures"
    folder.mkdir()
    printed = _render(run, str(folder), capsys)
    assert printed.parent == folder and printed.name.startswith("render-") and printed.suffix == ".png"
    assert [p.name for p in folder.iterdir()] == [printed.name]
    assert not (tmp_path / "pictures.png").exists()
    inside = _render(run, str(run), capsys)  # the run folder itself: the file in it, listed by that name
    assert inside.parent == run
    figures = results.read_manifest(run)["figures"]
    assert "." not in figures and inside.name in figures
    new = _render(run, str(tmp_path / "new") + "/", capsys)  # a trailing /: a folder, made when written
    assert new.parent == tmp_path / "new"


def test_render_to_a_name_without_suffix_prints_and_records_the_file_written(run, capsys):
    printed = _render(run, str(run / "noext"), capsys)
    assert printed == run / "noext.png"
    assert not (run / "noext").exists()
    figures = results.read_manifest(run)["figures"]
    assert "noext.png" in figures and "noext" not in figures
    gif = _render(run, str(run / "anim"), capsys, "--format", "gif")
    assert gif == run / "anim.gif" and "anim.gif" in results.read_manifest(run)["figures"]


def test_render_to_the_other_formats_suffix_is_refused_before_drawing(run, tmp_path, capsys):
    assert main(["render", str(run), "--frames", "2", "--format", "gif", "--to", str(tmp_path / "x.png")]) == 2
    assert re.search(r"--format gif writes a \.gif; name it .*x\.gif", capsys.readouterr().err)
    assert not list(tmp_path.iterdir())
    with pytest.raises(ConfigError, match="--to is empty"):
        render_run(run, frames=2, path="")

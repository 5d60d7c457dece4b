"""Fuzzing the robot-log loader: no table, CSV text or file crashes it with anything but a `HocbfError`."""
from __future__ import annotations

import io
import math

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import hocbf
from hocbf import HOCBF, HocbfError
from hocbf.learning import TrainConfig, read_log
from hocbf.learning import fit as learning
from hocbf.learning.fit import log_buffer

FUZZ = settings(deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
SYSTEM = hocbf.make_system("unicycle")
NEEDED = ["t", "x0", "x1", "x2", "u0"]
COLUMNS = [*NEEDED, "run", "extra", "x0.1", ""]

cells = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.floats(-3, 3), st.integers(-5, 5), st.integers(),
    st.booleans(), st.none(), st.text(max_size=5), st.sampled_from(["nan", "inf", "-inf", "1e400", "0x10", " 1 ",
                                                                    "1,5", "", "NA", "null", "1e-400"]))


@st.composite
def tables(draw):
    """A table with some of the log's columns (maybe repeated), of mixed types, 0 to 12 rows."""
    names = draw(st.lists(st.sampled_from(COLUMNS), max_size=8))
    if draw(st.booleans()):
        names = [*NEEDED, *names]  # often every needed column, so the checks past the first one run
    n = draw(st.integers(0, 12))
    data = {}
    columns = []
    for i, name in enumerate(names):
        kind = draw(st.sampled_from(["mixed", "finite", "time", "labels"]))
        if kind == "mixed":
            col = draw(st.lists(cells, min_size=n, max_size=n))
        elif kind == "finite":
            col = draw(st.lists(st.floats(-3, 3), min_size=n, max_size=n))
        elif kind == "time":
            steps = draw(st.lists(st.sampled_from([0.2, 0.2, 0.1, 0.0, -0.1]), min_size=n, max_size=n))
            col = list(np.cumsum(steps))
        else:
            col = draw(st.lists(st.sampled_from(["a", "b", 0, 1, 1.5, None, math.nan]), min_size=n, max_size=n))
        data[f"__{i}"] = col
        columns.append(name)
    frame = pd.DataFrame(data, index=range(n)) if data else pd.DataFrame(index=range(n))
    frame.columns = columns
    return frame


def check(call):
    try:
        call()
        event("accepted")
    except HocbfError as exc:
        assert str(exc)
        event(type(exc).__name__)


@settings(FUZZ, max_examples=200)
@given(tables())
def test_random_tables_fail_only_with_our_error(frame):
    check(lambda: read_log(frame, SYSTEM))


@settings(FUZZ, max_examples=100)
@given(tables())
def test_random_csv_files_fail_only_with_our_error(tmp_path, frame):
    path = tmp_path / "log.csv"
    frame.to_csv(path, index=False)
    check(lambda: read_log(path, SYSTEM))


csv_lines = st.lists(st.lists(st.sampled_from(["t", "x0", "x1", "x2", "u0", "run", "0", "0.2", "1", "-1", "nan", "a",
                                               '"', "'", "", " ", "1e3", "inf", "\t", ";"]), max_size=7)
                     .map(",".join), max_size=8).map("\n".join)


@settings(FUZZ, max_examples=200)
@given(st.one_of(csv_lines, st.text(max_size=60), st.binary(max_size=60)))
def test_random_csv_text_fails_only_with_our_error(tmp_path, text):
    path = tmp_path / "log.csv"
    path.write_bytes(text if isinstance(text, bytes) else text.encode("utf-8", "surrogatepass"))
    check(lambda: read_log(path, SYSTEM))


@settings(FUZZ, max_examples=40)
@given(st.binary(max_size=40))
def test_random_parquet_bytes_fail_only_with_our_error(tmp_path, data):
    path = tmp_path / "log.parquet"
    path.write_bytes(data)
    check(lambda: read_log(path, SYSTEM))


CBF = HOCBF.exponential(hocbf.make_barrier("circle", radius=1.5), SYSTEM, K=[1, 6])


@st.composite
def valid_logs(draw):
    """Logs that parse: finite values, strictly increasing time per run; 1 to 4 runs of 1 to 9 rows."""
    frames = []
    for r in range(draw(st.integers(1, 4))):
        n = draw(st.integers(1, 9))
        dt = draw(st.lists(st.floats(1e-3, 1.0), min_size=n, max_size=n))
        x = draw(st.lists(st.tuples(st.floats(-3, 3), st.floats(-3, 3), st.floats(-4, 4), st.floats(-1, 1)),
                          min_size=n, max_size=n))
        frame = pd.DataFrame(x, columns=["x0", "x1", "x2", "u0"])
        frame.insert(0, "t", np.cumsum(dt))
        frame["run"] = f"r{r}"
        frames.append(frame)
    return pd.concat(frames, ignore_index=True)


@st.composite
def corrupted_logs(draw):
    """A log that parses, then one defect: a cell replaced, a row repeated, two rows swapped, a column renamed."""
    log = draw(valid_logs())
    action = draw(st.sampled_from(["cell", "cell", "repeat", "swap", "rename", "none"]))
    i = draw(st.integers(0, len(log) - 1))
    if action == "cell":
        column = draw(st.sampled_from(list(log.columns)))
        log[column] = log[column].astype(object)
        log.loc[i, column] = draw(cells)
    elif action == "repeat":
        log = pd.concat([log.iloc[: i + 1], log.iloc[i:]], ignore_index=True)
    elif action == "swap" and len(log) > 1:
        j = draw(st.integers(0, len(log) - 1))
        order = list(range(len(log)))
        order[i], order[j] = order[j], order[i]
        log = log.iloc[order].reset_index(drop=True)
    elif action == "rename":
        log = log.rename(columns={draw(st.sampled_from(list(log.columns))): draw(st.sampled_from(COLUMNS))})
    return log


@settings(FUZZ, max_examples=200)
@given(corrupted_logs())
def test_logs_with_one_defect_fail_only_with_our_error_naming_where(frame):
    try:
        read_log(frame, SYSTEM)
        event("accepted")
    except HocbfError as exc:
        message = str(exc)
        assert "column" in message, message  # every defect of a parsed table names the column (and the row)
        event(message.split(":")[1].split()[0] if ":" in message else message)


@settings(FUZZ, max_examples=60)
@given(valid_logs(), st.sampled_from([TrainConfig(), TrainConfig(diff_method="savgol"), TrainConfig(diff_step=2)]))
def test_logs_that_parse_are_differentiated_or_refused_by_name(log, config):
    """Past `read_log`, `hocbf fit` cuts the log into targets: too short a log is a `LogError`, never a crash."""
    parsed = read_log(log, SYSTEM)
    assert len(parsed.t) == len(log)
    check(lambda: log_buffer(parsed, [CBF], config))


def test_csv_text_with_the_log_columns_parses():
    text = "t,x0,x1,x2,u0\n0,1,2,0.5,0\n0.2,1.1,2,0.5,0.1\n"
    parsed = read_log(io.StringIO(text) and pd.read_csv(io.StringIO(text)), SYSTEM)
    assert parsed.x.shape == (2, 3) and parsed.run.tolist() == [0, 0]


@settings(FUZZ, max_examples=60)
@given(valid_logs(), st.sampled_from([0.5, 0.8, 0.9, 0.95, 0.99]), st.sampled_from(["trajectory", "row"]),
       st.floats(0.05, 1.0), st.integers(0, 2**16))
def test_margin_of_a_short_log_reports_what_it_rests_on(log, quantile, scope, near, seed):
    """The margin's held-out n and achieved coverage are reported; too few scores warn, or raise by policy."""
    import warnings

    from hocbf import ConfigError
    from hocbf.learning.margin import CoverageWarning, conformal_rank, margin_calibration

    try:
        buffer = log_buffer(read_log(log, SYSTEM), [CBF], TrainConfig())
    except HocbfError:
        event("too short to differentiate")
        return
    ids = buffer.trajectory_ids()
    held = np.random.default_rng(seed).permutation(ids)[: max(1, len(ids) // 2)]
    rows = buffer.rows(0, held)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        cal = margin_calibration(CBF, None, rows, quantile, near, scope)
    assert 1 <= cal.n <= (len(rows["h"]) if scope == "row" else len(held)) and cal.rows <= len(rows["h"])
    assert (cal.rank, cal.achieved) == conformal_rank(cal.n, quantile) and cal.nominal == quantile
    assert cal.achieved == pytest.approx(cal.rank / (cal.n + 1)) and cal.margin >= 0
    assert any(issubclass(w.category, CoverageWarning) for w in caught) == cal.short
    event(f"short={cal.short}")
    if cal.short:
        with pytest.raises(ConfigError, match="too few"):
            margin_calibration(CBF, None, rows, quantile, near, scope, policy="raise")


@settings(FUZZ, max_examples=8)
@given(valid_logs())
def test_fit_log_on_a_tiny_log_records_its_rows_and_coverage(tmp_path, log):
    """End to end: the checkpoint says how many rows trained the model and what the margin rests on."""
    import warnings

    from hocbf.learning import fit_log
    from hocbf.learning.checkpoint import read_checkpoint

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            path = fit_log(log, SYSTEM, [CBF], config=TrainConfig(epochs=1, min_steps=1, hidden=(4,)),
                           out=tmp_path / "res.pt")
        except HocbfError as exc:
            event(type(exc).__name__)
            return
    (entry,), extra = read_checkpoint(path)
    cal, rows = entry["config"]["margin_calibration"], entry["config"]["training_rows"]
    assert 1 <= rows < extra["rows"] and 1 <= cal["n"] <= extra["rows"] - rows
    assert cal["achieved"] == pytest.approx(cal["rank"] / (cal["n"] + 1)) and cal["margin"] == extra["margins"][0]
    event("fitted")

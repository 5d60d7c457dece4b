"""Fuzzing what a run does to its output folder and with cells that fail: random cell parameters that make the
system raise (at load or mid-run), random contents of the output folder, and runs racing for one folder."""
from __future__ import annotations

import copy
import json
import threading
import warnings

import numpy as np
import pandas as pd
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hocbf import ConfigError, NonFiniteError
from hocbf.registry import lookup, register, unregister
from hocbf.study import Study, parse_study
from hocbf.study import folder
from hocbf.study import results as results_io

FUZZ = settings(deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

#: how a `Fragile` system fails, by its ``fault`` parameter
FAULTS = {0: None, 1: ZeroDivisionError, 2: RuntimeError, 3: "nan", 4: NonFiniteError, 5: ValueError, 6: IndexError}


class Fragile(lookup("systems", "unicycle")):
    """A unicycle that fails (``fault``, see `FAULTS`) from time ``at`` on."""

    defaults = {"r": 0.1, "L": 0.1, "u": 1.0, "fault": 0.0, "at": 0.0}

    def f(self, x, t):
        fault = FAULTS[int(self.fault)]
        if fault is not None and bool((t >= self.at).any()):
            if fault == "nan":
                return torch.full_like(x, float("nan"))
            raise fault(f"fault {int(self.fault)} at t={float(t.max()):g}")
        return super().f(x, t)


BASE = {
    "study": {"name": "fuzz-out", "seed": 2},
    "system": {"name": "fragile", "params": {}},
    "barriers": [{"name": "circle", "params": {"center": [-1.2, -1.2], "radius": 0.4}, "K": [1.0, 6.0]}],
    "controller": {"name": "go-to-goal", "params": {"goal": [2.5, 2.5]}},
    "goal": {"center": [2.5, 2.5], "half_width": 0.25},
    "sampler": {"low": [-2.5, -2.5], "high": [-1.9, -1.9], "heading": "goal"},
    "integration": {"dt": 0.2, "steps": 4},
    "evaluation": {"starts": 2, "seed": 1, "methods": ["none", "nominal"]},
}


@pytest.fixture(scope="module", autouse=True)
def fragile():
    register("systems", "fragile", Fragile)
    yield
    unregister("systems", "fragile")


def study(cells: list[dict] | None = None, **changes) -> Study:
    raw = copy.deepcopy(BASE)
    if cells is not None:
        raw["sweep"] = {"cells": cells}
    raw.update(changes)
    return Study(parse_study(raw, "fuzz-out.toml"))


values = st.sampled_from([0.0, -1.0, 1e-300, 1e300, 0.05, 0.1, 2.0])
cells = st.lists(st.fixed_dictionaries({"fault": st.sampled_from(sorted(FAULTS)).map(float),
                                        "at": st.sampled_from([0.0, 0.2, 0.6, 100.0])},
                                       optional={"L": values, "r": values, "u": values}),
                 min_size=1, max_size=3, unique_by=lambda c: json.dumps(c, sort_keys=True))


@pytest.mark.slow
@settings(FUZZ, max_examples=40)
@given(cells=cells)
def test_cells_that_raise_fail_at_load_or_are_recorded_never_crash(tmp_path_factory, cells):
    s = study(cells)
    try:
        s.check()
    except ConfigError as exc:
        assert "sweep cell '" in str(exc)
    out = tmp_path_factory.mktemp("cells")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a failed cell warns
        table = s.run(out, progress=False)
    assert list(table["cell"]) == [c.name for c in s.cells for _ in range(2)]
    for cell, params in zip(s.cells, cells):
        rows = table[table["cell"] == cell.name]
        if params["fault"] == 0 and not {"L", "r", "u"} & set(params):
            assert (rows["status"] == "ok").all()
        if (rows["status"] == "failed").any():
            assert rows["error"].str.len().gt(0).all() and rows["trajectories"].isna().all()
            assert not results_io.trajectory_path(out, cell.index).exists()
        else:
            assert (rows["trajectories"] == 2).all()
            assert results_io.trajectory_path(out, cell.index).exists()
    assert len(pd.read_csv(out / "results.csv")) == len(table)


#: names a folder may hold, and what to write there
NAMES = ["results.csv", "results.parquet", "study.json", "trajectories/cell-000.npz", "trajectories/cell-007.npz",
         "trajectories/mine.npz", "figures/safe-rate.png", "figures/own.png", "notes.txt", ".hidden", "deep/a/b.txt",
         ".results.csv.x1y2.tmp", ".write-test.abc", folder.LOCK]
MANIFESTS = [b"{not json", b"[1, 2]", json.dumps({"study": "other", "source": "o.toml"}).encode(),
             json.dumps({"study": "fuzz-out", "source": "fuzz-out.toml"}).encode(),
             json.dumps({"study": "fuzz-out", "files": ["study.json", "trajectories/cell-007.npz"],
                         "figures": ["figures/safe-rate.png"]}).encode()]
contents = st.dictionaries(st.sampled_from(NAMES), st.one_of(st.binary(max_size=20), st.sampled_from(MANIFESTS)),
                           max_size=6)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    return study().run(tmp_path_factory.mktemp("ref"), progress=False)


def _files(out) -> dict[str, bytes]:
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}


@pytest.mark.slow
@settings(FUZZ, max_examples=60)
@given(contents=contents, overwrite=st.booleans(), resume=st.booleans())
def test_random_folder_contents_are_refused_untouched_or_only_ours_change(tmp_path_factory, reference, contents,
                                                                         overwrite, resume):
    out = tmp_path_factory.mktemp("folder")
    for name, data in contents.items():
        (out / name).parent.mkdir(parents=True, exist_ok=True)
        (out / name).write_bytes(data)
    before = _files(out)
    try:
        manifest = results_io.read_manifest(out)
    except ConfigError:
        manifest = None
    ours = folder.declared(manifest) | set(results_io.study_files(study().config)) | {folder.LOCK}
    try:
        table = study().run(out, progress=False, overwrite=overwrite, resume=resume)
    except ConfigError as exc:
        if overwrite:  # --overwrite still refuses to resume what is not this configuration
            assert resume and "another configuration" in str(exc), exc
        after = _files(out)
        after.pop(folder.LOCK, None)
        before.pop(folder.LOCK, None)
        assert after == before, "a refused run changed the folder"
        return
    pd.testing.assert_frame_equal(results_io.reproducible(table), results_io.reproducible(reference))
    after = _files(out)
    for name, data in before.items():
        if not folder._ours(name, ours):
            assert after.get(name) == data, f"{name} was not this study's and changed"
    assert results_io.read_manifest(out)["study"] == "fuzz-out"


@settings(FUZZ, max_examples=8)
@given(runners=st.integers(2, 4), stagger=st.lists(st.sampled_from([0.0, 0.001, 0.01]), min_size=4, max_size=4))
def test_concurrent_runs_into_one_folder_one_wins_the_others_are_refused(tmp_path_factory, reference, runners,
                                                                         stagger):
    out = tmp_path_factory.mktemp("race")
    outcomes: list[object] = [None] * runners
    go = threading.Barrier(runners)

    def race(i: int) -> None:
        go.wait()
        threading.Event().wait(stagger[i])
        try:
            outcomes[i] = study().run(out, progress=False)
        except ConfigError as exc:
            outcomes[i] = exc

    threads = [threading.Thread(target=race, args=(i,)) for i in range(runners)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=300)
    wins = [o for o in outcomes if isinstance(o, pd.DataFrame)]
    refused = [o for o in outcomes if isinstance(o, ConfigError)]
    assert len(wins) >= 1 and len(wins) + len(refused) == runners
    assert all("in use by another hocbf run (pid" in str(e) for e in refused), [str(e) for e in refused]
    final = results_io.read_results(out)  # one whole table, never a mix
    pd.testing.assert_frame_equal(results_io.reproducible(final), results_io.reproducible(reference))
    assert sorted(p.name for p in (out / "trajectories").iterdir()) == ["cell-000.npz"]
    assert np.isfinite(final["min_h"]).all()

"""Figures: every shipped study's layout draws, a 2-state user system gets a labelled phase plane, cell names
of any script get their own files, and a damaged run folder is one clear error, not a traceback."""
from __future__ import annotations

import copy
import json
import os
import shutil
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

import hocbf
from hocbf.cli import main
from hocbf.study import Study, format_table, parse_study
from hocbf.study import plots
from hocbf.study import results as results_io

STUDIES = Path(__file__).resolve().parents[1] / "studies"
#: methods that need no training: the figures' code paths without minutes of learning
CHEAP = ["none", "nominal", "oracle"]


def cheap_quick(path: Path) -> dict:
    """The study file at ``path`` with its quick settings cut further and only the untrained methods."""
    raw = tomllib.loads(path.read_text())
    raw.setdefault("evaluation", {})["methods"] = CHEAP
    raw["quick"] = {"max_cells": 2, "evaluation": {"starts": 2}, "integration": {"steps": 40}}
    return raw


@pytest.mark.parametrize("study_file", sorted(STUDIES.glob("*.toml")), ids=lambda p: p.stem)
def test_figures_build_for_every_shipped_study(study_file, tmp_path):
    if tomllib.loads(study_file.read_text()).get("controller", {}).get("name") == "policy":
        pytest.importorskip("sb3_contrib", reason="the policy controller needs the rl extra")
    study = Study(parse_study(cheap_quick(study_file), str(study_file), quick=True))
    table = study.run(tmp_path, progress=False)
    written = plots.plot_run(tmp_path, formats=("png",))
    names = {p.name for p in written}
    assert "safe-rate.png" in names
    assert sum(n.startswith("trajectories-") for n in names) == len(study.cells)
    assert all(p.stat().st_size > 5000 for p in written)
    assert len(table) == len(study.cells) * len(CHEAP)


class Cart(hocbf.System):
    """p'' = u/mass; state (p, p')."""

    state_dim, control_dim = 2, 1
    defaults = {"mass": 1.0}
    control_bounds = ((-2.0,), (2.0,))
    state_names, state_units = ("p", "v"), ("m", "m/s")

    def f(self, x, t):
        return torch.stack([x[:, 1], torch.zeros_like(x[:, 1])], dim=-1)

    def g(self, x, t):
        col = torch.zeros_like(x)
        col[:, 1] = 1.0 / self.mass
        return col.unsqueeze(-1)


class Wall(hocbf.Barrier):
    def __init__(self, wall: float = 1.0):
        super().__init__()
        self.wall = wall

    def h(self, x, t):
        return self.wall - x[:, 0]


class Push(hocbf.Controller):
    def __init__(self, system, force: float = 1.0):
        self.force = force

    def __call__(self, x, t):
        return torch.full((x.shape[0], 1), self.force, dtype=x.dtype)


CART = {
    "study": {"name": "cart", "seed": 0},
    "system": {"name": "cart-2d", "params": {"mass": 1.0}},
    "barriers": [{"name": "wall-2d", "params": {"wall": 1.0}, "K": [1.0, 2.0]}],
    "controller": {"name": "push-2d", "params": {"force": 1.0}},
    "sampler": {"low": [-1.0, 0.0], "high": [-0.5, 0.2], "position": [0, 1]},
    "integration": {"dt": 0.05, "steps": 80},
    "evaluation": {"starts": 4, "methods": CHEAP},
    "sweep": {"cells": [{"name": "α", "mass": 1.6}, {"name": "β", "mass": 0.8}]},
}


@pytest.fixture(scope="module")
def cart_plugins():
    for group, name, obj in [("systems", "cart-2d", Cart), ("barriers", "wall-2d", Wall),
                             ("controllers", "push-2d", Push)]:
        hocbf.register(group, name, obj)
    yield
    for group, name in [("systems", "cart-2d"), ("barriers", "wall-2d"), ("controllers", "push-2d")]:
        hocbf.registry.unregister(group, name)


@pytest.fixture(scope="module")
def cart_once(cart_plugins, tmp_path_factory):
    out = tmp_path_factory.mktemp("cart")
    return out, Study(parse_study(copy.deepcopy(CART), "cart.toml")).run(out, progress=False)


@pytest.fixture
def cart_run(cart_once, tmp_path):
    """A copy of the cart run (a test may damage it)."""
    src, table = cart_once
    shutil.copytree(src, tmp_path / "run")
    return tmp_path / "run", table


def test_two_state_system_phase_plane_has_labels_and_cells_alpha_beta_differ(cart_run, monkeypatch):
    out, table = cart_run
    seen = []
    save = plots._save

    def record(fig, path, formats):
        seen.append((path.name, [(ax.get_xlabel(), ax.get_ylabel(), ax.get_title()) for ax in fig.axes]))
        return save(fig, path, formats)

    monkeypatch.setattr(plots, "_save", record)
    written = plots.plot_run(out, formats=("png",))
    names = {p.name for p in written}
    assert {"trajectories-α.png", "trajectories-β.png", "h-α.png", "h-β.png"} <= names  # not one "cell.png"
    labels = dict(seen)
    traj = labels["trajectories-α"]
    assert ("p (m)" in {x for x, _, _ in traj}) and ("v (m/s)" in {y for _, y, _ in traj})
    # the panel titles print the table's percentage, as format_table does
    row = table[(table["cell"] == "α") & (table["method"] == "none")].iloc[0]
    pct = f"{row['safe_rate']:.0%}"
    assert any(t.startswith("none:") and f"({pct})" in t for _, _, t in traj)
    assert pct in format_table(table)
    # every method has its curve in the h(t) figure
    assert all(x == plots.st.TIME_LABEL for x, _, _ in labels["h-α"] if x)


def test_no_goal_reads_dash_and_pushing_into_the_wall_is_unsafe(cart_run):
    _, table = cart_run
    assert table["goal_rate"].isna().all()
    lines = format_table(table).splitlines()
    col = lines[0].split().index("goal_rate")
    assert all(line.split()[col] == "-" for line in lines[1:])
    none = table[table["method"] == "none"]
    assert (none["safe_rate"] == 0.0).all()  # the push controller drives every start through the wall


def test_result_files_are_readable_by_others(cart_run):
    out, _ = cart_run
    old = os.umask(0o022)
    os.umask(old)
    if old != 0o022:
        pytest.skip(f"umask is {old:o}, not 022")
    for name in ("results.csv", "results.parquet", "study.json", "trajectories/cell-000.npz"):
        assert (out / name).stat().st_mode & 0o777 == 0o644, name


def test_snapshot_times_stay_inside_the_rollout(cart_run):
    out, _ = cart_run
    config, _ = plots.load_run(out)
    arrays = results_io.load_trajectories(out, 0)
    config = parse_study({**config.raw, "plot": {"times": [0.0, 1.0, 50.0, 100.0]}}, "x.toml")
    t_end = float(arrays["none"]["t"][int(max(a["steps"].max() for a in arrays.values()))])
    times = plots.snapshot_times(config, arrays)
    assert max(times) <= t_end + 1e-9 and 50.0 not in times and times[:2] == [0.0, 1.0]


@pytest.mark.parametrize("damage, words", [
    ("format", "--format 'xyz'"),
    ("npz", "cell-000.npz"),
    ("manifest", "study.json"),
    ("method", "lacks the column"),
])
def test_plot_of_a_damaged_run_is_one_line(cart_run, capsys, damage, words):
    out, table = cart_run
    args = ["plot", str(out)]
    if damage == "format":
        args += ["--format", "xyz"]
    elif damage == "npz":
        path = results_io.trajectory_path(out, 0)
        path.write_bytes(path.read_bytes()[:200])
    elif damage == "manifest":
        (out / "study.json").write_text('{"study": "cart", "config": [1, 2')
    else:
        table.drop(columns=["method"]).to_parquet(out / "results.parquet")
    assert main(args) == 2
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_animate_writes_a_gif_per_cell(cart_run, monkeypatch):
    from PIL import Image

    from hocbf.study import animate
    from hocbf.study.animate import animate_run

    monkeypatch.setattr(animate, "FRAMES", 8)
    out, _ = cart_run
    written = animate_run(out)
    assert [p.name for p in written] == ["animation-α.gif", "animation-β.gif"]
    with Image.open(written[0]) as gif:
        assert gif.n_frames == 8
        first = np.asarray(gif.convert("RGB")).copy()
        gif.seek(gif.n_frames - 1)
        assert not np.array_equal(first, np.asarray(gif.convert("RGB")))  # the robots move

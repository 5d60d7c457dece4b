"""Studies, figures and the CLI on a user's own system, not only a planar robot: a vector barrier beside a scalar
one, a position of 1 or 3 entries (and a system without a plane), notebook plugins through ``--import`` on every
command, and run folders whose stored imports are never run when drawn."""
from __future__ import annotations

import copy
import json
import sys
from pathlib import Path

import pytest
import torch

import hocbf
from hocbf.cli import main, parser
from hocbf.study import Study, load_study, parse_study
from hocbf.study import plots

CHEAP = ["none", "nominal", "oracle"]

BOX_CIRCLE = {
    "study": {"name": "box-circle", "seed": 0},
    "system": {"name": "double-integrator"},
    "barriers": [
        {"name": "box", "params": {"position": [0, 1], "low": [-3.0, -3.0], "high": [3.0, 3.0]}, "K": [1.0, 2.0]},
        {"name": "circle", "params": {"center": [0.0, 0.0], "radius": 0.5}, "K": [1.0, 2.0]},
    ],
    "controller": {"name": "pd", "params": {"goal": [2.0, 2.0]}},
    "goal": {"center": [2.0, 2.0], "half_width": 0.25},
    "sampler": {"low": [-2.5, -2.5], "high": [-1.5, -1.5], "position": [0, 1], "fill": [0.0, 0.0, 0.0, 0.0]},
    "integration": {"dt": 0.1, "steps": 40},
    "evaluation": {"starts": 3, "methods": CHEAP},
    "sweep": {"cells": [{"name": "mass=1.2", "mass": 1.2}]},
}


def test_a_vector_barrier_beside_a_scalar_one_runs_and_draws(tmp_path):
    study = Study(parse_study(copy.deepcopy(BOX_CIRCLE), "box-circle.toml"))
    study.check()  # stacked the barriers' rows: "stack expects each tensor to be equal size" before
    table = study.run(tmp_path, progress=False)
    assert (table["status"] == "ok").all() and len(table) == len(CHEAP)
    assert table.loc[table["method"] == "none", "unsafe"].item() == 3  # straight through the disc
    assert table.loc[table["method"] == "oracle", "unsafe"].item() == 0
    written = plots.plot_run(tmp_path, formats=("png",))
    assert {"trajectories-mass=1.2.png", "h-mass=1.2.png", "safe-rate.png"} <= {p.name for p in written}


def test_a_vector_barrier_start_inside_warns_like_a_scalar_one():
    raw = copy.deepcopy(BOX_CIRCLE)
    raw["barriers"][0]["params"].update(low=[0.0, 0.0], high=[3.0, 3.0])  # every start is left of the box
    with pytest.warns(UserWarning, match="every one of the 3 evaluation starts is inside an obstacle"):
        Study(parse_study(raw, "box-circle.toml")).check()


class Triple(hocbf.System):
    """p''' = gain·u: state (p, v, a); a wall on p has relative degree 3."""

    state_dim, control_dim = 3, 1
    defaults = {"gain": 1.0}
    control_bounds = ((-3.0,), (3.0,))
    state_names, state_units = ("p", "v", "a"), ("m", "m/s", "m/s²")

    def f(self, x, t):
        return torch.stack([x[:, 1], x[:, 2], torch.zeros_like(x[:, 0])], -1)

    def g(self, x, t):
        col = torch.zeros_like(x)
        col[:, 2] = self.gain
        return col.unsqueeze(-1)


class Wall(hocbf.Barrier):
    def __init__(self, wall: float = 1.0):
        super().__init__()
        self.wall = wall

    def h(self, x, t):
        return self.wall - x[:, 0]


class ToGoal(hocbf.Controller):
    def __init__(self, system, goal: float = 2.0):
        self.goal = goal

    def __call__(self, x, t):
        return 2.0 * (self.goal - x[:, :1]) - 3.0 * x[:, 1:2] - 3.0 * x[:, 2:3]


class Point3(hocbf.System):
    """A point in space: ṗ = u (three inputs); no names given, so the axes read "state i"."""

    state_dim, control_dim = 3, 3
    control_bounds = ((-1.0,) * 3, (1.0,) * 3)

    def f(self, x, t):
        return torch.zeros_like(x)

    def g(self, x, t):
        return torch.eye(3, dtype=x.dtype).expand(x.shape[0], 3, 3)


class Toward(hocbf.Controller):
    def __init__(self, system, goal=(2.0, 2.0, 2.0)):
        self.goal = torch.as_tensor(goal, dtype=torch.float64)

    def __call__(self, x, t):
        return self.goal.to(x) - x


class Leak(hocbf.System):
    """One state: ẋ = −x + u."""

    state_dim, control_dim = 1, 1

    def f(self, x, t):
        return -x

    def g(self, x, t):
        return torch.ones_like(x).unsqueeze(-1)


class Below(hocbf.Barrier):
    def h(self, x, t):
        return 1.0 - x[:, 0]


class Push(hocbf.Controller):
    def __init__(self, system):
        pass

    def __call__(self, x, t):
        return torch.full_like(x, 2.0)


PLUGINS = [("systems", "triple-1d", Triple), ("barriers", "wall-1d", Wall), ("controllers", "to-goal-1d", ToGoal),
           ("systems", "point-3d", Point3), ("controllers", "toward-3d", Toward), ("systems", "leak-1", Leak),
           ("barriers", "below-1", Below), ("controllers", "push-1", Push)]

TRIPLE = {
    "study": {"name": "triple", "seed": 0},
    "system": {"name": "triple-1d"},
    "barriers": [{"name": "wall-1d", "params": {"wall": 1.0}, "K": [1.0, 3.0, 3.0]}],
    "controller": {"name": "to-goal-1d", "params": {"goal": 2.0}},
    "goal": {"center": [2.0], "half_width": 0.1, "position": [0]},
    "sampler": {"low": [-1.0], "high": [0.0], "position": [0]},
    "integration": {"dt": 0.05, "steps": 60},
    "evaluation": {"starts": 2, "methods": CHEAP},
    "sweep": {"cells": [{"name": "gain=0.8", "gain": 0.8}]},
}
POINT3 = {
    "study": {"name": "point3", "seed": 0},
    "system": {"name": "point-3d"},
    "barriers": [{"name": "circle", "params": {"center": [0.0, 0.0, 0.0], "radius": 0.6, "position": [0, 1, 2]},
                  "K": [1.0]}],
    "controller": {"name": "toward-3d"},
    "goal": {"center": [2.0, 2.0, 2.0], "half_width": 0.2, "position": [0, 1, 2]},
    "sampler": {"low": [-2.0, -2.0, -2.0], "high": [-1.5, -1.5, -1.5], "position": [0, 1, 2]},
    "integration": {"dt": 0.1, "steps": 40},
    "evaluation": {"starts": 2, "methods": CHEAP},
}
LEAK = {
    "study": {"name": "leak", "seed": 0},
    "system": {"name": "leak-1"},
    "barriers": [{"name": "below-1", "K": [1.0]}],
    "controller": {"name": "push-1"},
    "sampler": {"kind": "list", "states": [[0.0], [0.5]]},
    "integration": {"dt": 0.1, "steps": 30},
    "evaluation": {"starts": 2, "methods": CHEAP},
}


@pytest.fixture(scope="module")
def user_plugins():
    for group, name, obj in PLUGINS:
        hocbf.register(group, name, obj)
    yield
    for group, name, _ in PLUGINS:
        hocbf.registry.unregister(group, name)


def _labels(monkeypatch) -> dict[str, list[tuple[str, str]]]:
    seen: dict[str, list[tuple[str, str]]] = {}
    save = plots._save

    def record(fig, path, formats):
        seen[path.name] = [(ax.get_xlabel(), ax.get_ylabel()) for ax in fig.axes] + [("title", fig._suptitle
                                                                                      .get_text())]
        return save(fig, path, formats)

    monkeypatch.setattr(plots, "_save", record)
    return seen


@pytest.mark.parametrize("raw, cell, xlabel, ylabel", [
    (TRIPLE, "gain=0.8", "time t", "p (m)"),  # one position entry: the states against time
    (LEAK, "nominal", "time t", "state 0"),  # one state, no goal: against time, "state 0", no "model unit"
    (POINT3, "nominal", "state 0", "state 1"),  # three entries: the plane of the first two
], ids=["one-entry", "no-plane", "three-entries"])
def test_a_study_of_any_position_runs_and_draws_its_figures(raw, cell, xlabel, ylabel, user_plugins, tmp_path,
                                                            monkeypatch):
    table = Study(parse_study(copy.deepcopy(raw), f"{raw['study']['name']}.toml")).run(tmp_path, progress=False)
    assert (table["status"] == "ok").all()
    seen = _labels(monkeypatch)
    written = plots.plot_run(tmp_path, formats=("png",))  # np.concatenate of 2-D and 1-D points before
    assert {f"trajectories-{cell}", f"h-{cell}", "safe-rate"} <= set(seen)
    axes = seen[f"trajectories-{cell}"]
    assert xlabel in {x for x, _ in axes} and ylabel in {y for _, y in axes}
    assert not any("model unit" in x + y for name in seen for x, y in seen[name])
    assert all(p.stat().st_size > 5000 for p in written)
    if raw is POINT3:
        assert "projected on the first two position entries" in axes[-1][1]


def test_every_built_in_system_names_its_states_and_units():
    from hocbf.registry import lookup, plugins
    from hocbf.study import style

    for name in plugins("systems"):
        cls = lookup("systems", name)
        if cls.__module__.split(".")[0] not in ("hocbf_plugins", "plugins"):
            continue  # a test's own system
        n = int(cls.state_dim)
        labels = [style.state_label(cls, i) for i in range(n)]
        assert len(getattr(cls, "state_units", ())) == n, name
        assert all("(" in label and "model unit" not in label and "state " not in label for label in labels), labels


NOTEBOOK = '''
import torch
import hocbf


class Quad(hocbf.System):
    """A notebook's planar point: ṗ = u."""

    state_dim, control_dim = 2, 2
    control_bounds = ((-1.0, -1.0), (1.0, 1.0))
    state_names, state_units = ("px", "pz"), ("m", "m")

    def f(self, x, t):
        return torch.zeros_like(x)

    def g(self, x, t):
        return torch.eye(2, dtype=x.dtype).expand(x.shape[0], 2, 2)


class Toward(hocbf.Controller):
    def __init__(self, system, goal=(2.0, 2.0)):
        self.goal = torch.as_tensor(goal, dtype=torch.float64)

    def __call__(self, x, t):
        return self.goal.to(x) - x


hocbf.register("systems", "nb-quad", Quad)
hocbf.register("controllers", "nb-toward", Toward)
'''


@pytest.fixture
def notebook(tmp_path, monkeypatch):
    """A study folder with a notebook module ``nbquad.py`` beside it, and another folder to work from."""
    folder = tmp_path / "project"
    folder.mkdir()
    (folder / "nbquad.py").write_text(NOTEBOOK)
    away = tmp_path / "away"
    away.mkdir()
    monkeypatch.chdir(away)
    yield folder
    _forget_notebook()


def _forget_notebook() -> None:
    """Unregister the notebook's plugins and forget its module, as a new process would start."""
    for group, name in (("systems", "nb-quad"), ("controllers", "nb-toward")):
        if name in hocbf.registry.plugins(group):
            hocbf.registry.unregister(group, name)
    sys.modules.pop("nbquad", None)


def _make_runnable(path: Path) -> None:
    """The template's circle and box sampler, the notebook's controller, a short cheap evaluation."""
    text = path.read_text()
    text = text.replace('name = "my-controller"', 'name = "nb-toward"')
    text = text.replace("K = [1.0, 6.0]", "K = [1.0]")  # relative degree 1: ṗ = u
    text = text.replace("steps = 300", "steps = 30").replace("starts = 20", "starts = 2")
    path.write_text(text)


def test_new_study_plot_and_render_take_a_notebook_module_from_another_folder(notebook, capsys):
    study = notebook / "quad.toml"
    assert main(["new-study", "--system", "nb-quad", "--import", "nbquad", "--out", str(study)]) == 0
    text = study.read_text()
    assert 'imports = ["nbquad"]' in text  # the study finds its module next to it
    _make_runnable(study)
    _forget_notebook()  # as a fresh process: the study's own imports bring it back
    run = notebook / "run"
    assert main(["run", str(study), "--out", str(run), "--no-plot", "--no-progress"]) == 0
    _forget_notebook()
    capsys.readouterr()
    # the stored study imports nbquad, which plot does not run by itself: it asks for --import
    assert main(["plot", str(run), "--format", "png"]) == 2
    err = capsys.readouterr().err
    assert "--import nbquad" in err and "nb-quad" in err
    assert "nb-quad" not in hocbf.registry.plugins("systems")
    # --import finds nbquad.py beside the run folder (not in the current folder)
    assert main(["plot", str(run), "--format", "png", "--import", "nbquad"]) == 0
    assert (run / "figures" / "safe-rate.png").is_file()
    code = main(["render", str(run), "--import", "nbquad", "--frames", "2"])
    assert code == 0, capsys.readouterr().err
    assert list((run / "figures").glob("render-*.png"))


def test_an_import_that_is_nowhere_names_both_places(notebook, capsys):
    study = notebook / "quad.toml"
    study.write_text("")
    assert main(["run", str(study), "--import", "missing_mod"]) == 2
    err = capsys.readouterr().err
    assert str(notebook / "missing_mod.py") in err and str(Path.cwd() / "missing_mod.py") in err


def test_every_command_has_the_same_import_option():
    sub = next(a for a in parser()._actions if a.dest == "command")
    for name in ("run", "plot", "render", "new-study", "fit", "train-policy"):
        helps = {a.dest: a.help for a in sub.choices[name]._actions}
        assert "imports" in helps, name
        assert "current folder" in helps["imports"], name


def test_drawing_a_run_folder_does_not_run_its_stored_imports(tmp_path, monkeypatch, capsys):
    """A downloaded run folder whose study.json lists a module: plot and render draw it from the stored data and
    never import the module (it would write a marker)."""
    raw = copy.deepcopy(BOX_CIRCLE)
    raw["evaluation"] = {"starts": 2, "methods": ["none", "nominal"]}
    raw["integration"]["steps"] = 20
    run = tmp_path / "run"
    Study(parse_study(raw, "box-circle.toml")).run(run, progress=False)
    manifest = json.loads((run / "study.json").read_text())
    manifest["config"]["study"]["imports"] = ["evil"]
    (run / "study.json").write_text(json.dumps(manifest))
    marker = tmp_path / "ran"
    for where in (run, tmp_path):  # next to the run, and in the current folder
        (where / "evil.py").write_text(f"open({str(marker)!r}, 'w').write('ran')\n")
    monkeypatch.chdir(tmp_path)
    assert main(["plot", str(run), "--format", "png"]) == 0, capsys.readouterr().err
    assert main(["render", str(run), "--frames", "2"]) == 0, capsys.readouterr().err
    assert not marker.exists()


def test_a_system_whose_init_skips_system_init_runs_on_the_generated_path():
    class Point(hocbf.System):  # a user's constructor that forgets super().__init__()
        state_dim, control_dim = 2, 1

        def __init__(self, gain: float) -> None:
            self.gain = gain
            self.control_bounds = ((-1.0,), (1.0,))

        def f(self, x, t):
            return torch.stack([x[:, 1], torch.zeros_like(x[:, 1])], 1)

        def g(self, x, t):
            return torch.stack([torch.zeros_like(x[:, :1]), self.gain * torch.ones_like(x[:, :1])], 1)

    class Wall(hocbf.Barrier):
        def h(self, x, t):
            return 1.0 - x[:, 0]

    system = Point(2.0)
    assert system.params == {} and repr(system) == "Point()"
    cbf = hocbf.HOCBF.exponential(Wall(), system, K=[1.0, 2.0])
    filt = hocbf.SafetyFilter(system, [cbf], lambda x, t: x[:, :1] * 0 + 1.0)
    x = torch.tensor([[0.0, 0.5], [0.8, 0.2]], dtype=torch.float64)
    res = filt.filter(x, torch.zeros(2, dtype=torch.float64))
    assert "generated" in filt.describe()
    # the same u as the autodiff filter (the generated code read no parameters it does not have)
    ref = hocbf.SafetyFilter(system, filt.cbfs, filt.controller, fast=False).filter(x, torch.zeros(2, dtype=torch.float64))
    torch.testing.assert_close(res.u, ref.u, rtol=0, atol=1e-12)

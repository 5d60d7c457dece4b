"""Issue 21, the third round: quietly wrong answers made loud, and the smaller items; one test (or a few) each."""
from __future__ import annotations

import math
import re

import numpy as np
import pytest
import torch

import hocbf
from hocbf import HOCBF, ConfigError, NonFiniteError, SafetyFilter, ShapeError
from hocbf.qp import QPProblem

F64 = torch.float64


def unicycle_filter(solver: str = "closed-form", fast=False, controller=True, bounds=True):
    sys = hocbf.make_system("unicycle", **({} if bounds else {"control_bounds": None}))
    cbf = HOCBF.exponential(hocbf.make_barrier("circle", radius=1.5), sys, K=[1.0, 6.0])
    ctrl = hocbf.make_controller("go-to-goal", system=sys, goal=(2.5, 2.5)) if controller else None
    return sys, SafetyFilter(sys, [cbf], ctrl, solver=solver, fast=fast)


def two_row_filter(solver: str, fast):
    """The double integrator between two circles: two rows, two controls (the dense QP in C)."""
    sys = hocbf.make_system("double-integrator")
    bars = [hocbf.make_barrier("circle", center=(1.0, 0.0), radius=0.5),
            hocbf.make_barrier("circle", center=(-1.0, 0.0), radius=0.5)]
    return sys, SafetyFilter(sys, [HOCBF.exponential(b, sys, K=[1.0, 2.0]) for b in bars], None, solver=solver,
                             fast=fast)


X3 = torch.tensor([[-2.0, -2.0, 0.7], [-1.8, -2.1, 0.8]], dtype=F64)
X4 = torch.tensor([[0.0, 2.0, 0.1, 0.0], [0.3, -2.0, 0.0, 0.2]], dtype=F64)
T2 = torch.zeros(2, dtype=F64)


# --- quietly wrong 1: a NaN u_nominal ------------------------------------------------------------------------

@pytest.mark.parametrize("fast", [False, True])
@pytest.mark.parametrize("solver", ["closed-form", "active-set", "daqp", "piqp", "auto"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_non_finite_u_nominal_is_a_named_error_on_every_backend(solver, fast, bad):
    sys, filt = unicycle_filter(solver, fast)
    k = torch.tensor([[0.2], [bad]], dtype=F64)
    with pytest.raises(NonFiniteError, match=r"u_nominal is NaN/inf at state 1"):
        filt.filter(X3, T2, u_nominal=k)
    sys2, filt2 = two_row_filter("active-set" if solver in ("closed-form", "auto") else solver, fast)
    k2 = torch.tensor([[0.1, bad], [0.0, 0.0]], dtype=F64)
    with pytest.raises(NonFiniteError, match=r"u_nominal is NaN/inf at state 0"):
        filt2.filter(X4, T2, u_nominal=k2)
    assert torch.isfinite(filt2.filter(X4, T2, u_nominal=torch.zeros(2, 2, dtype=F64)).u).all()


@pytest.mark.parametrize("solver", ["closed-form", "active-set", "daqp", "piqp", "qpsolvers"])
def test_a_qp_backend_called_directly_refuses_nan_data(solver):
    ones = lambda *s: torch.ones(*s, dtype=F64)  # noqa: E731
    for k, A, b in ((torch.tensor([[math.nan]], dtype=F64), ones(1, 1, 1), ones(1, 1)),
                    (ones(1, 1), torch.tensor([[[math.nan]]], dtype=F64), ones(1, 1)),
                    (ones(1, 1), ones(1, 1, 1), torch.tensor([[math.nan]], dtype=F64))):
        with pytest.raises(NonFiniteError, match="state 0"):
            hocbf.make_solver(solver)(QPProblem(k, A, b, -ones(1, 1), ones(1, 1)))


@pytest.mark.parametrize("fast", [False, True])
def test_a_controller_returning_nan_is_a_named_error(fast):
    """The controller's ``k`` NaN at one state (sqrt of a negative): traced into the kernel or not, an error."""
    sys = hocbf.make_system("unicycle")
    cbf = HOCBF.exponential(hocbf.make_barrier("circle", radius=1.5), sys, K=[1.0, 6.0])
    filt = SafetyFilter(sys, [cbf], lambda x, t: torch.sqrt(x[:, :1] + 1.9), solver="closed-form", fast=fast)
    filt.filter(X3[1:] * 0 + torch.tensor([[-1.0, -2.0, 0.7]], dtype=F64), T2[:1])  # finite there
    with pytest.raises(NonFiniteError, match=r"NaN/inf at state 0"):
        filt.filter(X3, T2)


def test_the_wrapper_replaces_a_non_finite_action_by_the_safe_one():
    pytest.importorskip("gymnasium")
    import gymnasium as gym

    import hocbf.envs as envs

    env = gym.make(envs.UNICYCLE_ID)
    safety = SafetyFilter(env.unwrapped.system, [HOCBF.exponential(env.unwrapped.barriers[0], env.unwrapped.system,
                                                                   K=[1.0, 6.0])], None, solver="closed-form")
    wrapped = envs.SafetyFilterWrapper(env, safety)
    wrapped.reset(seed=0)
    for action in ([math.nan], [math.inf], np.array([-math.inf])):
        obs, _, _, _, info = wrapped.step(action)
        assert info["nonfinite_action"] and np.isfinite(obs).all()
        assert info["u_nominal"].tolist() == [0.0]  # the centre of the box [-1, 1]
        direct = safety.filter(env.unwrapped.state * 0 + torch.as_tensor(obs[None]), env.unwrapped.t,
                               u_nominal=torch.zeros(1, 1, dtype=F64))
        assert np.isfinite(direct.u.numpy()).all()
    _, _, _, _, info = wrapped.step([0.3])
    assert not info["nonfinite_action"] and info["u_nominal"].tolist() == [0.3]
    vec = envs.SafetyFilterWrapper(gym.vector.SyncVectorEnv([lambda: gym.make(envs.UNICYCLE_ID)] * 2), safety)
    vec.reset(seed=1)
    obs, _, _, _, infos = vec.step(np.array([[math.nan], [0.2]]))
    assert infos["nonfinite_action"].tolist() == [True, False] and np.isfinite(obs).all()
    with pytest.raises(ShapeError, match=r"got 3 action entries .* expected 2 env\(s\) x 1"):
        vec.step(np.array([0.1, 0.2, 0.3]))
    with pytest.raises(ShapeError, match="None"):
        wrapped.step(None)


# --- smaller: HocbfEnv ------------------------------------------------------------------------------------------

def test_hocbf_env_checks_dt_steps_and_actions():
    pytest.importorskip("gymnasium")
    import hocbf.envs as envs
    from hocbf.envs.registration import make_unicycle

    for dt in (-1.0, 0.0, math.nan, math.inf, "0.1", True):
        with pytest.raises(ConfigError, match="dt must be a finite number > 0"):
            make_unicycle(dt=dt)
    for steps in (0, -3, 2.5, True):
        with pytest.raises(ConfigError, match="steps must be a whole number >= 1"):
            make_unicycle(steps=steps)
    env = make_unicycle()
    env.reset(seed=0)
    with pytest.raises(ConfigError, match="the action is None"):
        env.step(None)
    with pytest.raises(NonFiniteError, match="NaN/inf"):
        env.step([math.nan])
    x0 = env.state.clone()
    _, _, _, _, info = env.step([5.0])  # outside the box [-1, 1]: applied as 1
    assert info["action_clipped"]
    want = hocbf.rk4_step(env.system, x0, torch.zeros(1, dtype=F64), torch.ones(1, 1, dtype=F64), env.dt)
    torch.testing.assert_close(env.state, want, rtol=0, atol=0)
    _, _, _, _, info = env.step([0.5])
    assert not info["action_clipped"]
    assert isinstance(envs.HocbfEnv, type)


# --- quietly wrong 3: the relative degree in any units of h ------------------------------------------------------

class ScaledCircle(hocbf.Barrier):
    """The circle's ``h`` times ``s`` (the same barrier in other units)."""

    def __init__(self, s: float, relative_degree: int | None = None, mix: bool = False) -> None:
        self.s, self.inner, self.mix = s, hocbf.make_barrier("circle", radius=1.5), mix
        if relative_degree is not None:
            self.relative_degree = relative_degree

    def h(self, x, t):
        h = self.inner.h(x, t)
        return self.s * (h - h.mean() if self.mix else h)


@pytest.mark.parametrize("fast", [False, True])
@pytest.mark.parametrize("s", [1e-300, 1e-200, 1e-9, 1e9, 1e200])
def test_relative_degree_and_the_filter_do_not_depend_on_the_units_of_h(s, fast):
    sys = hocbf.make_system("unicycle")
    ctrl = hocbf.make_controller("go-to-goal", system=sys, goal=(2.5, 2.5))
    x = torch.tensor([[-2.0, -2.0, 0.7], [-1.0, -1.5, 0.9], [-1.6, 0.2, 0.0]], dtype=F64)
    t = torch.zeros(3, dtype=F64)
    ref = SafetyFilter(sys, [HOCBF.exponential(ScaledCircle(1.0), sys, K=[1.0, 6.0])], ctrl, fast=False).filter(x, t)
    for declared in (None, 2):
        cbf = HOCBF.exponential(ScaledCircle(s, declared), sys, K=[1.0, 6.0])
        assert cbf.relative_degree == 2
        got = SafetyFilter(sys, [cbf], ctrl, fast=fast).filter(x, t)
        assert got.status.tolist() == ref.status.tolist()
        torch.testing.assert_close(got.u, ref.u, atol=1e-9, rtol=0)
    with pytest.raises(hocbf.RelativeDegreeError, match="declares relative degree 1"):
        HOCBF(ScaledCircle(s, 1), sys)


@pytest.mark.parametrize("s", [1e-12, 1.0])
def test_a_barrier_mixing_rows_is_caught_in_any_units(s):
    with pytest.raises(hocbf.UserCodeError, match="mixes rows of the batch"):
        HOCBF.exponential(ScaledCircle(s, mix=True), hocbf.make_system("unicycle"), K=[1.0, 6.0])


def test_a_structurally_zero_gain_is_zero_in_float32():
    """``L_g h`` of the circle on the unicycle is 0 up to rounding: in float32 it is still relative degree 2."""
    sys = hocbf.make_system("unicycle")
    x = (2 * torch.randn(64, 3, generator=torch.Generator().manual_seed(0))).float()
    cbf = HOCBF(hocbf.make_barrier("ellipse", axes=(1.0, 2.0), angle=0.3), sys, samples=(x, torch.zeros(64)))
    assert cbf.relative_degree == 2


# --- quietly wrong 4: filter(params=) from several threads ------------------------------------------------------

@pytest.mark.parametrize("fast", [False, True])
def test_per_call_params_from_several_threads_are_call_local(fast):
    import threading

    sys = hocbf.make_system("unicycle")
    bar = hocbf.make_barrier("moving-circle", center=(-2.0, 0.0), velocity=(0.06, 0.0), radius=0.5)
    ctrl = hocbf.make_controller("go-to-goal", system=sys, goal=(2.5, 2.5))
    filt = SafetyFilter(sys, [HOCBF.exponential(bar, sys, K=[1.0, 6.0])], ctrl, fast=fast)
    g = torch.Generator().manual_seed(0)
    x, t = 2 * torch.randn(16, 3, generator=g, dtype=F64), torch.rand(16, generator=g, dtype=F64)
    centers = [(-1.0 + 0.25 * i, 0.1 * i) for i in range(6)]
    want = {c: filt.filter(x, t, params={"moving-circle.center": c}).u for c in centers}
    want[None] = filt.filter(x, t).u
    errors, stop = [], threading.Event()

    def worker(c):
        try:
            for _ in range(30):
                got = filt.filter(x, t, params=None if c is None else {"moving-circle.center": c}).u
                if not torch.equal(got, want[c]):
                    errors.append((c, float((got - want[c]).abs().max())))
        except Exception as exc:  # noqa: BLE001 - every failure is reported
            errors.append((c, repr(exc)))

    threads = [threading.Thread(target=worker, args=(c,)) for c in [*centers, None, None]]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    stop.set()
    assert not errors, errors[:5]
    assert filt.runtime_params()["moving-circle.center"].tolist() == [-2.0, 0.0]  # the stored one, untouched


def test_the_autodiff_filter_without_params_is_thread_safe():
    """torch.func's forward AD is process-global: concurrent autodiff jets raised UserCodeError (issue 21.4)."""
    import threading

    sys, filt = unicycle_filter("active-set", fast=False)
    g = torch.Generator().manual_seed(1)
    x = torch.cat([-2.5 + torch.rand(12, 2, generator=g, dtype=F64), torch.rand(12, 1, generator=g, dtype=F64)], 1)
    t = torch.zeros(12, dtype=F64)
    want, errors = filt.filter(x, t).u, []

    def worker():
        try:
            for _ in range(20):
                if not torch.equal(filt.filter(x, t).u, want):
                    errors.append("differs")
        except Exception as exc:  # noqa: BLE001
            errors.append(repr(exc))

    threads = [threading.Thread(target=worker) for _ in range(6)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert not errors, errors[:3]


# --- quietly wrong 5: sys.exit() / KeyboardInterrupt in a plugin during a cell -------------------------------

EXITER = '''
import sys
import torch
import hocbf
from hocbf import Controller, System


class Point(System):
    """A point; a cell's real plant of mode 1 calls sys.exit(3) in its rollout, of mode 2 raises KeyboardInterrupt."""

    state_dim = 2
    control_dim = 2
    defaults = {"mode": 0.0}
    control_bounds = ((-1.0, -1.0), (1.0, 1.0))

    def f(self, x, t):
        # the study's check calls a cell's real dynamics once; its rollout calls them again
        self.calls = getattr(self, "calls", 0) + 1
        if self.calls > 1 and self.mode == 1:
            sys.exit(3)
        if self.calls > 1 and self.mode == 2:
            raise KeyboardInterrupt
        return torch.zeros_like(x)

    def g(self, x, t):
        return torch.eye(2, dtype=x.dtype).expand(x.shape[0], 2, 2)


class Exiter(Controller):
    """Goes to the goal."""

    def __init__(self, system):
        self.system = system

    def __call__(self, x, t):
        return (torch.tensor([2.5, 2.5], dtype=x.dtype) - x).clamp(-1, 1)


hocbf.register("systems", "test-exit-point", Point)
hocbf.register("controllers", "test-exiter", Exiter)
'''

EXIT_STUDY = """
[study]
name = "exiter"
imports = ["exiter.py"]

[system]
name = "test-exit-point"

[[barriers]]
name = "circle"
params = { center = [0.0, 0.0], radius = 0.5 }
c = 1.0

[controller]
name = "test-exiter"

[goal]
center = [2.5, 2.5]
half_width = 0.25

[sampler]
low = [-2.5, -2.5]
high = [-1.5, -1.5]

[integration]
dt = 0.1
steps = 5

[evaluation]
starts = 3
methods = ["none"]

[sweep]
cells = [{ mode = 0.0 }, { mode = {mode} }, { mode = 3.0 }]
"""


@pytest.mark.slow
@pytest.mark.parametrize("workers, mode, raised", [("1", "1.0", "SystemExit(3)"), ("2", "1.0", "SystemExit(3)"),
                                                   ("2", "2.0", "KeyboardInterrupt")])
def test_a_plugin_calling_sys_exit_fails_its_cell_and_the_run_says_so(tmp_path, workers, mode, raised):
    """In the driver or a worker: the cell is failed (its error names what was raised), the others run, exit 1;
    a KeyboardInterrupt raised by code in a worker (which ignores SIGINT) fails its cell the same way."""
    import subprocess
    import sys as _sys

    import pandas as pd

    (tmp_path / "exiter.py").write_text(EXITER)
    study = tmp_path / "exiter.toml"
    study.write_text(EXIT_STUDY.replace("{mode}", mode))
    out = tmp_path / "out"
    proc = subprocess.run([_sys.executable, "-m", "hocbf.cli", "run", str(study), "--out", str(out), "--no-progress",
                           "--no-plot", "--workers", workers], capture_output=True, text=True, cwd=tmp_path,
                          timeout=600)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "1 cell(s) failed" in proc.stderr
    table = pd.read_csv(out / "results.csv")
    assert len(table) == 3
    bad = table[table["status"] != "ok"]
    assert len(bad) == 1 and raised in bad["error"].iloc[0] and bad["cell"].iloc[0] == f"mode={mode[0]}"


# --- quietly wrong 6: a MuJoCo blow-up on the first engine step ----------------------------------------------

def test_a_mujoco_blow_up_on_the_first_step_is_a_lost_rollout(tmp_path, monkeypatch):
    """The engine resets an unstable world to the origin with its clock at 0 + dt: from t = 0 the clock cannot
    tell; its warning counters do. The lost world is NaN, the other goes on."""
    pytest.importorskip("mujoco")
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warnings to MUJOCO_LOG.TXT here
    from hocbf_plugins.mujoco_unicycle import MujocoUnicycle

    plant = MujocoUnicycle()
    plant.reset(torch.tensor([[1.0, 1.0, 0.0], [2.0, 2.0, 0.0], [3.0, 0.0, 0.0]], dtype=F64))
    plant._state[1, plant._qvel] = 1e11  # a blow-up on the first engine step
    y = plant.step(torch.zeros(3, 1, dtype=F64), 0.01)
    assert torch.isnan(y[1]).all() and bool(torch.isfinite(y[[0, 2]]).all())
    assert plant._lost.tolist() == [False, True, False]
    y = plant.step(torch.zeros(3, 1, dtype=F64), 0.05)
    assert plant._lost.tolist() == [False, True, False] and bool(torch.isfinite(y[[0, 2]]).all())


def test_a_lost_rollout_is_neither_safe_nor_unsafe():
    from types import SimpleNamespace

    from hocbf.study.runner import summarize
    from hocbf.study.scene import build_scene

    config = hocbf.study.load_study("studies/experiment1.toml", quick=True)
    scene = build_scene(config, config.cells[0])
    min_h = torch.tensor([0.5, -0.2, 0.3, 0.1], dtype=F64)
    lost = torch.tensor([False, False, True, True])

    class Traj(SimpleNamespace):
        def safe_within(self, tol):
            return self.min_h >= -tol

    traj = Traj(min_h=min_h, nonfinite=lost, batch=4, reached_goal=torch.zeros(4, dtype=torch.bool),
                infeasible=torch.zeros(4, dtype=torch.long), steps=torch.full((4,), 5))
    row = summarize(scene, "none", traj, None, 0.0)
    assert row["unsafe"] == 1 and row["safe_rate"] == 0.5 and row["min_h"] == -0.2  # over the 2 kept
    row = summarize(scene, "none", Traj(**{**traj.__dict__, "nonfinite": torch.ones(4, dtype=torch.bool)}), None, 0.0)
    assert row["unsafe"] == 0 and math.isnan(row["safe_rate"])


@pytest.mark.parametrize("center", [[1.0, 2.0, 3.0], [1.0], [1.0, math.nan]])
def test_a_mujoco_obstacle_centre_of_other_than_two_numbers_is_refused(center):
    pytest.importorskip("mujoco")
    from hocbf_plugins.mujoco_unicycle import MujocoUnicycle

    with pytest.raises(ConfigError, match=r"obstacles\[0\] must be \{center = \[x, y\]"):
        MujocoUnicycle(obstacles=[{"center": center, "radius": 0.5}])


# --- quietly wrong 7: --resume across edited plugin code or policy files; smaller: [plot] / [quick] edits ------

def _resume_study(tmp_path, monkeypatch, extra: str = ""):
    from hocbf.study import Study, load_study

    monkeypatch.chdir(tmp_path)
    (tmp_path / "exiter.py").write_text(EXITER)
    study = tmp_path / "exiter.toml"
    study.write_text(EXIT_STUDY.replace("{mode}", "2.5") + extra)
    out = tmp_path / "out"
    Study(load_study(study)).run(out, progress=False)
    return study, out, lambda **kw: Study(load_study(study)).run(out, resume=True, progress=False, **kw)


def test_resume_is_refused_across_edited_plugin_code_unless_forced(tmp_path, monkeypatch):
    import warnings

    study, out, resume = _resume_study(tmp_path, monkeypatch)
    resume()  # nothing changed: resumes (nothing left to run)
    (tmp_path / "exiter.py").write_text(EXITER.replace("clamp(-1, 1)", "clamp(-0.5, 0.5)"))
    with pytest.raises(ConfigError, match=r"--resume refused: .*imported module .*exiter.py' changed .*--force"):
        resume()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        resume(force=True)
    assert any("--resume --force" in str(w.message) and "exiter.py" in str(w.message) for w in caught)
    resume()  # the manifest now records the new code


def test_resume_notices_a_changed_file_the_study_names(tmp_path, monkeypatch):
    """A policy zip named by a table is hashed into the manifest's ``inputs``; its new bytes are a difference."""
    from types import SimpleNamespace

    from hocbf.study.provenance import input_differences, run_inputs

    monkeypatch.chdir(tmp_path)
    (tmp_path / "policy.zip").write_bytes(b"one")
    config = SimpleNamespace(imports=(), source=str(tmp_path / "s.toml"), raw={
        "study": {"description": "policy.zip"}, "controller": {"name": "policy", "params": {"path": "policy.zip"}}})
    manifest = {"inputs": run_inputs(config)}
    assert list(manifest["inputs"]["files"]) == ["policy.zip"]
    assert input_differences(manifest, config) == []
    (tmp_path / "policy.zip").write_bytes(b"two")
    assert any("file 'policy.zip' changed" in d for d in input_differences(manifest, config))


def test_resume_is_not_refused_after_editing_only_plot_or_quick(tmp_path, monkeypatch):
    study, out, resume = _resume_study(tmp_path, monkeypatch, '\n[plot]\nh_starts = 1\n\n[quick]\n'
                                                              'integration = { steps = 3 }\n')
    text = study.read_text()
    study.write_text(text.replace('h_starts = 1', 'h_starts = 2').replace("steps = 3", "steps = 4"))
    resume()
    study.write_text(text.replace("steps = 5\n", "steps = 6\n", 1))
    with pytest.raises(ConfigError, match="another configuration"):
        resume()


def test_resume_is_refused_across_an_edited_import_given_on_the_command_line(tmp_path, monkeypatch, capsys):
    """``--import exiter.py`` (not in the study file) is fingerprinted like ``[study] imports``."""
    from hocbf.cli import main

    monkeypatch.chdir(tmp_path)
    (tmp_path / "exiter.py").write_text(EXITER)
    study = tmp_path / "exiter.toml"
    study.write_text(EXIT_STUDY.replace("{mode}", "2.5").replace('imports = ["exiter.py"]\n', ""))
    run = ["run", str(study), "--out", str(tmp_path / "out"), "--import", "exiter.py", "--no-plot"]
    assert main(run) == 0
    assert main([*run, "--resume"]) == 0  # nothing changed
    capsys.readouterr()
    (tmp_path / "exiter.py").write_text(EXITER.replace("clamp(-1, 1)", "clamp(-0.5, 0.5)"))
    assert main([*run, "--resume"]) != 0
    assert re.search(r"--resume refused: .*exiter.py' changed .*--force", capsys.readouterr().err)

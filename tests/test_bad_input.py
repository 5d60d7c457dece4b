"""Bad input, one test each: every one is a `HocbfError` whose message names the thing to fix.

Beyond the cases of test_chain, test_closed_loop, test_registry, test_study_config, test_learning_fit and
test_learning_checkpoint: plugins, parameters and study keys; types and shapes; NaN in user functions;
relative degree, c_j and K; start regions; robot logs; checkpoints; the output folder.
"""
from __future__ import annotations

import json
import math
import pickle
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

import hocbf
from hocbf import (HOCBF, Barrier, CheckpointError, ConfigError, HocbfError, LogError, NonFiniteError,
                   RelativeDegreeError, SafetyFilter, ShapeError, UnknownPluginError, ZeroResidual, simulate)
from hocbf.residual import Remainder, ResidualModel
from hocbf.study import Study, load_study

F64 = torch.float64

STUDY = """
[study]
name = "bad-input"

[system]
name = "unicycle"
params = { r = 0.1, L = 0.1, u = 1.0 }

[[barriers]]
name = "circle"
params = { center = [0.0, 0.0], radius = 1.5 }
K = [1.0, 6.0]

[controller]
name = "go-to-goal"
params = { goal = [2.5, 2.5] }

[goal]
center = [2.5, 2.5]
half_width = 0.25

[sampler]
low = [-2.5, -2.5]
high = [-1.5, -1.5]
heading = "goal"

[integration]
dt = 0.2
steps = 5

[solver]
name = "closed-form"

[evaluation]
starts = 2
methods = ["none", "nominal"]
"""


def study_error(tmp_path: Path, old: str, new: str) -> str:
    """The error of the study file `STUDY` with ``old`` replaced by ``new``, loaded and built as `hocbf run` does."""
    assert old in STUDY, old
    path = tmp_path / "study.toml"
    path.write_text(STUDY.replace(old, new, 1))
    with pytest.raises(HocbfError) as info:
        Study.from_file(path)
    message = str(info.value)
    assert str(path) in message, message  # every study error names the file
    return message


def raises(kind: type[Exception], call, *names: str) -> str:
    """``call()`` raises ``kind``; its message holds every one of ``names`` (the things to fix)."""
    with pytest.raises(kind) as info:
        call()
    message = str(info.value)
    for name in names:
        assert name in message, (name, message)
    return message


@pytest.fixture
def scene(unicycle, circle):
    cbf = HOCBF.exponential(circle, unicycle, K=[1, 6])
    ctrl = hocbf.make_controller("go-to-goal", system=unicycle)
    x = torch.tensor([[-2.0, -2.0, 0.8], [-1.8, -2.2, 0.7]], dtype=F64)
    return cbf, SafetyFilter(unicycle, [cbf], ctrl), x, torch.zeros(2, dtype=F64)


# --- unknown plugin / parameter / study key ---------------------------------------------------------------

def test_unknown_solver_in_a_filter_lists_the_registered_ones(unicycle, scene):
    cbf, filt, *_ = scene
    raises(UnknownPluginError, lambda: SafetyFilter(unicycle, [cbf], filt.controller, solver="piqpp"),
           "'piqpp'", "did you mean 'piqp'", "closed-form", "daqp")


def test_unknown_class_k_in_a_study(tmp_path):
    message = study_error(tmp_path, "K = [1.0, 6.0]", 'c = [1.0, 2.0]\nalphas = "quadratic"')
    assert "barriers[0]" in message and "'quadratic'" in message and "cubic" in message and "linear" in message


def test_unknown_real_parameter(unicycle):
    raises(ConfigError, lambda: unicycle.with_params(speed=0.7), "['speed']", "['L', 'r', 'u']")


def test_unknown_barrier_parameter_in_a_study(tmp_path):
    message = study_error(tmp_path, "radius = 1.5", "raduis = 1.5")
    assert "barriers[0]" in message and "raduis" in message


def test_unknown_solver_key_suggests_the_near_one(tmp_path):
    message = study_error(tmp_path, 'name = "closed-form"', 'name = "closed-form"\npolcy = "raise"')
    assert "solver.polcy: unknown key" in message and "did you mean 'policy'" in message


def test_unknown_solver_setting_in_a_study(tmp_path):
    message = study_error(tmp_path, 'name = "closed-form"', 'name = "daqp"\nparams = { iter_limt = 10 }')
    assert "solver" in message and "iter_limt" in message and "iter_limit" in message


def test_solver_policy_given_twice(tmp_path):
    message = study_error(tmp_path, 'name = "closed-form"', 'name = "piqp"\nparams = { policy = "raise" }')
    assert "solver.params" in message and "policy" in message


def test_controller_given_its_own_system(tmp_path):
    message = study_error(tmp_path, "params = { goal = [2.5, 2.5] }", 'params = { goal = [2.5, 2.5], system = 1 }')
    assert "controller" in message and "params.system" in message


def test_plugin_argument_named_name(tmp_path):
    message = study_error(tmp_path, "radius = 1.5 }", "radius = 1.5, name = 3 }")
    assert "barriers[0]" in message and "'name'" in message


# --- wrong types and shapes ------------------------------------------------------------------------------

def test_malformed_plugin_argument_is_named(tmp_path):
    message = study_error(tmp_path, "radius = 1.5", 'radius = "big"')
    assert "barriers[0]" in message and "circle" in message and "'big'" in message


def test_ecbf_gain_that_is_not_numbers(unicycle, circle):
    raises(ConfigError, lambda: HOCBF.exponential(circle, unicycle, K=["one", 6]), "ECBF gain K", "'one'")


def test_chain_constants_that_are_not_numbers(unicycle, circle):
    raises(ConfigError, lambda: HOCBF(circle, unicycle, c=["a", 1.0]), "constants c", "'a'")


def test_hocbf_of_a_name_instead_of_a_system(circle):
    raises(ConfigError, lambda: HOCBF(circle, "unicycle"), "hocbf.System", "str")


def test_filter_given_a_barrier_instead_of_an_hocbf(unicycle, circle, scene):
    raises(ConfigError, lambda: SafetyFilter(unicycle, [circle], scene[1].controller), "HOCBF", "Circle")


def test_filter_given_one_state_not_a_batch(scene):
    _, filt, x, t = scene
    raises(ShapeError, lambda: filt.filter(x[0], t[:1]), "x must be", "(B, 3)", "shape (3,)")


def test_fast_filter_given_one_state_not_a_batch(unicycle, scene):
    cbf, filt, x, t = scene
    fast = SafetyFilter(unicycle, [cbf], filt.controller, fast=True)
    fast.filter(x, t)  # traced on the good batch first
    raises(ShapeError, lambda: fast.filter(x[0], t[:1]), "x must be", "(B, 3)", "shape (3,)")


def test_filter_given_states_of_another_system(scene):
    _, filt, _, t = scene
    raises(ShapeError, lambda: filt.filter(torch.zeros(2, 4, dtype=F64), t), "(B, 3)", "shape (2, 4)")


def test_filter_given_one_time_for_a_batch(scene):
    _, filt, x, _ = scene
    raises(ShapeError, lambda: filt.filter(x, torch.tensor(0.0, dtype=F64)), "t must be", "(2,)", "shape ()")


def test_filter_given_integer_states(scene):
    _, filt, x, t = scene
    raises(ShapeError, lambda: filt.filter(x.long(), t), "float tensor", "torch.int64")


def test_filter_given_numpy_states(scene):
    _, filt, x, t = scene
    raises(ShapeError, lambda: filt.constraints(x.numpy(), t), "float tensor", "ndarray")


def test_simulate_given_one_start_not_a_batch(unicycle, scene):
    _, filt, x, _ = scene
    raises(ShapeError, lambda: simulate(unicycle, filt, x[0], 0.2, 5), "x0 must be", "(B, 3)")


def test_simulate_with_a_negative_step(unicycle, scene):
    _, filt, x, _ = scene
    raises(ConfigError, lambda: simulate(unicycle, filt, x, -0.2, 5), "dt > 0", "dt=-0.2")


def test_input_matrix_of_the_wrong_shape(circle):
    class FlatG(type(hocbf.make_system("unicycle"))):
        def g(self, x, t):
            return super().g(x, t)[..., 0]  # (B, n), not (B, n, m)

    raises(ShapeError, lambda: HOCBF(circle, FlatG(), c=1.0), "FlatG.g(x, t)", "(64, 3)", "expected (64, 3, 1)")


def test_barrier_of_the_wrong_shape(unicycle):
    class Column(Barrier):
        def h(self, x, t):
            return x[:, :1] ** 2 - 1  # (B, 1), not (B,)

    raises(ShapeError, lambda: HOCBF(Column(), unicycle, c=1.0), "Column.h(x, t)", "(64, 1)", "expected (64,)")


def test_barrier_indexing_a_state_the_system_lacks(unicycle):
    far = hocbf.make_barrier("circle", position=(0, 7))
    raises(ConfigError, lambda: HOCBF.exponential(far, unicycle, K=[1, 6]), "circle.h(x, t)", "IndexError", "7")


def test_residual_of_the_wrong_shape(scene):
    cbf, _, x, t = scene

    class Short(ResidualModel):
        def forward(self, x, t):
            return Remainder(torch.zeros(len(x), 1, dtype=x.dtype), torch.zeros(len(x), 1, dtype=x.dtype))

    raises(ShapeError, lambda: cbf.constraint(x, t, Short(2, 1)), "residual Short", "delta", "(2, 1)", "(2, 2)")


def test_controller_of_the_wrong_shape(unicycle, scene):
    cbf, _, x, t = scene

    class Flat(hocbf.Controller):
        def __call__(self, x, t):
            return torch.zeros(len(x), dtype=x.dtype)

    raises(ShapeError, lambda: SafetyFilter(unicycle, [cbf], Flat()).filter(x, t), "controller Flat", "(2, 1)")


def test_non_finite_system_parameter():
    raises(ConfigError, lambda: hocbf.make_system("unicycle", u=math.inf), "'u'", "finite")


def test_nan_input_bound():
    raises(ConfigError, lambda: hocbf.make_system("unicycle", control_bounds=((math.nan,), (1.0,))),
           "control_bounds", "NaN")


# --- a user f (g, h, residual) returning NaN ------------------------------------------------------------

def test_user_f_returning_nan(circle):
    class NanDrift(type(hocbf.make_system("unicycle"))):
        def f(self, x, t):
            out = super().f(x, t)
            return torch.where(x[:, :1] > 3.0, torch.nan, out)  # NaN on part of the state space

    raises(NonFiniteError, lambda: HOCBF.exponential(circle, NanDrift(), K=[1, 6]), "NanDrift.f(x, t)", "NaN",
           "samples=")


def test_user_g_failing_for_a_zero_parameter(circle):
    zero = hocbf.make_system("unicycle", L=0.0)  # g divides by L
    raises(ConfigError, lambda: HOCBF.exponential(circle, zero, K=[1, 6]), "unicycle.g(x, t)",
           "ZeroDivisionError", "parameters")


def test_barrier_whose_derivative_is_nan(unicycle):
    class Kinked(Barrier):
        def h(self, x, t):  # finite values, but the unused branch poisons the gradient
            return torch.where(x[:, 0] > 100.0, torch.sqrt(x[:, 0] - 200.0), x[:, 0] ** 2 + x[:, 1] ** 2 - 1)

    raises(NonFiniteError, lambda: HOCBF(Kinked(), unicycle, c=1.0), "L_g L_f^0 h of Kinked", "NaN")


def test_residual_returning_nan(scene):
    cbf, _, x, t = scene

    class NanResidual(ZeroResidual):
        def forward(self, x, t):
            rem = super().forward(x, t)
            return Remainder(rem.delta + torch.nan, rem.sigma)

    raises(NonFiniteError, lambda: cbf.constraint(x, t, NanResidual(2, 1)), "circle", "NaN", "residual")


def test_nan_start_in_a_simulation(unicycle, scene):
    _, filt, x, _ = scene
    bad = x.clone()
    bad[1, 0] = torch.nan
    raises(NonFiniteError, lambda: simulate(unicycle, filt, bad, 0.2, 5), "circle", "NaN", "nan")


# --- relative degree, c_j, K -------------------------------------------------------------------------------

def test_declared_relative_degree_too_high_in_a_study(tmp_path):
    message = study_error(tmp_path, "K = [1.0, 6.0]", "c = [1.0, 1.0, 1.0]\nrelative_degree = 3")
    assert "barriers[0]" in message and "declares relative degree 3" in message and "detected 2" in message


def test_declared_relative_degree_not_an_integer(unicycle, circle):
    raises(RelativeDegreeError, lambda: HOCBF(circle, unicycle, relative_degree=2.0), "integer >= 1", "2.0")


def test_barrier_without_relative_degree(unicycle):
    class Constant(Barrier):
        def h(self, x, t):
            return torch.ones_like(x[:, 0])

    raises(RelativeDegreeError, lambda: HOCBF(Constant(), unicycle, c=1.0), "Constant", "no relative degree")


def test_negative_constant_in_a_study(tmp_path):
    message = study_error(tmp_path, "K = [1.0, 6.0]", "c = [1.0, -2.0]")
    assert "barriers[0]" in message and "c_j must be > 0" in message and "-2.0" in message


def test_infinite_constant(unicycle, circle):
    raises(ConfigError, lambda: HOCBF(circle, unicycle, c=[1.0, math.inf]), "c_j must be > 0 and finite", "inf")


def test_non_hurwitz_gain_in_a_study(tmp_path):
    message = study_error(tmp_path, "K = [1.0, 6.0]", "K = [-1.0, 2.0]")
    assert "barriers[0]" in message and "not Hurwitz" in message


def test_nan_gain(unicycle, circle):
    raises(ConfigError, lambda: HOCBF.exponential(circle, unicycle, K=[math.nan, 6.0]), "ECBF gain K", "finite")


def test_gain_of_the_wrong_length_names_the_gain(unicycle, circle):
    raises(ConfigError, lambda: HOCBF.exponential(circle, unicycle, K=[1.0, 3.0, 3.0]), "K has 3 entries",
           "relative degree 2")


# --- an empty start region -------------------------------------------------------------------------------

def test_start_box_with_low_above_high(tmp_path):
    message = study_error(tmp_path, "high = [-1.5, -1.5]", "high = [-1.5, -3.0]")
    assert "sampler.low: must be <= high" in message


def test_zero_size_start_box(tmp_path):
    message = study_error(tmp_path, "high = [-1.5, -1.5]", "high = [-1.5, -2.5]")
    assert "sampler.high" in message and "zero width in entry 1" in message and 'kind = "fixed"' in message


def test_empty_list_of_starts(tmp_path):
    message = study_error(tmp_path, 'low = [-2.5, -2.5]\nhigh = [-1.5, -1.5]\nheading = "goal"',
                          'kind = "list"\nstates = []')
    assert "sampler.states" in message and "at least one state" in message


def test_start_of_the_wrong_dimension(tmp_path):
    message = study_error(tmp_path, 'low = [-2.5, -2.5]\nhigh = [-1.5, -1.5]\nheading = "goal"',
                          'kind = "fixed"\nstate = [-2.0, -2.0]')
    assert "sampler.state" in message and "3 entries" in message


# --- robot logs ------------------------------------------------------------------------------------------

def log_file(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "log.csv"
    path.write_text(text)
    return path


GOOD_LOG = "t,x0,x1,x2,u0\n0.0,-2,-2,0.7,0\n0.2,-1.98,-1.98,0.7,0.1\n0.4,-1.96,-1.96,0.72,0.1\n"


def test_log_file_missing_a_column(tmp_path, unicycle):
    path = log_file(tmp_path, GOOD_LOG.replace(",u0", ",w"))
    raises(LogError, lambda: hocbf.learning.read_log(path, unicycle), str(path), "['u0']", "control=")


def test_log_file_with_repeated_time(tmp_path, unicycle):
    path = log_file(tmp_path, GOOD_LOG.replace("0.4,", "0.2,"))
    raises(LogError, lambda: hocbf.learning.read_log(path, unicycle), "row 2 column 't'", "repeats")


def test_log_file_with_decreasing_time(tmp_path, unicycle):
    path = log_file(tmp_path, GOOD_LOG.replace("0.4,", "0.1,"))
    raises(LogError, lambda: hocbf.learning.read_log(path, unicycle), "row 2 column 't'", "goes back")


def test_log_file_with_an_empty_cell(tmp_path, unicycle):
    path = log_file(tmp_path, GOOD_LOG.replace("-1.98,-1.98", "-1.98,"))
    raises(LogError, lambda: hocbf.learning.read_log(path, unicycle), "row 1 column 'x1'", "nan")


def test_log_without_rows(tmp_path, unicycle):
    path = log_file(tmp_path, "t,x0,x1,x2,u0,run\n")
    raises(LogError, lambda: hocbf.learning.read_log(path, unicycle), str(path), "no rows")


def test_log_with_a_repeated_column(unicycle):
    log = pd.DataFrame([[0.0, 1, 1, 1, 0, 0], [0.2, 1, 1, 1, 0, 0]], columns=["t", "x0", "x0", "x1", "x2", "u0"])
    raises(LogError, lambda: hocbf.learning.read_log(log, unicycle), "['x0']", "more than once")


def test_log_row_without_a_run_label(tmp_path, unicycle):
    path = log_file(tmp_path, "run," + GOOD_LOG.replace("\n0.2", "\n,0.2").replace("\n0", "\na,0", 1)
                    .replace("\n0.4", "\na,0.4"))
    raises(LogError, lambda: hocbf.learning.read_log(path, unicycle), "row 1 column 'run'", "no run label")


def test_log_of_the_wrong_type(unicycle):
    raises(LogError, lambda: hocbf.learning.read_log(np.zeros((3, 5)), unicycle), "DataFrame", "ndarray")


# --- checkpoints: truncated or foreign ones are refused, never unpickled ----------------------------------

class _Payload:
    """A pickle that, if ever unpickled, leaves a file behind."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (Path.touch, (Path(self.marker),))


@pytest.fixture
def checkpoint_cbf(unicycle, circle):
    return HOCBF.exponential(circle, unicycle, K=[1, 6])


@pytest.mark.filterwarnings("ignore:Detected pickle protocol:UserWarning")
def test_checkpoint_that_would_run_code_is_never_unpickled(tmp_path, checkpoint_cbf):
    from hocbf.learning import load_residuals

    marker = tmp_path / "executed"
    path = tmp_path / "evil.pt"
    torch.save({"format": "hocbf.residuals", "version": 1, "entries": [_Payload(marker)]}, path)
    assert not marker.exists()
    raises(CheckpointError, lambda: load_residuals(path, [checkpoint_cbf]), str(path), "not a readable")
    assert not marker.exists()
    path.write_bytes(pickle.dumps(_Payload(marker)))  # a bare pickle, not even torch's zip
    raises(CheckpointError, lambda: load_residuals(path, [checkpoint_cbf]), "not a readable")
    assert not marker.exists()


def test_checkpoint_cut_at_any_length(tmp_path, checkpoint_cbf):
    from hocbf.learning import MLPResidual, load_residuals, save_residuals

    model = MLPResidual.for_hocbf(checkpoint_cbf, hidden=(4,))
    whole = save_residuals(tmp_path / "whole.pt", [model]).read_bytes()
    cut = tmp_path / "cut.pt"
    for n in sorted({0, 1, 64, len(whole) // 3, len(whole) // 2, len(whole) - 100, len(whole) - 1}):
        cut.write_bytes(whole[:n])
        raises(CheckpointError, lambda: load_residuals(cut, [checkpoint_cbf]), str(cut))


def test_lightning_checkpoint_is_foreign(tmp_path, checkpoint_cbf):
    from hocbf.learning import MLPResidual, load_residuals

    path = tmp_path / "epoch=3.ckpt"
    state = MLPResidual.for_hocbf(checkpoint_cbf, hidden=(4,)).state_dict()
    torch.save({"epoch": 3, "global_step": 10, "pytorch-lightning_version": "2.4.0", "state_dict": state}, path)
    raises(CheckpointError, lambda: load_residuals(path, [checkpoint_cbf]), "not a hocbf residual checkpoint",
           "'hocbf.residuals'")


def test_checkpoint_with_a_damaged_config(tmp_path, checkpoint_cbf):
    from hocbf.learning import load_residuals

    path = tmp_path / "damaged.pt"
    torch.save({"format": "hocbf.residuals", "version": 1,
                "entries": [{"config": json.dumps({"relative_degree": 2}), "state_dict": {}}]}, path)
    raises(CheckpointError, lambda: load_residuals(path, [checkpoint_cbf]), "damaged", "residual 0", "control_dim")


def test_checkpoint_of_a_newer_format(tmp_path, checkpoint_cbf):
    from hocbf.learning import load_residuals

    path = tmp_path / "v2.pt"
    torch.save({"format": "hocbf.residuals", "version": 2, "entries": []}, path)
    raises(CheckpointError, lambda: load_residuals(path, [checkpoint_cbf]), "version 2", "reads 1")


# --- the output folder ------------------------------------------------------------------------------------

def small_study(tmp_path: Path) -> Path:
    path = tmp_path / "study.toml"
    path.write_text(STUDY)
    return path


def test_output_folder_under_a_regular_file(tmp_path):
    (tmp_path / "file.txt").write_text("not a folder")
    out = tmp_path / "file.txt" / "sub"
    study = Study.from_file(small_study(tmp_path))
    raises(ConfigError, lambda: study.run(out, progress=False), str(out), "not a writable folder", "--out")


def test_output_folder_that_is_a_file(tmp_path):
    out = tmp_path / "results"
    out.write_text("a file where the folder should be")
    study = Study.from_file(small_study(tmp_path))
    raises(ConfigError, lambda: study.run(out, progress=False), str(out), "not a writable folder")
    assert out.read_text() == "a file where the folder should be"


def test_unwritable_output_folder_from_the_command_line(tmp_path, capsys):
    from hocbf.cli import main

    (tmp_path / "file.txt").write_text("")
    out = tmp_path / "file.txt" / "sub"
    assert main(["run", str(small_study(tmp_path)), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and str(out) in err and len(err.strip().splitlines()) == 1


def test_damaged_results_table_under_resume(tmp_path):
    study = Study.from_file(small_study(tmp_path))
    out = tmp_path / "out"
    study.run(out, progress=False)
    (out / "results.parquet").write_bytes(b"PAR1 not really")
    raises(ConfigError, lambda: study.run(out, resume=True, progress=False), "results.parquet", "not a readable",
           "delete it")


def test_study_file_that_is_not_text(tmp_path):
    path = tmp_path / "study.toml"
    path.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00")
    raises(ConfigError, lambda: load_study(path), str(path), "not UTF-8")


def test_study_file_that_is_a_folder(tmp_path):
    raises(ConfigError, lambda: load_study(tmp_path), str(tmp_path), "cannot be read")



# --- issue 14: for_initial_set, class-K alphas, c -----------------------------------------------------------

START = torch.tensor([[3.0, 0.0, 0.0], [0.0, 3.0, 1.0]], dtype=F64)


@pytest.mark.parametrize("margin", [-1, 0, 0.0, math.nan, math.inf, "0.1", True])
def test_for_initial_set_margin_that_is_not_positive(unicycle, circle, margin):
    """margin = -1 gave c < 0 (the filter collided); margin = 0 gave c = inf and a misleading error."""
    raises(ConfigError, lambda: HOCBF.for_initial_set(circle, unicycle, "linear", START, margin=margin),
           "for_initial_set(circle)", "margin must be a finite number > 0", repr(margin))


@pytest.mark.parametrize("x0, kind, words", [
    ([[3.0, 0.0, 0.0]], ConfigError, ["x0 must be a torch tensor", "list"]),
    (torch.zeros(3, dtype=F64), ShapeError, ["(B >= 1, 3)", "(3,)"]),
    (torch.zeros(2, 2, dtype=F64), ShapeError, ["(2, 2)"]),
    (torch.zeros(0, 3, dtype=F64), ShapeError, ["(0, 3)"]),
    (torch.tensor([[3, 0, 0]]), ConfigError, ["floating point", "torch.int64"]),
    (torch.tensor([[math.nan, 3.0, 0.0]], dtype=F64), NonFiniteError, ["start 0", "NaN/inf"]),
    (torch.tensor([[3.0, 0.0, 0.0], [1e200, 0.0, 0.0]], dtype=F64), NonFiniteError, ["start 1", "NaN/inf"])])
def test_for_initial_set_bad_starts(unicycle, circle, x0, kind, words):
    """A start of 1e200 gave h = inf and a NaN bound that max(0, nan) turned into c = margin, silently."""
    raises(kind, lambda: HOCBF.for_initial_set(circle, unicycle, "linear", x0), "for_initial_set(circle)", *words)


def test_for_initial_set_controller_of_the_wrong_shape(unicycle, circle):
    raises(ShapeError, lambda: HOCBF.for_initial_set(circle, unicycle, "linear", START,
                                                     controller=lambda x, t: torch.zeros(len(x))),
           "controller(x0, t) returned (2,)", "(2, 1)")


def test_for_initial_set_puts_every_start_inside_every_set(unicycle, circle):
    cbf = HOCBF.for_initial_set(circle, unicycle, "linear", START, margin=0.05)
    assert all(0.05 <= c < math.inf for c in cbf.c)
    assert bool((cbf.psi(START, torch.zeros(2, dtype=F64)) > 0).all())


@pytest.mark.parametrize("alpha, words", [
    (lambda s: s + 1.0, ["alpha(0) = 1", "must be 0"]),
    (lambda s: -s, ["increase strictly", "alpha(-10) = 10"]),
    (lambda s: s.clamp(min=0.0), ["increase strictly"]),
    (lambda s: torch.sin(s), ["increase strictly"]),
    (lambda s: s.sum(), ["elementwise", "()"]),
    (lambda s: torch.log(s), ["NaN/inf"])])
def test_alpha_that_is_not_class_k(unicycle, circle, alpha, words):
    """A non-class-K alpha was accepted: the chain's sets then mean nothing (the test: α(0) = 0, increasing)."""
    raises(ConfigError, lambda: HOCBF(circle, unicycle, alphas=["linear", alpha], c=1.0),
           "HOCBF alphas[1] of circle", *words)


def test_class_k_functions_pass_the_check(unicycle, circle):
    from hocbf.class_k import Power

    for alphas in ("linear", "cubic", Power(2.5), torch.tanh, lambda s: s + s**3, ["linear", torch.atan]):
        assert HOCBF(circle, unicycle, alphas=alphas, c=2.0).relative_degree == 2


@pytest.mark.parametrize("c", ["16", ["1", 2.0], [True, 1.0]])
def test_chain_constants_given_as_text_or_booleans(unicycle, circle, c):
    raises(ConfigError, lambda: HOCBF(circle, unicycle, c=c), "HOCBF constants c must be numbers")


def test_plain_function_controller_is_wrapped(unicycle, scene):
    from hocbf.controller import FunctionController, as_controller

    cbf, filt, x, t = scene
    ctrl = as_controller(lambda x, t: x[:, 2:3].numpy() * 0.0)  # array-likes become tensors of x's dtype
    assert isinstance(ctrl, FunctionController) and ctrl.name == "<lambda>"
    u = SafetyFilter(unicycle, [cbf], ctrl)(x, t)
    assert u.shape == (2, 1) and u.dtype == F64
    assert as_controller(filt.controller) is filt.controller
    raises(ShapeError, lambda: SafetyFilter(unicycle, [cbf], as_controller(lambda x, t: torch.zeros(len(x))))(x, t),
           "controller <lambda> returned (2,)", "(2, 1)")


@pytest.mark.parametrize("bad, words", [("go-to-goal", ["is a name", "make_controller('go-to-goal'"]),
                                        (3.0, ["function (x, t) -> u", "float"])])
def test_controller_that_is_not_callable(bad, words):
    from hocbf.controller import as_controller

    raises(ConfigError, lambda: as_controller(bad), *words)


def test_function_controller_that_fails_is_named(unicycle, scene):
    from hocbf.controller import as_controller

    def policy(x, t):
        return x @ torch.ones(5, 1, dtype=x.dtype)

    cbf, filt, x, t = scene
    raises(ConfigError, lambda: as_controller(policy)(x, t), "controller policy(x, t) failed", "(2, 3)")
    raises(ConfigError, lambda: as_controller(lambda x, t: object())(x, t), "must return a tensor", "object")


def test_ecbf_gain_as_a_string_is_refused(unicycle, circle):
    """``K = "16"`` once read as ``[1, 6]``."""
    from hocbf import HOCBF

    for K in ("16", ["1", "6"], [True, 6.0]):
        with pytest.raises(hocbf.ConfigError, match="list of numbers"):
            HOCBF.exponential(circle, unicycle, K=K)
    assert HOCBF.exponential(circle, unicycle, K=(1, 6)).c == pytest.approx([5.828427, 0.171573], rel=1e-5)

"""Third-round audit: every backend's ``u`` lies in the input box exactly, with the violations of that ``u``; a cached
kernel without the symbols its source defines is rebuilt (a fresh build without them is a `BuildError`)."""
from __future__ import annotations

import ctypes
import os
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

import hocbf
from hocbf import HOCBF, SafetyFilter
from hocbf.fastpath import cbuild, dense_qp
from hocbf.qp import OPTIMAL, QPProblem, violation

F64 = torch.float64
#: 20 rows on 2 inputs (more than 16: the numpy solvers' box then misses by up to ~1e-10)
B, Q, M = 200, 20, 2
SOURCE = "double twice(double x) { return 2.0 * x; }\n"
#: a valid library that is not the kernel: it has no ``twice``
OTHER = "double other(double x) { return 3.0 * x; }\n"


def box_problem(seed: int) -> QPProblem:
    """Random rows, ``k`` far outside the box ``[-1, 1]²`` (so that it binds): feasible and infeasible states."""
    rng = np.random.default_rng(seed)
    A = torch.as_tensor(rng.normal(size=(B, Q, M)), dtype=F64)
    b = torch.as_tensor(rng.normal(size=(B, Q)) + rng.uniform(-3.0, 1.0, size=(B, 1)), dtype=F64)
    k = torch.as_tensor(rng.normal(size=(B, M)) * 3, dtype=F64)
    return QPProblem(k, A, b, -torch.ones(B, M, dtype=F64), torch.ones(B, M, dtype=F64))


def assert_in_box_with_its_violations(problem: QPProblem, u: torch.Tensor, status: torch.Tensor,
                                      reported: torch.Tensor) -> None:
    """``lb <= u <= ub`` exactly; the reported violations are those of ``u`` (0 where OPTIMAL, to rounding)."""
    lb, ub = problem.bounds()
    assert bool(((lb <= u) & (u <= ub)).all()), float(torch.maximum(u - ub, lb - u).max())
    assert bool((u == lb).any() | (u == ub).any())  # the box binds
    at_u = violation(problem, u)
    relaxed = status != OPTIMAL
    assert bool(relaxed.any()) and bool((~relaxed).any())
    assert torch.equal(reported[relaxed], at_u[relaxed])
    assert bool((reported[~relaxed] == 0).all()) and float(at_u[~relaxed].max()) < 1e-8


@pytest.mark.parametrize("solver", ["daqp", "piqp"])
@pytest.mark.parametrize("seed", [0, 2])
def test_a_numpy_backend_returns_u_inside_the_box_with_its_violations(solver, seed):
    problem = box_problem(seed)
    result = hocbf.make_solver(solver)(problem)
    assert_in_box_with_its_violations(problem, result.u, result.status, result.violation)


@pytest.mark.parametrize("solver", ["daqp", "piqp"])
def test_the_filter_with_20_rows_keeps_u_inside_the_box(solver):
    rng = np.random.default_rng(1)
    system = hocbf.make_system("double-integrator")  # box [-1, 1]²
    cbfs = [HOCBF.exponential(hocbf.make_barrier("circle", center=tuple(rng.uniform(-3, 3, 2)), radius=0.3),
                              system, K=[1.0, 2.0]) for _ in range(Q)]
    n = 300
    x = torch.as_tensor(np.c_[rng.uniform(-3, 3, (n, 2)), rng.normal(size=(n, 2)) * 2], dtype=F64)
    k = torch.as_tensor(rng.normal(size=(n, 2)) * 5, dtype=F64)
    out = SafetyFilter(system, cbfs, None, solver=solver, fast=False).filter(x, torch.zeros(n, dtype=F64),
                                                                            u_nominal=k)
    lb, ub = (torch.as_tensor(v, dtype=F64).expand(n, M) for v in system.control_bounds)
    problem = QPProblem(k, out.a, out.b, lb, ub)
    assert_in_box_with_its_violations(problem, out.u, out.status, out.slack)


# --- the kernel cache: a library without the symbols its source defines ---------------------------------------

needs_cc = pytest.mark.skipif(cbuild.compiler() is None, reason="no C compiler")


@pytest.fixture
def cache(monkeypatch, tmp_path) -> Path:
    monkeypatch.setattr(cbuild, "_loaded", {})
    monkeypatch.setattr(cbuild, "_fallback", [])
    monkeypatch.setenv("HOCBF_CACHE_DIR", str(tmp_path / "kernels"))
    return tmp_path / "kernels"


def twice(lib: ctypes.CDLL, x: float) -> float:
    fn = lib.twice
    fn.restype, fn.argtypes = ctypes.c_double, [ctypes.c_double]
    return fn(x)


def plant_other(lib: Path, tmp_path: Path) -> None:
    """Replace ``lib`` by a valid library without the kernel's symbols, with a matching record of this user."""
    src, other = tmp_path / "other.c", tmp_path / "other.so"
    src.write_text(OTHER)
    assert os.system(f"{cbuild.compiler()} -shared -fPIC -o {other} {src}") == 0
    lib.unlink()
    lib.write_bytes(other.read_bytes())
    os.chmod(lib, 0o700)
    record = lib.with_name(lib.name + ".sha256")
    record.write_text(cbuild._sha256(lib) + "\n")
    os.chmod(record, 0o600)


@needs_cc
def test_a_cached_library_without_the_symbol_is_rebuilt_with_a_named_warning(cache, tmp_path, monkeypatch):
    cbuild.build(SOURCE)
    lib = cache / f"k{cbuild.cache_key(SOURCE, cbuild.compiler())}.so"
    plant_other(lib, tmp_path)
    assert cbuild.untrusted(lib) is None  # its record matches: only the symbol check catches it
    monkeypatch.setattr(cbuild, "_loaded", {})
    with pytest.warns(cbuild.CacheWarning, match=rf"{lib.name} is not loaded: it has no symbol twice.*rebuilding"):
        assert twice(cbuild.build(SOURCE), 1.5) == 3.0
    assert cbuild.untrusted(lib) is None
    monkeypatch.setattr(cbuild, "_loaded", {})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert twice(cbuild.build(SOURCE), 2.0) == 4.0  # the rebuilt kernel: loaded quietly


@needs_cc
def test_a_step_kernel_without_hocbf_step_is_rebuilt_not_an_attribute_error(cache, tmp_path, monkeypatch):
    """The audit's reproduction: the filter's cached kernel replaced by another library, record and all."""
    system = hocbf.make_system("unicycle")
    cbf = HOCBF.exponential(hocbf.make_barrier("circle", radius=1.5), system, K=[1.0, 6.0])
    controller = hocbf.make_controller("go-to-goal", system=system, goal=(2.5, 2.5))
    x, t = torch.tensor([[-2.0, -2.0, 0.7]], dtype=F64), torch.zeros(1, dtype=F64)
    first = SafetyFilter(system, [cbf], controller, fast=True)
    want = first.filter(x, t).u
    assert first.compiled() is not None
    (lib,) = cache.glob("k*.so")
    plant_other(lib, tmp_path)
    monkeypatch.setattr(cbuild, "_loaded", {})
    again = SafetyFilter(system, [cbf], controller, fast=True)
    with pytest.warns(cbuild.CacheWarning, match=r"is not loaded: it has no symbol .*hocbf_step.*rebuilding"):
        got = again.filter(x, t).u
    assert again.compiled() is not None and torch.equal(got, want)
    assert cbuild.untrusted(lib) is None


@needs_cc
@pytest.mark.parametrize("how", ["hidden by the source", "asked by the caller"])
def test_a_fresh_build_without_the_symbol_is_a_build_error_naming_it(cache, how):
    if how == "hidden by the source":
        source, symbols, name = '__attribute__((visibility("hidden")))\n' + SOURCE, None, "twice"
    else:
        source, symbols, name = SOURCE, ("twice", "hocbf_missing"), "hocbf_missing"
    with pytest.raises(cbuild.BuildError, match=rf"has no symbol {name}\b"):
        cbuild.build(source, symbols) if symbols else twice(cbuild.build(source), 1.0)
    assert not list(cache.glob("k*.so*"))  # nothing cached: the next call builds again


def test_exported_names_the_functions_a_source_defines_with_external_linkage():
    assert cbuild.exported(SOURCE) == ("twice",)
    assert cbuild.exported(dense_qp.BATCH_C) == ("hocbf_dense_qp_batch",)
    source = ("/* int commented(void) { */\nstatic int hidden(void) { return 0; }\nstatic inline int also(void) {\n"
              "  return 1; }\n#define MACRO(x) int macro(x) { \\\n  return 0; }\nint64_t\nshown(int a,\n      int b) {\n"
              "  if (a) {\n    return b;\n  }\n  return 0;\n}\ndouble *pointer(void) { return 0; }\n")
    assert cbuild.exported(source) == ("shown", "pointer")

"""Vector barriers (``h: (B, q)``): q HOCBF rows equal to q scalar barriers, named rows, bad shapes named."""
from __future__ import annotations

import tomllib
import warnings
from pathlib import Path

import pytest
import torch

import hocbf
from hocbf import HOCBF, Barrier, ConfigError, RelativeDegreeError, SafetyFilter, ShapeError, System
from hocbf_plugins.box import Box

ROOT = Path(__file__).resolve().parents[1]


class DI3(System):
    """A 3-D double integrator: ``p' = v``, ``v' = u`` (6 states, 3 inputs)."""

    state_dim, control_dim = 6, 3
    control_bounds = ((-2.0, -2.0, -2.0), (2.0, 2.0, 2.0))

    def f(self, x, t):
        return torch.cat([x[:, 3:], torch.zeros_like(x[:, 3:])], 1)

    def g(self, x, t):
        eye = torch.eye(3, dtype=x.dtype, device=x.device).expand(x.shape[0], 3, 3)
        return torch.cat([torch.zeros_like(eye), eye], 1)


class Toward(hocbf.Controller):
    """A PD law toward (3, -3, 0.5): it pushes the box's faces."""

    def __call__(self, x, t):
        goal = torch.tensor([3.0, -3.0, 0.5], dtype=x.dtype)
        return -2.0 * (x[:, :3] - goal) - x[:, 3:]


class Mixed(Barrier):
    """Three nonlinear, time-varying rows of relative degree 2 on `DI3`."""

    labels = ("ball", "slab", "wave")

    def h(self, x, t):
        p = x[:, :3]
        ball = 4.0 - (p * p).sum(-1)
        slab = 1.5 - p[:, 0] - 0.3 * torch.sin(p[:, 1]) + 0.1 * t
        wave = p[:, 2] + 1.0 + 0.2 * torch.cos(p[:, 0] * p[:, 1])
        return torch.stack([ball, slab, wave], 1)


class Row(Barrier):
    """Row ``i`` of a vector barrier as a scalar barrier."""

    def __init__(self, vector: Barrier, i: int) -> None:
        super().__init__()
        self.vector, self.i = vector, i

    def h(self, x, t):
        return self.vector.h(x, t)[:, self.i]


def states(B: int = 40, seed: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    x = 0.6 * torch.randn(B, 6, generator=gen, dtype=torch.float64)
    return x, torch.rand(B, generator=gen, dtype=torch.float64)


def split_filter(system, vector, alphas, cs, fast):
    """The vector barrier's rows as separate scalar HOCBFs (row i with ``alphas[i]``, ``cs[i]``)."""
    q = len(cs)
    cbfs = [HOCBF(Row(vector, i), system, alphas=alphas[i], c=cs[i]) for i in range(q)]
    return SafetyFilter(system, cbfs, Toward(), fast=fast)


@pytest.mark.parametrize("fast", [False, True])
@pytest.mark.parametrize("per_row", [False, True])
def test_vector_barrier_equals_its_rows_as_scalar_barriers(fast, per_row):
    system, vector = DI3(), Mixed()
    if per_row:
        alphas, cs = [["linear"], ["cubic", "linear"], ["linear"]], [[1.0, 2.0], [0.5], [3.0, 0.7]]
        cbf = HOCBF(vector, system, alphas=alphas, c=cs)
    else:
        alphas, cs = [["cubic", "linear"]] * 3, [[1.5, 0.8]] * 3
        cbf = HOCBF(vector, system, alphas=["cubic", "linear"], c=[1.5, 0.8])
    split = split_filter(system, vector, [a if len(a) == 2 else a * 2 for a in alphas],
                         [c if len(c) == 2 else c * 2 for c in cs], fast)
    whole = SafetyFilter(system, [cbf], Toward(), fast=fast)
    x, t = states()
    got, want = whole.filter(x, t), split.filter(x, t)
    for name in ("a", "b", "h", "u", "u_nominal"):
        assert torch.allclose(getattr(got, name), getattr(want, name), atol=1e-12, rtol=0), name
    assert got.a.shape == (40, 3, 3)
    assert bool((got.status == want.status).all())
    # the rows are active somewhere: the filter changes the nominal input
    assert float((got.u - got.u_nominal).abs().max()) > 1e-3
    if fast:
        assert whole.describe().startswith("rows: generated"), whole.describe()
    # HOCBF.constraint of a vector barrier: (B, q, m), (B, q)
    a, b = cbf.constraint(x, t)
    assert a.shape == (40, 3, 3) and b.shape == (40, 3)
    assert torch.allclose(a, got.a, atol=1e-12, rtol=0) and torch.allclose(b, got.b, atol=1e-12, rtol=0)
    assert cbf.psi(x, t).shape == (40, 3, 2)


def test_vector_stacks_with_scalar_barriers_in_order():
    system, vector = DI3(), Mixed()
    ball = Row(vector, 0)
    filt = SafetyFilter(system, [HOCBF(ball, system), HOCBF(vector, system, c=2.0)], Toward(), fast=False)
    assert filt.row_names == ["Row", "Mixed[ball]", "Mixed[slab]", "Mixed[wave]"]
    x, t = states(8)
    A, b, h = filt.constraints(x, t)
    assert A.shape == (8, 4, 3) and b.shape == (8, 4) and h.shape == (8, 4)
    assert torch.allclose(h[:, 0], h[:, 1], atol=0, rtol=0)
    assert torch.allclose(h[:, 1:], vector.h(x, t), atol=1e-15, rtol=0)
    assert "4 constraint rows" in filt.solver_reason


def test_for_initial_set_picks_each_rows_constants():
    system, vector = DI3(), Mixed()
    x0, _ = states(16, seed=5)
    x0 = 0.3 * x0
    whole = HOCBF.for_initial_set(vector, system, "linear", x0, margin=0.1)
    for i in range(3):
        alone = HOCBF.for_initial_set(Row(vector, i), system, "linear", x0, margin=0.1)
        assert [cj[i] for cj in whole.c] == pytest.approx(alone.c, abs=1e-12)
    assert bool((whole.psi(x0, torch.zeros(16, dtype=torch.float64)) > 0).all())


def test_box_in_3d_runs_on_the_default_filter_and_equals_daqp():
    system = DI3()
    box = Box(position=(0, 1, 2), low=-1.0, high=(1.0, 1.0, 0.8))
    assert box.labels == ["x[0]>=-1", "x[0]<=1", "x[1]>=-1", "x[1]<=1", "x[2]>=-1", "x[2]<=0.8"]
    cbf = HOCBF(box, system, c=[2.0, 2.0])
    assert cbf.relative_degree == 2 and cbf.rows == 6
    filt = SafetyFilter(system, cbf, Toward())
    assert "active-set" in filt.solver_reason
    x, t = states(200)
    x[:, :3], x[:, 3:] = x[:, :3].clamp(-0.7, 0.7), 0.25 * x[:, 3:]
    res = filt.filter(x, t)
    assert bool((res.status == hocbf.qp.OPTIMAL).all())
    ref = SafetyFilter(system, cbf, Toward(), solver="daqp", fast=False).filter(x, t)
    assert torch.allclose(res.u, ref.u, atol=1e-6, rtol=0)
    lhs = (res.a * res.u[:, None]).sum(-1) - res.b
    assert float(lhs.min()) > -1e-9 and float(res.u.abs().max()) <= 2.0 + 1e-12
    assert float((res.u - res.u_nominal).abs().max()) > 0.1  # faces are pushed
    traj = hocbf.simulate(system, filt, x[:20], dt=0.02, steps=100, check_start=False)
    assert traj.h.shape == (20, 101, 6) and traj.h_names == tuple(f"Box[{v}]" for v in box.labels)
    assert float(traj.min_h.min()) > -1e-6
    torch.testing.assert_close(traj.h[:, -1], box.h(traj.x[:, -1], traj.t[-1].expand(20)))


def test_box_rows_and_names():
    box = Box(position=(1, 3), low=(None, -2.0), high=(0.5, None), names=("py", "vy"))
    assert box.labels == ["py<=0.5", "vy>=-2"]
    x = torch.tensor([[0.0, 0.2, 0.0, -1.0]], dtype=torch.float64)
    assert box.h(x, torch.zeros(1)).tolist() == [[0.3, 1.0]]
    with pytest.raises(ConfigError, match="low < high"):
        Box(position=(0,), low=1.0, high=1.0)
    with pytest.raises(ConfigError, match="box low must be one number or 2"):
        Box(position=(0, 1), low=(0.0, 1.0, 2.0))
    with pytest.raises(ConfigError, match="no finite bound"):
        Box(position=(0,), low=None, high=None)


def test_box_is_registered_as_a_barrier_plugin():
    eps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["entry-points"]["hocbf.barriers"]
    assert eps["box"] == "hocbf_plugins.box:Box"


def test_labels_name_rows_in_the_start_warning():
    system = DI3()
    cbf = HOCBF(Box(position=(0, 1, 2), low=-1.0, high=1.0), system, c=1.0)
    filt = SafetyFilter(system, cbf, Toward(), fast=False)
    x0 = torch.zeros(2, 6, dtype=torch.float64)
    x0[1, 4] = 5.0  # fast toward the face y = 1: psi_1 of that row only is negative
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        filt.check_start(x0, torch.zeros(2, dtype=torch.float64))
    messages = [str(w.message) for w in caught]
    assert len(messages) == 1 and "Box[x[1]<=1]" in messages[0] and "start 1" in messages[0], messages


def test_rows_are_named_by_index_without_labels():
    class Two(Barrier):
        def h(self, x, t):
            return torch.stack([1.0 - x[:, 0], 1.0 + x[:, 0]], 1)

    cbf = HOCBF(Two(), DI3())
    assert cbf.row_names == ["Two[0]", "Two[1]"]


class Shaped(Barrier):
    """``h`` of the shape ``shape(B)`` (or that changes after set-up)."""

    def __init__(self, shape, later=None, labels=None):
        super().__init__()
        self.shape, self.later, self.switched = shape, later, False
        self.labels = labels

    def h(self, x, t):
        shape = self.later if self.switched else self.shape
        cols = 1.0 - x[:, :1] ** 2 - torch.arange(6, dtype=x.dtype) * 0.1
        return cols[:, :shape[1]].reshape(x.shape[0], *shape[1:]) if len(shape) > 1 else cols[:, 0]


def test_vector_of_the_wrong_shape_is_named():
    with pytest.raises(ShapeError, match=r"Shaped\.h\(x, t\).*returned \(64, 3, 1\), expected \(64,\) or \(B, q\)"):
        HOCBF(Shaped((None, 3, 1)), DI3())


def test_vector_changing_rows_is_named():
    cbf = HOCBF(Shaped((None, 3), later=(None, 2)), DI3())
    x, t = states(4)
    assert cbf.constraint(x, t)[1].shape == (4, 3)
    cbf.barrier.switched = True
    with pytest.raises(ShapeError, match=r"Shaped\.h\(x, t\) changed shape: it returned \(B, 3\) at set-up and now \(4, 2\)"):
        cbf.constraint(x, t)


def test_labels_of_the_wrong_length_are_named():
    with pytest.raises(ConfigError, match=r"Shaped\.labels must be 3 strings, one per row.*\['a', 'b'\]"):
        HOCBF(Shaped((None, 3), labels=("a", "b")), DI3())
    with pytest.raises(ConfigError, match=r"Shaped\.labels must be None strings.*scalar h"):
        HOCBF(Shaped((None,), labels=("a",)), DI3())


def test_rows_of_different_relative_degree_are_named():
    class Uneven(Barrier):
        labels = ("pos", "vel")

        def h(self, x, t):
            return torch.stack([1.0 - x[:, 0], 1.0 - x[:, 3]], 1)

    with pytest.raises(RelativeDegreeError, match=r"Uneven\[pos\]: 2, Uneven\[vel\]: 1"):
        HOCBF(Uneven(), DI3())


def test_per_row_constants_of_the_wrong_count_are_named():
    with pytest.raises(ConfigError, match="c per row needs 3 entries"):
        HOCBF(Mixed(), DI3(), c=[[1.0], [2.0]])


def test_residual_on_a_vector_barrier_is_refused():
    system = DI3()
    cbf = HOCBF(Mixed(), system)
    with pytest.raises(ConfigError, match="vector barrier Mixed"):
        SafetyFilter(system, cbf, Toward(), residuals=[hocbf.ZeroResidual(2, 3)])


def test_one_row_vector_barrier_needs_labels():
    with pytest.raises(ShapeError, match=r"returned \(64, 1\), expected \(64,\) or \(B, q\).*declare labels"):
        HOCBF(Shaped((None, 1)), DI3())
    cbf = HOCBF(Box(position=(2,), low=None, high=0.8), DI3())
    assert cbf.row_names == ["Box[x[2]<=0.8]"] and cbf.constraint(*states(5))[0].shape == (5, 1, 3)


@pytest.mark.parametrize("K", [[2.0, 3.0], [2.0, 1.0]])  # real poles, then complex ones (the ECBF row as is)
def test_exponential_vector_barrier_equals_its_rows(K):
    system, vector = DI3(), Mixed()
    whole = HOCBF.exponential(vector, system, K)
    x, t = states(12)
    a, b = whole.constraint(x, t)
    for i in range(3):
        ai, bi = HOCBF.exponential(Row(vector, i), system, K).constraint(x, t)
        assert torch.allclose(a[:, i], ai, atol=1e-12, rtol=0) and torch.allclose(b[:, i], bi, atol=1e-12, rtol=0)


class Masked(Barrier):
    """Branches by `torch.where`; untraceable: rows written into a fresh buffer, one under a boolean mask
    (autodiff takes those; the fast path falls back on them, for scalar barriers as well)."""

    labels = ("ball", "slab", "wave")

    def __init__(self, traceable: bool = True) -> None:
        super().__init__()
        self.traceable = traceable

    def h(self, x, t):
        near = x[:, 0] > 0
        ball = 4.0 - (x[:, :3] ** 2).sum(-1)
        slab = torch.where(near, 1.5 - x[:, 0] - 0.2 * x[:, 0] ** 2, 1.5 - x[:, 0])
        wave = torch.where(x[:, 2] > 0, x[:, 2] + 1.0, 1.0 + x[:, 2] - 0.1 * x[:, 2] ** 3)
        if self.traceable:
            return torch.stack([ball, slab, wave], 1)
        out = torch.empty(x.shape[0], 3, dtype=x.dtype)
        out[:, 0], out[:, 1], out[:, 2] = ball, 1.5 - x[:, 0], wave
        out[near, 1] = 1.5 - x[near, 0] - 0.2 * x[near, 0] ** 2
        return out


@pytest.mark.parametrize("fast,traceable", [(False, False), (True, True)])
def test_masked_vector_barrier_equals_its_rows(fast, traceable):
    system, vector = DI3(), Masked(traceable)
    whole = SafetyFilter(system, HOCBF(vector, system, c=[1.0, 2.0]), Toward(), fast=fast)
    split = split_filter(system, vector, [["linear"] * 2] * 3, [[1.0, 2.0]] * 3, fast)
    x, t = states()
    got, want = whole.filter(x, t), split.filter(x, t)
    for name in ("a", "b", "h", "u"):
        assert torch.allclose(getattr(got, name), getattr(want, name), atol=1e-12, rtol=0), name
    if fast:
        assert whole.describe().startswith("rows: generated"), whole.describe()

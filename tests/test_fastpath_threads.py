"""The kernels' loop over states on threads: the same numbers as on one thread; the setting and its errors."""
from __future__ import annotations

import pytest
import torch

import hocbf
from hocbf import HOCBF, SafetyFilter
from hocbf.errors import ConfigError
from hocbf.fastpath import cbuild, compile_filter, get_threads, set_threads

pytestmark = pytest.mark.skipif(cbuild.compiler() is None, reason="no C compiler")


@pytest.fixture(autouse=True)
def one_thread_after(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("HOCBF_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "kernels"))
    yield
    set_threads(1)



def unicycle_filter():
    system = hocbf.make_system("unicycle")
    cbfs = [HOCBF.exponential(hocbf.make_barrier("circle", center=c, radius=0.6), system, K=[1.0, 6.0])
            for c in ((0.0, 0.0), (1.5, 0.5), (-1.0, 1.2))]
    return SafetyFilter(system, cbfs, hocbf.make_controller("go-to-goal", system=system, goal=(2.5, 2.5)))


def test_threads_give_the_same_numbers_and_describe_says_so():
    fast = compile_filter(unicycle_filter())
    g = torch.Generator().manual_seed(0)
    x = 3 * torch.randn(9000, 3, generator=g, dtype=torch.float64)
    t = torch.zeros(9000, dtype=torch.float64)
    one = fast.filter(x, t)
    assert "1 thread" in fast.describe()
    set_threads(2)
    assert get_threads() == 2
    two = fast.filter(x, t)
    for name in ("u", "a", "b", "h", "status"):
        assert torch.equal(getattr(one, name), getattr(two, name)), name
    assert int((one.status != 0).sum()) > 0  # relaxed states counted on both threads alike
    want = "2 threads for large batches" if cbuild.openmp() else "no OpenMP"
    assert want in fast.describe()


def test_a_nonfinite_state_is_the_first_one_on_threads():
    fast = compile_filter(unicycle_filter())
    x = torch.zeros(9000, 3, dtype=torch.float64)
    x[:, 0] = torch.linspace(-2, 2, 9000, dtype=torch.float64)
    x[[7000, 3000, 8000], 1] = float("nan")
    t = torch.zeros(9000, dtype=torch.float64)
    set_threads(2)
    kernel = fast._compiled
    out = torch.empty(9000, kernel.width, dtype=torch.float64)
    extra = fast._extra_inputs(kernel, x, t)
    code = kernel.c(9000, x.data_ptr(), t.data_ptr(), *[e.data_ptr() for e in extra], out.data_ptr())
    assert code == 3000


@pytest.mark.parametrize("bad", [0, -2, 1.5, "2", True])
def test_set_threads_refuses_what_is_not_a_positive_integer(bad):
    with pytest.raises(ConfigError, match="positive integer"):
        set_threads(bad)
    assert get_threads() == 1


def test_a_fused_network_on_threads_gives_the_same_numbers():
    from hocbf.learning.mlp import MLPResidual

    filt = unicycle_filter()
    torch.manual_seed(0)
    filt = filt.with_residuals([MLPResidual.for_hocbf(c, hidden=(24, 20), dtype="float64") for c in filt.cbfs])
    fast = compile_filter(filt)
    assert fast._compiled.spec.networks
    g = torch.Generator().manual_seed(1)
    x, t = 3 * torch.randn(203, 3, generator=g, dtype=torch.float64), torch.zeros(203, dtype=torch.float64)
    one = fast.filter(x, t)
    set_threads(2)
    two = fast.filter(x, t)
    assert torch.equal(one.u, two.u) and torch.equal(one.b, two.b)
    torch.testing.assert_close(one.u, filt._filter_autodiff(x, t).u, atol=1e-9, rtol=1e-9)

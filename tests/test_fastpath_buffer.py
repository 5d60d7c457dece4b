"""The kernel's output buffer: handed out again only when no result, view or numpy array of it is alive."""
from __future__ import annotations

import gc

import pytest
import torch

import hocbf
from hocbf import HOCBF, SafetyFilter
from hocbf.fastpath import cbuild, compile_filter
from hocbf.fastpath.buffer import OutputBuffer, _use_count

needs_count = pytest.mark.skipif(_use_count is None, reason="this torch has no storage use count: never reuses")


@needs_count
def test_a_buffer_is_reused_only_when_nothing_refers_to_it():
    buf = OutputBuffer()
    a = buf.get(5, 3)
    first = a.data_ptr()
    del a
    b = buf.get(5, 3)
    assert b.data_ptr() == first  # freed: the same memory
    c = buf.get(5, 3)
    assert c.data_ptr() != first  # b is alive
    d = buf.get(5, 3)
    assert d.data_ptr() not in (first, c.data_ptr())  # b and c are alive: a third buffer
    del d
    e = buf.get(5, 3)
    assert e.data_ptr() not in (first, c.data_ptr())  # d was dropped from the two kept: a fresh one
    assert len(buf._held) == OutputBuffer.KEEP
    del b, c, e
    for keep in (lambda t: t[:, 1:], lambda t: t.numpy(), lambda t: t.reshape(-1), lambda t: t.T):
        buf = OutputBuffer()
        held = keep(buf.get(4, 2))
        gc.collect()
        x = buf.get(4, 2)
        y = buf.get(4, 2)
        ptrs = {x.data_ptr(), y.data_ptr()}
        assert len(ptrs) == 2  # the view/array keeps its buffer: neither x nor y is it
        del held, x, y
        assert buf.get(4, 2).data_ptr() in ptrs
    other = buf.get(6, 2)
    assert other.shape == (6, 2)  # another batch size: its own buffer


@needs_count
@pytest.mark.skipif(cbuild.compiler() is None, reason="no C compiler")
def test_a_kept_result_is_never_overwritten_by_the_next_call(tmp_path, monkeypatch):
    monkeypatch.setenv("HOCBF_CACHE_DIR", str(tmp_path / "kernels"))
    system = hocbf.make_system("unicycle")
    cbfs = [HOCBF.exponential(hocbf.make_barrier("circle", center=c, radius=0.6), system, K=[1.0, 6.0])
            for c in ((0.0, 0.0), (1.5, 0.5))]
    fast = compile_filter(SafetyFilter(system, cbfs, hocbf.make_controller("go-to-goal", system=system,
                                                                             goal=(2.5, 2.5))))
    g = torch.Generator().manual_seed(0)
    xs = [3 * torch.randn(300, 3, generator=g, dtype=torch.float64) for _ in range(4)]
    t = torch.zeros(300, dtype=torch.float64)
    want = [fast.filter(x, t).u.clone() for x in xs]
    results = [fast.filter(x, t) for x in xs]  # all four alive: four buffers
    for result, u in zip(results, want):
        assert torch.equal(result.u, u)
    us = [r.u for r in results]  # views outlive their results
    del results
    again = fast.filter(xs[0], t)
    assert again.u.data_ptr() not in {u.data_ptr() for u in us}
    for u, w in zip(us, want):
        assert torch.equal(u, w)
    del us, again
    ptrs = set()
    for x, w in zip(xs, want):  # res = filter(x) in a loop: two buffers take turns
        res = fast.filter(x, t)
        assert torch.equal(res.u, w)
        ptrs.add(res.u.data_ptr())
    assert len(ptrs) == 2

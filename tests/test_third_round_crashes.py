"""Crashes that became named errors or right answers (issue 21): a pinned input box, a full disk, train-policy and
new-study output paths, a dead worker, figures recorded when plot fails."""
from __future__ import annotations

import pytest
import torch

import hocbf
from hocbf import HOCBF, SafetyFilter


# --- a pinned input box (lb = ub) -----------------------------------------------------------------------

@pytest.mark.parametrize("system, bounds, x", [
    ("unicycle", ((0.3,), (0.3,)), [[1.0, 0.9, 0.3], [-1, -1, 0.1], [0.6, 0.0, 3.1]]),
    ("double-integrator", ((0.3, -1.0), (0.3, 1.0)), [[1.0, 0.9, 0.3, 0], [-1, -1, 0.1, 0], [0.6, 0, -3, 0]]),
    ("double-integrator", ((-0.2, 0.4), (-0.2, 0.4)), [[1.0, 0.9, 0.3, 0], [-1, -1, 0.1, 0], [0.6, 0, -3, 0]]),
])
@pytest.mark.parametrize("fast", [True, False])
def test_a_pinned_input_box_with_two_rows_is_solved_by_the_default_solver(system, bounds, x, fast):
    plant = hocbf.make_system(system, control_bounds=bounds)
    cbfs = [HOCBF.exponential(hocbf.make_barrier("circle", center=c, radius=0.5), plant, [1.0, 6.0])
            for c in ((0.0, 0.0), (2.0, 2.0))]
    x = torch.tensor(x, dtype=torch.float64)
    t = torch.zeros(len(x), dtype=torch.float64)
    out = SafetyFilter(plant, cbfs, hocbf.make_controller("go-to-goal", system=plant), fast=fast).filter(x, t)
    lb, ub = (torch.tensor(v, dtype=torch.float64) for v in bounds)
    assert bool(((out.u >= lb) & (out.u <= ub)).all())
    pinned = lb == ub
    assert torch.equal(out.u[:, pinned], lb[pinned].expand(len(x), -1))
    pytest.importorskip("daqp")
    ref = SafetyFilter(plant, cbfs, hocbf.make_controller("go-to-goal", system=plant), solver="daqp",
                       fast=False).filter(x, t)
    torch.testing.assert_close(out.u, ref.u, rtol=0, atol=1e-9)
    assert out.status.tolist() == ref.status.tolist()

"""Fuzzing the chain's inputs: class-K `alphas`, `c`, and `HOCBF.for_initial_set`'s margin and starts."""
from __future__ import annotations

import math

import torch
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import hocbf
from hocbf import HOCBF, HocbfError

FUZZ = settings(deadline=None, suppress_health_check=[HealthCheck.too_slow])
SYSTEM = hocbf.make_system("unicycle")
CIRCLE = hocbf.make_barrier("circle", radius=1.5)
coef = st.sampled_from([-1.0, -0.01, 0.0, 0.5, 1.0, 2.0])


@settings(FUZZ, max_examples=80)
@given(coef, coef, coef)
def test_alpha_is_accepted_exactly_when_class_k(a0, a1, a3):
    """α(s) = a0 + a1·s + a3·s³ is extended class-K iff a0 = 0, a1, a3 >= 0 and not both 0."""
    class_k = a0 == 0 and a1 >= 0 and a3 >= 0 and (a1, a3) != (0, 0)
    try:
        HOCBF(CIRCLE, SYSTEM, alphas=["linear", lambda s: a0 + a1 * s + a3 * s**3], c=1.0)
        accepted = True
    except HocbfError as exc:
        assert "alphas[1]" in str(exc)
        accepted = False
    assert accepted == class_k, (a0, a1, a3)
    event(f"accepted={accepted}")


margins = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-3, 3), st.booleans(),
                    st.sampled_from([1e-12, 1e-300, 1e300, "0.1", None]))


@st.composite
def starts(draw):
    """1-4 starts outside the circle (some maybe inside, NaN or huge)."""
    n = draw(st.integers(1, 4))
    radius = draw(st.lists(st.sampled_from([1.6, 2.0, 4.0, 1.6, 2.0, 3.0, 1.0, 1e200, math.nan]), min_size=n, max_size=n))
    angle = draw(st.lists(st.floats(-math.pi, math.pi), min_size=n, max_size=n))
    heading = draw(st.lists(st.floats(-4, 4), min_size=n, max_size=n))
    r, a = torch.tensor(radius, dtype=torch.float64), torch.tensor(angle, dtype=torch.float64)
    return torch.stack([r * torch.cos(a), r * torch.sin(a), torch.tensor(heading, dtype=torch.float64)], 1)


@settings(FUZZ, max_examples=100)
@given(st.one_of(st.floats(1e-6, 10.0), margins), starts(), st.sampled_from(["linear", "cubic"]))
def test_for_initial_set_gives_positive_constants_or_an_error(margin, x0, alpha):
    """Accepted: every c_j in (0, inf) and every start strictly inside every C_j; else a HocbfError."""
    try:
        cbf = HOCBF.for_initial_set(CIRCLE, SYSTEM, alpha, x0, margin=margin)
    except HocbfError as exc:
        assert "for_initial_set" in str(exc)
        event(str(exc).split(":")[1].split()[0])
        return
    assert isinstance(margin, (int, float)) and not isinstance(margin, bool) and 0 < margin < math.inf
    assert all(0 < c < math.inf for c in cbf.c), cbf.c
    psi = cbf.psi(x0, torch.zeros(len(x0), dtype=torch.float64))
    assert bool((psi > 0).all()) or margin < 1e-9, (psi, cbf.c)  # a margin of 1e-12 may round to the boundary
    event("accepted")

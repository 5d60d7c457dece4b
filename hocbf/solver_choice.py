"""Which QP backend a `SafetyFilter` runs: the one decision point behind ``solver="auto"``."""
from __future__ import annotations

from .errors import ConfigError
from .qp import QPBackend, too_many_rows

#: the most candidate active sets `active-set` enumerates (``plugins/active_set.py: MAX_CANDIDATES``)
ACTIVE_SET_CANDIDATES = 1 << 16


def auto_solver_name(q: int, m: int, box: bool) -> tuple[str, str]:
    """The backend ``solver="auto"`` picks for ``q`` rows and ``m`` controls, and why.

    One row: the exact closed form. More: the exact batched `active-set` backend where autodiff
    runs (GPU batches, ``fast=False``); the fast path fuses in C the closed form wherever one
    exists and otherwise the exact dense QP for ``q <= 40`` rows and ``m <= 12`` controls (see
    ``hocbf/fastpath/plan.py: fused_qp``); too many active sets to enumerate: `daqp`.
    """
    if q <= 1:
        return "closed-form", "one constraint row: the exact closed form"
    count = 3**m * 2**q if box else 2**q
    if count <= ACTIVE_SET_CANDIDATES:
        return "active-set", (f"{q} constraint rows: the exact batched active-set backend (the generated C "
                              "kernel fuses the exact dense QP instead where q <= 40, m <= 12)")
    return "daqp", f"{q} rows and {m} controls: {count} active sets are too many to enumerate, so daqp"


#: how `choose_solver` starts the reason of a backend that ``solver="auto"`` picked
AUTO_REASON = "solver='auto': "


def chosen_by_auto(reason: str) -> bool:
    """Whether the filter's backend was picked by ``solver="auto"`` (so the fast path may fuse an exact QP)."""
    return reason.startswith(AUTO_REASON)


def choose_solver(solver: str | QPBackend, policy: str | None, q: int, m: int, box: bool) -> tuple[QPBackend, str]:
    """The filter's backend and why: ``"auto"`` (see `auto_solver_name`), a registered name, or an instance.

    ``policy`` applies to a backend built here; an instance keeps its own, and a different
    ``policy`` given with it is an error (it would otherwise be ignored). A backend that takes fewer
    than ``q`` rows is refused here, once, when the filter is built (`too_many_rows`).
    """
    backend, why = _backend(solver, policy, q, m, box)
    error = too_many_rows(backend, q)
    if error:
        raise ConfigError(error)
    return backend, why


def _backend(solver: str | QPBackend, policy: str | None, q: int, m: int, box: bool) -> tuple[QPBackend, str]:
    from .registry import make_solver

    kwargs = {} if policy is None else {"policy": policy}
    if isinstance(solver, str):
        if solver == "auto":
            name, why = auto_solver_name(q, m, box)
            return make_solver(name, **kwargs), f"{AUTO_REASON}{why}"
        return make_solver(solver, **kwargs), f"solver={solver!r} as asked"
    if policy is not None and getattr(solver, "policy", policy) != policy:
        raise ConfigError(
            f"SafetyFilter got policy={policy!r} with a solver instance whose policy is {solver.policy!r}; "
            f"give the policy to the solver (make_solver({getattr(solver, 'name', 'name')!r}, policy={policy!r})) "
            "or pass the solver by name")
    return solver, f"solver {getattr(solver, 'name', type(solver).__name__)!r} given as an instance"


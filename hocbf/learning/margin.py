"""A calibrated safety margin: split conformal calibration of the learned constraint's error.

On held-out replay rows the learned constraint value ``ψ_r(x, u)`` (the HOCBF row ``a·u − b``
from the corrected jet, at the control applied) is compared with the same chain evaluated on
the measured ``h, h^(1) … h^(r)``. The margin ``ε`` is the conformal ``q``-quantile of the
overestimate ``ψ_r^learned − ψ_r^measured`` near the boundary (the rows of smallest ``|h|``),
taken per held-out trajectory (its largest error) by default: tightening the constraint to
``a·u >= b + ε`` then covers a whole run's error with probability ``>= q`` when runs are
exchangeable. A per-row quantile (``scope="row"``) is smaller but its rows are correlated.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from hocbf.chain import HOCBF
from hocbf.errors import ConfigError
from hocbf.jet import Jet
from hocbf.residual import ResidualModel

SCOPES = ("trajectory", "row")


def constraint_value(cbf: HOCBF, jet: Jet, u: Tensor) -> Tensor:
    """``ψ_r = a·u − b`` of ``cbf`` on ``jet`` at ``u: (B, m)``: ``(B,)``."""
    a, b = cbf.constraint_from_jet(jet)
    return (a * u).sum(-1) - b


def measured_jet(h: Tensor, targets: Tensor, u_lower: Tensor | None, gain: Tensor) -> Jet:
    """The jet of measured ``h: (B,)`` and ``targets: (B, r)``; the lower orders lose ``gain·u_lower``
    (their zero-order-hold part, with the model's ``gain: (B, m)``); ``h^(r)`` is measured at its own ``u``."""
    lower = targets[:, :-1]
    if u_lower is not None:
        lower = lower - (gain[:, None, :] * u_lower).sum(-1)
    values = torch.cat([h[:, None], lower], dim=1)
    return Jet(values, targets[:, -1], torch.zeros_like(gain))


@torch.no_grad()
def constraint_errors(cbf: HOCBF, residual: ResidualModel | None, x: Tensor, t: Tensor, u: Tensor, h: Tensor,
                      targets: Tensor, u_lower: Tensor | None = None) -> Tensor:
    """``ψ_r^learned(x, u) − ψ_r^measured``: ``(N,)`` (positive: the model overestimates safety)."""
    jet = cbf.jet(x, t)
    if residual is not None:
        rem = residual(x, t)
        jet = jet.corrected(rem.delta, rem.sigma)
    measured = measured_jet(h, targets, u_lower, jet.gain)
    return constraint_value(cbf, jet, u) - constraint_value(cbf, measured, u)


def conformal_quantile(scores: Tensor, quantile: float) -> float:
    """The split-conformal upper ``quantile`` of ``scores: (N,)``: the ``⌈(N+1)q⌉``-th smallest (or the largest)."""
    if not (0 < quantile < 1):
        raise ConfigError(f"margin quantile must be in (0, 1), got {quantile}")
    n = scores.numel()
    if n == 0:
        raise ConfigError("conformal calibration needs at least one held-out row")
    k = min(n, math.ceil((n + 1) * quantile))
    return float(torch.sort(scores.flatten()).values[k - 1])


def calibrate_margin(cbf: HOCBF, residual: ResidualModel | None, rows: dict[str, Tensor], quantile: float = 0.95,
                     near: float = 0.25, scope: str = "trajectory") -> float:
    """``ε >= 0``: the conformal ``quantile`` of the constraint error near the boundary.

    ``rows`` holds held-out ``x, t, u, h, targets`` and optionally ``u_lower`` and ``trajectory``
    (e.g. `ReplayBuffer.rows`); the ``near`` fraction of them with the smallest ``|h|`` are scored.
    ``scope="trajectory"`` scores each held-out trajectory by its largest error there (the
    trajectories, not their correlated rows, are exchangeable: ``ε`` then covers a whole run with
    probability ``>= quantile``); ``"row"`` scores rows.
    """
    if not (0 < near <= 1):
        raise ConfigError(f"margin near-boundary fraction must be in (0, 1], got {near}")
    if scope not in SCOPES:
        raise ConfigError(f"margin scope must be one of {SCOPES}, got {scope!r}")
    h = rows["h"]
    n = h.numel()
    k = min(n, max(math.ceil(near * n), 20))
    idx = torch.argsort(h.abs())[:k]
    pick = {name: rows[name][idx] for name in ("x", "t", "u", "h", "targets")}
    u_lower = rows["u_lower"][idx] if "u_lower" in rows else None
    errors = constraint_errors(cbf, residual, pick["x"], pick["t"], pick["u"], pick["h"], pick["targets"], u_lower)
    if scope == "trajectory":
        if "trajectory" not in rows:
            raise ConfigError("margin scope 'trajectory' needs a trajectory column in the calibration rows")
        _, group = torch.unique(rows["trajectory"][idx], return_inverse=True)
        errors = torch.full((int(group.max()) + 1,), -torch.inf, dtype=errors.dtype).scatter_reduce(
            0, group, errors, reduce="amax")
    return max(0.0, conformal_quantile(errors, quantile))

"""A calibrated safety margin: split conformal calibration of the learned constraint's error.

On held-out replay rows the learned constraint value ``ψ_r(x, u)`` (the HOCBF row ``a·u − b``
from the corrected jet, at the control applied) is compared with the same chain evaluated on
the measured ``h, h^(1) … h^(r)``. The margin ``ε`` is the conformal ``q``-quantile of the
overestimate ``ψ_r^learned − ψ_r^measured`` near the boundary (the rows of smallest ``|h|``),
taken per held-out trajectory (its largest error) by default: tightening the constraint to
``a·u >= b + ε`` then covers a whole run's error with probability ``>= q`` when runs are
exchangeable. A per-row quantile (``scope="row"``) is smaller but its rows are correlated.

With ``n`` held-out scores the rank ``k = ⌈(n+1)q⌉`` exists only for ``n >= q/(1−q)`` (19 for
``q = 0.95``); below that the largest score is all there is, and it covers a new run with
probability ``n/(n+1)`` only. `Calibration` reports that achieved level next to the nominal ``q``;
``policy="warn"`` warns about the shortfall, ``"raise"`` refuses it. It also reports the margin's empirical
coverage on the held-out data, ``exceeded``: the fraction of all held-out rows (near the boundary or not)
whose constraint error is larger than ``ε``. With noisy measurements the "measured" side of that error holds
the differentiation's noise too, so ``exceeded`` counts rows where model error plus target noise pass ``ε``.

An ensemble residual (``members > 1``) is calibrated **locally adaptively**: the scores are the errors
divided by the ensemble's spread ``s(x)`` at their rows, and the margin at a state is ``κ·s(x)`` with ``κ``
the conformal quantile of those normalized scores. ``s`` is fixed before calibration (trained on other
trajectories), so the same exchangeability argument gives the same finite-sample coverage, while the margin
is wide only where the members disagree (Lei et al. 2018, "locally weighted" split conformal).
"""
from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import Tensor

from hocbf.chain import HOCBF
from hocbf.errors import ConfigError
from hocbf.jet import Jet
from hocbf.residual import ResidualModel

SCOPES = ("trajectory", "row")
#: what a calibration on too few held-out scores for its quantile does
POLICIES = ("warn", "raise")


class CoverageWarning(UserWarning):
    """A conformal margin calibrated on too few held-out scores: it covers less than the nominal quantile."""


@dataclass(frozen=True)
class Calibration:
    """A conformal margin and what it rests on: ``n`` held-out scores (trajectories or rows by ``scope``,
    from ``rows`` rows), the ``nominal`` quantile ``q``, the rank ``k`` used and the ``achieved`` coverage
    ``k/(n+1)`` (``>= nominal`` unless ``n`` is too small for ``q``), and ``exceeded``: the fraction of all
    ``heldout`` held-out rows whose constraint error exceeds the margin."""

    margin: float
    n: int
    rows: int
    scope: str
    nominal: float
    rank: int
    achieved: float
    exceeded: float = math.nan
    heldout: int = 0
    kappa: float = math.nan

    @property
    def short(self) -> bool:
        """Whether the achieved coverage is below the nominal one."""
        return self.achieved < self.nominal

    def to_dict(self) -> dict[str, Any]:
        """JSON-able fields (what a checkpoint and a results table keep)."""
        return asdict(self)


def conformal_rank(n: int, quantile: float) -> tuple[int, float]:
    """The rank ``k = min(n, ⌈(n+1)q⌉)`` of the split-conformal ``quantile`` of ``n`` scores and its coverage ``k/(n+1)``."""
    if not (0 < quantile < 1):
        raise ConfigError(f"margin quantile must be in (0, 1), got {quantile}")
    if n < 1:
        raise ConfigError("conformal calibration needs at least one held-out row")
    k = min(n, math.ceil((n + 1) * quantile))
    return k, k / (n + 1)


def scores_needed(quantile: float) -> int:
    """The fewest held-out scores whose conformal ``quantile`` reaches coverage ``quantile``."""
    n = max(1, math.floor(quantile / (1 - quantile)) - 1)
    while math.ceil((n + 1) * quantile) > n:
        n += 1
    return n


def constraint_value(cbf: HOCBF, jet: Jet, u: Tensor, x: Tensor | None = None) -> Tensor:
    """``ψ_r = a·u − b`` of ``cbf`` on ``jet`` at ``u: (B, m)``: ``(B,)`` (a NaN/inf names its state of ``x``)."""
    a, b = cbf.constraint_from_jet(jet, x=x)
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
                      targets: Tensor, u_lower: Tensor | None = None, history: Tensor | None = None) -> Tensor:
    """``ψ_r^learned(x, u) − ψ_r^measured``: ``(N,)`` (positive: the model overestimates safety; ``history``:
    the rows' past states and inputs, for a residual that takes them)."""
    jet = cbf.jet(x, t)
    if residual is not None:
        rem = residual(x, t) if history is None else residual(x, t, history)
        jet = jet.corrected(rem.delta, rem.sigma)
    measured = measured_jet(h, targets, u_lower, jet.gain)
    return constraint_value(cbf, jet, u, x) - constraint_value(cbf, measured, u, x)


def conformal_quantile(scores: Tensor, quantile: float, policy: str = "warn", what: str = "margin") -> float:
    """The split-conformal upper ``quantile`` of ``scores: (N,)``: the ``⌈(N+1)q⌉``-th smallest.

    Too few scores for ``quantile`` (``N < q/(1−q)``): the largest, with a `CoverageWarning`
    (``policy="warn"``) or a `ConfigError` (``"raise"``) naming the achieved coverage ``N/(N+1)``.
    """
    k, achieved = conformal_rank(scores.numel(), quantile)
    _check_coverage(scores.numel(), quantile, achieved, policy, what)
    return float(torch.sort(scores.flatten()).values[k - 1])


def _check_coverage(n: int, quantile: float, achieved: float, policy: str, what: str) -> None:
    if policy not in POLICIES:
        raise ConfigError(f"margin policy must be one of {POLICIES}, got {policy!r}")
    if achieved >= quantile:
        return
    message = (f"{what}: {n} held-out score(s) are too few for the conformal quantile {quantile:g} (it needs "
               f"{scores_needed(quantile)}); the margin is their largest, which covers a new one with probability "
               f"{achieved:.3g} only. Hold out more (TrainConfig.trajectories, calib_fraction) or lower "
               "margin_quantile")
    if policy == "raise":
        raise ConfigError(message + " (margin_policy = 'raise')")
    warnings.warn(message, CoverageWarning, stacklevel=3)


def spread_of(residual: ResidualModel | None) -> Any:
    """The ensemble behind ``residual`` (a `WithoutMargin` view unwrapped) when it has a spread, else ``None``."""
    model = getattr(residual, "model", residual)
    return model if int(getattr(model, "members", 1)) > 1 and hasattr(model, "uncertainty") else None


@torch.no_grad()
def effective_spread(model: Any, x: Tensor, t: Tensor, history: Tensor | None = None) -> Tensor:
    """The spread the margin multiplies, ``min(s(x), FADE·s_trust)``: ``(N,)``."""
    from .ensemble import capped

    return capped(model.uncertainty(x, t, history), model.trust_level)


def calibrate_margin(cbf: HOCBF, residual: ResidualModel | None, rows: dict[str, Tensor], quantile: float = 0.95,
                     near: float = 0.25, scope: str = "trajectory", policy: str = "warn") -> float:
    """``ε >= 0``: the conformal ``quantile`` of the constraint error near the boundary (`margin_calibration`)."""
    return margin_calibration(cbf, residual, rows, quantile, near, scope, policy).margin


def margin_calibration(cbf: HOCBF, residual: ResidualModel | None, rows: dict[str, Tensor], quantile: float = 0.95,
                       near: float = 0.25, scope: str = "trajectory", policy: str = "warn") -> Calibration:
    """The `Calibration` of ``ε >= 0``, the conformal ``quantile`` of the constraint error near the boundary.

    ``rows`` holds held-out ``x, t, u, h, targets`` and optionally ``u_lower`` and ``trajectory``
    (e.g. `ReplayBuffer.rows`); the ``near`` fraction of them with the smallest ``|h|`` are scored.
    ``scope="trajectory"`` scores each held-out trajectory by its largest error there (the
    trajectories, not their correlated rows, are exchangeable: ``ε`` then covers a whole run with
    probability ``>= quantile``); ``"row"`` scores rows. Too few scores for ``quantile``: see
    `conformal_quantile` (``policy``).
    """
    if not (0 < near <= 1):
        raise ConfigError(f"margin near-boundary fraction must be in (0, 1], got {near}")
    if scope not in SCOPES:
        raise ConfigError(f"margin scope must be one of {SCOPES}, got {scope!r}")
    h = rows["h"]
    n = h.numel()
    if n == 0:
        raise ConfigError(f"conformal calibration of {cbf.barrier.name} needs at least one held-out row")
    k = min(n, max(math.ceil(near * n), 20))
    idx = torch.argsort(h.abs())[:k]
    pick = {name: rows[name][idx] for name in ("x", "t", "u", "h", "targets")}
    u_lower = rows["u_lower"][idx] if "u_lower" in rows else None
    past = rows.get("history")
    errors = constraint_errors(cbf, residual, pick["x"], pick["t"], pick["u"], pick["h"], pick["targets"], u_lower,
                               None if past is None else past[idx])
    ensemble = spread_of(residual)
    scale = None if ensemble is None else effective_spread(ensemble, rows["x"], rows["t"], past)  # every row's
    if scale is not None:  # locally adaptive: |error| / s(x)
        errors = errors / scale[idx]
    if not bool(torch.isfinite(errors).all()):
        bad = int(torch.nonzero(~torch.isfinite(errors))[0])
        raise ConfigError(f"conformal margin of {cbf.barrier.name}: the constraint error of held-out row {bad} is "
                          "NaN/inf; the held-out rows hold non-finite or overflowing values")
    if scope == "trajectory":
        if "trajectory" not in rows:
            raise ConfigError("margin scope 'trajectory' needs a trajectory column in the calibration rows")
        # every held-out run is scored: one that never comes near the boundary scores −inf (it is covered by
        # any margin, as a new such run would be), so the n runs stay the exchangeable sample
        runs, group = torch.unique(rows["trajectory"], return_inverse=True)
        errors = torch.full((len(runs),), -torch.inf, dtype=errors.dtype).scatter_reduce(
            0, group[idx], errors, reduce="amax")
    what = f"conformal margin of {cbf.barrier.name} ({scope} scores)"
    eps = max(0.0, conformal_quantile(errors, quantile, policy, what))
    rank, achieved = conformal_rank(errors.numel(), quantile)
    every = constraint_errors(cbf, residual, rows["x"], rows["t"], rows["u"], h, rows["targets"], rows.get("u_lower"),
                              past)
    if ensemble is None:
        exceeded = float((every > eps).double().mean())
        return Calibration(eps, int(errors.numel()), int(k), scope, float(quantile), rank, achieved, exceeded, n)
    margins = eps * scale  # κ·s(x) per held-out row
    exceeded = float((every > margins).double().mean())
    typical = float(margins[idx].median())  # the margin's size near the boundary, for tables
    return Calibration(typical, int(errors.numel()), int(k), scope, float(quantile), rank, achieved, exceeded, n,
                       kappa=eps)

"""Checks that say when a learned filter cannot be trusted, and what to change.

After training, on held-out closed-loop rows (the margin's calibration rollouts):

- **out of data**: the share of rows where the ensemble's spread ``s(x)`` passes its trust level (the
  training rows' 99% quantile): the learned remainder is extrapolating there;
- **gain flip**: the share of rows where the learned input gain ``L_g ĥ + Σ`` has the opposite sign of the
  nominal ``L_g ĥ`` in some input while the members disagree on that sign (or, for one network, at all): the
  data cannot support turning the QP's push around.

In a study, against the nominal filter's rollouts from the same starts:

- **infeasible**: the learned QP is infeasible on many more steps than the nominal one;
- **less safe**: the learned filter is safe on fewer starts than the nominal one.

Each failed check is a `Finding` (a short text and what to change); `warn` raises them as one
`LearningWarning`.
"""
from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

#: a share of held-out rows out of the data above this is a finding
OUT_OF_DATA = 0.05
#: a share of held-out rows whose learned gain contradicts the nominal one above this is a finding
GAIN_FLIP = 0.02
#: the learned QP infeasible on more than this factor of the nominal's steps (plus `INFEASIBLE_SLACK`)
INFEASIBLE_FACTOR, INFEASIBLE_SLACK = 2.0, 0.01
#: the learned filter reaching the goal from this share of the starts fewer than the nominal one is a finding
GOAL_DROP = 0.10


class LearningWarning(UserWarning):
    """A learned filter that failed a trust check: it may be less safe than the nominal one."""


@dataclass(frozen=True)
class Finding:
    """One failed check: ``code`` (``out-of-data``, ``gain-flip``, ``infeasible``, ``less-safe``), what was
    seen and what to change."""

    code: str
    text: str
    advice: str


@torch.no_grad()
def model_checks(cbf: Any, model: Any, rows: Mapping[str, Tensor]) -> dict[str, float]:
    """``out_of_data`` and ``gain_flip`` shares of held-out ``rows`` (``x, t``, optionally ``history``) for one barrier."""
    x, t, past = rows["x"], rows["t"], rows.get("history")
    if len(x) == 0:
        return {"out_of_data": float("nan"), "gain_flip": float("nan")}
    gain = cbf.jet(x, t).gain.to(x.dtype)  # the nominal L_g ĥ^(r−1): (N, m)
    ensemble = int(getattr(model, "members", 1)) > 1
    if ensemble:
        d, sigma = model._members(x, t, past)  # (K, N, ·), (K, N, m)
        s = model.spread_of(d, sigma)
        out = float((s > model.trust_level).double().mean())
        lam = model.trust(s)[:, None]
        learned = gain + lam * sigma.mean(0)
        unsure = (gain + sigma).sign().ne((gain + sigma.mean(0)).sign()).any(0)  # members disagree on the sign
    else:
        rem = model(x, t) if past is None else model(x, t, past)
        out, learned, unsure = 0.0, gain + rem.sigma, torch.ones_like(gain, dtype=torch.bool)
    scale = gain.abs().amax(0, keepdim=True)
    flip = (learned.sign() != gain.sign()) & (gain.abs() > 1e-3 * scale) & unsure
    return {"out_of_data": out, "gain_flip": float(flip.any(1).double().mean())}


def model_findings(checks: Mapping[str, float], barrier: str) -> list[Finding]:
    """The findings of `model_checks` for ``barrier``."""
    found = []
    share = checks.get("out_of_data", float("nan"))
    if share == share and share > OUT_OF_DATA:
        found.append(Finding("out-of-data", f"{barrier}: the learned model is outside its data on {share:.0%} of the "
                             "held-out closed-loop steps (the filter falls back to the nominal row there)",
                             "more training trajectories (train.trajectories), or starts that cover the states the "
                             "learned filter visits"))
    share = checks.get("gain_flip", float("nan"))
    if share == share and share > GAIN_FLIP:
        found.append(Finding("gain-flip", f"{barrier}: the learned input gain contradicts the nominal one's sign on "
                             f"{share:.0%} of the held-out steps, where the data cannot support it",
                             "more input excitation (train.exploration_std) so that Σ is identifiable from the data, "
                             "or learn the top order only"))
    return found


def rollout_findings(learned: Mapping[str, Any], nominal: Mapping[str, Any],
                     oracle: Mapping[str, Any] | None = None) -> list[Finding]:
    """Findings from a learned method's results row against the nominal filter's row (same starts); the goal rate
    against the ``oracle`` row's where it ran (a nominal filter that cuts through the obstacle reaches the goal
    more often), else the nominal's."""
    found = []
    steps = max(1.0, float(learned.get("mean_steps", 0.0)) * float(learned.get("trajectories", 0) or 0))
    ours, theirs = float(learned.get("qp_infeasible_steps", 0)), float(nominal.get("qp_infeasible_steps", 0))
    if ours > INFEASIBLE_FACTOR * theirs + INFEASIBLE_SLACK * steps:
        found.append(Finding("infeasible", f"its QP is infeasible on {ours:.0f} steps, the nominal filter's on "
                             f"{theirs:.0f}: the learned constraints cannot be met together",
                             "a wider input box or fewer conflicting barriers; for an actuator lag, a longer history "
                             "(train.history) or hocbf.with_actuator"))
    if float(learned.get("safe_rate", 1.0)) < float(nominal.get("safe_rate", 0.0)):
        found.append(Finding("less-safe", f"safe on {learned['safe_rate']:.0%} of the starts, the nominal filter on "
                             f"{nominal['safe_rate']:.0%}",
                             "more trajectories and excitation (train.trajectories, train.exploration_std); with "
                             "noise or lag, train.history or hocbf.with_actuator"))
    goal = lambda row: float(row.get("goal_rate", float("nan")))  # noqa: E731 - NaN: no goal, or not run
    reference, name = (oracle, "oracle") if oracle is not None and goal(oracle) == goal(oracle) else (nominal, "nominal")
    ours, theirs = goal(learned), goal(reference)
    if ours == ours and theirs == theirs and ours < theirs - GOAL_DROP:
        found.append(Finding("stalls", f"reaches the goal from {ours:.0%} of the starts, the {name} filter from "
                             f"{theirs:.0%}: its safety comes from keeping away",
                             "more input excitation (train.exploration_std) so that Σ is identifiable; with a "
                             "measurement delay, the current state predicted from the delayed one "
                             "([plant] predict = true)"))
    return found


def summary(findings: Sequence[Finding]) -> str:
    """``"ok"`` or the failed checks' codes, for a results table's ``trust`` column."""
    return "ok" if not findings else ", ".join(dict.fromkeys(f.code for f in findings))


def warn(where: str, findings: Sequence[Finding], stacklevel: int = 2) -> None:
    """One `LearningWarning` naming ``where`` (a study case, a log), each finding and what to change."""
    if not findings:
        return
    seen = "; ".join(f.text for f in findings)
    advice = "; ".join(dict.fromkeys(f.advice for f in findings))
    warnings.warn(f"{where}: the learned filter cannot be trusted: {seen}. To change: {advice}", LearningWarning,
                  stacklevel=stacklevel + 1)

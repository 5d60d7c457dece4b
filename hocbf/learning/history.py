"""History features: the remainder from ``x`` and the last ``k`` measured states and inputs (``[train] history``).

A first-order actuator lag makes the applied input a filtered past of the commands, so the remainder of
``h^(r)`` depends on more than ``x``. A row's history is ``(B, k, n + m)``: ``[x_{j−1}, u_{j−1}]`` first, back
to ``[x_{j−k}, u_{j−k}]``. Before a rollout's start the first measured state is repeated and the inputs are
zero (the actuator at rest, as the `lag` wrapper starts). The network sees its usual features of ``x`` plus
``x − x_{j−i}`` (angle entries wrapped to ``(−π, π]``) and ``u_{j−i}`` for ``i = 1 … k``.

At evaluation the model keeps the history of the rollout it is in (`reset_history` at the start,
`observe` after each step's control: batched ``(B, k, n + m)`` tensors, no loop over states); called on
another batch (a start check, a sample) it uses the padded history of ``x`` at rest.
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from hocbf.errors import ConfigError, ShapeError

from .mlp import MLPResidual, hocbf_meta


def history_rows(x: np.ndarray, u: np.ndarray, state: np.ndarray, step: np.ndarray, k: int,
                 start: np.ndarray | None = None) -> np.ndarray:
    """The history ``(N, k, n + m)`` of rows ``(state, step)`` of rollouts ``x: (B, T+1, n)``, ``u: (B, T, m)``;
    ``start: (N,)`` the step each row's run begins at (default 0: one rollout per ``state``; a log's runs differ)."""
    first = np.zeros_like(step) if start is None else np.asarray(start)
    back = step[:, None] - 1 - np.arange(k)[None, :]  # (N, k): the steps j−1 … j−k
    before = back < first[:, None]
    idx = np.maximum(back, first[:, None])
    xs = x[state[:, None], idx]
    us = np.where(before[..., None], 0.0, u[state[:, None], np.minimum(idx, u.shape[1] - 1)])
    return np.concatenate([xs, us], axis=-1)


def padded_history(x: Tensor, k: int, m: int) -> Tensor:
    """The history at rest of ``x: (B, n)``: ``x`` repeated, zero inputs: ``(B, k, n + m)``."""
    B, n = x.shape
    return torch.cat([x[:, None, :].expand(B, k, n), x.new_zeros(B, k, m)], dim=-1)


class HistoryResidual(MLPResidual):
    """An `MLPResidual` whose input also holds the last ``history`` measured states and inputs.

    Args:
        history: ``k >= 1`` past steps.
        state_dim: ``n``.
        base_dim: the number of features of ``x`` (default ``features.dim``); the rest as `MLPResidual`.
    """

    def __init__(self, relative_degree: int, control_dim: int, in_dim: int | None = None, *, history: int,
                 state_dim: int, **kwargs: Any) -> None:
        if isinstance(history, bool) or int(history) != history or history < 1:
            raise ConfigError(f"HistoryResidual history must be an integer >= 1, got {history!r}")
        features = kwargs.get("features")
        base = getattr(features, "dim", state_dim) if features is not None else state_dim
        extra = int(history) * (int(state_dim) + int(control_dim))
        super().__init__(relative_degree, control_dim, base + extra if in_dim is None else in_dim, **kwargs)
        self.history, self.state_dim = int(history), int(state_dim)
        self.angles = list(getattr(features, "angles", []))
        self._memory: Tensor | None = None

    @classmethod
    def for_hocbf(cls, cbf: Any, *, history: int = 1, features: Any = None,  # type: ignore[override]
                  **kwargs: Any) -> HistoryResidual:
        """A history network for ``cbf`` (its barrier on the nominal system), `default_features` of ``x`` unless
        given; ``kwargs`` as `MLPResidual` (``orders``, ``hidden``, …)."""
        from .features import default_features

        features = features if features is not None else default_features(cbf.system, cbf.barrier)
        return cls(cbf.relative_degree, cbf.system.control_dim, history=history, state_dim=cbf.system.state_dim,
                   features=features, meta=hocbf_meta(cbf), **kwargs)

    def featurize(self, x: Tensor, t: Tensor, history: Tensor | None = None) -> Tensor:
        """``(B, d + k(n + m))``: the features of ``x``, ``x − x_{j−i}`` and ``u_{j−i}`` (see the module)."""
        if history is None:
            history = self._rollout_history(x)
        n, k = self.state_dim, self.history
        if history.shape != (x.shape[0], k, n + self.control_dim):
            raise ShapeError(f"HistoryResidual: history has shape {tuple(history.shape)}, expected "
                             f"{(x.shape[0], k, n + self.control_dim)} (the last {k} states and inputs)")
        history = history.to(x.dtype)
        dx = x[:, None, :] - history[..., :n]
        if self.angles:
            ang = dx[..., self.angles]
            dx = dx.clone()
            dx[..., self.angles] = torch.atan2(torch.sin(ang), torch.cos(ang))
        base = super().featurize(x, t)
        return torch.cat([base, dx.flatten(1), history[..., n:].flatten(1)], dim=1)

    def _rollout_history(self, x: Tensor) -> Tensor:
        mem = self._memory
        if mem is not None and mem.shape[0] == x.shape[0]:
            return mem.to(x.dtype)
        return padded_history(x, self.history, self.control_dim)

    def reset_history(self, x0: Tensor) -> None:
        """Start a rollout's history at the first measured states ``x0: (B, n)`` (at rest before it)."""
        self._memory = padded_history(x0.detach(), self.history, self.control_dim)

    def observe(self, x: Tensor, u: Tensor) -> None:
        """Push the measured ``x: (B, n)`` and the applied ``u: (B, m)`` as the newest history entry."""
        newest = torch.cat([x.detach(), u.detach().to(x.dtype)], dim=1)[:, None, :]
        if self._memory is None or self._memory.shape[0] != x.shape[0]:
            self.reset_history(x)
        self._memory = torch.cat([newest, self._memory[:, :-1].to(x.dtype)], dim=1)

    def config(self) -> dict[str, Any]:
        """`MLPResidual.config` with ``history`` and ``state_dim``."""
        return {**super().config(), "history": self.history, "state_dim": self.state_dim}

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, history={self.history}"

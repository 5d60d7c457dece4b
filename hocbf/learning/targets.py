"""Targets ``h^(1) … h^(r)`` by numerical differentiation of sampled ``h`` along trajectories.

Both methods fit a polynomial in time to the samples around ``t_k`` and read its
derivatives at ``t_k``: ``"central"`` interpolates the smallest symmetric stencil
(``h' = (h_{k+1} − h_{k−1})/2Δ``, ``h'' = (h_{k+1} − 2h_k + h_{k−1})/Δ²`` for ``r = 2``),
``"savgol"`` (Savitzky–Golay) fits a lower-degree polynomial to a wider window by least squares.
Times may be non-uniform (a robot's log); a uniform grid computes the weights once.

``window = "auto"`` (the Savitzky–Golay default) picks the half-width from the data (`choose_window`):
the one whose predicted mean-squared error of ``h^(r)``, noise variance × the sum of the squared
weights plus the squared bias of the first Taylor term the fit does not reproduce, is least.

Under zero-order hold ``h^(r)`` jumps with ``u``, so the ``h^(r)`` estimate at ``t_k`` is an
average of ``drift + gain·u`` over the stencil: it is paired with the same average of the
controls (its Peano kernel), e.g. ``(u_{k−1} + u_k)/2`` for the second central difference.
The lower orders pick up the jumps too (the central ``h'`` is off by ``G·dt/4·(u_k − u_{k−1})``):
each is paired with its own control weighting, which the learner multiplies by its ``gain + Σ``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from hocbf.errors import ConfigError

from .stencil import stencil_weights
from .window import choose_window

Method = Literal["central", "savgol"]
METHODS = ("central", "savgol")
AUTO = "auto"


@dataclass(frozen=True)
class Differentiator:
    """How targets are differentiated.

    Args:
        method: ``"central"`` (interpolating stencil, the default) or ``"savgol"``.
        step: the spacing of the stencil in samples (``h_{k±step}``, …).
        window: Savitzky–Golay half-width in stencil points (``2·window + 1`` points), or ``"auto"``
            (also ``None``): chosen per call of `differentiate` from the noise level (`choose_window`).
            Ignored by ``"central"`` (half-width ``ceil(r/2)``).
        degree: Savitzky–Golay polynomial degree (``>= r``); ``None``: ``r + 1``.
    """

    method: Method = "central"
    step: int = 1
    window: int | Literal["auto"] | None = None
    degree: int | None = None

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ConfigError(f"differentiation method must be one of {METHODS}, got {self.method!r}")
        if int(self.step) != self.step or self.step < 1:
            raise ConfigError(f"differentiation step must be an integer >= 1 (samples), got {self.step!r}")
        w = self.window
        if w is not None and w != AUTO and (isinstance(w, (bool, str)) or int(w) != w or w < 1):
            raise ConfigError(f'savgol window (half-width) must be an integer >= 1 or "auto", got {w!r}')

    @property
    def auto(self) -> bool:
        """Whether the Savitzky–Golay half-width is chosen from the data."""
        return self.method == "savgol" and self.window in (None, AUTO)

    def with_window(self, window: int) -> Differentiator:
        """The same settings with a fixed half-width."""
        return Differentiator(self.method, self.step, int(window), self.degree)

    def half_width(self, r: int) -> int:
        """Stencil half-width in stencil points for order ``r`` (``"auto"``: the narrowest it may choose)."""
        if self.method == "central":
            return math.ceil(r / 2)
        if self.auto:
            degree = self.degree if self.degree is not None else r + 1
            return max(math.ceil(r / 2) + 1, math.ceil(max(degree, r) / 2))
        return int(self.window)

    def poly_degree(self, r: int, window: int | None = None) -> int:
        """The degree of the fitted polynomial for order ``r`` (at half-width ``window``, default `half_width`)."""
        points = 2 * (self.half_width(r) if window is None else window) + 1
        if self.method == "central":
            return points - 1
        degree = self.degree if self.degree is not None else r + 1
        degree = min(degree, points - 1)
        if degree < r:
            raise ConfigError(f"savgol needs degree >= r = {r} and a window of more than r points; got degree "
                              f"{self.degree}, window half-width {self.half_width(r)}")
        return degree

    def reach(self, r: int) -> int:
        """How many samples the stencil reaches on each side of ``t_k`` (``"auto"``: at least)."""
        return self.half_width(r) * self.step


@dataclass
class Targets:
    """Measured derivatives on the interior samples of a batch of trajectories.

    ``state, step: (N,)`` index the sample (trajectory ``state`` of the batch, time index
    ``step``); ``derivs: (N, r)`` = the estimates of ``h^(1) … h^(r)``; ``u: (N, m)`` the control
    paired with ``h^(r)``; ``u_lower: (N, r−1, m)`` the control weighting each lower estimate picked
    up from the jumps of ``u`` (it measures ``h^(m) + G·u_lower_m``, ``G`` the real ``L_g h^(r−1)``);
    ``h: (N,)`` the sampled value itself; ``window`` the half-width used (stencil points) and ``noise_std``
    the noise level of ``h`` it was chosen for (NaN unless the window was ``"auto"``).
    """

    state: np.ndarray
    step: np.ndarray
    derivs: np.ndarray
    u: np.ndarray
    u_lower: np.ndarray
    h: np.ndarray
    window: int = 0
    noise_std: float = math.nan

    def __len__(self) -> int:
        return len(self.step)


def control_weights(weights: np.ndarray, offsets: np.ndarray, edges: np.ndarray, r: int) -> np.ndarray:
    """How much each held control enters each order's estimate: ``(..., r, E-1)``.

    ``weights: (..., r, P)`` come from `stencil_weights` at ``offsets: (..., P)`` (from ``t_k``);
    ``edges: (..., E)`` are the sample times bounding the zero-order-hold intervals. By Taylor's
    formula with integral remainder about ``t_k``, the order-``m`` estimate is
    ``h^(m)(t_k) + Σ_j w_mj ∫_0^{τ_j} h^(r)(s) (τ_j − s)^(r−1)/(r−1)! ds``; with ``h^(r) = A + G u``
    (``A, G`` frozen over the stencil) that is ``h^(m) + G·Σ_i ω_mi u_i`` for ``m < r`` (weights
    summing to 0: ``dt/4·(u_k − u_{k−1})`` for the central ``h'``) and ``A + G·Σ_i ω_ri u_i``
    for ``m = r`` (summing to 1: ``(u_{k−1} + u_k)/2`` for the central ``h''``).
    """
    tau = offsets[..., None, None, :]  # (..., 1, 1, P)
    lo, hi = np.minimum(tau, 0.0), np.maximum(tau, 0.0)
    a = np.clip(edges[..., None, :-1, None], lo, hi)  # (..., 1, E-1, P)
    b = np.clip(edges[..., None, 1:, None], lo, hi)
    part = np.sign(tau) * ((tau - a) ** r - (tau - b) ** r) / math.factorial(r)
    return (part * weights[..., :, None, :]).sum(-1)


def differentiate(h: np.ndarray, times: np.ndarray, u: np.ndarray, lengths: np.ndarray, r: int,
                  diff: Differentiator | None = None, noise_std: float | None = None) -> Targets:
    """Targets on every interior sample of each trajectory's active part.

    ``h: (B, T+1)`` sampled barrier values; ``times: (T+1,)`` shared or ``(B, T+1)`` per
    trajectory (increasing; non-uniform steps get per-row weights); ``u: (B, T, m)`` held
    controls (``u[:, k]`` on ``[t_k, t_{k+1}]``); ``lengths: (B,)`` active steps per trajectory
    (samples ``0 … lengths[b]`` are used). ``noise_std``: the std of the noise on each sample of ``h``,
    for ``window="auto"`` (``None``: estimated from ``h``, `noise_level`).
    """
    diff = diff or Differentiator()
    h, u = np.asarray(h, dtype=np.float64), np.asarray(u, dtype=np.float64)
    times, lengths = np.asarray(times, dtype=np.float64), np.asarray(lengths, dtype=np.int64)
    if r < 1:
        raise ConfigError(f"relative degree must be >= 1, got {r}")
    sigma = math.nan
    if diff.auto:
        window, sigma = choose_window(h, times, lengths, r, diff, noise_std)
        diff = diff.with_window(window)
    B, T1 = h.shape
    s, w = diff.step, diff.half_width(r)
    reach = w * s
    degree = diff.poly_degree(r)
    steps = np.arange(reach, T1 - reach)
    valid = steps[None, :] <= (lengths[:, None] - reach)  # (B, K): the stencil lies in the active part
    state, col = np.nonzero(valid)
    step = steps[col]
    if len(step) == 0:
        m = u.shape[-1]
        return Targets(state=state, step=step, derivs=np.zeros((0, r)), u=np.zeros((0, m)),
                       u_lower=np.zeros((0, r - 1, m)), h=np.zeros(0), window=w, noise_std=sigma)
    window = np.arange(-reach, reach + 1)  # every sample the stencil spans (edges of the held intervals)
    points = window[::s]  # the stencil's own samples
    grid = np.broadcast_to(times, (B, T1)) if times.ndim == 1 else times
    t_window = grid[state[:, None], step[:, None] + window] - grid[state, step][:, None]  # (N, 2·reach+1)
    tol = 1e-9 * max(1.0, float(np.abs(t_window).max()))
    if np.allclose(t_window, t_window[:1], rtol=0.0, atol=tol):
        t_window = t_window[:1]  # a uniform grid: one set of weights for every row
    t_points = t_window[..., ::s]
    W = stencil_weights(t_points, r, degree)  # (1 or N, r, P)
    samples = h[state[:, None], step[:, None] + points]  # (N, P)
    derivs = np.einsum("nrp,np->nr", np.broadcast_to(W, (len(step), *W.shape[1:])), samples)
    omega = control_weights(W, t_points, t_window, r)  # (1 or N, r, 2·reach)
    held = u[state[:, None], step[:, None] + window[:-1]]  # (N, 2·reach, m)
    paired = np.einsum("nri,nim->nrm", np.broadcast_to(omega, (len(step), *omega.shape[1:])), held)
    return Targets(state=state, step=step, derivs=derivs, u=paired[:, r - 1], u_lower=paired[:, : r - 1],
                   h=h[state, step], window=w, noise_std=sigma)

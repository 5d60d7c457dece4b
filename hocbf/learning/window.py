"""The Savitzky–Golay half-width from the noise level: least predicted mean-squared error of ``h^(r)``.

For half-width ``w`` (degree ``d``) the estimate of ``h^(r)`` is ``Σ_j W_j h(t_k + τ_j)``. White noise of std
``σ`` on each sample adds variance ``σ² Σ_j W_j²``; the first Taylor term the fit does not reproduce adds the
bias ``c_p h^(p)``, ``c_p = Σ_j W_j τ_j^p / p!`` (``p = d+1``, or ``d+2`` where symmetry cancels it). The mean
of ``h^(p)²`` is estimated from the data by a wide degree-``p+2`` fit, less that fit's own noise variance; ``σ``
is the declared noise when there is one, else `noise_level`. The chosen ``w`` minimizes
``σ² Σ W² + c_p² E[h^(p)²]`` over ``w_min … min(MAX_WINDOW, what the longest trajectory holds)``.
"""
from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from hocbf.errors import ConfigError

from .stencil import stencil_weights

#: the widest half-width (in stencil points) `choose_window` tries
MAX_WINDOW = 30


class Stencil(Protocol):
    """What `choose_window` needs of a `hocbf.learning.targets.Differentiator`."""

    step: int

    def half_width(self, r: int) -> int: ...

    def poly_degree(self, r: int, window: int | None = None) -> int: ...


def noise_level(h: np.ndarray, lengths: np.ndarray, order: int) -> float:
    """The std of white noise on ``h: (B, T+1)``: a MAD of its ``order``-th differences in the active parts."""
    d = np.diff(h, n=order, axis=1)  # (B, T+1-order)
    valid = np.arange(d.shape[1])[None, :] + order <= np.asarray(lengths)[:, None]
    d = d[valid]
    if d.size == 0:
        return 0.0
    mad = np.median(np.abs(d - np.median(d)))
    return float(1.4826 * mad / math.sqrt(math.comb(2 * order, order)))


def _windows(h: np.ndarray, lengths: np.ndarray, half: int, step: int) -> np.ndarray:
    """Every ``2·half+1``-sample stencil (spacing ``step``) that lies in an active part: ``(N, 2·half+1)``."""
    reach = half * step
    B, T1 = h.shape
    centers = np.arange(reach, T1 - reach)
    b, col = np.nonzero(centers[None, :] <= np.asarray(lengths)[:, None] - reach)
    offsets = np.arange(-reach, reach + 1, step)
    return h[b[:, None], centers[col][:, None] + offsets]


def bias_term(weights: np.ndarray, tau: np.ndarray, degree: int) -> tuple[int, float]:
    """The first Taylor order ``p > degree`` the stencil ``weights: (P,)`` at ``tau: (P,)`` does not cancel, and
    its coefficient ``c_p = Σ W τ^p / p!``."""
    for p in (degree + 1, degree + 2):
        terms = weights * tau**p / math.factorial(p)
        if abs(terms.sum()) > 1e-9 * np.abs(terms).sum():
            return p, float(terms.sum())
    return degree + 2, 0.0


def derivative_power(h: np.ndarray, lengths: np.ndarray, p: int, spacing: float, step: int, sigma: float) -> float:
    """``E[h^(p)²]`` along the trajectories: a wide degree-``p+2`` fit's ``h^(p)`` squared, less its noise part."""
    half = 2 * p + 2
    tau = spacing * np.arange(-half, half + 1, dtype=np.float64)
    w = stencil_weights(tau[None], p, p + 2)[0, p - 1]
    est = _windows(h, lengths, half, step) @ w
    return max(float(np.mean(est**2)) - sigma**2 * float(np.sum(w**2)), 0.0)


def predicted_errors(h: np.ndarray, lengths: np.ndarray, r: int, diff: Stencil, spacing: float,
                     sigma: float, widths: np.ndarray) -> np.ndarray:
    """The predicted mean-squared error of ``h^(r)`` at each half-width of ``widths: (W,)``: ``(W,)``."""
    power: dict[int, float] = {}
    out = []
    for w in widths:
        degree = diff.poly_degree(r, int(w))
        tau = spacing * np.arange(-w, w + 1, dtype=np.float64)
        weights = stencil_weights(tau[None], r, degree)[0, r - 1]
        p, c = bias_term(weights, tau, degree)
        if p not in power:
            power[p] = derivative_power(h, lengths, p, spacing, diff.step, sigma)
        out.append(sigma**2 * float(np.sum(weights**2)) + c**2 * power[p])
    return np.asarray(out)


def samples_needed(r: int, diff: Stencil) -> int:
    """The fewest samples a trajectory needs for ``window="auto"`` to estimate the bias of order ``r``."""
    degree = diff.poly_degree(r, MAX_WINDOW)
    return 2 * (2 * (degree + 2) + 2) * diff.step + 1


def choose_window(h: np.ndarray, times: np.ndarray, lengths: np.ndarray, r: int, diff: Stencil,
                  noise_std: float | None = None) -> tuple[int, float]:
    """The half-width (stencil points) of least predicted error for ``h: (B, T+1)``, and the noise std used.

    ``noise_std``: the std of the noise on each ``h`` sample (``None`` or NaN: `noise_level` of the data).
    """
    lengths = np.asarray(lengths, dtype=np.int64)
    longest = int(lengths.max()) if lengths.size else 0
    need = samples_needed(r, diff)
    if longest + 1 < need:
        raise ConfigError(f'savgol window "auto" (diff_window) needs a trajectory of at least {need} samples to '
                          f"estimate the bias of h^({r}); the longest has {longest + 1}. Set diff_window to an integer "
                          "half-width, or record longer runs")
    grid = np.asarray(times, dtype=np.float64)
    steps = np.diff(grid, axis=-1)
    spacing = float(np.median(steps)) * diff.step  # non-uniform times: the choice is made on the median step
    sigma = float(noise_std) if noise_std is not None and math.isfinite(noise_std) else noise_level(h, lengths, r + 2)
    w_min = diff.half_width(r)
    w_max = max(w_min, min(MAX_WINDOW, longest // (2 * diff.step)))
    widths = np.arange(w_min, w_max + 1)
    mse = predicted_errors(h, lengths, r, diff, spacing, sigma, widths)
    return int(widths[int(np.argmin(mse))]), sigma

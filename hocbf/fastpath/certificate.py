"""The safety-filter QP's own optimality certificate: how far ``u`` is from optimal, relative to the problem's scale.

For ``min ½‖u − k‖²`` s.t. ``A u >= b``, ``lb <= u <= ub`` (rows normalized, ``A_n u >= b_n``, so that every
residual is in the units of ``u``), `residual` gives per state the largest of

- primal feasibility: ``max(0, b_n − A_n u)`` (hard states) and the box ``max(0, lb − u, u − ub)``;
- stationarity with dual feasibility and complementarity: ``‖u − k − Gᵀν‖`` for the best ``ν >= 0`` on the
  constraints active at ``u`` (slack within the tolerance; an inactive one has ``ν = 0``), found by NNLS;

divided by the problem's scale ``max(|k|, |u|, |finite box|, |b_n|)`` (no ``1 +``: units cancel). A relaxed state (``least-violation``) is
certified lexicographically: stage 1, ``u`` minimizes ``½‖max(0, b_n − A_n u)‖²`` on the box (its projected
gradient ``A_nᵀ v`` vanishes: the least violation's optimality), then stage 2, the KKT conditions above with
the rows held at their violations ``b_n − v``. The ``slack`` policy's ``u`` has ``u − k − ρ A_nᵀ v`` in the
box's normal cone. An exact solution has a residual at rounding (``1e-15``); `hocbf.fastpath.validate`
accepts the fused QP where it is below `CERTIFICATE_TOL`, whatever a reference solver reached.
"""
from __future__ import annotations

import numpy as np

#: the largest certificate residual (relative to the problem's scale) validation accepts
CERTIFICATE_TOL = 1e-9


def nnls(M: np.ndarray, d: np.ndarray) -> np.ndarray:
    """``ν: (a,)`` = argmin over ``ν >= 0`` of ``‖M ν − d‖`` for a small ``M: (m, a)`` (Lawson–Hanson's active set).

    Here rather than scipy.optimize's: importing that costs 0.45 s, a third of a filter's cold set-up."""
    m, a = M.shape
    nu, P = np.zeros(a), np.zeros(a, dtype=bool)
    w = M.T @ d  # the dual: in the units of M·d, as its tolerance
    tol = 10 * np.finfo(float).eps * max(m, a) * float(np.abs(M).sum(0).max(initial=0.0)) * float(np.abs(d).max())
    for _ in range(3 * a + 3):
        if P.all() or w[~P].max() <= tol:
            break
        P[np.flatnonzero(~P)[np.argmax(w[~P])]] = True
        while True:
            s = np.zeros(a)
            s[P] = np.linalg.lstsq(M[:, P], d, rcond=None)[0]
            if (s[P] > 0).all():
                break
            neg = np.flatnonzero(P & (s <= 0))  # step back to where the first of these reaches 0; it leaves
            ratio = nu[neg] / np.maximum(nu[neg] - s[neg], 1e-300)
            nu = nu + ratio.min() * (s - nu)
            P[neg[np.argmin(ratio)]] = False
            P &= nu > 0
            nu[~P] = 0.0
            if not P.any():
                s = nu
                break
        nu = s
        w = M.T @ (d - M @ nu)
    return nu


def _stationarity(d: np.ndarray, G: np.ndarray) -> float:
    """``min over ν >= 0 of ‖d − Gᵀν‖`` (``G: (a, m)`` the active constraints' inward normals)."""
    if not len(G):
        return float(np.abs(d).max(initial=0.0))
    nu = nnls(G.T, d)
    return float(np.abs(d - G.T @ nu).max(initial=0.0))


def residual_one(k: np.ndarray, A: np.ndarray, b: np.ndarray, lb: np.ndarray, ub: np.ndarray, u: np.ndarray,
                 relaxed: bool, rho: float = 0.0, tol: float = CERTIFICATE_TOL) -> float:
    """The certificate residual of one state (``A: (q, m)``); a ``relaxed`` one (the hard QP infeasible) by the
    least violation's optimality, or by the ``slack`` policy's where ``rho > 0`` (its weight)."""
    norm = np.linalg.norm(A, axis=1)
    norm = np.where(norm > 0, norm, 1.0)
    An, bn = A / norm[:, None], b / norm
    box = np.concatenate([lb[np.isfinite(lb)], ub[np.isfinite(ub)]])
    scale = max(np.abs(k).max(initial=0.0), np.abs(u).max(initial=0.0), np.abs(box).max(initial=0.0),
                np.abs(bn).max(initial=0.0))
    scale = scale if scale > 0 else 1.0  # units cancel: no "1 +" that would set a unit
    slack = An @ u - bn
    v = np.maximum(-slack, 0.0)
    worst = float(np.maximum(lb - u, 0.0).max(initial=0.0) + np.maximum(u - ub, 0.0).max(initial=0.0))
    at_lb, at_ub = u - lb <= tol * scale, ub - u <= tol * scale
    m = len(u)
    box_normals = np.vstack([np.eye(m)[at_lb], -np.eye(m)[at_ub]])
    if relaxed:
        g = An.T @ v  # minus the gradient of ½‖v‖² (stage 1), or of the slack penalty over ρ
        if rho > 0:  # u − k − ρ A_nᵀ v in the box's normal cone
            d = (u - k) - rho * g
            return max(worst, _stationarity(d, box_normals) / (scale + rho * np.abs(g).max(initial=0.0)))
        worst = max(worst, _stationarity(-g, box_normals) / scale)  # stage 1: −A_nᵀ v in the normal cone
        bn = bn - v  # stage 2: the rows held at their least violations
        slack = An @ u - bn
    else:
        worst = max(worst, float(v.max(initial=0.0)) / scale)
    active = slack <= tol * scale
    G = np.vstack([An[active], box_normals])
    return max(worst, _stationarity(u - k, G) / scale)


def residual(k: np.ndarray, A: np.ndarray, b: np.ndarray, lb: np.ndarray, ub: np.ndarray, u: np.ndarray,
             relaxed: np.ndarray, rho: float = 0.0) -> np.ndarray:
    """`residual_one` per state: ``k, u, lb, ub: (B, m)``, ``A: (B, q, m)``, ``b: (B, q)``, ``relaxed: (B,)``; ``(B,)``."""
    return np.array([residual_one(k[i], A[i], b[i], lb[i], ub[i], u[i], bool(relaxed[i]), rho)
                     for i in range(len(k))])

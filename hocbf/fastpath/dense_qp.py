"""An exact dense QP in C (Goldfarb–Idnani dual active set), for the fused multi-row fast path.

``DENSE_QP_C`` is the C of ``hocbf/fastpath/c/dense_qp.c`` (C99, no malloc, no globals, needs ``<math.h>`` and ``<stdint.h>``)
after the ``#define`` lines of `DEFINES` (the constants shared with Python); it defines

    static int hocbf_dense_qp(int m, int q, const double *k, const double *A, const double *b,
                              const double *lb, const double *ub, int policy, double rho,
                              double *u, double *viol);

for ``min ½‖u − k‖²  s.t.  A u >= b,  lb <= u <= ub`` with ``m <= HOCBF_QP_MAXM = 12`` controls and
``q <= HOCBF_QP_MAXQ = 40`` rows. ``A`` is ``(q, m)`` row-major, ``b: (q,)``, ``k, lb, ub: (m,)``
(``±INFINITY`` for a missing bound; ``lb <= ub`` is assumed). It writes ``u: (m,)`` and the violation of
each row ``viol: (q,) = max(0, b − A u)`` (in the units of ``b``; 0 where OPTIMAL) and returns the status of `hocbf.qp`:

- ``0`` OPTIMAL: the hard QP is feasible and ``u`` is its minimiser.
- ``1`` RELAXED: the hard QP is infeasible; ``u`` follows ``policy``:
  ``HOCBF_QP_LEAST_VIOLATION (0)``: first the least row-normalized violation within the box
  (stage 1: ``min ½‖s‖²`` over ``(u, s)`` with ``A_n u + s >= b_n``, ``s >= 0``, the box, where
  ``A_n, b_n`` are the rows divided by ``‖a_i‖``, so units cancel), then the ``u`` nearest ``k`` at
  that violation (stage 2). Stage 1 is solved as the strictly convex ``min ½‖s‖² + ½ε‖u − k‖²``,
  ``ε = HOCBF_QP_LV_EPS = 1e-8`` (dimensionless), refined by ``HOCBF_QP_REFINE = 1`` proximal step
  (as `hocbf.qp.QPBackend.least_violation`, the one driver of every backend: one step leaves an O(ε²)
  error, so the violations are the least ones to rounding), then
  stage 2 exactly with the violations it found. Stage 1 eliminates ``s = (b_n − A_n u)₊`` and runs a
  primal-dual active set on the violated rows and the bounds (`hocbf_dense_pdas`: m × m Cholesky
  solves, a KKT check at the end; the refinement starts from its sets), falling back to
  Goldfarb–Idnani on the ``(u, s)`` QP where it does not converge; stage 2 starts Goldfarb–Idnani
  from stage 1's active bounds and violated rows (where their multipliers are >= 0).
  ``HOCBF_QP_SLACK (1)``: ``min ½‖u − k‖² + ½ρ‖s‖²`` with ``A_n u + s >= b_n``, ``s >= 0``, the box:
  ``s`` is in the units of ``u`` (a row-normalized distance), so ``ρ = rho`` is dimensionless (on the raw
  rows it is the weight ``ρ/‖a_i‖²``).
- ``2`` INFEASIBLE: the hard QP is infeasible and ``policy == HOCBF_QP_RAISE (2)``; ``u`` and ``viol``
  are still the least-violation ones, for the error message.
- ``3`` (``FAILED``): the iteration limit was hit (not seen on any test problem; `solve` raises a
  `hocbf.errors.SolverError`, as the torch `active-set` backend does).

The box is hard under every policy. A row with ``a = 0`` is satisfied or violated whatever ``u``;
parallel and duplicate rows are handled by the active set (a row whose normal lies in the span of the
active ones is never added). Infeasibility is proved, not guessed: one row cannot hold anywhere in the
box (by more than 1e-9 of its scale, `hocbf_box_infeasible`, which spares the hard QP), or the dual
step is unbounded.

`build_batch` compiles it with `hocbf.fastpath.cbuild` together with
``int64_t hocbf_dense_qp_batch(int64_t B, int m, int q, k, A, b, lb, ub, int policy, double rho, u, viol,
int64_t *status)`` (arrays of ``B`` problems, C-contiguous), which loops over the states in C, and
`solve` calls that from numpy.
"""
from __future__ import annotations

import ctypes
from functools import lru_cache

import numpy as np

from ..errors import ConfigError, SolverError
from ..qp import LV_EPS, REFINE_STEPS
from . import cbuild

MAXM, MAXQ = 12, 40
LEAST_VIOLATION, SLACK, RAISE = 0, 1, 2
POLICY_CODES = {"least-violation": LEAST_VIOLATION, "slack": SLACK, "raise": RAISE}
FAILED = 3
#: proximal refinements of least-violation's stage 1 in C: as many as `hocbf.qp.QPBackend.least_violation`
REFINE = REFINE_STEPS

#: the one template: the constants C shares with Python, written before ``hocbf/fastpath/c/dense_qp.c``
DEFINES = {"HOCBF_QP_MAXM": MAXM, "HOCBF_QP_MAXQ": MAXQ, "HOCBF_QP_LEAST_VIOLATION": LEAST_VIOLATION,
           "HOCBF_QP_SLACK": SLACK, "HOCBF_QP_RAISE": RAISE, "HOCBF_QP_LV_EPS": LV_EPS, "HOCBF_QP_REFINE": REFINE}
DENSE_QP_C = "".join(f"#define {name} {value!r}\n" for name, value in DEFINES.items()) + cbuild.c_source("dense_qp.c")
BATCH_C = "#include <math.h>\n#include <stdint.h>\n" + DENSE_QP_C + cbuild.c_source("dense_qp_batch.c")


@lru_cache(maxsize=1)
def build_batch() -> ctypes.CDLL:
    """The compiled ``hocbf_dense_qp_batch`` (cached on disk by `cbuild.build`)."""
    lib = cbuild.build(BATCH_C)
    ptr = ctypes.c_void_p
    lib.hocbf_dense_qp_batch.restype = ctypes.c_int64
    lib.hocbf_dense_qp_batch.argtypes = [ctypes.c_int64, ctypes.c_int, ctypes.c_int, ptr, ptr, ptr, ptr, ptr,
                                         ctypes.c_int, ctypes.c_double, ptr, ptr, ptr]
    return lib


def solve(k: np.ndarray, A: np.ndarray, b: np.ndarray, lb: np.ndarray, ub: np.ndarray,
          policy: str = "least-violation", rho: float = 1e6) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``u: (B, m)``, ``status: (B,)`` and ``viol: (B, q)`` for ``k, lb, ub: (B, m)``, ``A: (B, q, m)``, ``b: (B, q)``."""
    B, q, m = A.shape
    if m > MAXM or q > MAXQ:
        raise ConfigError(f"the dense QP takes m <= {MAXM} controls and q <= {MAXQ} rows, got m={m}, q={q}")
    if policy not in POLICY_CODES:
        raise ConfigError(f"dense QP policy {policy!r} is not one of {tuple(POLICY_CODES)}")
    data = [np.ascontiguousarray(np.broadcast_to(a, s), dtype=np.float64)
            for a, s in ((k, (B, m)), (A, (B, q, m)), (b, (B, q)), (lb, (B, m)), (ub, (B, m)))]
    u, viol, status = np.empty((B, m)), np.empty((B, q)), np.empty(B, dtype=np.int64)
    failed = build_batch().hocbf_dense_qp_batch(B, m, q, *(a.ctypes.data for a in data), POLICY_CODES[policy],
                                                float(rho), u.ctypes.data, viol.ctypes.data, status.ctypes.data)
    if failed >= 0:
        raise SolverError(f"the dense QP hit its iteration limit on state {failed}")
    return u, status, viol

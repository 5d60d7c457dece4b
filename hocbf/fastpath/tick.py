"""One state per call, for a control loop's tick: the kernel on preallocated numpy buffers, one ctypes call.

`SafetyFilter.step` lands here. The batch path (`FastFilter.run`) allocates an output tensor, slices it
into a `FusedResult` and pays torch's dispatch on each of those ops: about 20 µs for one state, most of it
not the kernel. A `Tick` owns the kernel's buffers (``x: (n,)``, ``t: (1,)``, ``k: (m,)``, the output row)
and calls the C function through a prototype without argument conversion.
"""
from __future__ import annotations

import ctypes

import numpy as np

from ..errors import NonFiniteError
from .plan import Kernel


class Tick:
    """``kernel`` (generated C, QP fused, no torch residual) for one state: `__call__` writes ``u: (m,)``."""

    def __init__(self, kernel: Kernel, n: int, m: int) -> None:  # noqa: D107
        self.kernel, self.n, self.m = kernel, n, m
        self.x, self.t, self.k, self.out = np.zeros(n), np.zeros(1), np.zeros(m), np.zeros(kernel.width)
        self._u = self.out[kernel.offsets["u"]:kernel.offsets["u"] + m]
        self._status = kernel.offsets["status"]
        fixed = {"x": self.x, "t": self.t, "k": self.k}
        self._args = [ctypes.c_int64(1)]
        self._p_at = None
        for i, name in enumerate(kernel.arguments):
            if name in fixed:
                self._args.append(ctypes.c_void_p(fixed[name].ctypes.data))
            elif name == "p":
                self._p_at, self._p = i + 1, None
                self._args.append(ctypes.c_void_p(0))
            elif name == "w":  # the fused networks' weights: one tensor the kernel keeps
                self._args.append(ctypes.c_void_p(kernel.weights.data_ptr()))  # type: ignore[union-attr]
            else:
                raise ValueError(f"a Tick takes no kernel input {name!r}")
        self._args.append(ctypes.c_void_p(self.out.ctypes.data))
        address = ctypes.cast(kernel.c, ctypes.c_void_p).value
        self._fn = ctypes.CFUNCTYPE(ctypes.c_int64)(address)  # arguments passed as ctypes objects, unconverted

    @staticmethod
    def takes(kernel: Kernel) -> bool:
        """Whether ``kernel`` runs as a `Tick`: C, its QP fused, every input a buffer (no torch residual)."""
        return kernel.c is not None and kernel.spec.qp is not None and "r" not in kernel.arguments

    def __call__(self, x, t: float, u_nominal=None, out: np.ndarray | None = None) -> tuple[np.ndarray, int] | None:
        """Run one state: ``u: (m,)`` (into ``out`` when given, else a new array) and the status (``0``:
        optimal, else relaxed), or ``None`` for a non-finite row (the batch path names it)."""
        try:
            self.x[:] = x
            if u_nominal is not None:
                self.k[:] = u_nominal
        except (ValueError, TypeError, RuntimeError):  # a wrong size, a tensor that requires grad, ...: the batch
            return None  # path converts what it can and names what it cannot
        if u_nominal is not None and not np.isfinite(self.k).all():
            raise NonFiniteError(f"u_nominal is NaN/inf: {self.k.tolist()} at x = {self.x.tolist()}; the filter "
                                 "needs a finite nominal input")
        self.t[0] = t
        if self._p_at is not None:
            p = self.kernel.params.vector()  # type: ignore[union-attr]  # rebuilt only after a change
            if p is not self._p:
                self._p, self._args[self._p_at] = p, ctypes.c_void_p(p.data_ptr())
        code = self._fn(*self._args)  # ``-1 −`` the infeasible count, else the bad state (`codegen.c_source`)
        if code >= 0:
            return None
        status = 0 if code == -1 else int(self.out[self._status])
        if out is None:
            return self._u.copy(), status
        out[...] = self._u
        return out, status

"""`HOCBF`: the high-order CBF chain of a barrier on a system (paper eq. 7-8)."""
from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from . import taylor
from .barrier import Barrier
from .class_k import ClassK, Linear, as_class_k, check_class_k
from .errors import ConfigError, HocbfError, NonFiniteError, RelativeDegreeError, ShapeError
from .jet import Jet, jet_function, lie_gain_and_size
from .system import System
from .user_code import check_shapes, raise_diagnosed

if TYPE_CHECKING:
    from .residual import ResidualModel

AlphaLike = ClassK | Callable[[Tensor], Tensor] | str


def sample_states(system: System, n: int = 64, seed: int = 0, scale: float = 2.0,
                  dtype: torch.dtype = torch.float64) -> tuple[Tensor, Tensor]:
    """Seeded sample states ``(n, state_dim)`` and times ``(n,)`` for checks and detection."""
    gen = torch.Generator().manual_seed(seed)
    x = scale * torch.randn(n, system.state_dim, generator=gen, dtype=dtype)
    t = 5.0 * torch.rand(n, generator=gen, dtype=dtype)
    return x, t


def detect_relative_degree(system: System, barrier: Barrier, x: Tensor, t: Tensor,
                           tol: float = 1e-8, max_degree: int = 6, q: int | None = None) -> int:
    """The first ``j`` with ``L_g L_f^(j-1) h ≠ 0`` on the sample states.

    Relative, so that the answer does not depend on the units of ``h``, ``x`` or ``u``: ``L_g φ = ∇φ·g``
    (``φ = L_f^(j-1) h``) counts as zero where ``|∇φ·g| <= tol·(|∇φ|·|g|)`` (the size of its terms, which
    its rounding error is relative to; at least 64 ulp of the dtype) on every sample state.
    For a vector barrier of ``q`` rows, every row must have the same ``j``; rows that differ (or
    have none) are named in the error.
    """
    names = barrier.row_names(q)
    found: list[int | None] = [None] * len(names)
    rel = max(float(tol), 64 * torch.finfo(x.dtype).eps) if x.is_floating_point() else float(tol)
    for j in range(1, max_degree + 1):
        try:
            gain, size = lie_gain_and_size(system, barrier, j, x, t, vector=q is not None)
        except HocbfError:
            raise
        except Exception as exc:  # a raw torch error: name the function and the pattern
            raise_diagnosed(system, barrier, x, t, exc)
        if not bool(torch.isfinite(gain).all()):
            raise NonFiniteError(f"L_g L_f^{j - 1} h of {barrier.name} on {system.name} is NaN/inf on sample states: "
                                 "a derivative of f, g or h is not defined there")
        above = gain.abs() > rel * size
        nonzero = above.reshape(gain.shape[0], len(names), -1).any(2).any(0).tolist()
        found = [j if (r is None and nz) else r for r, nz in zip(found, nonzero)]
        if all(r is not None for r in found):
            break
    missing = [name for name, r in zip(names, found) if r is None]
    if missing:
        raise RelativeDegreeError(
            f"{', '.join(missing)} has no relative degree <= {max_degree} on {system.name}: "
            f"L_g L_f^j h vanishes on every sample state (relative tolerance {rel:g} of |grad L_f^j h|·|g|)")
    if len(set(found)) > 1:
        rows = ", ".join(f"{name}: {r}" for name, r in zip(names, found))
        raise RelativeDegreeError(
            f"the rows of the vector barrier {barrier.name} have different relative degrees on {system.name} "
            f"({rows}): hocbf needs one relative degree per barrier; split the rows of other degrees into "
            "another barrier")
    return found[0]


class HOCBF:
    """A barrier of relative degree ``r`` on a system, with class-K ``alphas`` and ``c_j > 0``.

    ``ψ_0 = h``, ``ψ_j = ψ_{j-1}' + c_j α_j(ψ_{j-1})``; the constraint is ``ψ_r >= 0``,
    i.e. ``a·u >= b`` with ``a = L_g ψ_{r-1}`` (paper eq. 8).

    A vector barrier (``h: (B, q)``) gives q rows, each its own chain; ``alphas`` and ``c`` are
    then shared by all rows, or given per row as a list of q lists (each: one entry per order,
    or one entry for all orders), e.g. ``c=[[1.0], [2.0]]``. Its jet is ``values: (B, q, r)``,
    and `constraint` returns ``a: (B, q, m)``, ``b: (B, q)``; ``row_names`` names the rows.

    Args:
        alphas: one class-K function per order (or one for all; names such as ``"linear"``).
        c: the constants ``c_1 … c_r`` (or one for all). A float tensor of shape ``(r,)`` (or ``()``) makes
            them a run-time parameter of the filter, ``"<barrier>.c"``: read at every call (the generated
            code too), set by `SafetyFilter.update`, and differentiable (a ``c`` that requires grad gets a
            gradient of ``u``: learning the constants).
        relative_degree: overrides the barrier's declared one; else detected on samples.
        tol: the relative tolerance of the detection (``|L_g L_f^j h| <= tol·|∇L_f^j h|·|g|`` counts as
            zero: the same answer in any units of ``h``, see `detect_relative_degree`).
        samples: states and times ``(x, t)`` for the shape check and the detection.
    """

    def __init__(self, barrier: Barrier, system: System, alphas: AlphaLike | Sequence[AlphaLike] = "linear",
                 c: float | Sequence[float] = 1.0, *, relative_degree: int | None = None, tol: float = 1e-8,
                 samples: tuple[Tensor, Tensor] | None = None) -> None:
        if not isinstance(system, System) or not isinstance(barrier, Barrier):
            raise ConfigError(f"HOCBF(barrier, system) takes a hocbf.Barrier and a hocbf.System, got "
                              f"{type(barrier).__name__} and {type(system).__name__}")
        self.barrier, self.system = barrier, system
        x, t = samples if samples is not None else sample_states(system)
        self.q = check_shapes(system, barrier, x, t)
        labels = barrier.labels
        if labels is not None and (self.q is None or len(labels) != self.q
                                   or not all(isinstance(v, str) for v in labels)):
            what = "a scalar h (B,)" if self.q is None else f"q = {self.q} rows (h: (B, {self.q}))"
            raise ConfigError(f"{barrier.name}.labels must be {self.q} strings, one per row, for {what}; "
                              f"got {list(labels)!r}")
        #: the names of the rows, in order: ``[name]`` or ``name[label]`` per row
        self.row_names = barrier.row_names(self.q)
        detected = detect_relative_degree(system, barrier, x, t, tol, q=self.q)
        declared = relative_degree if relative_degree is not None else barrier.relative_degree
        if declared is not None and (isinstance(declared, bool) or not isinstance(declared, int) or declared < 1):
            raise RelativeDegreeError(f"{barrier.name} relative degree must be an integer >= 1, got {declared!r}")
        if declared is not None and declared != detected:
            raise RelativeDegreeError(
                f"{barrier.name} declares relative degree {declared} on {system.name}, but "
                f"L_g L_f^{detected - 1} h is not zero on sample states (detected {detected}); "
                "fix the declaration or the barrier")
        r = self.relative_degree = detected
        # per order: one value for every row, or a tuple of q (one per row)
        self.alphas = [_each(as_class_k, a) for a in _per_row(alphas, r, self.q, "alphas")]
        for j, alpha in enumerate(self.alphas):
            for i, a in enumerate(alpha if isinstance(alpha, tuple) else (alpha,)):
                check_class_k(a, f"HOCBF alphas[{j}] of {self.row_names[i] if isinstance(alpha, tuple) else barrier.name}")
        #: the constants as a tensor, where ``c`` was given as one (a run-time parameter ``"<barrier>.c"``)
        self.c_tensor: Tensor | None = None
        self.K_tensor: Tensor | None = None
        if isinstance(c, Tensor):
            self.c_tensor = _gain_tensor(c, r, f"HOCBF constants c of {barrier.name}")
            c = self.c_tensor.detach().reshape(-1).tolist() if self.c_tensor.dim() else float(self.c_tensor)
        constants = _per_row(c, r, self.q, "c")
        if any(isinstance(v, (str, bool)) for cj in constants for v in (cj if isinstance(cj, tuple) else (cj,))):
            raise ConfigError(f"HOCBF constants c must be numbers, got c = {c!r}")
        self.c = [_each(lambda v: _numbers([v], "HOCBF constants c")[0], cj) for cj in constants]
        bad = [v for cj in self.c for v in (cj if isinstance(cj, tuple) else (cj,)) if not 0 < v < math.inf]
        if bad:
            raise ConfigError(f"HOCBF constants c_j must be > 0 and finite, got c = {self.c}")
        self.K: list[float] | None = None
        self._complex_poles = False
        self._jet = jet_function(system, barrier, r, vector=self.q is not None)

    @classmethod
    def exponential(cls, barrier: Barrier, system: System, K: Sequence[float], **kwargs) -> HOCBF:
        """The ECBF ``h^(r) + k_{r-1} h^(r-1) + … + k_0 h >= 0`` as a linear chain.

        ``c_j`` are the negated roots of ``s^r + k_{r-1}s^{r-1} + … + k_0`` (largest first);
        ``K`` must be Hurwitz; with complex poles the ECBF row is used as is (no real ``ψ_j``).
        A float tensor ``K: (r,)`` is a run-time parameter of the filter, ``"<barrier>.K"``: the row is then
        the ECBF row ``h^(r) + Σ k_j h^(j) >= 0`` itself (the same row), read at every call and
        differentiable in ``K`` (Hurwitz is checked here, on its value at construction).
        """
        K_tensor = None
        if isinstance(K, Tensor):
            K_tensor = _gain_tensor(K, None, f"ECBF gain K of {barrier.name}")
            K = K_tensor.detach().reshape(-1).tolist()
        K = _numbers(K, "ECBF gain K")
        if not K or not all(math.isfinite(k) for k in K):
            raise ConfigError(f"ECBF gain K must be a non-empty list of finite numbers, got {K}")
        roots = np.roots([1.0, *reversed(K)])
        if not np.all(roots.real < 0):
            raise ConfigError(f"ECBF gain K = {K} is not Hurwitz: s^{len(K)} + ... has roots {roots.tolist()}")
        # repeated real poles come back from np.roots with tiny imaginary parts
        complex_poles = bool(np.any(np.abs(roots.imag) > 1e-6 * np.maximum(1, np.abs(roots))))
        c = sorted((-roots.real).tolist(), reverse=True)
        self = cls(barrier, system, alphas=Linear(), c=1.0, **kwargs)
        if self.relative_degree != len(K):
            raise ConfigError(f"ECBF gain K has {len(K)} entries but {barrier.name} has relative degree "
                              f"{self.relative_degree} on {system.name}")
        self.c = c
        self.K = K
        self.K_tensor = K_tensor
        self._complex_poles = complex_poles
        return self

    @property
    def tensor_constants(self) -> tuple[tuple[str, str], ...]:
        """The constants given as tensors: ``(name, attribute)`` pairs, the filter's run-time parameters
        ``"<barrier>.<name>"`` (`hocbf.params`)."""
        return tuple((name, attr) for name, attr in (("c", "c_tensor"), ("K", "K_tensor"))
                     if getattr(self, attr) is not None)

    @classmethod
    def for_initial_set(cls, barrier: Barrier, system: System, alphas: AlphaLike | Sequence[AlphaLike],
                        x0: Tensor, margin: float = 0.1, t0: float = 0.0,
                        controller: Callable[[Tensor, Tensor], Tensor] | None = None, **kwargs) -> HOCBF:
        """Constants ``c_j`` so that every start ``x0: (B, n)`` lies in ``∩ Int(C_j)`` (Proposition 1).

        Recursively ``c_j = max(0, max_x0 −ψ'_{j-1}/α_j(ψ_{j-1})) + margin``; ``c_r`` does the same
        for the top constraint under ``controller`` (``u = 0`` if none). ``margin > 0`` (finite) keeps
        every start strictly inside each ``C_j`` (with ``0`` the worst start would lie on a boundary).
        """
        name = f"HOCBF.for_initial_set({barrier.name})"
        if isinstance(margin, bool) or not isinstance(margin, numbers.Real) or not 0 < margin < math.inf:
            raise ConfigError(f"{name}: margin must be a finite number > 0 (it keeps the starts strictly inside "
                              f"every C_j; c_j = its bound + margin), got margin = {margin!r}")
        probe = cls(barrier, system, alphas, c=1.0, **kwargs)
        x0 = _check_starts(name, system, x0)
        r, t = probe.relative_degree, torch.full((x0.shape[0],), float(t0), dtype=x0.dtype)
        jet = probe.jet(x0, t)
        if not bool((jet.values[..., 0] > 0).all()):
            outside = (jet.values[..., 0] <= 0).reshape(x0.shape[0], -1)
            rows = [n for n, bad in zip(probe.row_names, outside.any(0).tolist()) if bad]
            raise ConfigError(f"{name}: {int(outside.any(1).sum())} start(s) are not in "
                              f"Int(C_1) (h <= 0 for {', '.join(rows)})")
        u = controller(x0, t) if controller is not None else torch.zeros(x0.shape[0], system.control_dim, dtype=x0.dtype)
        if not isinstance(u, Tensor) or tuple(u.shape) != (x0.shape[0], system.control_dim):
            got = tuple(u.shape) if isinstance(u, Tensor) else type(u).__name__
            raise ShapeError(f"{name}: controller(x0, t) returned {got}, expected {(x0.shape[0], system.control_dim)}")
        h_series = taylor.from_derivatives([*jet.values.unbind(-1), jet.top(u.to(x0.dtype))])
        finite = torch.stack([torch.isfinite(v).reshape(x0.shape[0], -1).all(1) for v in h_series], 1).all(1)
        if not bool(finite.all()):
            i = int(torch.nonzero(~finite)[0])
            raise NonFiniteError(f"{name}: h or a derivative of it is NaN/inf at start {i} (x0 = {x0[i].tolist()}), "
                                 "so no finite c_j puts it inside the sets")
        psi, c = h_series, []
        for j in range(r):
            value, rate = psi[0], psi[1]
            ratio = -rate / _apply(probe.alphas[j], value)
            if not bool(torch.isfinite(ratio).all()):
                i = int(torch.nonzero(~torch.isfinite(ratio.reshape(x0.shape[0], -1)).all(1))[0])
                raise NonFiniteError(f"{name}: psi_{j} or its rate is NaN/inf at start {i} (x0 = {x0[i].tolist()}), "
                                     f"so c_{j + 1} has no finite bound there")
            bound = ratio.max(0).values.clamp(min=0.0) + margin  # per row for q rows
            c.append(float(bound) if bound.dim() == 0 else tuple(bound.tolist()))
            psi = _chain_step(psi, probe.alphas[j], c[-1])
        probe.c = c
        return probe

    @property
    def rows(self) -> int:
        """How many constraint rows this HOCBF gives: 1, or q for a vector barrier."""
        return 1 if self.q is None else self.q

    def jet(self, x: Tensor, t: Tensor) -> Jet:
        """The nominal jet of ``h`` at ``x: (B, n)``, ``t: (B,)``."""
        try:
            jet = self._jet(x, t)
        except HocbfError:
            raise
        except Exception as exc:  # a raw torch error: name the function and the pattern
            raise_diagnosed(self.system, self.barrier, x, t, exc)
        want = (self.relative_degree,) if self.q is None else (self.q, self.relative_degree)
        if tuple(jet.values.shape[1:]) != want:
            was = "(B,)" if self.q is None else f"(B, {self.q})"
            raise ShapeError(f"{self.barrier.name}.h(x, t) changed shape: it returned {was} at set-up and now "
                             f"{(x.shape[0], *jet.values.shape[1:-1])}; a barrier keeps its number of rows")
        return jet

    def psi(self, x: Tensor, t: Tensor, residual: ResidualModel | None = None) -> Tensor:
        """All ``ψ_0 … ψ_{r-1}``: ``(B, r)`` (``(B, q, r)`` for q rows)."""
        if self._complex_poles:
            raise ConfigError(f"{self}: ECBF gains with complex poles define no real HOCBF sets psi_j")
        jet = self._corrected(self.jet(x, t), x, t, residual)[0]
        psi, out = taylor.from_derivatives(list(jet.values.unbind(-1))), []
        for j in range(self.relative_degree):
            out.append(psi[0])
            if j < self.relative_degree - 1:
                psi = _chain_step(psi, self.alphas[j], self._c(j))
        return torch.stack(out, dim=-1)

    def constraint(self, x: Tensor, t: Tensor, residual: ResidualModel | None = None) -> tuple[Tensor, Tensor]:
        """The row ``a·u >= b``: ``a: (B, m)``, ``b: (B,)`` (q rows: ``(B, q, m)``, ``(B, q)``; a residual
        corrects the jet)."""
        jet = self.jet(x, t)
        return self.constraint_from_jet(*self._corrected(jet, x, t, residual), x=x, nominal=jet)

    def constraint_from_jet(self, jet: Jet, margin: Tensor | None = None, x: Tensor | None = None,
                            nominal: Jet | None = None) -> tuple[Tensor, Tensor]:
        """``(a, b)`` from a (possibly corrected) jet; ``margin: (B,)`` tightens ``b``; ``nominal``, the jet
        before the correction, tells a NaN of the residual from one of ``f``, ``g``, ``h``."""
        a, b = self.row_from_jet(jet, margin)
        if not (bool(torch.isfinite(a).all()) and bool(torch.isfinite(b).all())):
            self._raise_non_finite(jet, x, nominal)
        return a, b

    def row_from_jet(self, jet: Jet, margin: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """`constraint_from_jet` without the finiteness check (no data-dependent branch: traceable)."""
        if self._complex_poles or self.K_tensor is not None:  # the ECBF row itself: h^(r) + Σ k_j h^(j) >= 0
            K = self.K_tensor if self.K_tensor is not None else torch.as_tensor(self.K)
            b = -(jet.drift + jet.values @ K.to(dtype=jet.values.dtype, device=jet.values.device).reshape(-1))
        else:
            series = taylor.from_derivatives([*jet.values.unbind(-1), jet.drift])
            for j in range(self.relative_degree):
                series = _chain_step(series, self.alphas[j], self._c(j))
            b = -series[0]
        a = jet.gain
        if margin is not None:
            b = b + margin
        return a, b

    def _c(self, j: int):
        """``c_{j+1}``: the tensor's entry where the constants are a run-time parameter, else the number."""
        if self.c_tensor is None:
            if self.K_tensor is not None:  # the ψ_j of the current K: its poles
                roots = np.roots([1.0, *reversed(self.K_tensor.detach().reshape(-1).tolist())])
                return sorted((-roots.real).tolist(), reverse=True)[j]
            return self.c[j]
        return self.c_tensor[j] if self.c_tensor.dim() else self.c_tensor

    def block(self, a: Tensor, b: Tensor, jet: Jet) -> tuple[Tensor, Tensor, Tensor]:
        """Rows ``a, b`` of this HOCBF and ``h`` from its jet as ``(B, k, m)``, ``(B, k)``, ``(B, k)``."""
        if self.q is None:
            return a[:, None], b[:, None], jet.values[:, :1]
        return a, b, jet.values[..., 0]

    def _corrected(self, jet: Jet, x: Tensor, t: Tensor, residual: ResidualModel | None) -> tuple[Jet, Tensor | None]:
        if residual is None:
            return jet, None
        rem = residual(x, t)
        B, r, m = x.shape[0], self.relative_degree, self.system.control_dim
        for what, value, want in (("delta", rem.delta, (B, r)), ("sigma", rem.sigma, (B, m)), ("margin", rem.margin, (B,))):
            if value is not None and tuple(value.shape) != want:
                raise ShapeError(f"residual {type(residual).__name__} for {self.barrier.name} returned {what} of shape "
                                 f"{tuple(value.shape)}, expected {want}")
        return jet.corrected(rem.delta, rem.sigma), rem.margin

    def _raise_non_finite(self, jet: Jet, x: Tensor | None, nominal: Jet | None = None) -> None:
        def non_finite(j: Jet) -> Tensor:
            B = j.values.shape[0]
            return ~torch.cat([torch.isfinite(v).reshape(B, -1) for v in (j.values, j.drift, j.gain)], 1).all(1)

        bad = non_finite(jet)
        where = "the class-K functions or the residual" if not bool(bad.any()) else (
            f"the Lie derivatives of {self.barrier.name} along {self.system.name} (f, g or h)")
        if nominal is not None and nominal is not jet and bool(bad.any()) and not bool(non_finite(nominal).any()):
            where = "the residual: its remainder (delta or sigma) is NaN/inf"
        idx = int(torch.nonzero(bad)[0]) if bool(bad.any()) else None
        state = f" at state {x[idx].tolist()}" if (x is not None and idx is not None) else ""
        raise NonFiniteError(f"HOCBF constraint of {self.barrier.name} is NaN/inf{state}: it comes from {where}")

    def __repr__(self) -> str:
        kind = f"K={self.K}" if self.K is not None else f"alphas={self.alphas}, c={self.c}"
        return f"HOCBF({self.barrier.name} on {self.system.name}, r={self.relative_degree}, {kind})"


def _gain_tensor(value: Tensor, r: int | None, name: str) -> Tensor:
    """``value`` checked to be a float tensor of shape ``()`` or ``(r,)`` (``r=None``: any 1-D), kept as given (so
    that a gradient reaches it)."""
    if not value.is_floating_point() or value.dim() > 1 or (value.dim() == 1 and r is not None and len(value) != r) \
            or (r is None and value.dim() != 1):
        want = "a 1-D float tensor" if r is None else f"a float tensor of shape () or ({r},) (relative degree {r})"
        raise ConfigError(f"{name} must be {want}, got {value.dtype} of shape {tuple(value.shape)}")
    return value


def _check_starts(name: str, system: System, x0) -> Tensor:
    """``x0`` as a finite floating batch ``(B, n)`` of ``system``'s states, or an error naming what is wrong."""
    if not isinstance(x0, Tensor):
        raise ConfigError(f"{name}: x0 must be a torch tensor of starts (B, {system.state_dim}), got "
                          f"{type(x0).__name__} (use torch.as_tensor(x0, dtype=torch.float64))")
    if x0.ndim != 2 or x0.shape[1] != system.state_dim or x0.shape[0] == 0:
        raise ShapeError(f"{name}: x0 must have shape (B >= 1, {system.state_dim}) for {system.name}, got "
                         f"{tuple(x0.shape)} (one start: x0[None])")
    if not x0.is_floating_point():
        raise ConfigError(f"{name}: x0 must be floating point, got {x0.dtype} (use x0.double())")
    if not bool(torch.isfinite(x0).all()):
        i = int(torch.nonzero(~torch.isfinite(x0).all(1))[0])
        raise NonFiniteError(f"{name}: start {i} of x0 is NaN/inf: {x0[i].tolist()}")
    return x0


def _chain_step(psi: taylor.Series, alpha: ClassK | tuple[ClassK, ...], c: float | tuple[float, ...]) -> taylor.Series:
    """``ψ_j = ψ_{j-1}' + c α(ψ_{j-1})`` on series (one order shorter); a tuple ``alpha`` or ``c`` holds
    one per row of ``(B, q)`` series (the rows are chained one by one)."""
    if isinstance(alpha, tuple) or isinstance(c, tuple):
        q = psi[0].shape[-1]
        alphas = alpha if isinstance(alpha, tuple) else (alpha,) * q
        cs = c if isinstance(c, tuple) else (c,) * q
        cols = [_chain_step([p[..., i] for p in psi], a, ci) for i, (a, ci) in enumerate(zip(alphas, cs))]
        return [torch.stack(terms, -1) for terms in zip(*cols)]
    # α∘p = p for the linear α (the ECBF's): the general composition would only add zeros
    comp = psi[:-1] if type(alpha) is Linear else taylor.compose(alpha.derivative, psi[:-1])
    return [d + c * a for d, a in zip(taylor.derivative(psi), comp)]


def _apply(alpha: ClassK | tuple[ClassK, ...], value: Tensor) -> Tensor:
    """``α(value)``, row by row for a tuple of q (``value: (B, q)``)."""
    if not isinstance(alpha, tuple):
        return alpha(value)
    return torch.stack([a(value[..., i]) for i, a in enumerate(alpha)], -1)


def _each(fn: Callable, value):
    """``fn`` of a value, or of each entry of a per-row tuple."""
    return tuple(fn(v) for v in value) if isinstance(value, tuple) else fn(value)


def _per_row(value, r: int, q: int | None, name: str) -> list:
    """`_per_order`, or for q rows given as q lists (``[[...], [...]]``) a tuple of q per order."""
    nested = isinstance(value, (list, tuple)) and bool(value) and all(isinstance(v, (list, tuple)) for v in value)
    if q is None or not nested:
        return _per_order(value, r, name)
    if len(value) != q:
        raise ConfigError(f"HOCBF {name} per row needs {q} entries (one per row), got {len(value)}")
    rows = [_per_order(v[0] if len(v) == 1 else v, r, f"{name}[{i}]") for i, v in enumerate(value)]
    return [tuple(row[j] for row in rows) for j in range(r)]


def _numbers(values, name: str) -> list[float]:
    if isinstance(values, (str, bytes)) or any(isinstance(v, (str, bytes, bool)) for v in values):
        raise ConfigError(f"{name} must be a list of numbers, got {values!r}")  # "16" is not [1, 6]
    try:
        return [float(v) for v in values]
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be numbers, got {values!r}") from None


def _per_order(value, r: int, name: str) -> list:
    if isinstance(value, (str, ClassK)) or callable(value) or np.isscalar(value):
        return [value] * r
    value = list(value)
    if len(value) != r:
        raise ConfigError(f"HOCBF {name} needs {r} entries (relative degree {r}), got {len(value)}")
    return value

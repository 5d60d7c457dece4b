"""`with_actuator`: a first-order actuator lag as one more order of the model (state ``(x, u_a)``, control the command).

A plant whose input passes a lag ``τ u̇_a = u_c − u_a`` is, exactly, the control-affine system

    ẋ   = f(x, t) + g(x, t) u_a
    u̇_a = (u_c − u_a) / τ

of state ``z = (x, u_a)`` (``n + m`` entries) and control the command ``u_c``. A barrier ``h(x)`` of relative degree
``r`` on the plain model has relative degree ``r + 1`` on it: the command reaches ``h^(r)`` only through ``u̇_a``.
"""
from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .barrier import Barrier
from .chain import HOCBF
from .class_k import Linear
from .controller import Controller, as_controller
from .errors import ConfigError, ShapeError
from .system import System

Tau = float | Sequence[float]


def _check_tau(tau: Any, m: int) -> list[float]:
    """``tau`` (one number, or one per input) as ``m`` floats, each finite and > 0; else a `ConfigError` naming it."""
    vals = [tau] if isinstance(tau, numbers.Real) else list(tau) if isinstance(tau, Sequence) else None
    if (vals is None or len(vals) not in (1, m)
            or not all(isinstance(v, numbers.Real) and not isinstance(v, bool) for v in vals)):
        raise ConfigError(f"with_actuator tau (the actuator time constant) must be a number or {m} numbers "
                          f"(one per input), got {tau!r}")
    if any(not math.isfinite(v) or v <= 0 for v in vals):
        raise ConfigError(f"with_actuator tau (the actuator time constant) must be finite and > 0, got {tau!r}")
    return [float(v) for v in vals]


class ActuatedSystem(System):
    """``system`` behind a first-order actuator: state ``(x, u_a)`` ``(B, n + m)``, control the command ``(B, m)``.

    Its parameters are the inner system's plus the time constant: ``tau`` (one for every input) or
    ``tau_0 … tau_{m-1}`` (one per input). `with_params` changes either kind (``real = nominal.with_params(L=0.13)``).
    The command's bounds are the inner input's (the lag keeps ``u_a`` inside them when it starts there).
    """

    def __init__(self, system: System, tau: Tau) -> None:
        if not isinstance(system, System):
            raise ConfigError(f"with_actuator needs a hocbf.System, got {type(system).__name__}")
        n, m = system.state_dim, system.control_dim
        taus = _check_tau(tau, m)
        names = ["tau"] if len(taus) == 1 else [f"tau_{i}" for i in range(m)]
        clash = sorted(set(names) & set(system.params))
        if clash:
            raise ConfigError(f"with_actuator: {system.name} already has parameter(s) {clash}; the actuator's time "
                              f"constant is named {names}; rename the system's parameter")
        self.inner = system
        self.state_dim, self.control_dim = n + m, m
        self._tau_names = names
        self.defaults = {**system.params, **dict(zip(names, taus))}
        System.__init__(self, control_bounds=system.control_bounds)

    # the inner system's parameters live on ``inner``; ``_params`` mirrors them with the time constants
    def with_params(self, **changes: float) -> ActuatedSystem:
        """A new augmented system with some parameters changed: the inner system's and/or ``tau``."""
        unknown = sorted(set(changes) - set(self._params))
        if unknown:
            raise ConfigError(f"{self.name} has no parameter(s) {unknown}; its parameters are {sorted(self._params)}")
        inner = {k: v for k, v in changes.items() if k not in self._tau_names}
        taus = [changes.get(k, self._params[k]) for k in self._tau_names]
        new = ActuatedSystem(self.inner.with_params(**inner) if inner else self.inner,
                             taus[0] if len(taus) == 1 else taus)
        new.control_bounds = self.control_bounds
        if hasattr(self, "plugin_name"):
            new.plugin_name = self.plugin_name
        return new

    @property
    def tau(self) -> Tensor:
        """The time constants ``(m,)`` (float64)."""
        return torch.tensor([self._params[k] for k in self._tau_names], dtype=torch.float64).expand(self.control_dim)

    @property
    def name(self) -> str:
        return getattr(self, "plugin_name", f"{self.inner.name}+actuator")

    def f(self, x: Tensor, t: Tensor) -> Tensor:
        n = self.inner.state_dim
        xs, ua = x[:, :n], x[:, n:]
        dx = self.inner.f(xs, t) + torch.einsum("bnm,bm->bn", self.inner.g(xs, t), ua)
        return torch.cat([dx, -ua / self.tau.to(x)], dim=-1)

    def g(self, x: Tensor, t: Tensor) -> Tensor:
        n, m = self.inner.state_dim, self.control_dim
        top = torch.zeros(x.shape[0], n, m, dtype=x.dtype, device=x.device)
        lag = torch.diag(1.0 / self.tau.to(x)).expand(x.shape[0], m, m)
        return torch.cat([top, lag], dim=1)

    # --- lifting what was written on x ---------------------------------------------------------------------
    def lift(self, obj: Any, u0: Tensor | float | None = None, pole: float | None = None) -> Any:
        """What was written on ``x``, made to read the augmented state ``z = (x, u_a)``:

        - a `Barrier` → one whose ``h(z, t) = h(z[:, :n], t)`` (a declared relative degree ``r`` becomes ``r + 1``);
        - an `HOCBF` of relative degree ``r`` on the inner system → the HOCBF of the lifted barrier on this system,
          of relative degree ``r + 1``: its chain is the old one with one more linear order of constant ``pole``
          (default ``1/τ``, the slowest actuator's own rate); an ECBF's ``K`` becomes the coefficients of
          ``(s^r + k_{r-1}s^{r-1} + … + k_0)(s + pole)``, so the old constraint is now the set ``ψ_r >= 0``;
        - a `Controller` (or a function ``(x, t) → u``) → one whose command is its ``u`` at ``z[:, :n]``;
        - states ``(B, n)`` → ``(B, n + m)`` with the actuator at ``u0`` (zeros by default: at rest);
        - a list or tuple of those → each lifted.

        ``aug.lift(HOCBF.exponential(barrier, system, K))`` is the usual way; ``aug.lift(barrier)`` with a new HOCBF
        of ``r + 1`` gains is the other.
        """
        n = self.inner.state_dim
        if isinstance(obj, (list, tuple)):
            return type(obj)(self.lift(o, u0) for o in obj)
        if isinstance(obj, Barrier):
            return LiftedBarrier(obj, n)
        if isinstance(obj, HOCBF):
            return self._lift_hocbf(obj, pole)
        if isinstance(obj, Tensor):
            if obj.ndim != 2 or obj.shape[1] != n:
                raise ShapeError(f"{self.name}.lift: states must be (B, {n}) (the {self.inner.name} state), "
                                 f"got shape {tuple(obj.shape)}")
            ua = torch.zeros(obj.shape[0], self.control_dim, dtype=obj.dtype, device=obj.device)
            if u0 is not None:
                ua = ua + torch.as_tensor(u0, dtype=obj.dtype, device=obj.device)
            return torch.cat([obj, ua], dim=1)
        if isinstance(obj, Controller) or callable(obj):
            return LiftedController(as_controller(obj), n)
        raise ConfigError(f"{self.name}.lift takes a Barrier, a Controller (or a function (x, t) -> u), states "
                          f"(B, {n}) or a list of those, got {type(obj).__name__}")

    def _lift_hocbf(self, cbf: HOCBF, pole: float | None) -> HOCBF:
        if cbf.system.state_dim != self.inner.state_dim or cbf.system.control_dim != self.control_dim:
            raise ConfigError(f"{self.name}.lift: the HOCBF {cbf.barrier.name} is on {cbf.system.name} "
                              f"(n = {cbf.system.state_dim}, m = {cbf.system.control_dim}), not on "
                              f"{self.inner.name}")
        p = 1.0 / float(self.tau.max()) if pole is None else pole
        if isinstance(p, bool) or not isinstance(p, numbers.Real) or not 0 < p < math.inf:
            raise ConfigError(f"{self.name}.lift: pole (the added order's constant) must be finite and > 0, got {p!r}")
        barrier = LiftedBarrier(cbf.barrier, self.inner.state_dim)
        if cbf.K is not None:  # (s^r + … + k_0)(s + p), coefficients lowest first, the leading 1 dropped
            K = [float(k) for k in np.convolve([*cbf.K, 1.0], [float(p), 1.0])[:-1]]
            return HOCBF.exponential(barrier, self, K)
        if cbf.q is None:
            return HOCBF(barrier, self, alphas=[*cbf.alphas, Linear()], c=[*cbf.c, float(p)])
        row = lambda v, i: v[i] if isinstance(v, tuple) else v  # noqa: E731 - per-row entry of a per-order list
        alphas = [[row(a, i) for a in cbf.alphas] + [Linear()] for i in range(cbf.q)]
        c = [[row(v, i) for v in cbf.c] + [float(p)] for i in range(cbf.q)]
        return HOCBF(barrier, self, alphas=alphas, c=c)

    def project(self, z: Tensor) -> Tensor:
        """The plant's state ``(B, n)`` (or ``(..., n)``) of augmented states ``(..., n + m)``."""
        return z[..., : self.inner.state_dim]

    def __repr__(self) -> str:
        taus = ", ".join(f"{k}={self._params[k]:g}" for k in self._tau_names)
        return f"with_actuator({self.inner!r}, {taus})"


class LiftedBarrier(Barrier):
    """``barrier`` read on the first ``n`` entries of the state: ``h(z, t) = barrier.h(z[:, :n], t)``."""

    def __init__(self, barrier: Barrier, n: int) -> None:
        super().__init__()
        self.barrier, self.n = barrier, n
        self.labels = barrier.labels
        declared = getattr(barrier, "relative_degree", None)
        self.relative_degree = None if declared is None else declared + 1

    def h(self, x: Tensor, t: Tensor) -> Tensor:
        return self.barrier.h(x[:, : self.n], t)

    @property
    def name(self) -> str:
        return self.barrier.name

    def __repr__(self) -> str:
        return f"LiftedBarrier({self.barrier!r})"


class LiftedController(Controller):
    """``controller`` read on the first ``n`` entries of the state: the command is its ``u`` at ``z[:, :n]``."""

    def __init__(self, controller: Controller, n: int) -> None:
        self.controller, self.n = controller, n

    def __call__(self, x: Tensor, t: Tensor) -> Tensor:
        return self.controller(x[:, : self.n], t)

    @property
    def name(self) -> str:
        return self.controller.name

    def __repr__(self) -> str:
        return f"LiftedController({self.controller!r})"


def with_actuator(system: System, tau: Tau) -> ActuatedSystem:
    """``system`` behind a first-order actuator lag ``τ u̇_a = u_c − u_a``: state ``(x, u_a)``, control ``u_c``.

    ``tau``: one time constant (parameter ``tau``) or one per input (``tau_0 …``), each finite and > 0.
    ``aug.lift(barrier)``, ``aug.lift(controller)`` and ``aug.lift(x0)`` carry what was written on ``x`` over.
    """
    return ActuatedSystem(system, tau)


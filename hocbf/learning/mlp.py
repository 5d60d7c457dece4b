"""`MLPResidual`: the paper's remainder network (2 hidden layers × 200, tanh), standardized in and out."""
from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from hocbf.errors import ConfigError
from hocbf.residual import Orders, Remainder, ResidualModel, WithoutMargin

from .features import Features, StateFeatures, default_features

if TYPE_CHECKING:
    from hocbf.chain import HOCBF

ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU, "softplus": nn.Softplus, "silu": nn.SiLU}
DTYPES = {"float32": torch.float32, "float64": torch.float64}


def hocbf_meta(cbf: HOCBF) -> dict[str, Any]:
    """The facts a checkpoint keeps about the HOCBF a residual was made for (system, barrier, chain)."""
    return {"system": cbf.system.name, "params": cbf.system.params, "state_dim": cbf.system.state_dim,
            "barrier": cbf.barrier.name, "barrier_repr": repr(cbf.barrier), "K": cbf.K, "c": cbf.c}


class MLPResidual(ResidualModel):
    """``(x, t) → Remainder``: ``Δ_1 … Δ_r`` (``orders="all"``) or ``Δ_r`` only (``"top"``) and ``Σ_r: (B, m)``.

    The network sees ``features(x, t)`` standardized by ``in_mean, in_std`` and outputs
    ``Δ = out_mean + out_scale·o``, ``Σ = sigma_scale·o`` (buffers, set by `set_standardization`).
    ``margin`` (a calibrated scalar buffer) tightens the constraint while ``use_margin`` is on;
    ``margin_calibration`` (`hocbf.learning.margin.Calibration.to_dict`) says what it rests on and
    ``training_rows`` how many rows the last fit used (both ``None`` until set, both saved).

    Args:
        relative_degree: ``r`` of the barrier.
        control_dim: ``m``.
        in_dim: the number of features ``d`` (default: ``features.dim``).
        features: ``(x, t) → (B, d)``; ``None``: the raw state.
        orders: ``"all"`` (default) or ``"top"`` (the paper).
        hidden: hidden layer widths.
        activation: ``"tanh"`` (default), ``"relu"``, ``"softplus"`` or ``"silu"``.
        dtype: the network's dtype (``"float32"`` or ``"float64"``); inputs and outputs keep theirs.
        meta: JSON-able facts the checkpoint keeps (system, barrier, chain), set by `for_hocbf`.
    """

    def __init__(self, relative_degree: int, control_dim: int, in_dim: int | None = None, *,
                 features: Features | None = None, orders: Orders = "all", hidden: Sequence[int] = (200, 200),
                 activation: str = "tanh", dtype: str = "float32", meta: dict[str, Any] | None = None) -> None:
        super().__init__(relative_degree, control_dim, orders)
        if in_dim is None:
            in_dim = getattr(features, "dim", None)
            if in_dim is None:
                raise ConfigError("MLPResidual needs in_dim (the number of features) when features has no .dim")
        if activation not in ACTIVATIONS:
            raise ConfigError(f"MLPResidual activation must be one of {sorted(ACTIVATIONS)}, got {activation!r}")
        if dtype not in DTYPES:
            raise ConfigError(f"MLPResidual dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
        hidden = [int(w) for w in hidden]
        if any(w < 1 for w in hidden):
            raise ConfigError(f"MLPResidual hidden widths must be >= 1, got {hidden}")
        self.in_dim, self.hidden, self.activation, self.dtype_name = int(in_dim), hidden, activation, dtype
        self.features = features
        self.meta: dict[str, Any] = dict(meta or {})
        self.n_delta = relative_degree if orders == "all" else 1
        widths = [self.in_dim, *hidden]
        layers: list[nn.Module] = []
        for a, b in zip(widths[:-1], widths[1:]):
            layers += [nn.Linear(a, b), ACTIVATIONS[activation]()]
        layers.append(nn.Linear(widths[-1], self.n_delta + control_dim))
        self.net = nn.Sequential(*layers).to(DTYPES[dtype])
        f64 = torch.float64
        self.register_buffer("in_mean", torch.zeros(self.in_dim, dtype=f64))
        self.register_buffer("in_std", torch.ones(self.in_dim, dtype=f64))
        self.register_buffer("out_mean", torch.zeros(self.n_delta, dtype=f64))
        self.register_buffer("out_scale", torch.ones(self.n_delta, dtype=f64))
        self.register_buffer("sigma_scale", torch.ones(control_dim, dtype=f64))
        self.register_buffer("margin", torch.zeros((), dtype=f64))
        self.use_margin = True
        self.margin_calibration: dict[str, Any] | None = None
        self.training_rows: int | None = None

    @classmethod
    def for_hocbf(cls, cbf: HOCBF, *, orders: Orders = "all", hidden: Sequence[int] = (200, 200),
                  features: Features | None = None, **kwargs: Any) -> MLPResidual:
        """A network for ``cbf`` (its barrier on the nominal system), with `default_features` unless given."""
        features = features if features is not None else default_features(cbf.system, cbf.barrier)
        return cls(cbf.relative_degree, cbf.system.control_dim, features=features, orders=orders, hidden=hidden,
                   meta=hocbf_meta(cbf), **kwargs)

    @property
    def corrected_orders(self) -> list[int]:
        """The (0-based) orders this model corrects: ``[r−1]`` for ``"top"``, all for ``"all"``."""
        return list(range(self.relative_degree)) if self.orders == "all" else [self.relative_degree - 1]

    @property
    def target_scale(self) -> Tensor:
        """The typical size of each order's remainder ``(r,)`` (ones where not corrected): the loss weights."""
        scale = torch.ones(self.relative_degree, dtype=torch.float64, device=self.out_scale.device)
        scale[self.corrected_orders] = self.out_scale
        return scale

    def featurize(self, x: Tensor, t: Tensor, history: Tensor | None = None) -> Tensor:
        """``features(x, t)``: ``(B, d)`` (the raw state when there are no features; ``history`` is unused)."""
        return self.features(x, t) if self.features is not None else x

    @torch.no_grad()
    def set_standardization(self, x: Tensor, t: Tensor, u: Tensor, residual: Tensor,
                            history: Tensor | None = None) -> None:
        """Input and output scales from data: ``x: (N, n)``, ``t: (N,)``, ``u: (N, m)``,
        ``residual: (N, r)`` = measured minus nominal ``h^(1..r)`` (the top one at ``u``), ``history``
        the rows' past states and inputs (`hocbf.learning.history.HistoryResidual`)."""
        z = self.featurize(x, t, history).to(torch.float64)
        std = z.std(0) if len(z) > 1 else torch.ones(z.shape[1], dtype=torch.float64)
        self.in_mean.copy_(z.mean(0))
        self.in_std.copy_(torch.where(std > 1e-8 * (1 + z.abs().mean(0)), std, torch.ones_like(std)))
        res = residual[:, self.corrected_orders].to(torch.float64)
        scale = res.std(0) if len(res) > 1 else res.abs().mean(0)
        floor = 1e-6 * (1 + res.abs().mean(0))
        scale = torch.where(scale > floor, scale, floor)
        self.out_mean.copy_(res.mean(0))
        self.out_scale.copy_(scale)
        u_rms = u.to(torch.float64).pow(2).mean(0).sqrt()
        self.sigma_scale.copy_(scale[-1] / torch.where(u_rms > 1e-8, u_rms, torch.ones_like(u_rms)))

    def forward(self, x: Tensor, t: Tensor, history: Tensor | None = None) -> Remainder:
        """The remainder at ``x: (B, n)``, ``t: (B,)``: ``delta (B, r)``, ``sigma (B, m)``, ``margin (B,)``/``None``."""
        z = (self.featurize(x, t, history).to(self.in_mean.dtype) - self.in_mean) / self.in_std
        o = self.net(z.to(DTYPES[self.dtype_name])).to(x.dtype)
        d = self.out_mean.to(x.dtype) + self.out_scale.to(x.dtype) * o[:, : self.n_delta]
        sigma = self.sigma_scale.to(x.dtype) * o[:, self.n_delta :]
        if self.orders == "top":
            d = torch.cat([torch.zeros(x.shape[0], self.relative_degree - 1, dtype=x.dtype, device=x.device), d], 1)
        margin = None
        if self.use_margin and float(self.margin) != 0.0:
            margin = self.margin.to(x.dtype).expand(x.shape[0])
        return Remainder(d, sigma, margin)

    def without_margin(self) -> WithoutMargin:
        """The same network with no margin (the ``learned-nomargin`` filter); shares the weights."""
        return WithoutMargin(self)

    def config(self) -> dict[str, Any]:
        """The constructor settings and meta, JSON-able (what a checkpoint needs to rebuild it)."""
        spec = self.features.spec() if isinstance(self.features, StateFeatures) else None
        return {"relative_degree": self.relative_degree, "control_dim": self.control_dim, "in_dim": self.in_dim,
                "orders": self.orders, "hidden": self.hidden, "activation": self.activation,
                "dtype": self.dtype_name, "features": spec, "use_margin": self.use_margin, "meta": self.meta,
                "margin_calibration": self.margin_calibration, "training_rows": self.training_rows}

    def extra_repr(self) -> str:
        return (f"r={self.relative_degree}, m={self.control_dim}, orders={self.orders!r}, "
                f"margin={float(self.margin):.3g}{'' if self.use_margin else ' (off)'}")



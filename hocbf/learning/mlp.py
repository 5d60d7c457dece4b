"""`MLPResidual`: the paper's remainder network (2 hidden layers × 200, tanh), standardized in and out."""
from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

from hocbf.errors import ConfigError
from hocbf.residual import Orders, Remainder, ResidualModel, WithoutMargin

from .ensemble import EnsembleNet, capped, chain_weights, check_members, spread, trust_weight
from .features import Features, StateFeatures, default_features

if TYPE_CHECKING:
    from hocbf.chain import HOCBF

ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU, "softplus": nn.Softplus, "silu": nn.SiLU}
DTYPES = {"float32": torch.float32, "float64": torch.float64}


def entering(gain: Tensor, reach: Tensor, rtol: float = 1e-9) -> Tensor:
    """Which inputs enter the nominal top row: ``(m,)`` bool from ``gain: (N, m)`` on the data and each input's
    ``reach: (m,)`` (its box or largest |u_i|). An input whose effect ``max|gain_i|·reach_i`` is below ``rtol`` of
    the largest is structurally absent (a torque in a thrust-only row): its ``Σ_i`` cannot be identified from
    closed-loop data, where ``u_i`` follows the state, and is held at 0 (docs/learning.md)."""
    effect = gain.abs().amax(0) * torch.where(reach > 0, reach, torch.ones_like(reach))
    if float(effect.max()) == 0.0:
        return torch.ones_like(effect, dtype=torch.bool)
    return effect > rtol * effect.max()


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

    ``members = K > 1``: an ensemble of ``K`` networks (`hocbf.learning.ensemble`). The remainder is their
    mean; their spread ``s(x)`` gives the margin ``κ·min(s, 2·s_trust)`` (``kappa``, calibrated
    conformally on ``|error| / s``) and the trust ``λ(x)``: past the training data's spread level
    ``s_trust`` the remainder fades to zero, leaving the nominal constraint with the margin.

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
        members: the ensemble size ``K >= 1`` (1: one network, the paper's).
    """

    def __init__(self, relative_degree: int, control_dim: int, in_dim: int | None = None, *,
                 features: Features | None = None, orders: Orders = "all", hidden: Sequence[int] = (200, 200),
                 activation: str = "tanh", dtype: str = "float32", meta: dict[str, Any] | None = None,
                 members: int = 1) -> None:
        super().__init__(relative_degree, control_dim, orders)
        self.members = check_members(members)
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
        if self.members == 1:
            layers: list[nn.Module] = []
            for a, b in zip(widths[:-1], widths[1:]):
                layers += [nn.Linear(a, b), ACTIVATIONS[activation]()]
            layers.append(nn.Linear(widths[-1], self.n_delta + control_dim))
            self.net: nn.Module = nn.Sequential(*layers).to(DTYPES[dtype])
        else:
            self.net = EnsembleNet(self.members, [*widths, self.n_delta + control_dim], ACTIVATIONS[activation],
                                   DTYPES[dtype])
        f64 = torch.float64
        self.register_buffer("in_mean", torch.zeros(self.in_dim, dtype=f64))
        self.register_buffer("in_std", torch.ones(self.in_dim, dtype=f64))
        self.register_buffer("out_mean", torch.zeros(self.n_delta, dtype=f64))
        self.register_buffer("out_scale", torch.ones(self.n_delta, dtype=f64))
        self.register_buffer("sigma_scale", torch.ones(control_dim, dtype=f64))
        self.register_buffer("margin", torch.zeros((), dtype=f64))
        if self.members > 1:  # the ensemble's margin and trust (a one-network checkpoint has none of them)
            self.register_buffer("chain_weights", torch.ones(self.n_delta, dtype=f64))
            self.register_buffer("u_bound", torch.ones(control_dim, dtype=f64))
            self.register_buffer("kappa", torch.zeros((), dtype=f64))
            self.register_buffer("spread_floor", torch.zeros((), dtype=f64))
            self.register_buffer("trust_level", torch.zeros((), dtype=f64))
        self.use_margin, self.box_known = True, False
        self.margin_calibration: dict[str, Any] | None = None
        self.training_rows: int | None = None

    @classmethod
    def for_hocbf(cls, cbf: HOCBF, *, orders: Orders = "all", hidden: Sequence[int] = (200, 200),
                  features: Features | None = None, **kwargs: Any) -> MLPResidual:
        """A network for ``cbf`` (its barrier on the nominal system), with `default_features` unless given;
        an ensemble also takes the chain's weights of the orders and the input box (its spread's ``w``, ``U``)."""
        features = features if features is not None else default_features(cbf.system, cbf.barrier)
        model = cls(cbf.relative_degree, cbf.system.control_dim, features=features, orders=orders, hidden=hidden,
                    meta=hocbf_meta(cbf), **kwargs)
        if model.members > 1:
            with torch.no_grad():
                model.chain_weights.copy_(chain_weights(cbf, model.corrected_orders))
                box = cbf.system.bounds(torch.zeros(1, cbf.system.control_dim, dtype=torch.float64))
                if box is not None:
                    bound = torch.maximum(box[0].abs(), box[1].abs()).reshape(-1).to(torch.float64)
                    model.u_bound.copy_(torch.where(torch.isfinite(bound), bound, torch.zeros_like(bound)))
                    model.box_known = bool(torch.isfinite(bound).all())
        return model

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
                            history: Tensor | None = None, gain: Tensor | None = None) -> None:
        """Input and output scales from data: ``x: (N, n)``, ``t: (N,)``, ``u: (N, m)``,
        ``residual: (N, r)`` = measured minus nominal ``h^(1..r)`` (the top one at ``u``), ``history``
        the rows' past states and inputs (`hocbf.learning.history.HistoryResidual`), ``gain: (N, m)`` the
        nominal ``L_g ĥ^(r−1)`` on them: ``Σ_i`` is kept at 0 for an input that never enters it (`entering`)."""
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
        if self.members > 1 and not self.box_known and len(u):
            self.u_bound.copy_(u.to(torch.float64).abs().max(0).values)  # no input box: the data's largest |u_i|
        if gain is not None and len(gain):
            reach = self.u_bound if self.box_known else u.to(torch.float64).abs().max(0).values
            self.sigma_scale.mul_(entering(gain.to(torch.float64), reach).to(self.sigma_scale))

    def _members(self, x: Tensor, t: Tensor, history: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Each network's ``Δ`` of the corrected orders ``(K, B, d)`` and ``Σ (K, B, m)`` (``K = 1`` for one)."""
        z = (self.featurize(x, t, history).to(self.in_mean.dtype) - self.in_mean) / self.in_std
        o = self.net(z.to(DTYPES[self.dtype_name])).to(x.dtype)
        if o.dim() == 2:
            o = o[None]
        d = self.out_mean.to(x.dtype) + self.out_scale.to(x.dtype) * o[..., : self.n_delta]
        return d, self.sigma_scale.to(x.dtype) * o[..., self.n_delta :]

    def _padded(self, d: Tensor) -> Tensor:
        """``Δ`` of the corrected orders ``(..., B, d)`` as all ``r`` orders ``(..., B, r)`` (zeros below for "top")."""
        if self.orders == "all":
            return d
        return torch.cat([d.new_zeros(*d.shape[:-1], self.relative_degree - 1), d], -1)

    def member_remainders(self, x: Tensor, t: Tensor, history: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Every member's remainder, for training: ``delta (K, B, r)``, ``sigma (K, B, m)``."""
        d, sigma = self._members(x, t, history)
        return self._padded(d), sigma

    def spread_of(self, d: Tensor, sigma: Tensor) -> Tensor:
        """The spread ``s`` (with its floor) of the members' ``d: (K, B, d)``, ``sigma: (K, B, m)``: ``(B,)``."""
        return spread(d, sigma, self.chain_weights, self.u_bound) + self.spread_floor.to(d.dtype)

    def uncertainty(self, x: Tensor, t: Tensor, history: Tensor | None = None) -> Tensor:
        """The ensemble's spread ``s(x)`` (with its floor): ``(B,)``; zeros for one network."""
        if self.members == 1:
            return x.new_zeros(x.shape[0])
        return self.spread_of(*self._members(x, t, history))

    def trust(self, s: Tensor) -> Tensor:
        """``λ(x)`` from the spread ``s: (B,)``: 1 inside the data, fading to 0 off it (`trust_weight`)."""
        return trust_weight(s, self.trust_level)

    def forward(self, x: Tensor, t: Tensor, history: Tensor | None = None) -> Remainder:
        """The remainder at ``x: (B, n)``, ``t: (B,)``: ``delta (B, r)``, ``sigma (B, m)``, ``margin (B,)``/``None``."""
        d, sigma = self._members(x, t, history)
        margin = None
        if self.members == 1:
            d, sigma = d[0], sigma[0]
        else:  # the mean, faded off the data; the margin from the spread
            s = self.spread_of(d, sigma)
            lam = self.trust(s)
            d, sigma = lam[:, None] * d.mean(0), lam[:, None] * sigma.mean(0)
            if self.use_margin and float(self.kappa) > 0.0:
                margin = self.kappa.to(x.dtype) * capped(s, self.trust_level)
        d = self._padded(d)
        if self.use_margin and float(self.margin) != 0.0:
            flat = self.margin.to(x.dtype).expand(x.shape[0])
            margin = flat if margin is None else margin + flat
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
                "margin_calibration": self.margin_calibration, "training_rows": self.training_rows,
                "members": self.members}

    def extra_repr(self) -> str:
        ensemble = f", members={self.members}, kappa={float(self.kappa):.3g}" if self.members > 1 else ""
        return (f"r={self.relative_degree}, m={self.control_dim}, orders={self.orders!r}, "
                f"margin={float(self.margin):.3g}{'' if self.use_margin else ' (off)'}{ensemble}")



"""`ResidualLearner`: a LightningModule that fits any remainder model to measured derivatives.

It needs nothing else of hocbf: a batch is a dict with ``x: (B, n)``, ``u: (B, m)``,
``targets: (B, r)`` (measured ``h^(1) … h^(r)``) and optionally ``t: (B,)``,
``nominal: (B, r)`` (the nominal ``ĥ^(1) … ĥ^(r−1)`` and the drift part of ``ĥ^(r)``) and
``gain: (B, m)`` (the nominal ``L_g ĥ^(r−1)``) and ``u_lower: (B, r−1, m)`` (the controls
each lower-order estimate picked up under zero-order hold, see `hocbf.learning.targets`);
missing parts are zero. The model maps ``(x, t)`` to a `Remainder` (or a
``(delta (B, r), sigma (B, m))`` pair), and the predicted measurements are
``ĥ^(m) + Δ_m + (gain + Σ_r)·u_lower_m`` (``m < r``) and ``drift + Δ_r + (gain + Σ_r)·u``.
"""
from __future__ import annotations

from collections.abc import Sequence

import lightning as L
import torch
from torch import Tensor, nn

from hocbf.errors import ConfigError, ShapeError


def corrected_derivatives(model: nn.Module, batch: dict[str, Tensor], members: bool = False) -> Tensor:
    """The model's prediction of the measured ``h^(1) … h^(r)``: ``(B, r)`` (see the module docstring);
    ``members``: each ensemble member's, ``(K, B, r)`` (a model with ``member_remainders``)."""
    x, u, targets = batch["x"], batch["u"], batch["targets"]
    B, r = targets.shape
    t = batch.get("t")
    t = torch.zeros(B, dtype=x.dtype, device=x.device) if t is None else t
    history = batch.get("history")
    if members:
        delta, sigma = model.member_remainders(x, t, history)
    else:
        out = model(x, t) if history is None else model(x, t, history)
        delta, sigma = (out.delta, out.sigma) if hasattr(out, "delta") else out
    if delta.shape[-2:] != (B, r) or sigma.shape[-2:] != u.shape:
        raise ShapeError(f"the residual model returned delta {tuple(delta.shape)} and sigma {tuple(sigma.shape)}; "
                         f"expected {(B, r)} and {tuple(u.shape)} for targets {(B, r)} and u {tuple(u.shape)}")
    nominal = batch.get("nominal")
    gain = batch.get("gain")
    pred = delta if nominal is None else nominal.to(delta) + delta
    effective = sigma if gain is None else gain.to(sigma) + sigma
    top = pred[..., r - 1] + (effective * u.to(sigma)).sum(-1)
    lower = pred[..., : r - 1]
    u_lower = batch.get("u_lower")
    if u_lower is not None:
        lower = lower + (effective[..., None, :] * u_lower.to(sigma)).sum(-1)
    return torch.cat([lower, top[..., None]], dim=-1)


class ResidualLearner(L.LightningModule):
    """Fits ``model`` by MSE on every corrected order; Adam with a cosine-decayed learning rate.

    Args:
        model: a `ResidualModel` or any ``nn.Module`` ``(x, t) → Remainder | (delta, sigma)``.
        lr: the initial learning rate (decays to ``lr·min_lr_ratio`` over the run).
        weight_decay: Adam's L2 weight decay.
        min_lr_ratio: the cosine schedule's floor, as a fraction of ``lr``.
        orders: the (0-based) orders in the loss; default ``model.corrected_orders``, or the
            model's ``orders`` (``"top"``: the last only), or all.
        scale: per-order loss scale ``(r,)`` (each MSE is divided by ``scale²``); default
            ``model.target_scale`` if it has one, else ones.
    """

    def __init__(self, model: nn.Module, lr: float = 1e-3, weight_decay: float = 0.0, min_lr_ratio: float = 0.0,
                 orders: Sequence[int] | None = None, scale: Sequence[float] | Tensor | None = None) -> None:
        super().__init__()
        if not lr > 0:
            raise ConfigError(f"learning rate must be > 0, got {lr}")
        if not (0 <= min_lr_ratio <= 1):
            raise ConfigError(f"min_lr_ratio must be in [0, 1], got {min_lr_ratio}")
        self.model, self.lr = model, float(lr)
        self.weight_decay, self.min_lr_ratio = float(weight_decay), float(min_lr_ratio)
        self._orders = None if orders is None else [int(o) for o in orders]
        self._scale = None if scale is None else torch.as_tensor(scale, dtype=torch.float64)

    def loss_orders(self, r: int) -> list[int]:
        """The orders (0-based) the loss counts, for targets of width ``r``."""
        if self._orders is not None:
            return self._orders
        if hasattr(self.model, "corrected_orders"):
            return list(self.model.corrected_orders)
        return [r - 1] if getattr(self.model, "orders", "all") == "top" else list(range(r))

    def loss_scale(self, r: int, like: Tensor) -> Tensor:
        """Per-order scale ``(r,)``."""
        scale = self._scale if self._scale is not None else getattr(self.model, "target_scale", None)
        if scale is None:
            return torch.ones(r, dtype=like.dtype, device=like.device)
        return torch.as_tensor(scale).to(like)

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        """Corrected ``h^(1..r)`` ``(B, r)`` (an ensemble: every member's, ``(K, B, r)``)."""
        members = int(getattr(self.model, "members", 1)) > 1 and hasattr(self.model, "member_remainders")
        return corrected_derivatives(self.model, batch, members=members)

    def _step(self, batch: dict[str, Tensor], stage: str) -> Tensor:
        pred = self(batch)
        targets = batch["targets"].to(pred)
        r = targets.shape[1]
        err = (pred - targets) ** 2  # (B, r), or (K, B, r): each member fits on its own
        mse = err.mean(-2).reshape(-1, r).mean(0)  # (r,)
        orders = self.loss_orders(r)
        scaled = mse[orders] / self.loss_scale(r, mse)[orders] ** 2
        loss = scaled.mean()
        B = targets.shape[0]
        on_step = stage == "train"
        self.log(f"{stage}_loss", loss, on_step=on_step, on_epoch=True, batch_size=B, prog_bar=True)
        for j in orders:
            self.log(f"{stage}_mse_h{j + 1}", mse[j], on_step=False, on_epoch=True, batch_size=B)
        return loss

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        return self._step(batch, "train")

    def validation_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        return self._step(batch, "val")

    def configure_optimizers(self):
        opt = torch.optim.Adam(self.model.parameters(), lr=self.lr, weight_decay=self.weight_decay)
        total = max(1, int(self.trainer.estimated_stepping_batches))
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=total, eta_min=self.lr * self.min_lr_ratio)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}

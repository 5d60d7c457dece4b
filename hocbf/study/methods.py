"""The evaluated methods: none, nominal, learned, learned-nomargin, learned-top, oracle."""
from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from ..controller import Controller
from ..residual import ResidualModel, WithoutMargin
from ..system import System
from .scene import Scene
from .schema import METHOD_NAMES

Policy = Callable[[Tensor, Tensor], Tensor]


@dataclass(frozen=True)
class Training:
    """The residual training a method needs: which ``orders`` are learned and the ``margin`` calibration."""

    orders: str
    margin: str


#: all orders with a calibrated margin (``learned`` uses it as is, ``learned-nomargin`` without the margin)
ALL_ORDERS = Training("all", "conformal")
#: the paper's: the top order only, no margin
TOP_ORDER = Training("top", "off")


class ClippedController(Controller):
    """The nominal controller clipped to ``system``'s input box (the ``none`` method)."""

    def __init__(self, controller: Controller, system: System) -> None:
        self.controller, self.system = controller, system

    def __call__(self, x: Tensor, t: Tensor) -> Tensor:
        """``(B, m)``."""
        u = self.controller(x, t)
        box = self.system.bounds(u)
        return u if box is None else torch.minimum(torch.maximum(u, box[0]), box[1])

    @property
    def name(self) -> str:
        return f"clip({self.controller.name})"


def without_margin(model: ResidualModel) -> ResidualModel:
    """``model`` with its calibrated margin off (the network is shared, not copied)."""
    drop = getattr(model, "without_margin", None)
    return drop() if callable(drop) else WithoutMargin(model)


@dataclass(frozen=True)
class Method:
    """A named way to pick ``u``: ``build(scene, residuals)`` gives the policy rolled out on the real model."""

    name: str
    description: str
    training: Training | None
    build: Callable[[Scene, Sequence[ResidualModel] | None], Policy]


def _learned(residuals: Sequence[ResidualModel] | None, scene: Scene, margin: bool) -> Policy:
    models = list(residuals or [])
    return scene.nominal_filter.with_residuals(models if margin else [without_margin(m) for m in models])


METHODS: dict[str, Method] = {m.name: m for m in [
    Method("none", "the nominal controller clipped to the input box, no filter", None,
           lambda scene, res: ClippedController(scene.controller, scene.nominal)),
    Method("nominal", "the safety filter on the nominal model", None,
           lambda scene, res: scene.nominal_filter),
    Method("learned", "nominal filter + learned remainder of all orders + calibrated margin", ALL_ORDERS,
           lambda scene, res: _learned(res, scene, margin=True)),
    Method("learned-nomargin", "the same networks as learned, margin off", ALL_ORDERS,
           lambda scene, res: _learned(res, scene, margin=False)),
    Method("learned-top", "the paper's: learned remainder of the top order only, no margin", TOP_ORDER,
           lambda scene, res: _learned(res, scene, margin=False)),
    Method("oracle", "the safety filter built on the real model", None,
           lambda scene, res: scene.oracle_filter),
]}

if tuple(METHODS) != METHOD_NAMES:  # the study schema names the methods for editors and errors
    raise ImportError(f"hocbf.study.schema.METHOD_NAMES {METHOD_NAMES} differs from METHODS {tuple(METHODS)}")

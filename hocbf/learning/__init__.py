"""Learning the HOCBF remainder from replay data (paper section III and Algorithm 1).

Names load lazily, so ``import hocbf.learning`` does not import Lightning until a trainer is used.
"""
from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "ReplayBuffer": "buffer",
    "Differentiator": "targets", "Targets": "targets", "differentiate": "targets",
    "choose_window": "window", "noise_level": "window",
    "StateFeatures": "features", "default_features": "features",
    "MLPResidual": "mlp", "WithoutMargin": "mlp",
    "ResidualLearner": "lightning_module", "corrected_derivatives": "lightning_module",
    "ReplayDataModule": "datamodule",
    "ExplorationNoise": "exploration",
    "calibrate_margin": "margin", "constraint_errors": "margin", "conformal_quantile": "margin",
    "TrainConfig": "config", "TrainResult": "trainer", "train_residuals": "trainer", "fit_residual": "trainer",
    "save_residuals": "checkpoint", "load_residuals": "checkpoint", "save_residual": "checkpoint",
    "load_residual": "checkpoint",
    "fit_log": "fit", "read_log": "fit",
    "EnsembleNet": "ensemble",
    "LearningWarning": "trust", "Finding": "trust", "model_checks": "trust",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'hocbf.learning' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__

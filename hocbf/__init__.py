"""hocbf: learning high-order control barrier functions for safety-critical control."""
from __future__ import annotations

from .barrier import Barrier
from .chain import HOCBF, detect_relative_degree
from .class_k import ClassK, Cubic, FunctionClassK, Linear, Power
from .controller import Controller
from .errors import (CastWarning, CheckpointError, ConfigError, HocbfError, InfeasibleError, LogError, NonFiniteError,
                     RelativeDegreeError, ShapeError, UnknownPluginError, UserCodeError)
from .goal import BoxGoal
from .jet import Jet
from .qp import INFEASIBLE, OPTIMAL, RELAXED, QPBackend, QPProblem, QPResult
from .registry import make, make_barrier, make_controller, make_plant, make_solver, make_system, plugins, register
from .residual import Remainder, ResidualModel, ZeroResidual
from .safety_filter import FilterResult, SafetyFilter
from .simulate import Trajectory, rk4_step, simulate
from .system import System
from .actuator import ActuatedSystem, with_actuator  # noqa: F401 - a first-order actuator lag as a model
from . import fastpath as _fastpath  # noqa: E402,F401 - hocbf.fastpath (its "fast" accelerator: an entry point)
from .fastpath import explain  # noqa: E402 - every op of a filter's user functions and whether the fast path covers it
from .fastpath import qp_layer  # noqa: E402 - the filter's QP as a batched, exact, differentiable layer
from .plant import ModelPlant, Plant, simulate_plant  # noqa: E402


__version__ = "0.1.0"

#: learning names re-exported lazily (Lightning is imported only when they are used)
_LEARNING = ("MLPResidual", "ReplayBuffer", "ReplayDataModule", "ResidualLearner", "TrainConfig", "TrainResult",
             "train_residuals", "fit_log")


def __getattr__(name: str):
    if name in _LEARNING:
        from . import learning

        return getattr(learning, name)
    raise AttributeError(f"module 'hocbf' has no attribute {name!r}")

__all__ = [
    "Barrier", "BoxGoal", "CastWarning", "CheckpointError", "ClassK", "ConfigError", "Controller", "Cubic", "FilterResult",
    "FunctionClassK", "HOCBF", "HocbfError", "INFEASIBLE", "InfeasibleError", "Jet", "Linear", "LogError",
    "NonFiniteError", "OPTIMAL", "RELAXED", "Power", "QPBackend", "QPProblem", "QPResult", "RelativeDegreeError",
    "Remainder", "ResidualModel", "SafetyFilter", "ShapeError", "System", "Trajectory", "UnknownPluginError",
    "UserCodeError", "ZeroResidual", "detect_relative_degree", "make", "make_barrier", "make_controller", "make_solver",
    "make_plant", "make_system", "explain", "qp_layer", "ModelPlant", "Plant", "plugins", "register", "rk4_step", "simulate", "simulate_plant", *_LEARNING,
]

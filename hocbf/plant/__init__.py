"""Real plants: what a study rolls its methods out on (a `System`, a physics engine, with noise and delay)."""
from __future__ import annotations

from .base import Plant, check_dims
from .model import ModelPlant
from .rollout import PlantTrajectory, simulate_plant
from .wrappers import ActuatorLag, DelayPredictor, Disturbance, MeasurementDelay, MeasurementNoise, wrap

__all__ = ["ActuatorLag", "DelayPredictor", "Disturbance", "MeasurementDelay", "MeasurementNoise", "ModelPlant", "Plant",
           "PlantTrajectory", "check_dims", "simulate_plant", "wrap"]

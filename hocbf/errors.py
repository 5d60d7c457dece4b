"""Error types: every failure hocbf raises is a `HocbfError` that names what to fix."""
from __future__ import annotations


class HocbfError(Exception):
    """Base class of every error hocbf raises on purpose."""


class ConfigError(HocbfError, ValueError):
    """A bad setting: an unknown name, a wrong type or an out-of-range value."""


class UnknownPluginError(ConfigError, KeyError):
    """A plugin name that no entry point or `register` call provides."""

    def __str__(self) -> str:  # KeyError would repr() the message
        return str(self.args[0]) if self.args else ""


class ShapeError(HocbfError, ValueError):
    """A user function returned a tensor of the wrong shape."""


class NonFiniteError(HocbfError, FloatingPointError):
    """A NaN or inf appeared in a model, a barrier, a constraint or a QP."""


class RelativeDegreeError(HocbfError, ValueError):
    """The declared relative degree disagrees with the detected one, or none was found."""


class SolverError(HocbfError, RuntimeError):
    """A QP solver failed on a problem it should solve: its iteration limit, or no solution of a relaxed QP
    (which always has one). Not the user's setting: raise the solver's limit or pick another backend."""


class InfeasibleError(HocbfError, RuntimeError):
    """A safety-filter QP has no solution and the policy is ``raise``."""


class DiskFullError(HocbfError, OSError):
    """A file could not be written for lack of space (``ENOSPC``, ``EDQUOT``): the message names the file and the
    space left; what was written before is kept (every result file is replaced atomically)."""


class CheckpointError(HocbfError, ValueError):
    """A checkpoint that is truncated, foreign, or made for another system or barrier."""


class LogError(ConfigError):
    """A malformed robot log (missing columns, non-monotone time, NaN)."""


class UserCodeError(ConfigError):
    """A user's ``f``, ``g`` or ``h`` written in a way the batched autodiff jet cannot differentiate
    (numpy, a Python number taken from the state, an in-place write into ``x``, rows of the batch mixed,
    mixed dtypes or devices); the message names the function, the pattern and the fix."""


class CastWarning(UserWarning):
    """A user function returned another dtype or device than the states'; hocbf casts it, and says what to change."""


class FastPathWarning(UserWarning):
    """The fast path could not be used for a filter (or a rollout) and the autodiff one runs instead."""

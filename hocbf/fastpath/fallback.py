"""The warning of a fast path that could not be used (the autodiff filter or rollout runs instead)."""
from __future__ import annotations


class FastPathWarning(UserWarning):
    """The fast path could not be used for a filter (or a rollout) and the autodiff one runs instead."""

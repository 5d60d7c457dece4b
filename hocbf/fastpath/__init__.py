"""The fast path: a filter step (and a rollout step) traced once and run as generated code.

``compile_filter(filter)`` (or ``SafetyFilter(..., fast=True)``) traces the nominal controller,
the autodiff jets and HOCBF chains and the closed-form QP at one state into straight-line code:
C (compiled once, cached on disk) for any batch, or Python floats for one state without a compiler.
"""
from __future__ import annotations

from .cbuild import BuildError, cache_dir, compiler
from .filter import FastFilter, FastPathWarning, compile_filter
from .scalar import TraceError

__all__ = ["BuildError", "FastFilter", "FastPathWarning", "TraceError", "cache_dir", "compile_filter", "compiler"]

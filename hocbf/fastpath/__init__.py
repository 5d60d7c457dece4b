"""The fast path: a filter step (and a rollout step) traced once and run as generated code.

A layer above the core: ``SafetyFilter(fast="auto")`` (the default) reaches it only through the
`hocbf.accelerator` seam; `accelerate` is the ``"fast"`` plugin of the registry's ``accelerators`` group
(the entry point ``hocbf.accelerators`` in ``pyproject.toml``).
The passes, one file each (see ``docs/fastpath.md``): `trace` (aten graph) → `interpret` and the
`rules_*` tables (scalar `Program`, `scalar`) → `codegen` (C or Python kernel; `network`: a learned
residual's layers in C) → `cbuild` (build and disk cache) → `plan`/`validate`/`filter` (the runtime
filter) and `rollout` (fused RK4).
"""
from __future__ import annotations

from .cbuild import BuildError, cache_dir, compiler
from ..errors import FastPathWarning
from .explain import explain
from .filter import FastFilter, accelerate, compile_filter
from .program import TraceError
from .qp_layer import qp_layer
from .threads import get_threads, set_threads

__all__ = ["BuildError", "FastFilter", "FastPathWarning", "TraceError", "accelerate", "cache_dir",
           "compile_filter", "compiler", "explain", "get_threads", "qp_layer", "set_threads"]

"""`explain`: every aten op of a filter's user functions (``f``, ``g``, each ``h``, the controller) and whether
the fast path covers it; `fix_for`: the one fix a user can make for an op without a rule."""
from __future__ import annotations

import warnings
from typing import TYPE_CHECKING

import torch
from torch._decomp import decomposition_table

from .interpret import UnsupportedOp
from .linalg import DECOMPOSITIONS
from .rules import HANDLERS

if TYPE_CHECKING:
    from ..safety_filter import SafetyFilter

#: ops that only check or describe tensors (no arithmetic): dropped from the listing
_QUIET = ("sym_size", "sym_stride", "sym_numel", "_assert", "getitem")


def covered(op: object) -> str:
    """How the fast path takes ``op``: ``"rule"``, ``"formula"`` (`linalg`), ``"decomposed"`` (torch's own) or ``""``."""
    if op in DECOMPOSITIONS:
        return "formula"
    if isinstance(op, torch._ops.OpOverload):
        packet = op._schema.name.split("::")[-1]
        if f"{packet}.{op._overloadname}" in HANDLERS or packet in HANDLERS:
            return "rule"
        if op in decomposition_table:
            return "decomposed"
    return ""


def fix_for(message: str) -> str:
    """The fix to suggest for a trace failure ``message`` (``""``: none beyond the message)."""
    if "no scalar rule for" in message:
        return ("write it with elementary torch ops (+, *, /, sin, exp, sqrt, torch.where, torch.stack, @), or "
                "open an issue naming the op; hocbf.explain(filter) lists every op and its coverage")
    if "data-dependent" in message or "branch" in message.lower():
        return "replace the Python branch on a value by torch.where(condition, a, b)"
    return ""


def _ops(fn, *examples) -> list[str]:
    """The aten ops of ``fn`` on fake ``examples``, functionalized, with their coverage, in order of first use."""
    from torch.fx.experimental.proxy_tensor import make_fx

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            gm = make_fx(torch.func.functionalize(lambda *a: fn(*a), remove="mutations_and_views"),
                         tracing_mode="fake", _allow_non_fake_inputs=True)(*examples)
        except Exception as exc:  # noqa: BLE001 - the reason is what the user needs
            return [f"does not trace: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"]
    lines, seen = [], set()
    for node in gm.graph.nodes:
        if node.op != "call_function" or str(node.target) in seen or any(q in str(node.target) for q in _QUIET):
            continue
        seen.add(str(node.target))
        how = covered(node.target)
        how = "decomposed by torch: its parts are checked by the trace" if how == "decomposed" else how
        lines.append(f"{node.target}: {'covered (' + how + ')' if how else 'NOT covered (no rule)'}")
    return lines


def explain(filt: SafetyFilter) -> str:
    """Every op of ``filt``'s user functions (after functionalization, at one state) and whether the fast path
    covers it, then what runs (`SafetyFilter.describe`). Derivatives are taken of these ops by torch."""
    system = filt.system
    n = system.state_dim
    x, t = torch.zeros(1, n, dtype=torch.float64), torch.zeros(1, dtype=torch.float64)
    parts = [(f"{system.name}.f", system.f), (f"{system.name}.g", system.g)]
    parts += [(f"{cbf.barrier.name}.h", cbf.barrier.h) for cbf in filt.cbfs]
    if filt.controller is not None:
        parts.append((f"controller {filt.controller.name}", filt.controller))
    out = []
    for name, fn in parts:
        out.append(f"{name}:")
        out.extend(f"  {line}" for line in _ops(fn, x, t))
    out.append(f"what runs: {filt.describe()}")
    return "\n".join(out)


__all__ = ["UnsupportedOp", "covered", "explain", "fix_for"]

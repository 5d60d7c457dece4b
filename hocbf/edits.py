"""`Edited`: a component counts assignments to its public attributes, so that code traced from it notices them."""
from __future__ import annotations

from typing import Any


class Edited:
    """Base of `System`, `Barrier` and `Controller`: ``_edits`` counts assignments to public attributes.

    The generated code (`hocbf.fastpath`) bakes a component's attributes in as constants; it compares
    ``_edits`` on each call and retraces after a change (``circle.radius = 2.0``), instead of answering with
    the old value. Run-time parameters (``runtime_params``) are read at each call and are not counted; an
    in-place change of a mutable attribute (a tensor's ``fill_``) is not seen: assign, or call ``retrace``.
    """

    _edits: int = 0

    def __setattr__(self, name: str, value: Any) -> None:
        super().__setattr__(name, value)
        if name[:1] == "_":
            return
        declared = getattr(self, "runtime_params", ())
        store = getattr(self, "__dict__", None)  # None: a subclass with __slots__ only (never retraced on edits)
        if store is not None and (not isinstance(declared, (tuple, list)) or name not in declared):
            store["_edits"] = store.get("_edits", 0) + 1

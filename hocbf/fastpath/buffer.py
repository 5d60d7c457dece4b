"""The kernel's output rows ``(B, width)``, reused across calls of one shape while no earlier result holds them.

A fresh ``torch.empty`` of a few MB per call is a fresh ``mmap`` in glibc (above its threshold), so every call
pays a minor page fault per 4 KiB page it writes: at B = 1e5 and 26 rows that was 30k faults and +47% per call.
A result (`FusedResult`) is a set of views of a buffer, so a buffer is handed out again only when nothing outside
this object refers to its memory: no result, no view, no numpy array of it. It keeps two buffers per kernel.
"""
from __future__ import annotations

import threading

import torch
from torch import Tensor

_use_count = getattr(torch._C, "_storage_Use_Count", None)  # private; without it, never reuse


def _free(held: Tensor) -> bool:
    """Whether no tensor but ``held`` refers to its memory (every caller got a view, so a kept result counts)."""
    # the storage's references: ``held``'s own and the temporary storage object of this call
    return _use_count is not None and _use_count(held.untyped_storage()._cdata) == 2


class OutputBuffer:
    """``get(B, width)``: a view of a ``(B, width)`` float64 tensor, one of the last two when its shape matches
    and no earlier view of it is alive (two: ``res = filter(x)`` in a loop holds the last result during the call)."""

    KEEP = 2

    def __init__(self) -> None:
        self._held: list[Tensor] = []
        self._lock = threading.Lock()

    def get(self, B: int, width: int) -> Tensor:
        with self._lock:
            for held in self._held:
                if held.shape == (B, width) and _free(held):
                    return held.view(B, width)
            held = torch.empty(B, width, dtype=torch.float64)
            self._held = [held, *self._held[: self.KEEP - 1]]
            return held.view(B, width)

"""Progress: tqdm bars on a terminal, plain lines (one per finished item, no escape codes) in a log."""
from __future__ import annotations

import sys
import time
from typing import Any, TextIO

from tqdm.auto import tqdm


class PlainProgress:
    """The part of the tqdm interface the runner uses, printing ``desc: n/total unit (s)`` per update."""

    def __init__(self, total: int, desc: str, unit: str, initial: int = 0, file: TextIO | None = None) -> None:
        self.total, self.desc, self.unit, self.n = total, desc, unit, initial
        self.file, self.start, self.postfix = file or sys.stderr, time.perf_counter(), ""

    def set_postfix_str(self, text: str) -> None:
        self.postfix = text

    def update(self, n: int = 1) -> None:
        self.n += n
        seconds = time.perf_counter() - self.start
        print(f"{self.desc}: {self.n}/{self.total} {self.unit}(s) done ({seconds:.1f} s)", file=self.file, flush=True)

    def close(self) -> None:
        pass


def say(text: str, file: TextIO | None = None) -> None:
    """Print a line of ``text`` to ``file`` (default stderr) above any running tqdm bar, not into it."""
    tqdm.write(text.rstrip("\n"), file=file or sys.stderr)


def progress_bar(total: int, desc: str, unit: str, enabled: bool = True, initial: int = 0, inner: bool = False,
                 file: TextIO | None = None) -> Any:
    """A tqdm bar if ``file`` (default stderr) is a terminal; else plain lines (none for an ``inner`` bar)."""
    file = file or sys.stderr
    tty = hasattr(file, "isatty") and file.isatty()
    if enabled and not tty:
        return tqdm(total=total, disable=True) if inner else PlainProgress(total, desc, unit, initial, file)
    return tqdm(total=total, initial=initial, desc=desc, unit=unit, leave=not inner, disable=not enabled,
                position=1 if inner else 0, file=file)

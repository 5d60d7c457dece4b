"""`graceful_stop`: SIGINT and SIGTERM ask a run to stop starting cells and keep those that finish; a second
signal stops it at once (`KeyboardInterrupt`)."""
from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator

SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextlib.contextmanager
def graceful_stop() -> Iterator[threading.Event]:
    """An event the first SIGINT/SIGTERM sets (handlers only in the main thread; restored on exit)."""
    stop = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def handler(signum: int, frame: object) -> None:
        from .progress import say  # above the progress bar, not inside it

        name = signal.Signals(signum).name
        if stop.is_set():
            say(f"hocbf: {name} again: stopping now; the cells finished so far are kept")
            raise KeyboardInterrupt
        stop.set()
        say(f"hocbf: {name}: finishing the running cell(s) and keeping them; no new cell starts (interrupt again "
            "to stop now)")

    old = {s: signal.signal(s, handler) for s in SIGNALS}
    try:
        yield stop
    finally:
        for s, h in old.items():
            signal.signal(s, h)

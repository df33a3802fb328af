"""SIGTERM and SIGINT that finish a recording instead of truncating it.

A file sink killed mid-write lacks its footer (``rerun rrd verify`` fails),
so whoever owns a recording makes both signals unwind through its
``close()``: either by setting an event its loop waits on, or by raising in
the main thread so ``finally`` blocks run.
"""

from __future__ import annotations

import atexit
import contextlib
import signal
import threading
from collections.abc import Callable
from typing import Any

SIGNALS = (signal.SIGTERM, signal.SIGINT)


def install_signal_handlers(
    close: Callable[[], Any], on_signal: Callable[[int], None] | None = None
) -> dict[int, Any]:
    """Make SIGTERM and SIGINT end in ``close()``; returns the previous handlers.

    With ``on_signal``, a signal only calls it with the signal number (the
    caller's loop ends and closes). Without, SIGINT raises ``KeyboardInterrupt`` and SIGTERM
    ``SystemExit(143)`` in the main thread, so ``finally`` blocks run. Either way ``close``
    is also registered to run at exit, whatever the caller does (it must be idempotent).
    Main thread only (returns {} elsewhere: signals cannot be handled there).
    """
    if threading.current_thread() is not threading.main_thread():
        return {}
    atexit.register(close)

    def handler(signum: int, _frame: object) -> None:
        if on_signal is not None:
            on_signal(signum)
            return
        if signum == signal.SIGINT:
            raise KeyboardInterrupt
        raise SystemExit(128 + signum)

    return {sig: signal.signal(sig, handler) for sig in SIGNALS}


def restore_signal_handlers(close: Callable[[], Any], previous: dict[int, Any]) -> None:
    """Undo :func:`install_signal_handlers` (once ``close`` has run)."""
    atexit.unregister(close)
    for sig, handler in previous.items():
        with contextlib.suppress(Exception):
            signal.signal(sig, handler)

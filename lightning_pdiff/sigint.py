"""Ctrl-C that is not lost inside a garbage-collector callback.

Python's own SIGINT handler raises ``KeyboardInterrupt`` wherever the main thread happens to be. When that is inside a
``gc.callbacks`` function (JAX registers one, ``_xla_gc_callback``), Python reports the exception as unraisable
("Exception ignored in ...") and goes on: the Ctrl-C is gone, and a long run such as ``pdiff archive generate``
carries on as if nothing had been pressed. :func:`installed` puts in a handler that raises the same
``KeyboardInterrupt`` and also remembers the press; long loops call :func:`check` between their steps, which raises
it again when the first one was swallowed.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from types import FrameType

_pending = threading.Event()


def _on_sigint(signum: int, frame: FrameType | None) -> None:
    _pending.set()
    raise KeyboardInterrupt


def check() -> None:
    """Raise ``KeyboardInterrupt`` if Ctrl-C came since the last one raised here (a swallowed one, see above)."""
    if _pending.is_set():
        _pending.clear()
        raise KeyboardInterrupt


@contextlib.contextmanager
def installed() -> Iterator[None]:
    """Inside the block, Ctrl-C raises ``KeyboardInterrupt`` as usual and is remembered for :func:`check`.

    Only in the main thread, and only where SIGINT has Python's default handler (an ignored SIGINT, or a caller's
    own handler, is left alone); the previous handler is back after the block.
    """
    _pending.clear()
    main = threading.current_thread() is threading.main_thread()
    if not main or signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        yield
        return
    signal.signal(signal.SIGINT, _on_sigint)
    try:
        yield
    finally:
        # Lightning may have replaced ours (it ignores SIGINT while it stops a fit): put Python's default back either way.
        signal.signal(signal.SIGINT, signal.default_int_handler)
        _pending.clear()

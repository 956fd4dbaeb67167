"""Ctrl-C and SIGTERM that stop a command the same way, and are not lost inside a garbage-collector callback.

Python's own SIGINT handler raises ``KeyboardInterrupt`` wherever the main thread happens to be. When that is inside a
``gc.callbacks`` function (JAX registers one, ``_xla_gc_callback``), Python reports the exception as unraisable
("Exception ignored in ...") and goes on: the Ctrl-C is gone, and a long run such as ``pdiff archive generate``
carries on as if nothing had been pressed. :func:`installed` puts in a handler that raises the same
``KeyboardInterrupt`` and also remembers the press; long loops call :func:`check` between their steps, which raises
it again when the first one was swallowed. The same goes for a press that lands in an object's ``__del__`` (numba's
and llvmlite's finalisers, say): Python would print it as "Exception ignored in: ..." with a traceback, which
:func:`installed` keeps off the terminal, since the press is remembered and raised again.

SIGTERM (Slurm's preemption, ``docker stop``, ``timeout``) would end the process on the spot, keeping nothing.
Inside :func:`installed` it raises :class:`Terminated`, a ``KeyboardInterrupt``, so everything that saves its work
on Ctrl-C saves it on SIGTERM too; only the exit code (143) and the first word of the message differ. A second
SIGTERM while the first is being handled is only remembered. During a Lightning fit, Lightning's own SIGTERM handler
runs first and calls this one: then nothing is raised here, Lightning stops the fit itself at the end of the current
batch (``SIGTERMException``, a ``SystemExit``), where its state is whole, and :func:`check` raises
:class:`Terminated` at the next step of a long loop that runs in between (a rollout evaluation).
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from collections.abc import Iterator
from types import FrameType

_pending = threading.Event()  # Ctrl-C since the last one raised by check()
_pending_term = threading.Event()  # SIGTERM since the last one raised by check()
_term_raised = threading.Event()  # Terminated was raised once: later SIGTERMs are only remembered


class Terminated(KeyboardInterrupt):
    """Raised in the main thread when SIGTERM arrives inside :func:`installed` (a ``KeyboardInterrupt``: whatever
    keeps its work on Ctrl-C keeps it on SIGTERM)."""

    def __init__(self) -> None:
        super().__init__("SIGTERM")


def _on_sigint(signum: int, frame: FrameType | None) -> None:
    _pending.set()
    raise KeyboardInterrupt


def _on_sigterm(signum: int, frame: FrameType | None) -> None:
    _pending_term.set()
    if _term_raised.is_set():
        return  # already stopping: the cleanup under way must not be cut short
    _term_raised.set()
    if signal.getsignal(signal.SIGTERM) is not _on_sigterm:
        return  # called by Lightning's handler, which stops the fit at the end of the current batch
    raise Terminated


def check() -> None:
    """Raise :class:`Terminated` if SIGTERM came, or ``KeyboardInterrupt`` if Ctrl-C came, since the last one raised
    here (a swallowed one, or a SIGTERM that Lightning's handler took, see above)."""
    if _pending_term.is_set():
        _pending_term.clear()
        _term_raised.set()
        raise Terminated
    if _pending.is_set():
        _pending.clear()
        raise KeyboardInterrupt


def _quiet_unraisable(previous):
    """An ``sys.unraisablehook`` that drops a remembered Ctrl-C or SIGTERM (:func:`check` raises it again) and
    passes anything else on to ``previous``."""

    def hook(unraisable) -> None:
        if isinstance(unraisable.exc_value, KeyboardInterrupt) and (_pending.is_set() or _pending_term.is_set()):
            return
        previous(unraisable)

    return hook


def _clear() -> None:
    _pending.clear()
    _pending_term.clear()
    _term_raised.clear()


@contextlib.contextmanager
def installed() -> Iterator[None]:
    """Inside the block, Ctrl-C raises ``KeyboardInterrupt`` as usual and SIGTERM raises :class:`Terminated`; both
    are remembered for :func:`check`.

    Only in the main thread, and only where SIGINT has Python's default handler, and SIGTERM the system's default
    (an ignored signal, or a caller's own handler, is left alone); the previous handlers are back after the block.
    """
    _clear()
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    sigint = signal.getsignal(signal.SIGINT) is signal.default_int_handler
    sigterm = signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
    if sigint:
        signal.signal(signal.SIGINT, _on_sigint)
    if sigterm:
        signal.signal(signal.SIGTERM, _on_sigterm)
    unraisable = sys.unraisablehook
    sys.unraisablehook = _quiet_unraisable(unraisable)
    try:
        yield
    finally:
        sys.unraisablehook = unraisable
        # Lightning may have replaced ours (it ignores SIGINT while it stops a fit): put the defaults back either way.
        if sigint:
            signal.signal(signal.SIGINT, signal.default_int_handler)
        if sigterm:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
        _clear()

"""What ``pdiff`` says when a long command is interrupted (Ctrl-C): one line on stderr, exit code 130.

The line says what was kept and how to go on::

    pdiff: interrupted: kept the checkpoint runs/a.ckpt.safetensors (iteration 50 of 200, 412 elites); to go on, run
    the same command with --resume

The dispatcher in :mod:`lightning_pdiff.cli.main` opens one :class:`Progress` per command (:func:`watch`); the command
(or a callback of its fit) fills it in as it goes (:func:`current`), and the dispatcher prints :meth:`Progress.line`
when the command is interrupted. A command that notes nothing gets "nothing was kept". Every file this package writes
is written whole or not at all (:mod:`lightning_pdiff.archive.files`), so an interruption leaves no half file where a
finished one is expected.

Lightning catches Ctrl-C inside ``Trainer.fit`` itself: it calls the callbacks' ``on_exception``, tears down and
raises ``SystemExit(1)`` while handling the ``KeyboardInterrupt`` (``lightning.pytorch.trainer.call``, Lightning
2.6); :func:`interrupted` recognises both forms.
"""

from __future__ import annotations

import contextlib
import contextvars
import logging
from collections.abc import Callable, Iterator

#: The exit code of a command stopped by Ctrl-C (128 + SIGINT, as a shell reports it).
EXIT_CODE = 130

#: A part of the message, or a function giving it at interruption time (``None``: nothing to say).
Text = str | Callable[[], str | None]

#: The :meth:`Progress.keep` key of what a Lightning fit kept (its checkpoints).
FIT_KEY = "fit"

_CURRENT: contextvars.ContextVar[Progress | None] = contextvars.ContextVar("pdiff_progress", default=None)


def _text(part: Text | None) -> str | None:
    return part() if callable(part) else part


class Progress:
    """What an interrupted command has kept, and how to go on from there.

    Attributes:
        command: How the advice names the command to run (``"the same command"``; a command that runs others,
            like ``quickstart``, names the one to go on with).
    """

    def __init__(self) -> None:
        self.command = "the same command"
        self._kept: dict[str, Text] = {}
        self._then: Text | None = None
        self._then_default: Text | None = None

    def keep(self, what: Text | None, key: str = "") -> None:
        """Note something kept (``"the checkpoint X (iteration 4 of 10)"``); a later note under the same ``key``
        replaces it (``None`` drops it), notes under other keys join it. A function is asked at interruption time,
        and may answer ``None`` (nothing yet)."""
        if what is None:
            self._kept.pop(key, None)
        else:
            self._kept[key] = what

    def go_on(self, then: Text | None, default: bool = False) -> None:
        """How to go on (``"run the same command with --resume"``; ``None`` or a function answering ``None``: run
        :attr:`command` again). ``default``: the advice when the command gives none itself (a fit's callback, whose
        command may know better)."""
        if default:
            self._then_default = then
        else:
            self._then = then

    def line(self) -> str:
        """The one line ``pdiff`` prints, ``pdiff: interrupted: kept ...; to go on, ...``."""
        kept = [t for t in (_text(part) for part in self._kept.values()) if t]
        then = _text(self._then) or _text(self._then_default) or f"run {self.command} again"
        what = "kept " + " and ".join(kept) if kept else "nothing was kept"
        return " ".join(f"pdiff: interrupted: {what}; to go on, {then}".split())


class _Unwatched(Progress):
    """Outside ``pdiff`` (a notebook calling a command's library function): notes go nowhere."""

    def keep(self, what: Text | None, key: str = "") -> None:
        pass

    def go_on(self, then: Text | None, default: bool = False) -> None:
        pass


def current() -> Progress:
    """The running command's :class:`Progress` (one that keeps nothing when no command is watched)."""
    return _CURRENT.get() or _Unwatched()


@contextlib.contextmanager
def watch() -> Iterator[Progress]:
    """A fresh :class:`Progress` for the command run inside the block."""
    progress = Progress()
    token = _CURRENT.set(progress)
    try:
        yield progress
    finally:
        _CURRENT.reset(token)


def interrupted(e: BaseException) -> bool:
    """Whether ``e`` is Ctrl-C: a ``KeyboardInterrupt``, or the ``SystemExit`` Lightning raises while handling one."""
    if isinstance(e, KeyboardInterrupt):
        return True
    return isinstance(e, SystemExit) and isinstance(e.__context__, KeyboardInterrupt)


class _DropLightningNotice(logging.Filter):
    """Lightning logs "Detected KeyboardInterrupt, attempting graceful shutdown ..." before it stops a fit; the
    one line ``pdiff`` prints says that and more."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "Detected KeyboardInterrupt" not in str(record.msg)


def quiet_lightning_notice() -> None:
    """Drop Lightning's own Ctrl-C notice (the logger of ``rank_zero_info``; a filter, so nothing else changes)."""
    log = logging.getLogger("lightning.pytorch.utilities.rank_zero")
    if not any(isinstance(f, _DropLightningNotice) for f in log.filters):
        log.addFilter(_DropLightningNotice())

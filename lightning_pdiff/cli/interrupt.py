"""What ``pdiff`` says when a long command is interrupted: one line on stderr, and exit code 130 for Ctrl-C (SIGINT),
143 for SIGTERM (Slurm's preemption, ``docker stop``, ``timeout``), 128 plus the signal's number as a shell reports it.

The line says what was kept and how to go on; after SIGTERM it starts ``pdiff: terminated:`` instead::

    pdiff: interrupted: kept the checkpoint runs/a.ckpt.safetensors (iteration 50 of 200, 412 elites); to go on, run
    the same command with --resume

The dispatcher in :mod:`lightning_pdiff.cli.main` opens one :class:`Progress` per command (:func:`watch`); the command
(or a callback of its fit) fills it in as it goes (:func:`current`), and the dispatcher prints :meth:`Progress.line`
when the command is interrupted. A command that notes nothing gets "nothing was kept". Every file this package writes
is written whole or not at all (:mod:`lightning_pdiff.archive.files`), so an interruption leaves no half file where a
finished one is expected.

Lightning catches Ctrl-C inside ``Trainer.fit`` itself: it calls the callbacks' ``on_exception``, tears down and
raises ``SystemExit(1)`` while handling the ``KeyboardInterrupt`` (``lightning.pytorch.trainer.call``, Lightning
2.6); on SIGTERM it stops the fit at the end of a batch with its ``SIGTERMException``, a ``SystemExit`` whose code
is ``None``. :func:`interrupted` recognises these forms and :func:`terminated` tells SIGTERM's
(:class:`lightning_pdiff.sigint.Terminated`, or Lightning's exception) from Ctrl-C's.
"""

from __future__ import annotations

import contextlib
import contextvars
import logging
import sys
from collections.abc import Callable, Iterator

from lightning_pdiff.sigint import Terminated

#: The exit code of a command stopped by Ctrl-C (128 + SIGINT, as a shell reports it).
EXIT_CODE = 130

#: The exit code of a command stopped by SIGTERM (128 + SIGTERM).
TERMINATED_EXIT_CODE = 143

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

    def line(self, terminated: bool = False) -> str:
        """The one line ``pdiff`` prints, ``pdiff: interrupted: kept ...; to go on, ...`` (``pdiff: terminated:
        ...`` after SIGTERM)."""
        kept = [t for t in (_text(part) for part in self._kept.values()) if t]
        then = _text(self._then) or _text(self._then_default) or f"run {self.command} again"
        what = "kept " + " and ".join(kept) if kept else "nothing was kept"
        how = "terminated" if terminated else "interrupted"
        return " ".join(f"pdiff: {how}: {what}; to go on, {then}".split())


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


def _lightning_sigterm(e: BaseException) -> bool:
    """Whether ``e`` is Lightning's ``SIGTERMException`` (only when Lightning is loaded: ``pdiff --help`` must not
    load it)."""
    exceptions = sys.modules.get("lightning.pytorch.utilities.exceptions")
    return exceptions is not None and isinstance(e, exceptions.SIGTERMException)


def terminated(e: BaseException) -> bool:
    """Whether ``e`` is SIGTERM's: :class:`~lightning_pdiff.sigint.Terminated`, Lightning's ``SIGTERMException``,
    or the ``SystemExit`` Lightning raises while handling a :class:`~lightning_pdiff.sigint.Terminated`."""
    if isinstance(e, Terminated) or _lightning_sigterm(e):
        return True
    return isinstance(e, SystemExit) and isinstance(e.__context__, Terminated)


def interrupted(e: BaseException) -> bool:
    """Whether ``e`` is Ctrl-C or SIGTERM: a ``KeyboardInterrupt``, the ``SystemExit`` Lightning raises while handling
    one, or Lightning's ``SIGTERMException``."""
    if isinstance(e, KeyboardInterrupt) or _lightning_sigterm(e):
        return True
    return isinstance(e, SystemExit) and isinstance(e.__context__, KeyboardInterrupt)


def exit_code(e: BaseException) -> int:
    """The exit code of a command that :func:`interrupted` stopped: 143 after SIGTERM, 130 after Ctrl-C."""
    return TERMINATED_EXIT_CODE if terminated(e) else EXIT_CODE


#: What Lightning logs itself when it stops a fit (``pdiff`` prints one line that says that and more): before it
#: stops one on Ctrl-C, and when SIGTERM arrives (``[rank: 0] Received SIGTERM: 15``).
_LIGHTNING_NOTICES = {
    "lightning.pytorch.utilities.rank_zero": "Detected KeyboardInterrupt",
    "lightning.pytorch.trainer.connectors.signal_connector": "Received SIGTERM",
}


class _DropLightningNotice(logging.Filter):
    """Drops the records of one logger whose message holds ``text``."""

    def __init__(self, text: str) -> None:
        super().__init__()
        self.text = text

    def filter(self, record: logging.LogRecord) -> bool:
        return self.text not in str(record.msg)


def quiet_lightning_notice() -> None:
    """Drop Lightning's own Ctrl-C and SIGTERM notices (filters on the loggers that log them, so nothing else
    changes)."""
    for name, text in _LIGHTNING_NOTICES.items():
        log = logging.getLogger(name)
        if not any(isinstance(f, _DropLightningNotice) for f in log.filters):
            log.addFilter(_DropLightningNotice(text))

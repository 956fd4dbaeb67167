"""``pdiff``: one entry point for training (LightningCLI) and the archive/evaluation tools.

``pdiff fit|validate|test|predict ...`` goes to LightningCLI in subclass mode; every other first word
(``archive``, ...) is a plain argparse tool.

Bad input, in either, gets one line on stderr, ``pdiff: error: <file or option>: <what is wrong> (<what to do>)``,
and exit code 2; ``--debug`` (anywhere on the command line) or ``PDIFF_DEBUG=1`` shows the traceback instead.
Anything else (a bug) keeps its traceback. Ctrl-C gets one line too, ``pdiff: interrupted: kept ...; to go on,
...``, and exit code 130; SIGTERM (Slurm's preemption, ``docker stop``, ``timeout``) the same line starting
``pdiff: terminated:``, after the same saving, and exit code 143 (:mod:`lightning_pdiff.cli.interrupt`,
:mod:`lightning_pdiff.sigint`). All of it is decided in one place, :func:`run_command`.
"""

from __future__ import annotations

import argparse
import os
import pickle
import re
import signal
import sys
import threading
import traceback
from collections.abc import Callable, Iterator, Sequence

from lightning_pdiff import sigint
from lightning_pdiff.archive import ArchiveError
from lightning_pdiff.cli import interrupt
from lightning_pdiff.platform import EnvBuildError

LIGHTNING_COMMANDS = ("fit", "validate", "test", "predict")
DEBUG_FLAG = "--debug"

#: What an interrupted ``pdiff fit`` says when its trainer did not say more (no FitInterruptNote callback).
FIT_KEPT = "the checkpoints the fit wrote before (in <trainer.default_root_dir>/checkpoints; last.ckpt is the latest)"
FIT_THEN = "run the same command with --ckpt_path last (or without it, if no last.ckpt was written)"

#: The errors that mean bad input (a file, an option, the machine's state), each raised with a message that
#: names the file or option. ``ValueError`` covers :class:`ArchiveError`, ``CheckpointError`` and the option
#: checks; ``OSError`` covers missing files, write failures and an unavailable text encoder.
USER_ERRORS: tuple[type[BaseException], ...] = (ArchiveError, ValueError, OSError, EnvBuildError)


class ToolArgumentParser(argparse.ArgumentParser):
    """argparse, with its errors on one line in the ``pdiff: error: ...`` form (no usage block)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        message = re.sub(r"^argument ([^:]+): ", r"\1: ", message)
        if not message.endswith(")"):
            message += f" (see {self.prog} --help)"
        print(f"pdiff: error: {one_line(message)}", file=sys.stderr)
        raise SystemExit(2)


def one_line(text: str) -> str:
    """``text`` with its lines joined: a message printed as a refusal is one line."""
    return "; ".join(part.strip() for part in str(text).splitlines() if part.strip())


def describe(e: BaseException) -> str:
    """The one-line message of a user error: its own message (which names the file or option), or, for a bare
    operating-system error, ``<file>: <reason>``."""
    if isinstance(e, OSError) and type(e).__str__ is OSError.__str__ and e.filename is not None:
        return f"{e.filename}: {e.strerror}"
    return one_line(str(e)) or type(e).__name__


def build_tool_parser() -> argparse.ArgumentParser:
    from lightning_pdiff import __version__
    from lightning_pdiff.cli import archive, distill, doctor, evaluate, explore, quickstart, sample
    from lightning_pdiff.platform import package_versions

    parser = ToolArgumentParser(
        prog="pdiff",
        description="Distil QD archives into generative models. Training: pdiff fit --config conf/...",
    )
    versions = ", ".join(f"{k} {v or '-'}" for k, v in package_versions().items())
    parser.add_argument("--version", action="version", version=f"lightning_pdiff {__version__} ({versions})")
    parser.add_argument(DEBUG_FLAG, action="store_true",
                        help="on an error, show the full traceback instead of one line (also PDIFF_DEBUG=1)")
    sub = parser.add_subparsers(dest="command", required=True)
    doctor.register(sub)
    archive.register(sub)
    evaluate.register(sub)
    sample.register(sub)
    quickstart.register(sub)
    distill.register(sub)
    explore.register(sub)
    return parser


def split_debug(argv: Sequence[str]) -> tuple[list[str], bool]:
    """``argv`` without ``--debug`` (before a ``--``), and whether debugging was asked for (flag or
    ``PDIFF_DEBUG``)."""
    argv = list(argv)
    end = argv.index("--") if "--" in argv else len(argv)
    debug = DEBUG_FLAG in argv[:end]
    rest = [a for a in argv[:end] if a != DEBUG_FLAG] + argv[end:]
    env = os.environ.get("PDIFF_DEBUG", "").strip().lower()
    return rest, debug or env not in ("", "0", "false", "no")


def run_command(command: Callable[[], int | None], debug: bool = False, hint: Callable[[str], str] | None = None) -> int:
    """Run one command: its exit code, or, for bad input, one line and 2, for Ctrl-C one line and 130, for SIGTERM
    one line and 143. A signal that came while the command finished (one Lightning took at the end of a fit) still
    counts.

    Args:
        command: The command, called with no arguments; it notes what it keeps in :func:`interrupt.current`.
        debug: Re-raise instead (the traceback).
        hint: Turns the message of an argument error into the printed one (``pdiff fit``'s "see --help").
    """
    # Lightning ignores SIGINT while it stops an interrupted fit and leaves it so; a caller in the same process
    # (a notebook, a test) gets its Ctrl-C back.
    previous = signal.getsignal(signal.SIGINT) if threading.current_thread() is threading.main_thread() else None
    interrupt.quiet_lightning_notice()
    with interrupt.watch() as progress:
        try:
            with sigint.installed():
                code = int(command() or 0)
                sigint.check()
                return code
        except (KeyboardInterrupt, SystemExit) as e:
            if debug or not interrupt.interrupted(e):
                raise
            print(progress.line(terminated=interrupt.terminated(e)), file=sys.stderr)
            return interrupt.exit_code(e)
        except Exception as e:
            message = None if debug else error_message(e)
            if message is None:
                raise
            if hint is not None and isinstance(e, argparse.ArgumentError):
                message = hint(message)
            print(f"pdiff: error: {message}", file=sys.stderr)
            return 2
        finally:
            if previous is not None and signal.getsignal(signal.SIGINT) is not previous:
                signal.signal(signal.SIGINT, previous)


def run_tool(argv: Sequence[str], debug: bool = False) -> int:
    parser = build_tool_parser()
    try:
        args = parser.parse_args(list(argv))
    except SystemExit as e:  # --help, --version, or a usage error already printed on one line
        return e.code if isinstance(e.code, int) else 0 if e.code is None else 2
    return run_command(lambda: args.func(args), debug)


# ------------------------------------------------------------------------------------------ pdiff fit & co.
def _chain(e: BaseException) -> Iterator[BaseException]:
    """``e`` and the exceptions it was raised from or while handling, outermost first."""
    seen: set[int] = set()
    cur: BaseException | None = e
    while cur is not None and id(cur) not in seen:
        seen.add(id(cur))
        yield cur
        cur = cur.__cause__ or cur.__context__


def _raised_in(e: BaseException, package: str) -> bool:
    frames = traceback.extract_tb(e.__traceback__)
    return bool(frames) and f"{os.sep}{package}{os.sep}" in frames[-1].filename


def condense_parser_error(message: str) -> str:
    """jsonargparse's nested message (``Parser key "data": ... Errors: - ... Parser key "batch_size": Expected
    ...``) as ``data.init_args.batch_size: Expected ...``."""
    keys: list[str] = []
    details: list[str] = []
    given = None
    for raw in message.splitlines():
        line = raw.strip()
        if line.startswith("- "):
            line = line[2:]
        m = re.match(r'Parser key "([^"]+)":\s*(.*)$', line)
        if m:
            if m.group(1) not in keys:
                keys.append(m.group(1))
            line = m.group(2)
            if not line:
                continue
        if line.startswith("Problem with given class_path"):
            keys.append("init_args")
            continue
        if line.startswith(("Does not validate against any", "Subtypes:", "Errors:", "Given value type:")):
            continue
        if line.startswith("Given value:"):
            given = line[len("Given value:"):].strip()
            continue
        if "NoneType" in line:  # the "or None" branch of an Optional: never the problem
            continue
        details.append(line)
    detail = details[0] if details else one_line(message)
    if given and "Got value" not in detail and not given.startswith(("Namespace(", "NestedArg(")):
        detail += f" (got {given!r})"
    return f"{'.'.join(keys)}: {detail}" if keys else detail


def error_message(e: BaseException) -> str | None:
    """The one-line message for an error a command raised, or ``None`` when it is not bad input (a bug: the
    traceback is kept).

    jsonargparse (LightningCLI's parser) wraps an error raised while instantiating a class ("Does not validate
    against any of the Union subtypes"); the wrapped error, raised by this package, Lightning or a library, is
    the one that explains.
    """
    if isinstance(e, argparse.ArgumentError):
        return condense_parser_error(str(e))
    # Lightning's "you configured it wrong", when Lightning is loaded at all.
    lightning = sys.modules.get("lightning.fabric.utilities.exceptions")
    misconfigured = (lightning.MisconfigurationException,) if lightning is not None else ()
    for exc in _chain(e):
        if _raised_in(exc, "jsonargparse"):
            continue
        if isinstance(exc, pickle.UnpicklingError):
            return f"a checkpoint holds objects other than tensors and plain values: {one_line(exc)[:200]}"
        if isinstance(exc, (*USER_ERRORS, *misconfigured)):
            return describe(exc)
        return None
    return condense_parser_error(str(e))


def run_lightning(argv: Sequence[str] | None, debug: bool = False) -> int:
    """``None``: LightningCLI reads ``sys.argv`` itself (passing it too makes Lightning warn)."""
    from lightning_pdiff.cli.lightning import build_cli

    command = next((a for a in (argv or sys.argv[1:]) if a in LIGHTNING_COMMANDS), "fit")

    def fit() -> int:
        # What Ctrl-C keeps, until the fit's FitInterruptNote names its exact checkpoint.
        progress = interrupt.current()
        progress.keep(FIT_KEPT, key=interrupt.FIT_KEY)
        progress.go_on(FIT_THEN, default=True)
        try:
            build_cli(None if argv is None else list(argv), exit_on_error=False)
        except SystemExit as e:  # --help, --print_config; Ctrl-C or SIGTERM during a fit goes on to run_command
            if interrupt.interrupted(e):
                raise
            return e.code if isinstance(e.code, int) else 0 if e.code is None else 2
        return 0

    def hint(message: str) -> str:
        return message if message.endswith(")") else f"{message} (see pdiff {command} --help)"

    return run_command(fit, debug, hint)


def main(args: Sequence[str] | None = None) -> int:
    argv, debug = split_debug(sys.argv[1:] if args is None else args)
    if argv and argv[0] in LIGHTNING_COMMANDS:
        if args is None:
            sys.argv = [sys.argv[0], *argv]  # without --debug, which LightningCLI does not know
        code = run_lightning(None if args is None else argv, debug)
        if args is None and code:
            sys.exit(code)
        return code
    code = run_tool(argv, debug)
    if args is None:
        sys.exit(code)
    return code


if __name__ == "__main__":
    main()

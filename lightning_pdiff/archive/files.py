"""Writing result files safely: whole or not at all, with the permissions a plain ``open()`` gives, and with a
one-line error that names the destination.

Every file this project writes (archives, policy files, reports, figures, labels, rollout-cache entries,
training checkpoints, benchmark results) goes through :func:`atomic_writer` or :func:`write_atomic`: to a
temporary file next to the destination, which is then renamed over it. A crash, a full disk or a read-only
folder never leaves half a file, and never harms the file that was there before. A figure is drawn onto an
:func:`atomic_writer` handle (``lightning_pdiff.evaluation.plots.save_figure``); a checkpoint of ``pdiff fit``
is saved by ``lightning_pdiff.cli.lightning.AtomicCheckpointIO``.

Exempt, because they are streams that grow while a run goes on rather than files written once: TensorBoard
event files (appended by their writer), the JSON-lines probe log and the per-part subprocess logs of the GPU
benchmark. A reader of a stream that stopped early sees its complete records so far. ``tests/test_atomic_writes.py``
checks the source tree for any other write.

:func:`check_destination` refuses, before any work starts, the destinations that could only fail at the end (an
existing file without ``overwrite``, a directory, a folder that cannot be written). :func:`folder_problem` tells
whether files can be written in a folder at all (the caches check theirs with it).
"""

from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

#: What to do about the usual reasons a write fails.
_ADVICE = {
    errno.ENOSPC: "free some space or write elsewhere",
    errno.EDQUOT: "free some space or write elsewhere",
    errno.EROFS: "write to another folder",
    errno.EACCES: "write to a folder you may write to",
    errno.EPERM: "write to a folder you may write to",
    errno.EISDIR: "name a file, not a directory",
    errno.ENOTDIR: "a part of the path is a file, not a folder",
    errno.ENAMETOOLONG: "use a shorter name",
}


class WriteError(OSError):
    """A file could not be written. The message names it, the cause and what to do; nothing was replaced.

    Attributes:
        path: The destination.
    """

    def __init__(self, path: str | os.PathLike, cause: OSError) -> None:
        why = cause.strerror or str(cause)
        super().__init__(cause.errno, why)
        self.path = Path(path)
        self.message = f"{self.path}: cannot write it: {why} ({_ADVICE.get(cause.errno, 'check the destination')}; " \
            "nothing was replaced)"

    def __str__(self) -> str:
        return self.message


def file_mode() -> int:
    """The permission bits a new file gets from ``open()`` under the current umask (e.g. 0o644)."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def _existing_ancestor(path: Path) -> Path:
    p = path.absolute().parent
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def check_destination(path: str | os.PathLike, overwrite: bool = False) -> None:
    """Refuse, before any work, a destination that cannot be written.

    Raises:
        FileExistsError: ``path`` exists and ``overwrite`` is false.
        WriteError: ``path`` is a directory, a part of it is a file, or its folder cannot be written.
    """
    path = Path(path)
    if path.is_dir():
        raise WriteError(path, OSError(errno.EISDIR, "it is a directory"))
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path}: already exists (pass --overwrite to replace it)")
    folder = _existing_ancestor(path)
    if not folder.is_dir():
        raise WriteError(path, OSError(errno.ENOTDIR, f"{folder} is a file, not a folder"))
    if not os.access(folder, os.W_OK | os.X_OK):
        raise WriteError(path, OSError(errno.EACCES, f"the folder {folder} is not writable (read-only or not yours)"))


def folder_problem(folder: str | os.PathLike, create: bool = True) -> OSError | None:
    """Why files cannot be written in ``folder``, or ``None`` if they can.

    With ``create`` the folder is made (with its parents) and a temporary file is created in it and removed
    again: the one check that also sees a read-only file system, a full quota or a foreign owner. Without it
    nothing is created: an existing folder is tested the same way, a missing one by its nearest existing
    ancestor's permissions.
    """
    folder = Path(folder)
    try:
        if folder.exists() and not folder.is_dir():
            return NotADirectoryError(errno.ENOTDIR, "it is a file, not a folder", str(folder))
        if not folder.exists():
            if not create:
                ancestor = _existing_ancestor(folder / "x")
                if not ancestor.is_dir():
                    return NotADirectoryError(errno.ENOTDIR, f"{ancestor} is a file, not a folder", str(folder))
                if not os.access(ancestor, os.W_OK | os.X_OK):
                    return PermissionError(errno.EACCES, f"{ancestor} is not writable", str(folder))
                return None
            folder.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-check.", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        return e
    return None


@contextlib.contextmanager
def atomic_writer(path: str | os.PathLike, mode: str = "wb") -> Iterator[IO[Any]]:
    """Open a temporary file next to ``path``; when the block ends without error, give it the usual permissions
    and rename it over ``path``. On any error the temporary file is removed and ``path`` is left as it was.

    Raises:
        WriteError: for any operating-system error (full disk, read-only folder, ...).
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as e:
        raise WriteError(path, e) from e
    try:
        with os.fdopen(fd, mode) as f:
            yield f
        # mkstemp makes the file private (0600); give it the permissions a plain open() would have.
        os.chmod(tmp, file_mode())
        os.replace(tmp, path)
    except BaseException as e:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(e, OSError) and not isinstance(e, WriteError):
            raise WriteError(path, e) from e
        raise


def write_atomic(path: str | os.PathLike, data: bytes | bytearray | memoryview | str) -> Path:
    """Write ``data`` (bytes-like, or text as UTF-8) to ``path`` through :func:`atomic_writer`; returns the path."""
    with atomic_writer(path, "wb") as f:
        f.write(data.encode("utf-8") if isinstance(data, str) else data)
    return Path(path)

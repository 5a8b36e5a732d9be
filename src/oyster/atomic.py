"""Atomic file writes: a crash never leaves a half-written file that a later run would trust.

Every file oyster writes (label stores, frames, checkpoints' side files, reports, pictures, exports)
goes through :func:`atomic_write`: the content is written to a hidden temporary file in the target's
folder (same file system, so the final rename is atomic), then ``os.replace`` puts it in place.

Folders that must change as a whole (a simulated log, an export) are built in a hidden sibling
folder and swapped in by :func:`replacing_dir`: a reader sees the old folder or the complete new
one, never a mix.

Files and folders get the permissions of an ordinary ``open`` / ``mkdir``: ``0o666`` / ``0o777``
less the process's umask (``0644`` / ``0755`` with the usual umask 022), so that collaborators can
read a shared run directory. (``tempfile.mkstemp`` / ``mkdtemp`` alone would give ``0600`` /
``0700``.)
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import sys
import tempfile
import threading
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any

_UMASK_LOCK = threading.Lock()


def current_umask() -> int:
    """The process's umask (e.g. ``0o022``), read without changing it where the OS allows."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    with _UMASK_LOCK:  # the portable way sets and restores it
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def default_file_mode() -> int:
    """``0o666`` less the umask: the mode ``open(path, "w")`` would give a new file."""
    return 0o666 & ~current_umask()


def default_dir_mode() -> int:
    """``0o777`` less the umask: the mode ``os.mkdir`` would give a new folder."""
    return 0o777 & ~current_umask()


def _name_target(exc: OSError, path: Path) -> OSError:
    """Make an ``OSError`` name ``path`` (what the user asked for) rather than nothing or one of
    its hidden staging files ``.NAME.*`` (a full disk raises ``ENOSPC`` without a file name)."""
    hidden = exc.filename is not None and os.path.basename(os.fsdecode(exc.filename)).startswith(
        f".{path.name}.")
    if exc.filename is None or hidden:
        exc.filename = str(path)
        exc.filename2 = None
    return exc


def atomic_write(
    path: str | os.PathLike[str], write: Callable[[IO[bytes]], Any], fsync: bool = False
) -> Path:
    """Call ``write(file)`` on a temporary binary file next to ``path``, then rename it into place.

    Creates missing parent folders. On any error (or interrupt) the temporary file is removed and
    ``path`` is left as it was; an ``OSError`` (no permission, disk full) names ``path``.
    ``fsync=True`` flushes the data to disk before the rename (for small state files whose loss
    would lose track of finished work). The file gets :func:`default_file_mode` (umask honoured).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp: str | None = None
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        with os.fdopen(fd, "wb") as f:
            if hasattr(os, "fchmod"):
                os.fchmod(f.fileno(), default_file_mode())
            write(f)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        if not hasattr(os, "fchmod"):  # pragma: no cover - Windows
            os.chmod(tmp, default_file_mode())
        os.replace(tmp, path)
    except BaseException as exc:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
        if isinstance(exc, OSError):
            _name_target(exc, path)
        raise
    return path


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically, flushed to disk before the rename."""
    data = text.encode("utf-8")
    return atomic_write(path, lambda f: f.write(data), fsync=True)


def make_temp_dir(parent: str | os.PathLike[str], prefix: str) -> Path:
    """A new, empty folder ``parent/prefixXXXXXXXX`` with :func:`default_dir_mode` (``mkdtemp``
    would make it ``0o700``, unreadable to the rest of a team)."""
    tmp = Path(tempfile.mkdtemp(prefix=prefix, dir=parent))
    os.chmod(tmp, default_dir_mode())
    return tmp


# ------------------------------------------------------------------------- whole-folder swaps

_TMP_TAG = ".tmp-"
_OLD_TAG = ".old-"
_AT_FDCWD = -100
_RENAME_EXCHANGE = 2


def _exchange(a: Path, b: Path) -> bool:
    """Swap the paths ``a`` and ``b`` in one atomic step (Linux ``renameat2(RENAME_EXCHANGE)``).

    Returns False where the OS or the file system cannot (the caller falls back to two renames).
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):  # no glibc wrapper (glibc < 2.28, musl)
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    fn.restype = ctypes.c_int
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.EOPNOTSUPP, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def remove_stale_siblings(path: str | os.PathLike[str]) -> None:
    """Delete the hidden staging folders that an interrupted :func:`replacing_dir` of ``path``
    left beside it (``.NAME.tmp-*``, ``.NAME.old-*``). One writer per folder at a time."""
    path = Path(path)
    if not path.parent.is_dir():
        return
    for tag in (_TMP_TAG, _OLD_TAG):
        for p in path.parent.glob(f".{path.name}{tag}*"):
            shutil.rmtree(p, ignore_errors=True)


def swap_in_dir(new: str | os.PathLike[str], path: str | os.PathLike[str]) -> Path:
    """Put the finished folder ``new`` at ``path``, replacing what is there whole.

    Atomic where the OS can exchange two paths (Linux); elsewhere the old folder is renamed
    aside and ``new`` renamed in, so a crash in between leaves ``path`` absent (never a mix of
    old and new). The old content is then deleted.
    """
    new, path = Path(new), Path(path)
    if not path.exists() and not path.is_symlink():
        os.replace(new, path)
        return path
    if _exchange(new, path):
        old = new  # after the exchange, ``new`` holds the old content
    else:
        old = path.parent / f".{path.name}{_OLD_TAG}{uuid.uuid4().hex[:8]}"
        os.replace(path, old)
        os.replace(new, path)
    if old.is_dir() and not old.is_symlink():
        shutil.rmtree(old, ignore_errors=True)
    else:
        old.unlink(missing_ok=True)
    return path


@contextlib.contextmanager
def replacing_dir(path: str | os.PathLike[str]) -> Iterator[Path]:
    """A fresh hidden sibling folder to fill; when the block ends without error it replaces
    ``path`` whole (:func:`swap_in_dir`), on an error it is deleted and ``path`` is untouched.

    Leftovers of an earlier interrupted call for the same ``path`` are removed first. ``OSError``
    raised while staging names ``path``.

    Example::

        with replacing_dir("out/log-a") as tmp:
            write_everything_into(tmp)
        # out/log-a is the complete new folder
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_siblings(path)
        tmp = make_temp_dir(path.parent, prefix=f".{path.name}{_TMP_TAG}")
    except OSError as exc:
        _name_target(exc, path)
        raise
    try:
        yield tmp
        swap_in_dir(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


__all__ = [
    "atomic_write",
    "atomic_write_text",
    "current_umask",
    "default_dir_mode",
    "default_file_mode",
    "make_temp_dir",
    "remove_stale_siblings",
    "replacing_dir",
    "swap_in_dir",
]

"""Checks on where a command writes, made before any work, and one wording for OS errors.

Every command that writes (``--out``, ``--run_dir``, ``--picture``) calls :func:`check_output_dir`
or :func:`check_output_file` first, so a folder that cannot be written fails in a second, not
after a log's clustering. Every command that reads one store and writes another calls
:func:`check_not_input`, so it never overwrites what it reads. ``oyster.cli.main`` turns an
``OSError`` that still happens mid-run (a disk that fills up) into a one-line error with
:func:`describe_os_error`.
"""

from __future__ import annotations

import errno
import os
from collections.abc import Mapping
from pathlib import Path

from oyster.errors import OutputError

PathLike = str | os.PathLike[str]


def describe_os_error(exc: OSError) -> str:
    """One line naming the path(s) of ``exc`` and the reason, e.g.
    ``'runs/a/x.parquet': No space left on device (the disk is full)``."""
    reason = exc.strerror or (str(exc.args[0]) if exc.args else "") or type(exc).__name__
    hints = {errno.ENOSPC: "the disk is full", errno.EDQUOT: "the disk quota is exhausted"}
    hint = hints.get(exc.errno) if exc.errno is not None else None
    if hint and hint.lower() not in reason.lower():
        reason += f" ({hint})"
    names = [os.fsdecode(n) for n in (exc.filename, exc.filename2) if n is not None]
    where = " -> ".join(repr(n) for n in names)
    return f"{where}: {reason}" if where else f"{reason} ({type(exc).__name__})"


def _where(command: str | None, option: str, path: PathLike) -> str:
    head = f"{command} " if command else ""
    return f"{head}{option} {os.fsdecode(path)!r}"


def _existing_ancestor(path: Path) -> Path:
    """``path`` or its nearest ancestor that exists (as a file or a folder)."""
    p = path.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _check_folder_writable(folder: Path, where: str) -> None:
    """``folder`` (existing) is a folder we may create files in, on a disk with space left."""
    if not folder.is_dir():
        raise OutputError(f"{where}: {str(folder)!r} is a file, not a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(f"{where}: no permission to write in {str(folder)!r}")
    try:
        st = os.statvfs(folder)
    except (OSError, AttributeError):  # no statvfs (Windows) or an odd file system: skip
        return
    if st.f_bavail == 0 and st.f_blocks > 0:
        raise OutputError(f"{where}: no space left on the device holding {str(folder)!r} "
                          "(the disk is full)")


def check_output_dir(path: PathLike, option: str = "--out", command: str | None = None) -> Path:
    """Check that the folder ``path`` can be written (it need not exist yet); nothing is created.

    Raises ``OutputError`` naming ``command option path`` when ``path`` is an existing file, when
    a parent on the way is a file, when the nearest existing folder is not writable by this
    process, or when its disk is full. Returns ``Path(path)``.
    """
    p = Path(path)
    where = _where(command, option, path)
    if p.exists() and not p.is_dir():
        raise OutputError(f"{where}: exists and is a file, not a folder")
    _check_folder_writable(_existing_ancestor(p), where)
    return p


def check_output_file(path: PathLike, option: str = "--out", command: str | None = None) -> Path:
    """Check that the file ``path`` can be written: not a folder, its folder writable.

    Raises ``OutputError`` as :func:`check_output_dir`. (An existing file is replaced by a
    rename, so only its folder's permissions matter.) Returns ``Path(path)``.
    """
    p = Path(path)
    where = _where(command, option, path)
    if p.is_dir():
        raise OutputError(f"{where}: is a folder; give a file path")
    _check_folder_writable(_existing_ancestor(p.absolute().parent), where)
    return p


def check_not_input(command: str, inputs: Mapping[str, PathLike | None],
                    outputs: Mapping[str, PathLike | None]) -> None:
    """Refuse an output that is one of the command's inputs, or a folder holding one.

    Paths are compared resolved (symbolic links, ``..`` and the working folder undone), so
    ``--labels S --out ./S/`` is caught too.

    Args:
        command: e.g. ``"oyster refine"``, for the message.
        inputs: option name -> path read (None: not given).
        outputs: option name -> path written (None: not given).

    Raises:
        OutputError: naming both options and the path.
    """
    for out_name, out in outputs.items():
        if out is None:
            continue
        out_p = Path(out).resolve()
        for in_name, inp in inputs.items():
            if inp is None:
                continue
            in_p = Path(inp).resolve()
            if out_p == in_p:
                raise OutputError(f"{command}: {out_name} {os.fsdecode(out)!r} is the input "
                                  f"{in_name} {os.fsdecode(inp)!r} ({str(in_p)!r}); writing it "
                                  f"would overwrite what the command reads: give another "
                                  f"{out_name}")
            if out_p in in_p.parents:
                raise OutputError(f"{command}: {out_name} {os.fsdecode(out)!r} holds the input "
                                  f"{in_name} {os.fsdecode(inp)!r} ({str(in_p)!r}); writing it "
                                  f"could overwrite what the command reads: give another "
                                  f"{out_name}")


__all__ = ["check_not_input", "check_output_dir", "check_output_file", "describe_os_error"]

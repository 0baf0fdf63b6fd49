"""What the core command lines (omni_train, omni_evaluate, omni_demo) share: user mistakes end in
one line, ``<prog>: error: <message>`` and exit status 2, not a traceback.

A user mistake is an error the code raises about its input: a missing folder or file, a dataset
or split that does not exist, a checkpoint that does not fit, an option value out of range
(:class:`~freeomnimvs_ros.core.config.ConfigError` and the ``ValueError`` of option checks such as
``resolve_device``). Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import errno
import os
import sys
from pathlib import Path
from typing import Callable, Sequence

# an OSError with one of these is about the disk a command writes to, not a bug
_DISK_ERRNOS = frozenset({errno.ENOSPC, errno.EROFS, errno.EDQUOT})


class OutputError(OSError):
    """An output the command cannot write (a full disk, a read-only folder), naming it."""


def check_writable(option: str, path: str | Path, image: bool = False) -> None:
    """Raise :class:`OutputError` before any work when the file ``path`` (given as ``option``) cannot
    be written: a folder in its place, a folder without write permission, or, with ``image``, a
    name that names no image format OpenCV writes. Folders that do not exist yet are fine (made)."""
    path = Path(path)
    if image:
        import cv2

        if not cv2.haveImageWriter(str(path)):
            raise OutputError(f"{option} {path}: not an image file name OpenCV can write (use .png or .jpg)")
    if path.is_dir():
        raise OutputError(f"{option} {path} is a folder: give a file name")
    folder = path.parent.resolve()
    while not folder.exists():  # the nearest folder that exists is where the new ones are made
        folder = folder.parent
    if not folder.is_dir() or not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(f"{option} {path}: cannot write in {folder}")


def input_errors() -> tuple[type[BaseException], ...]:
    """Errors about the files a command was given or writes (omni_bag adds its own to these)."""
    from .checkpoint import CheckpointError
    from .data.omnimvs import DatasetError
    from .geometry.rig import RigCalibrationError

    return (CheckpointError, DatasetError, RigCalibrationError, OutputError, FileNotFoundError, FileExistsError,
            NotADirectoryError, IsADirectoryError, PermissionError)


def is_input_error(exc: BaseException) -> bool:
    """:func:`input_errors`, or an OSError of a full or read-only disk. Not any OSError: a broken
    pipe, a socket or a device error is not the user's input, and keeps its traceback."""
    return isinstance(exc, input_errors()) or (isinstance(exc, OSError) and exc.errno in _DISK_ERRNOS)


def run_cli(prog: str, body: Callable[[Sequence[str] | None], int], argv: Sequence[str] | None,
            option_errors: tuple[type[BaseException], ...] = (ValueError,)) -> int:
    """``body(argv)``, with user errors printed as one line (exit status 2): :func:`is_input_error`
    and ``option_errors`` (the ``ValueError`` of option checks; a command whose own code could
    raise ValueError for a bug names narrower ones)."""
    try:
        return body(argv)
    except Exception as exc:  # not SystemExit (--help) or KeyboardInterrupt; the types load only now
        if not (is_input_error(exc) or isinstance(exc, option_errors)):
            raise
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2


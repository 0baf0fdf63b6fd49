"""What the core command lines (omni_train, omni_evaluate, omni_demo) share: user mistakes end in
one line, ``<prog>: error: <message>`` and exit status 2, not a traceback.

A user mistake is an error the code raises about its input: a missing folder or file, a dataset
or split that does not exist, a checkpoint that does not fit, an option value out of range
(:class:`~freeomnimvs_ros.core.config.ConfigError` and the ``ValueError`` of option checks such as
``resolve_device``). Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import sys
from typing import Callable, Sequence


def input_errors() -> tuple[type[BaseException], ...]:
    """Errors about the files a command was given (omni_bag adds its own to these)."""
    from .checkpoint import CheckpointError
    from .data.omnimvs import DatasetError
    from .geometry.rig import RigCalibrationError

    # OSError: a missing file, and also an output that cannot be written (a full disk, a read-only
    # mount): a message naming the path, not a traceback
    return (CheckpointError, DatasetError, RigCalibrationError, OSError)


def user_errors() -> tuple[type[BaseException], ...]:
    """:func:`input_errors` and the ``ValueError`` of option checks."""
    return (*input_errors(), ValueError)


def run_cli(prog: str, body: Callable[[Sequence[str] | None], int], argv: Sequence[str] | None) -> int:
    """``body(argv)``, with user errors printed as one line (exit status 2)."""
    try:
        return body(argv)
    except Exception as exc:  # not SystemExit (--help) or KeyboardInterrupt; the types load only now
        if not isinstance(exc, user_errors()):
            raise
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2


"""Python ``logging`` of the package, forwarded to a ROS logger while a node runs.

The core has no ROS import and reports through ``logging`` (a re-fitted inverse polynomial, a
calibration mask that is not found, an unreadable sweep cache). Without a bridge those lines reach
only the process's stderr; with it they reach ``/rosout`` and ``ros2 run``'s console like the
node's own messages, with the logger name and level kept. Every node attached hears every
record (the core cannot tell which node a record belongs to); a robot runs one depth node per
process.
"""

from __future__ import annotations

import logging
from typing import Any

PACKAGE_LOGGER = "freeomnimvs_ros"


class RosLogHandler(logging.Handler):
    """A ``logging.Handler`` that calls ``ros_logger.debug/info/warning/error/fatal``."""

    def __init__(self, ros_logger: Any) -> None:
        super().__init__()
        self.ros_logger = ros_logger
        self.restore: tuple[int, bool] | None = None  # the Python logger's level and propagate before
        self.setFormatter(logging.Formatter("[%(name)s] %(message)s"))

    def emit(self, record: logging.LogRecord) -> None:
        try:
            text = self.format(record)
            if record.levelno >= logging.CRITICAL:
                self.ros_logger.fatal(text)
            elif record.levelno >= logging.ERROR:
                self.ros_logger.error(text)
            elif record.levelno >= logging.WARNING:
                self.ros_logger.warning(text)
            elif record.levelno >= logging.INFO:
                self.ros_logger.info(text)
            else:
                self.ros_logger.debug(text)
        except Exception:  # a failing log call must never take the node down
            self.handleError(record)


def attach(ros_logger: Any, name: str = PACKAGE_LOGGER) -> RosLogHandler:
    """Forward the records of logger ``name`` (and its children) to ``ros_logger``; undo with :func:`detach`.

    While attached, the Python logger takes the ROS logger's level (``--log-level debug`` shows the
    core's debug records too) and stops passing records on to the root logger's handlers, which
    would print them a second time."""
    logger = logging.getLogger(name)
    handler = RosLogHandler(ros_logger)
    if not any(isinstance(h, RosLogHandler) for h in logger.handlers):  # the first: keep what to restore
        handler.restore = (logger.level, logger.propagate)
    logger.addHandler(handler)
    level = _python_level(ros_logger)
    if level is not None:
        logger.setLevel(level)
    logger.propagate = False
    return handler


def detach(handler: RosLogHandler | None, name: str = PACKAGE_LOGGER) -> None:
    if handler is None:
        return
    logger = logging.getLogger(name)
    logger.removeHandler(handler)
    rest = [h for h in logger.handlers if isinstance(h, RosLogHandler)]
    restore, handler.restore = handler.restore, None
    if restore is not None:
        if rest:
            rest[0].restore = restore  # the next one to go puts the logger back
        else:
            logger.setLevel(restore[0])
            logger.propagate = restore[1]


def _python_level(ros_logger: Any) -> int | None:
    """The ROS logger's effective severity as a ``logging`` level (rcutils and ``logging`` share
    10/20/30/40/50); None when it cannot tell."""
    try:
        return int(ros_logger.get_effective_level())
    except Exception:  # a logger without levels (a test double): leave the Python level alone
        return None

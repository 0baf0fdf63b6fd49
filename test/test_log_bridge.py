"""The bridge from the package's Python logging to a ROS logger (no rclpy needed: a fake logger)."""

from __future__ import annotations

import logging

from freeomnimvs_ros.ros import log_bridge


class _FakeRosLogger:
    def __init__(self) -> None:
        self.calls: list[tuple[str, str]] = []

    def __getattr__(self, level: str):
        if level not in ("debug", "info", "warning", "error", "fatal"):
            raise AttributeError(level)
        return lambda text: self.calls.append((level, text))


def test_levels_map_and_detach_stops_forwarding():
    ros_logger = _FakeRosLogger()
    core = logging.getLogger("freeomnimvs_ros.core.geometry.rig")
    old_level = core.level
    core.setLevel(logging.DEBUG)
    handler = log_bridge.attach(ros_logger)
    try:
        core.debug("d")
        core.info("i")
        core.warning("w %d", 3)
        core.error("e")
        core.critical("c")
        logging.getLogger("somebody_else").warning("not ours")
    finally:
        log_bridge.detach(handler)
        core.setLevel(old_level)
    prefix = "[freeomnimvs_ros.core.geometry.rig] "
    assert ros_logger.calls == [("debug", prefix + "d"), ("info", prefix + "i"), ("warning", prefix + "w 3"),
                                ("error", prefix + "e"), ("fatal", prefix + "c")]
    core.warning("after detach")
    assert len(ros_logger.calls) == 5


def test_a_failing_ros_logger_does_not_raise(capsys):
    class Broken:
        def warning(self, text):
            raise RuntimeError("context is shut down")

    handler = log_bridge.attach(Broken())
    try:
        logging.getLogger("freeomnimvs_ros.core").warning("still fine")  # must not raise
    finally:
        log_bridge.detach(handler)
    assert "context is shut down" in capsys.readouterr().err  # logging's own report of a handler error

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


def test_the_python_logger_takes_the_ros_level_and_stops_propagating_while_attached():
    class LeveledRosLogger(_FakeRosLogger):
        def get_effective_level(self):
            return 10  # rcutils DEBUG

    package = logging.getLogger(log_bridge.PACKAGE_LOGGER)
    before = (package.level, package.propagate)
    first = log_bridge.attach(LeveledRosLogger())
    second = log_bridge.attach(LeveledRosLogger())
    try:
        assert package.level == logging.DEBUG and package.propagate is False
        logging.getLogger("freeomnimvs_ros.core.x").debug("seen")
        assert first.ros_logger.calls == [("debug", "[freeomnimvs_ros.core.x] seen")]
        log_bridge.detach(first)
        assert package.propagate is False  # the second is still attached
    finally:
        log_bridge.detach(second)
        log_bridge.detach(first)  # twice: harmless
    assert (package.level, package.propagate) == before

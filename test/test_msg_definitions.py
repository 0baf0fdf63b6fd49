"""Installed message definitions for the types rosbags' typestore lacks (ros/msg_definitions.py).

The definitions are the ROS wheels' own (``<venv>/share/<package>/msg``); a typestore without a
package stands in for a robot's own messages."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest

from freeomnimvs_ros.ros.msg_definitions import MissingDefinition, add_installed_types, definition_dirs

rosbags_typesys = pytest.importorskip("rosbags.typesys")
SHARE = Path(sys.prefix) / "share"


def _store_without(prefix: str):
    jazzy = rosbags_typesys.get_typestore(rosbags_typesys.Stores.ROS2_JAZZY)
    store = rosbags_typesys.get_typestore(rosbags_typesys.Stores.EMPTY)
    store.register({name: d for name, d in jazzy.fielddefs.items() if not name.startswith(prefix)})
    return jazzy, store


def _share_with(tmp_path: Path, package: str, pattern: str) -> Path:
    """A share folder holding only ``package``'s definition files matching ``pattern``."""
    src = SHARE / package / "msg"
    if not any(src.glob(pattern)):
        pytest.skip(f"no {pattern} of {package} installed under {SHARE}")
    dst = tmp_path / "share" / package / "msg"
    dst.mkdir(parents=True)
    for f in src.glob(pattern):
        shutil.copy(f, dst)
    return tmp_path / "share"


def test_idl_definitions_with_includes_give_the_standard_types(tmp_path):
    """rosidl's .idl files #include the types they use: with only .idl files installed, TransitionEvent
    and the two types it uses come out as rosbags' own Jazzy definitions, constants included."""
    jazzy, store = _store_without("lifecycle_msgs/")
    share = _share_with(tmp_path, "lifecycle_msgs", "*.idl")
    added = add_installed_types(store, "lifecycle_msgs/msg/TransitionEvent", [share])
    assert added == ["lifecycle_msgs/msg/State", "lifecycle_msgs/msg/Transition", "lifecycle_msgs/msg/TransitionEvent"]
    for name in added:
        assert store.fielddefs[name] == jazzy.fielddefs[name]
    assert store.generate_msgdef("lifecycle_msgs/msg/TransitionEvent")[0].startswith("uint64 timestamp")


def test_msg_definitions_follow_nested_types_and_skip_the_known_ones(tmp_path):
    jazzy, store = _store_without("diagnostic_msgs/")
    share = _share_with(tmp_path, "diagnostic_msgs", "*.msg")
    added = add_installed_types(store, "diagnostic_msgs/msg/DiagnosticArray", [share])
    # through the sequence of statuses to their key/values; std_msgs' Header was known already
    assert added == ["diagnostic_msgs/msg/DiagnosticArray", "diagnostic_msgs/msg/DiagnosticStatus",
                     "diagnostic_msgs/msg/KeyValue"]
    assert add_installed_types(store, "diagnostic_msgs/msg/DiagnosticArray", [share]) == []  # known now


def test_a_missing_nested_definition_registers_nothing(tmp_path):
    """DiagnosticArray installed without the DiagnosticStatus it holds: refused by name, and the store
    is left as it was (a half-registered type could not be written to a bag)."""
    _, store = _store_without("diagnostic_msgs/")
    share = tmp_path / "share"
    (share / "diagnostic_msgs" / "msg").mkdir(parents=True)
    shutil.copy(SHARE / "diagnostic_msgs" / "msg" / "DiagnosticArray.msg", share / "diagnostic_msgs" / "msg")
    before = set(store.fielddefs)
    with pytest.raises(MissingDefinition, match="DiagnosticStatus.msg"):
        add_installed_types(store, "diagnostic_msgs/msg/DiagnosticArray", [share])
    assert set(store.fielddefs) == before
    with pytest.raises(MissingDefinition, match="not a package/kind/Name"):
        add_installed_types(store, "diagnostic_msgs/DiagnosticArray", [share])


def test_definition_dirs_take_ament_prefixes_first(tmp_path, monkeypatch):
    (tmp_path / "ws" / "share").mkdir(parents=True)
    monkeypatch.setenv("AMENT_PREFIX_PATH", f"{tmp_path / 'ws'}:{tmp_path / 'missing'}")
    dirs = definition_dirs()
    assert dirs[0] == tmp_path / "ws" / "share" and tmp_path / "missing" / "share" not in dirs
    assert (Path(sys.prefix) / "share" in dirs) == (Path(sys.prefix) / "share").is_dir()

"""launch/depth_node.launch.py starts the installed depth_node with the packaged parameters.

``launch`` and ``launch_ros`` are not available as wheels here, so the launch
file runs against small recording stand-ins of the classes it uses: the test
checks what the file asks launch to do (package, executable, parameters file,
arguments), and that those names exist in this package, not launch itself.
"""

from __future__ import annotations

import ast
import importlib.util
import sys
import types
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAUNCH_FILE = ROOT / "launch" / "depth_node.launch.py"


class _Recorded:
    """Stands in for a launch class: keeps its constructor arguments."""

    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs


def _stand_in_modules() -> dict[str, types.ModuleType]:
    classes = {
        "launch": ["LaunchDescription"],
        "launch.actions": ["DeclareLaunchArgument", "EmitEvent", "RegisterEventHandler"],
        "launch.conditions": ["IfCondition", "UnlessCondition"],
        "launch.events": ["matches_action"],
        "launch.substitutions": ["AndSubstitution", "LaunchConfiguration", "PathJoinSubstitution"],
        "launch_ros.actions": ["LifecycleNode", "Node"],
        "launch_ros.event_handlers": ["OnStateTransition"],
        "launch_ros.events.lifecycle": ["ChangeState"],
        "launch_ros.parameter_descriptions": ["ParameterValue"],
        "launch_ros.substitutions": ["FindPackageShare"],
    }
    modules = {"launch_ros": types.ModuleType("launch_ros"), "launch_ros.events": types.ModuleType("launch_ros.events")}
    for name, members in classes.items():
        module = types.ModuleType(name)
        for member in members:
            setattr(module, member, type(member, (_Recorded,), {}))
        modules[name] = module
    return modules


@pytest.fixture()
def description(monkeypatch):
    for name, module in _stand_in_modules().items():
        monkeypatch.setitem(sys.modules, name, module)
    spec = importlib.util.spec_from_file_location("depth_node_launch", LAUNCH_FILE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.generate_launch_description()


def _setup_constant(name: str):
    """A literal assigned at the top of setup.py (running setup.py would build)."""
    tree = ast.parse((ROOT / "setup.py").read_text())
    for stmt in tree.body:
        if isinstance(stmt, ast.Assign) and any(getattr(t, "id", None) == name for t in stmt.targets):
            return ast.literal_eval(stmt.value)
    raise AssertionError(f"setup.py has no {name}")


def _kind(action) -> str:
    return type(action).__name__


def _is_configuration(value, name: str) -> bool:
    return _kind(value) == "LaunchConfiguration" and value.args == (name,)


def _actions(description, kind: str) -> list:
    return [a for a in description.args[0] if _kind(a) == kind]


def test_launch_file_starts_the_packaged_depth_node_with_the_installed_params(description):
    (node,) = _actions(description, "Node")
    package = ET.parse(ROOT / "package.xml").getroot().findtext("name")
    assert node.kwargs["package"] == package
    scripts = dict(line.replace(" ", "").split("=") for line in _setup_constant("CONSOLE_SCRIPTS"))
    assert scripts[node.kwargs["executable"]] == "freeomnimvs_ros.ros.depth_node:main"
    declared = {a.args[0]: a for a in _actions(description, "DeclareLaunchArgument")}
    assert set(declared) == {"params_file", "use_sim_time", "log_level", "managed", "autostart", "namespace"}
    assert all(a.kwargs["description"] for a in declared.values())
    # every launch argument it reads is declared
    params_file, sim_time = node.kwargs["parameters"]
    assert _is_configuration(params_file, "params_file")
    value = sim_time["use_sim_time"]
    assert _is_configuration(value.args[0], "use_sim_time") and value.kwargs["value_type"] is bool
    assert node.kwargs["arguments"][:2] == ["--ros-args", "--log-level"]
    assert _is_configuration(node.kwargs["arguments"][2], "log_level")
    # the default parameters file is the one setup.py installs into share/<package>/config
    share, *parts = declared["params_file"].kwargs["default_value"].args[0]
    assert _kind(share) == "FindPackageShare" and share.args == (package,)
    assert parts == ["config", "depth_node.yaml"] and ROOT.joinpath(*parts).is_file()
    assert declared["use_sim_time"].kwargs["default_value"] == "false"
    # the plain node is the one that runs unless managed:=true
    condition = node.kwargs["condition"]
    assert _kind(condition) == "UnlessCondition" and _is_configuration(condition.args[0], "managed")
    assert declared["managed"].kwargs["default_value"] == "false"


def test_managed_runs_the_lifecycle_node_with_the_same_options(description):
    (node,) = _actions(description, "Node")
    (lifecycle,) = _actions(description, "LifecycleNode")
    scripts = dict(line.replace(" ", "").split("=") for line in _setup_constant("CONSOLE_SCRIPTS"))
    assert scripts[lifecycle.kwargs["executable"]] == "freeomnimvs_ros.ros.depth_lifecycle_node:main"
    condition = lifecycle.kwargs["condition"]
    assert _kind(condition) == "IfCondition" and _is_configuration(condition.args[0], "managed")
    # launch_ros' LifecycleNode has no default namespace: both take the launch argument's, the root by default
    assert _is_configuration(lifecycle.kwargs["namespace"], "namespace")
    assert _is_configuration(node.kwargs["namespace"], "namespace")
    declared = {a.args[0]: a for a in _actions(description, "DeclareLaunchArgument")}
    assert declared["namespace"].kwargs["default_value"] == ""
    differing = {"executable", "condition"}
    assert {k: v for k, v in lifecycle.kwargs.items() if k not in differing} == {
        k: v for k, v in node.kwargs.items() if k not in differing
    }
    assert lifecycle.kwargs["name"] == "depth_node"  # the docs' `ros2 lifecycle set /depth_node ...`


def _autostart_condition(action) -> None:
    condition = action.kwargs["condition"]
    assert _kind(condition) == "IfCondition"
    (both,) = condition.args
    assert _kind(both) == "AndSubstitution"
    assert [a.args for a in both.args] == [("managed",), ("autostart",)]


def test_autostart_configures_then_activates_only_after_configuring(description):
    from lifecycle_msgs.msg import Transition

    actions = description.args[0]
    (lifecycle,) = _actions(description, "LifecycleNode")
    declared = {a.args[0]: a for a in _actions(description, "DeclareLaunchArgument")}
    assert declared["autostart"].kwargs["default_value"] == "false"  # a manager may drive the node
    (configure,) = _actions(description, "EmitEvent")
    _autostart_condition(configure)
    event = configure.kwargs["event"]
    assert event.kwargs["transition_id"] == Transition.TRANSITION_CONFIGURE
    assert event.kwargs["lifecycle_node_matcher"].args == (lifecycle,)
    (register,) = _actions(description, "RegisterEventHandler")
    _autostart_condition(register)
    (handler,) = register.args
    assert handler.kwargs["target_lifecycle_node"] is lifecycle
    # configuring -> inactive only: a deactivate (active -> deactivating -> inactive) must stay inactive
    assert (handler.kwargs["start_state"], handler.kwargs["goal_state"]) == ("configuring", "inactive")
    assert handler.kwargs["handle_once"] is True  # a configure after a cleanup does not activate
    (activate,) = handler.kwargs["entities"]
    assert _kind(activate) == "EmitEvent"
    assert activate.kwargs["event"].kwargs["transition_id"] == Transition.TRANSITION_ACTIVATE
    assert activate.kwargs["event"].kwargs["lifecycle_node_matcher"].args == (lifecycle,)
    # the handler is in place before the configure event goes out
    assert actions.index(register) < actions.index(configure)

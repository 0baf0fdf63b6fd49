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
        "launch.actions": ["DeclareLaunchArgument"],
        "launch.substitutions": ["LaunchConfiguration", "PathJoinSubstitution"],
        "launch_ros.actions": ["Node"],
        "launch_ros.parameter_descriptions": ["ParameterValue"],
        "launch_ros.substitutions": ["FindPackageShare"],
    }
    modules = {"launch_ros": types.ModuleType("launch_ros")}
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


def test_launch_file_starts_the_packaged_depth_node_with_the_installed_params(description):
    actions = description.args[0]
    node = next(a for a in actions if type(a).__name__ == "Node")
    package = ET.parse(ROOT / "package.xml").getroot().findtext("name")
    assert node.kwargs["package"] == package
    scripts = dict(line.replace(" ", "").split("=") for line in _setup_constant("CONSOLE_SCRIPTS"))
    assert scripts[node.kwargs["executable"]] == "freeomnimvs_ros.ros.depth_node:main"
    declared = {a.args[0]: a for a in actions if type(a).__name__ == "DeclareLaunchArgument"}
    assert set(declared) == {"params_file", "use_sim_time", "log_level"}
    assert all(a.kwargs["description"] for a in declared.values())
    # every launch argument it reads is declared
    params_file, sim_time = node.kwargs["parameters"]
    assert type(params_file).__name__ == "LaunchConfiguration" and params_file.args == ("params_file",)
    value = sim_time["use_sim_time"]
    assert value.args[0].args == ("use_sim_time",) and value.kwargs["value_type"] is bool
    assert node.kwargs["arguments"][:2] == ["--ros-args", "--log-level"]
    assert node.kwargs["arguments"][2].args == ("log_level",)
    # the default parameters file is the one setup.py installs into share/<package>/config
    share, *parts = declared["params_file"].kwargs["default_value"].args[0]
    assert type(share).__name__ == "FindPackageShare" and share.args == (package,)
    assert parts == ["config", "depth_node.yaml"] and ROOT.joinpath(*parts).is_file()
    assert declared["use_sim_time"].kwargs["default_value"] == "false"

"""Message definitions from the installed ROS 2 packages, for types rosbags' typestore lacks.

rosbags knows the standard Jazzy messages. A robot's own (``my_robot_msgs/msg/Status``) or a
stack's (``nav2_msgs/msg/Costmap``) are installed as ``share/<package>/msg/<Name>.msg`` (and
``.idl``) under a prefix of ``AMENT_PREFIX_PATH`` (a colcon or apt install) or of the Python
environment (the ROS wheels). :func:`add_installed_types` reads a type's definition from there,
with the definitions of the types it uses, and registers them, so the bag carries them as
``ros2 bag record`` would.
"""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path
from typing import Any, Iterable, Iterator

__all__ = ["MissingDefinition", "add_installed_types", "definition_dirs"]

_TYPE_NAME = re.compile(r"^[A-Za-z][\w]*/msg/[A-Za-z][\w]*$")


class MissingDefinition(LookupError):
    """A message type whose definition is not installed under any of the searched folders."""


def definition_dirs() -> list[Path]:
    """The ``share`` folders to look in: each ``AMENT_PREFIX_PATH`` entry's, then the Python
    environment's (where the ROS wheels install theirs)."""
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p] + [sys.prefix]
    dirs: list[Path] = []
    for prefix in prefixes:
        share = Path(prefix) / "share"
        if share.is_dir() and share not in dirs:
            dirs.append(share)
    return dirs


def _definition(msgtype: str, dirs: Iterable[Path]) -> dict[str, Any]:
    """The types one installed definition file gives, for ``msgtype`` (``pkg/msg/Name``)."""
    from rosbags.typesys import get_types_from_idl, get_types_from_msg

    package, _, name = msgtype.split("/")
    searched = []
    for share in dirs:
        folder = share / package / "msg"
        searched.append(str(folder))
        if (folder / f"{name}.msg").is_file():
            return get_types_from_msg((folder / f"{name}.msg").read_text(), msgtype)
        if (folder / f"{name}.idl").is_file():
            return get_types_from_idl((folder / f"{name}.idl").read_text())
    raise MissingDefinition(f"no definition of {msgtype} ({name}.msg or .idl) in {', '.join(searched) or 'no folder'}")


def _used_types(fielddef: Any) -> Iterator[str]:
    """The message type names a parsed definition's fields refer to (nested in arrays and sequences)."""
    if isinstance(fielddef, str):
        if _TYPE_NAME.match(fielddef):
            yield fielddef
    elif isinstance(fielddef, (tuple, list)):
        for item in fielddef:
            yield from _used_types(item)


def add_installed_types(typestore: Any, msgtype: str, dirs: Iterable[Path] | None = None) -> list[str]:
    """Register ``msgtype`` and the types it uses that ``typestore`` lacks, from their installed
    definitions. Returns the names added; raises :class:`MissingDefinition` (nothing registered)
    when one of them is not installed."""
    dirs = definition_dirs() if dirs is None else list(dirs)
    found: dict[str, Any] = {}
    todo = [msgtype]
    while todo:
        name = todo.pop()
        if name in found or name in typestore.fielddefs:
            continue
        types = _definition(name, dirs)
        if name not in types:
            raise MissingDefinition(f"the installed definition of {name} does not define it")
        found.update(types)
        for _consts, fields in types.values():
            todo.extend(t for t in _used_types(fields) if t not in found and t not in typestore.fielddefs)
    typestore.register(found)
    return sorted(found)

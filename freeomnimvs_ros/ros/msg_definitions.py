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

# rosidl's .idl files #include the .idl of every type they use; rosbags' parser has no preprocessor
_PREPROCESSOR_LINE = re.compile(r"(?m)^[ \t]*#.*$")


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
    """The types one installed definition file gives, for ``msgtype`` (``pkg/msg/Name``: its
    ``share/pkg/msg/Name.msg`` or ``.idl``)."""
    from rosbags.typesys import get_types_from_idl, get_types_from_msg

    parts = msgtype.split("/")
    if len(parts) != 3:
        raise MissingDefinition(f"{msgtype} is not a package/kind/Name type name")
    package, kind, name = parts
    searched = []
    for share in dirs:
        folder = Path(share) / package / kind
        searched.append(str(folder))
        if (folder / f"{name}.msg").is_file():
            return get_types_from_msg((folder / f"{name}.msg").read_text(encoding="utf-8"), msgtype)
        if (folder / f"{name}.idl").is_file():
            text = _PREPROCESSOR_LINE.sub("", (folder / f"{name}.idl").read_text(encoding="utf-8"))
            return get_types_from_idl(text)
    # an action's or a service's inner types (Fibonacci_FeedbackMessage) live in its own file
    raise MissingDefinition(f"no {name}.msg or {name}.idl in {', '.join(searched) or 'no folder'}")


def _used_types(desc: Any) -> Iterator[str]:
    """The type names a parsed field description refers to, through arrays and sequences."""
    from rosbags.typesys.base import Nodetype

    kind, detail = desc
    if kind == Nodetype.NAME:
        yield detail
    elif kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
        yield from _used_types(detail[0])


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
        new = {k: v for k, v in types.items() if k not in typestore.fielddefs}  # a file's siblings may be known
        found.update(new)
        for _consts, fields in new.values():
            for _field, desc in fields:
                todo.extend(t for t in _used_types(desc) if t not in found and t not in typestore.fielddefs)
    typestore.register(found)  # every type they use is now defined: the bag's definition can be written
    return sorted(found)

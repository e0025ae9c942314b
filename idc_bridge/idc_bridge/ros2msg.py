"""ROS 2 message definitions as one text (the ``ros2msg`` schema encoding of MCAP and Foxglove). No rclpy.

A reader that has no ROS install (Foxglove, ``mcap-ros2-support``) decodes a CDR message from its type's
``.msg`` text followed by the text of every message type it uses, each after a separator line of 80 ``=`` and
a ``MSG: <package>/<Type>`` line (the layout ``ros2 bag`` writes into MCAP files). The ``.msg`` files come from
the ``share/<package>/msg`` folder of the install that provides the Python message module (a venv or
``/opt/ros/<distro>``), or from the prefixes on ``AMENT_PREFIX_PATH``.
"""

from __future__ import annotations

import functools
import importlib.util
import os
import re
import sys
from pathlib import Path

SEPARATOR = "=" * 80
PRIMITIVES = frozenset(
    {
        "bool",
        "byte",
        "char",
        "float32",
        "float64",
        "int8",
        "uint8",
        "int16",
        "uint16",
        "int32",
        "uint32",
        "int64",
        "uint64",
        "string",
        "wstring",
    }
)
_BASE_TYPE = re.compile(r"^([A-Za-z0-9_/]+)")


class MessageDefinitionError(LookupError):
    """A message type's ``.msg`` file cannot be found or read; the text names the type and where it looked."""


def type_name(msg) -> str:
    """``package/msg/Type`` of a generated ROS 2 message class or instance (``visualization_msgs/msg/Marker``)."""
    cls = msg if isinstance(msg, type) else type(msg)
    package = cls.__module__.split(".")[0]
    return f"{package}/msg/{cls.__name__}"


def split_name(name: str) -> tuple[str, str]:
    """(package, Type) of ``package/msg/Type`` or ``package/Type``."""
    parts = name.split("/")
    if len(parts) == 3 and parts[1] == "msg":
        return parts[0], parts[2]
    if len(parts) == 2:
        return parts[0], parts[1]
    raise MessageDefinitionError(f"message type {name!r}: expected package/msg/Type or package/Type")


def _prefixes(package: str) -> list[Path]:
    """Install prefixes that may hold ``share/<package>``: the ament index's, the one of the importable module,
    the running Python's, then every one on ``AMENT_PREFIX_PATH``."""
    out: list[Path] = []
    try:
        from ament_index_python.packages import get_package_prefix

        out.append(Path(get_package_prefix(package)))
    except Exception:  # noqa: BLE001 - no index, or the package is not in it: the other places may have it
        pass
    spec = importlib.util.find_spec(package)
    if spec is not None and spec.origin:
        # <prefix>/lib/pythonX.Y/site-packages/<package>/__init__.py
        out.append(Path(spec.origin).resolve().parents[4])
    out.append(Path(sys.prefix))
    out += [Path(p) for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    return list(dict.fromkeys(out))


@functools.lru_cache(maxsize=None)
def msg_file_text(name: str) -> str:
    """The text of the ``.msg`` file of ``name`` (``package/msg/Type`` or ``package/Type``)."""
    package, typ = split_name(name)
    tried = []
    for prefix in _prefixes(package):
        path = prefix / "share" / package / "msg" / f"{typ}.msg"
        tried.append(str(path))
        if path.is_file():
            return path.read_text(encoding="utf-8")
    raise MessageDefinitionError(
        f"no .msg file for {package}/msg/{typ} (looked at {tried or 'no prefix'}); "
        f"is the ROS package {package} installed?"
    )


def field_types(text: str, package: str) -> list[str]:
    """The message types (``package/Type``, no primitives) that the fields of a ``.msg`` text use, in order.

    Constants (``int8 RED=0``) and comments are skipped; array and bound markers (``[]``, ``[3]``, ``<=8``)
    are dropped; a type without a package is of ``package`` (``Header`` is ``std_msgs/Header``)."""
    out: list[str] = []
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        tokens = line.split()
        if len(tokens) < 2 or "=" in tokens[1]:  # a constant: "type NAME=value" or "type NAME = value"
            continue
        m = _BASE_TYPE.match(tokens[0])
        if m is None:
            continue
        base = m.group(1)
        if base in PRIMITIVES:
            continue
        if base == "Header":  # the one ROS 1 short name a .msg may still use
            base = "std_msgs/Header"
        full = base if "/" in base else f"{package}/{base}"
        if full not in out:
            out.append(full)
    return out


@functools.lru_cache(maxsize=None)
def message_definition(name: str) -> str:
    """The ``ros2msg`` text of ``name``: its ``.msg`` text, then every type it uses (breadth first, once each)
    after a ``MSG: package/Type`` header.

    Raises:
        MessageDefinitionError: a ``.msg`` file of the type or of one it uses is not installed.
    """
    package, typ = split_name(name)
    main = msg_file_text(f"{package}/{typ}")
    parts, seen, todo = [main.rstrip("\n")], {f"{package}/{typ}"}, field_types(main, package)
    while todo:
        dep = todo.pop(0)
        if dep in seen:
            continue
        seen.add(dep)
        text = msg_file_text(dep)
        parts += [SEPARATOR, f"MSG: {dep}", text.rstrip("\n")]
        todo += field_types(text, split_name(dep)[0])
    return "\n".join(parts) + "\n"

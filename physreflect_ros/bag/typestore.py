"""One definition for topics and bags: rosbags types registered from the .msg files of msg_defs/.

rclpy's serialized bytes of our messages equal rosbags' CDR bytes of the same content (tested), so
the recorder can write what it receives without converting, and bags are read without rclpy.

A bag recorded by an older version of our messages carries its own definitions (every MCAP
channel's ros2msg schema): store_for_schema decodes such a message as it was written, so a
message definition that grows a field never makes older recordings unreadable.
"""

from __future__ import annotations

import os
import sys
from functools import lru_cache
from pathlib import Path
from typing import Any

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from physreflect_ros.bag.errors import MessageDefinitionError

PACKAGE = "physreflect_msgs"
MSG_DIR_VAR = "PHYSREFLECT_MSG_DIR"


def find_msg_dir() -> Path:
    """Locate our .msg files: $PHYSREFLECT_MSG_DIR, the source tree's msg_defs/msg, or an installed share/."""
    candidates: list[Path] = []
    if os.environ.get(MSG_DIR_VAR):
        candidates.append(Path(os.environ[MSG_DIR_VAR]))
    # the source tree (a clone, or an editable install)
    candidates.append(Path(__file__).resolve().parents[2] / "msg_defs" / "msg")
    # an installed interface package (colcon install space, or our venv prefix)
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    prefixes.append(sys.prefix)
    candidates.extend(Path(p) / "share" / PACKAGE / "msg" for p in prefixes)
    for cand in candidates:
        if cand.is_dir() and any(cand.glob("*.msg")):
            return cand
    msg = f"no .msg files of {PACKAGE} found; looked in: {', '.join(str(c) for c in candidates)}"
    raise MessageDefinitionError(msg)


def msg_texts(msg_dir: Path | None = None) -> dict[str, str]:
    """Map 'physreflect_msgs/msg/Name' to the text of msg_defs/msg/Name.msg."""
    directory = find_msg_dir() if msg_dir is None else msg_dir
    texts = {f"{PACKAGE}/msg/{p.stem}": p.read_text() for p in sorted(directory.glob("*.msg"))}
    if not texts:
        msg = f"{directory} holds no .msg files"
        raise MessageDefinitionError(msg)
    return texts


def _our_types(msg_dir: Path) -> dict[str, Any]:
    """rosbags type definitions of every .msg file in msg_dir (and the types they use)."""
    types: dict[str, Any] = {}
    for name, text in msg_texts(msg_dir).items():
        try:
            types.update(get_types_from_msg(text, name))
        except Exception as exc:  # rosbags raises its own parse errors; name the file
            msg = f"cannot parse {name}.msg: {exc}"
            raise MessageDefinitionError(msg) from exc
    return types


@lru_cache(maxsize=4)
def _typestore_for(msg_dir: str) -> Typestore:
    store = get_typestore(Stores.ROS2_JAZZY)
    store.register(_our_types(Path(msg_dir)))
    return store


def typestore(msg_dir: Path | None = None) -> Typestore:
    """The ROS 2 Jazzy typestore with our message types registered (cached per msg dir)."""
    return _typestore_for(str(find_msg_dir() if msg_dir is None else msg_dir))


@lru_cache(maxsize=64)
def store_for_schema(typename: str, schema: bytes) -> Typestore:
    """The typestore that decodes `typename` as a bag's embedded ros2msg schema defines it: ours when
    the definitions agree (or the bag has none), else one with the bag's definitions in place of ours."""
    ours = typestore()
    if not schema:
        return ours
    try:
        theirs = get_types_from_msg(schema.decode("utf-8"), typename)
    except Exception:  # a schema we cannot parse: decode with ours, as before
        return ours
    if all(name in ours.fielddefs and ours.fielddefs[name] == defs for name, defs in theirs.items()):
        return ours
    store = get_typestore(Stores.ROS2_JAZZY)
    types = _our_types(find_msg_dir())
    base = set(store.fielddefs)
    # ours for every type the bag does not define, the bag's for the ones it does (ROS's own stay Jazzy's)
    store.register({k: v for k, v in types.items() if k not in theirs and k not in base})
    store.register({k: v for k, v in theirs.items() if k not in base})
    return store


def store_for(message: Any) -> Typestore:
    """The typestore for a BagMessage (its recorded definition, or ours)."""
    return store_for_schema(message.typename, getattr(message, "schema", b"") or b"")


def type_name(short: str) -> str:
    """'Transition' -> 'physreflect_msgs/msg/Transition'; full names pass through."""
    return short if "/" in short else f"{PACKAGE}/msg/{short}"


def message_names(msg_dir: Path | None = None) -> list[str]:
    """Full type names of all our messages."""
    return list(msg_texts(msg_dir))

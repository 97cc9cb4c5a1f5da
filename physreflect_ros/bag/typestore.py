"""One definition for topics and bags: rosbags types registered from the .msg files of msg_defs/.

rclpy's serialized bytes of our messages equal rosbags' CDR bytes of the same content (tested), so
the recorder can write what it receives without converting, and bags are read without rclpy.
"""

from __future__ import annotations

import os
import sys
from functools import lru_cache
from pathlib import Path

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


@lru_cache(maxsize=4)
def _typestore_for(msg_dir: str) -> Typestore:
    store = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for name, text in msg_texts(Path(msg_dir)).items():
        try:
            types.update(get_types_from_msg(text, name))
        except Exception as exc:  # rosbags raises its own parse errors; name the file
            msg = f"cannot parse {name}.msg: {exc}"
            raise MessageDefinitionError(msg) from exc
    store.register(types)
    return store


def typestore(msg_dir: Path | None = None) -> Typestore:
    """The ROS 2 Jazzy typestore with our message types registered (cached per msg dir)."""
    return _typestore_for(str(find_msg_dir() if msg_dir is None else msg_dir))


def type_name(short: str) -> str:
    """'Transition' -> 'physreflect_msgs/msg/Transition'; full names pass through."""
    return short if "/" in short else f"{PACKAGE}/msg/{short}"


def message_names(msg_dir: Path | None = None) -> list[str]:
    """Full type names of all our messages."""
    return list(msg_texts(msg_dir))

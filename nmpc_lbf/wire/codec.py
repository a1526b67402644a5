"""ROS 2 CDR encode/decode through one rosbags typestore holding the standard and the project's types."""

from __future__ import annotations

import math
from functools import lru_cache
from pathlib import Path
from typing import Any

from rosbags.typesys import Stores, get_types_from_msg, get_typestore

MSG_DIR = Path(__file__).parent / "msg"
OWN_PACKAGE = "nmpc_lbf_msgs"


def _build_typestore():
    store = get_typestore(Stores.ROS2_HUMBLE)
    own = {}
    for path in sorted(MSG_DIR.glob("*.msg")):
        own.update(get_types_from_msg(path.read_text(), f"{OWN_PACKAGE}/msg/{path.stem}"))
    store.register(own)
    return store


TYPESTORE = _build_typestore()


def encode(msg: Any, typename: str) -> bytes:
    """CDR bytes (little endian, with the 4-byte encapsulation header) of a typestore message."""
    return bytes(TYPESTORE.serialize_cdr(msg, typename))


def decode(data: bytes | bytearray | memoryview, typename: str) -> Any:
    """A typestore message from CDR bytes; raises on bytes that are not a `typename`."""
    return TYPESTORE.deserialize_cdr(bytes(data), typename)


@lru_cache(maxsize=None)
def msgdef(typename: str) -> str:
    """The ros2msg schema text of `typename` with its dependencies, as MCAP's ros2 profile wants."""
    return TYPESTORE.generate_msgdef(typename, ros_version=2)[0]


def msg_class(typename: str):
    return TYPESTORE.types[typename]


def stamp_from_seconds(t: float):
    """builtin_interfaces/Time from seconds (simulation time)."""
    if not math.isfinite(t) or t < 0:
        raise ValueError(f"stamp must be a finite non-negative time, got {t}")
    sec = int(math.floor(t))
    nanosec = int(round((t - sec) * 1e9))
    if nanosec >= 1_000_000_000:
        sec, nanosec = sec + 1, nanosec - 1_000_000_000
    return msg_class("builtin_interfaces/msg/Time")(sec=sec, nanosec=nanosec)


def seconds_from_stamp(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


def stamp_key(stamp) -> int:
    """Integer nanoseconds of a stamp: exact equality for matching a command to its observation."""
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def header(t: float, frame_id: str = ""):
    return msg_class("std_msgs/msg/Header")(stamp=stamp_from_seconds(t), frame_id=frame_id)

"""ROS 2 CDR encode/decode through one rosbags typestore holding the standard and the project's types."""

from __future__ import annotations

import math
from collections.abc import Iterable
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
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


def warm_up(typenames: Iterable[str]) -> None:
    """Encode and decode one empty message of each type, now rather than in a control loop.

    rosbags writes a type's serializer the first time one is encoded: 47 ms for MarkerArray, 28 ms
    for Path, 16 ms for NmpcDiagnostics. An agent whose first tracks appeared mid-run spent that
    inside a 50 ms control tick and missed it (docs/decisions.md, "The first message of a type")."""
    for typename in typenames:
        decode(encode(default_msg(typename), typename), typename)


def decode(data: bytes | bytearray | memoryview, typename: str) -> Any:
    """A typestore message from CDR bytes; raises on bytes that are not a `typename`."""
    return TYPESTORE.deserialize_cdr(bytes(data), typename)


def decode_recorded(data: bytes | bytearray | memoryview, typename: str, schema: str = "") -> Any:
    """Like decode, with the ros2msg schema a recording carries when it is not today's (a recording
    made before a message gained fields still decodes, with the fields it had). A schema that does
    not parse falls back to today's type."""
    store = recorded_typestore(typename, schema)
    if store is TYPESTORE:
        return decode(data, typename)
    return store.deserialize_cdr(bytes(data), typename)


@lru_cache(maxsize=32)
def recorded_typestore(typename: str, schema: str):
    """The typestore to read `typename` recorded with the ros2msg `schema` by: today's (TYPESTORE)
    when the schema is today's, empty, or does not parse; else one of that schema alone (it
    carries its dependencies)."""
    if not schema or schema == msgdef(typename):
        return TYPESTORE
    store = get_typestore(Stores.EMPTY)
    try:
        store.register(get_types_from_msg(schema, typename))
    except Exception:  # noqa: BLE001 - rosbags raises several kinds; today's type is the fallback
        return TYPESTORE
    return store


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


def seconds_from_key(key: int) -> float:
    """The seconds of a stamp key, exactly as seconds_from_stamp gives them for its stamp."""
    sec, nanosec = divmod(key, 1_000_000_000)
    return sec + nanosec * 1e-9


def header(t: float, frame_id: str = ""):
    return msg_class("std_msgs/msg/Header")(stamp=stamp_from_seconds(t), frame_id=frame_id)


_NUMPY = {
    "bool": np.bool_,
    "byte": np.uint8,
    "char": np.uint8,
    "octet": np.uint8,
    "int8": np.int8,
    "uint8": np.uint8,
    "int16": np.int16,
    "uint16": np.uint16,
    "int32": np.int32,
    "uint32": np.uint32,
    "int64": np.int64,
    "uint64": np.uint64,
    "float32": np.float32,
    "float64": np.float64,
}


def default_msg(typename: str, **fields):
    """A message of `typename` with every field zero / empty, then `fields` set."""
    _, fielddefs = TYPESTORE.fielddefs[typename]
    values = {}
    for name, (nodetype, spec) in fielddefs:
        if name in fields:
            values[name] = fields[name]
        else:
            values[name] = _default_value(int(nodetype), spec)
    unknown = set(fields) - set(values)
    if unknown:
        raise TypeError(f"{typename} has no field {sorted(unknown)}")
    return msg_class(typename)(**values)


def _default_value(nodetype: int, spec):
    if nodetype == 1:  # BASE
        kind = spec[0]
        return "" if kind in ("string", "wstring") else (False if kind == "bool" else 0)
    if nodetype == 2:  # NAME
        return default_msg(spec)
    (inner_type, inner_spec), length = spec
    if int(inner_type) == 1 and inner_spec[0] in _NUMPY:
        return np.zeros(length if nodetype == 3 else 0, dtype=_NUMPY[inner_spec[0]])
    if nodetype == 3:  # fixed ARRAY of strings or messages
        return [_default_value(int(inner_type), inner_spec) for _ in range(length)]
    return []  # SEQUENCE

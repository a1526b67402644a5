"""Random instances of any typestore message type, for property tests of the codecs."""

from __future__ import annotations

import numpy as np
from rosbags.typesys.base import Nodetype

from nmpc_lbf.wire.codec import TYPESTORE

NUMPY_DTYPES = {
    "float32": np.float32,
    "float64": np.float64,
    "int8": np.int8,
    "uint8": np.uint8,
    "int16": np.int16,
    "uint16": np.uint16,
    "int32": np.int32,
    "uint32": np.uint32,
    "int64": np.int64,
    "uint64": np.uint64,
}


def _scalar(kind: str, rng: np.random.Generator):
    if kind in ("string", "wstring"):
        return "".join(rng.choice(list("abc_xyz/019"), size=rng.integers(0, 12)))
    if kind == "bool":
        return bool(rng.integers(0, 2))
    if kind in ("byte", "char", "octet"):
        return int(rng.integers(0, 127))
    if kind.startswith("float"):
        return float(np.asarray(rng.normal() * 10, NUMPY_DTYPES[kind]))
    info = np.iinfo(NUMPY_DTYPES[kind])
    return int(rng.integers(max(info.min, -1000), min(info.max, 100000)))


def _array(element, length: int, rng: np.random.Generator):
    nodetype, detail = element
    if nodetype == Nodetype.BASE and detail[0] in NUMPY_DTYPES:
        kind = detail[0]
        if kind.startswith("float"):
            return (rng.normal(size=length) * 10).astype(NUMPY_DTYPES[kind])
        return rng.integers(0, 100, size=length).astype(NUMPY_DTYPES[kind])
    return [_value(element, rng) for _ in range(length)]


def _value(field, rng):
    nodetype, detail = field
    if nodetype == Nodetype.BASE:
        return _scalar(detail[0], rng)
    if nodetype == Nodetype.NAME:
        return random_message(detail, rng)
    if nodetype == Nodetype.ARRAY:
        element, length = detail
        return _array(element, length, rng)
    element, _bound = detail  # SEQUENCE
    return _array(element, int(rng.integers(0, 5)), rng)


def random_message(typename: str, rng: np.random.Generator):
    """A message of `typename` with every field filled with random values (sequences of 0-4 items)."""
    _consts, fields = TYPESTORE.fielddefs[typename]
    values = {name: _value(field, rng) for name, field in fields}
    return TYPESTORE.types[typename](**values)


def assert_messages_equal(a, b, path="msg"):
    """Deep equality of two typestore messages (numpy arrays compared element-wise)."""
    if hasattr(a, "__msgtype__"):
        assert a.__msgtype__ == b.__msgtype__, path
        for name, _ in TYPESTORE.fielddefs[a.__msgtype__][1]:
            assert_messages_equal(getattr(a, name), getattr(b, name), f"{path}.{name}")
    elif isinstance(a, np.ndarray):
        np.testing.assert_array_equal(a, np.asarray(b), err_msg=path)
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            assert_messages_equal(x, y, f"{path}[{i}]")
    else:
        assert a == b, f"{path}: {a!r} != {b!r}"

"""The wire contract every component imports: keys, ROS 2 message types and codecs, Zenoh sessions.

The agent never imports the world server and the world server never imports the agent; both
import this package only, so a real robot behind zenoh-bridge-ros2dds can replace the world.
"""

from nmpc_lbf.wire.codec import (
    TYPESTORE,
    decode,
    encode,
    header,
    msgdef,
    seconds_from_stamp,
    stamp_from_seconds,
)
from nmpc_lbf.wire.keys import (
    CLOCK,
    TF,
    WORLD_EVENTS,
    WORLD_MARKERS,
    WORLD_SERVER_TOKEN,
    RobotKeys,
    robot_of_key,
    type_of_key,
)

_SESSION = ("DEFAULT_ENDPOINT", "open_session", "session_config")


def __getattr__(name: str):
    """The session helpers import zenoh, so only on first use: the codec and keys load without it."""
    if name in _SESSION:
        from nmpc_lbf.wire import session

        return getattr(session, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "TYPESTORE",
    "decode",
    "encode",
    "msgdef",
    "stamp_from_seconds",
    "seconds_from_stamp",
    "header",
    "CLOCK",
    "TF",
    "WORLD_EVENTS",
    "WORLD_MARKERS",
    "WORLD_SERVER_TOKEN",
    "RobotKeys",
    "robot_of_key",
    "type_of_key",
    "DEFAULT_ENDPOINT",
    "open_session",
    "session_config",
]

"""A run's MCAP as a rosbag2 folder (metadata.yaml beside the .mcap), for `ros2 bag info/play`.

`nmpc-lbf run` writes DIR/rosbag2/ after the run; `export_rosbag2(RUN.mcap, FOLDER)` does it for
any recording. The folder is written by rosbags' rosbag2 Writer with its mcap storage (metadata
version 8, what rosbag2 writes from Iron on), so its metadata counts and durations are those
rosbag2 computes itself. Every typed channel is copied with its CDR bytes unchanged and its ROS 2
type (the project's own nmpc_lbf_msgs types carry their msg definitions, so `ros2 bag play` and
Foxglove decode them without the package); timestamps are the recorder's receive times. Schemaless
channels (bytes outside the wire contract, or not CDR) have no ROS 2 type and are left out.
rosbag2 keeps bags readable by later distributions, not earlier ones: should Humble's
`ros2 bag info` refuse the version-8 metadata, move metadata.yaml away and `ros2 bag reindex` the
folder there (the .mcap itself opens in any ROS 2 and in Foxglove as it is).
"""

from __future__ import annotations

import shutil
from pathlib import Path

from rosbags.rosbag2 import StoragePlugin, Writer

from nmpc_lbf.wire.codec import recorded_typestore
from nmpc_log.mcap_io import iter_messages, topic_of_key

FOLDER_NAME = "rosbag2"


def export_rosbag2(mcap: str | Path, out: str | Path) -> dict[str, int]:
    """Write the rosbag2 folder `out` (replaced if it exists) from `mcap`; messages per topic."""
    out = Path(out)
    if out.exists():
        shutil.rmtree(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    counts: dict[str, int] = {}
    with Writer(out, version=8, storage_plugin=StoragePlugin.MCAP) as writer:
        connections = {}
        for message in iter_messages(mcap):
            if message.typename is None:
                continue
            connection = connections.get((message.key, message.typename))
            if connection is None:  # the recording's own schema, which an older recording's bytes follow
                store = recorded_typestore(message.typename, message.schema)
                connection = writer.add_connection(topic_of_key(message.key), message.typename, typestore=store)
                connections[message.key, message.typename] = connection
            writer.write(connection, message.log_time, message.data)
            counts[connection.topic] = counts.get(connection.topic, 0) + 1
    return counts

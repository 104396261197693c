"""rosbag2 directories with MCAP storage: streaming writer and readers (no rclpy needed).

The writer streams zstd-compressed MCAP chunks to disk as they fill, with
``ros2msg`` schemas (so ``ros2 bag``, Foxglove and PlotJuggler open it), and
writes ``metadata.yaml`` when the bag is closed.  It writes through the MCAP writer of
``foxglove-sdk`` (Rust, several times cheaper a message than the pure-Python
``mcap`` writer, which the readers here use: bench/bench_recorder.py); a channel appears in the file with its first message.  A bag closed by
:meth:`BagWriter.close` records in its custom data whether the test completed
or was aborted, and why; a bag whose recorder died has no metadata.yaml and
is not mistaken for a complete one.
"""
from __future__ import annotations

import struct
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml
from rosbags.typesys import Stores, get_typestore

from pdtm_ros.io.files import write_text_atomic

_TYPESTORE = None

# Written into the bag by the recorder itself (no DDS topic): the text of the params file it was
# started with, which for a rig is the whole test's (std_msgs/msg/String, one message per file).
T_PARAMS_FILE = "/pdtm/params_file"


def typestore():
    global _TYPESTORE
    if _TYPESTORE is None:
        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


def ros2msg_schema(msgtype: str) -> bytes:
    """The ``ros2msg`` schema text of a ROS type (the type and every type it uses), as MCAP and Foxglove
    want it."""
    msgdef, _ = typestore().generate_msgdef(msgtype, ros_version=2)
    return msgdef.encode()


def _qos_yaml(reliable: bool, transient_local: bool, depth: int) -> str:
    """offered_qos_profiles in the form rosbag2 (Jazzy) stores in metadata and MCAP channels."""
    prof = {
        "history": "keep_last", "depth": depth,
        "reliability": "reliable" if reliable else "best_effort",
        "durability": "transient_local" if transient_local else "volatile",
        "deadline": {"sec": 2147483647, "nsec": 4294967295},
        "lifespan": {"sec": 2147483647, "nsec": 4294967295},
        "liveliness": "automatic",
        "liveliness_lease_duration": {"sec": 2147483647, "nsec": 4294967295},
        "avoid_ros_namespace_conventions": False,
    }
    return yaml.safe_dump([prof], sort_keys=False)


@dataclass
class TopicInfo:
    name: str
    msgtype: str  # e.g. sensor_msgs/msg/JointState
    reliable: bool = True
    transient_local: bool = False
    depth: int = 10
    count: int = 0
    qos_yaml: str | None = None  # offered_qos_profiles as stored (else made from the three fields above)

    def offered_qos(self) -> str:
        return self.qos_yaml or _qos_yaml(self.reliable, self.transient_local, self.depth)


@dataclass
class BagWriter:
    """Streaming rosbag2 (version 9) + MCAP writer; ``add`` CDR bytes as they were received."""

    path: Path
    topics: dict[str, TopicInfo] = field(default_factory=dict)

    def __post_init__(self):
        self.path = Path(self.path)
        if self.path.exists():
            raise FileExistsError(f"{self.path} exists already: choose another --out (bags are never overwritten)")
        self.path.mkdir(parents=True)
        self.file_name = f"{self.path.name}_0.mcap"
        import foxglove
        from foxglove.mcap import MCAPCompression, MCAPWriteOptions

        self._context = foxglove.Context()  # this bag's channels and its writer, apart from any other
        # zstd chunks of 256 KiB, compressed in the recorder's thread (no compression threads)
        options = MCAPWriteOptions(compression=MCAPCompression.Zstd, profile="ros2", chunk_size=256 * 1024,
                                   compression_threads=0)
        self._writer = foxglove.open_mcap(self.path / self.file_name, context=self._context, writer_options=options)
        self._channels: dict[str, object] = {}
        self._schemas: dict[str, object] = {}
        self.t_first: int | None = None
        self.t_last = 0
        self.closed = False

    def add_topic(self, info: TopicInfo) -> None:
        import foxglove

        if info.msgtype not in self._schemas:
            self._schemas[info.msgtype] = foxglove.Schema(name=info.msgtype, encoding="ros2msg",
                                                          data=ros2msg_schema(info.msgtype))
        channel = foxglove.Channel(info.name, schema=self._schemas[info.msgtype], message_encoding="cdr",
                             context=self._context, metadata={"offered_qos_profiles": info.offered_qos()})
        self._channels[info.name] = channel
        self.topics[info.name] = info

    def add(self, topic: str, data: bytes, log_time_ns: int) -> None:
        """One message, its CDR bytes as received, at ``log_time_ns`` (its log and publish time)."""
        info = self.topics[topic]
        # (bytes: the writer would take another buffer for a JSON message)
        self._channels[topic].log(data if type(data) is bytes else bytes(data), log_time=log_time_ns)
        info.count += 1
        if self.t_first is None:
            self.t_first = log_time_ns
        self.t_last = max(self.t_last, log_time_ns)

    def close(self, custom_data: dict[str, str]) -> None:
        """Finish the MCAP file, then write metadata.yaml (the mark of a finalised bag)."""
        if self.closed:
            return
        self._writer.close()
        start = self.t_first or 0
        duration = max(self.t_last - start, 0)
        ts = typestore()
        topics = []
        for info in self.topics.values():
            topics.append({
                "topic_metadata": {
                    "name": info.name, "type": info.msgtype, "serialization_format": "cdr",
                    "offered_qos_profiles": info.offered_qos(),
                    "type_description_hash": ts.hash_rihs01(info.msgtype),
                },
                "message_count": info.count,
            })
        total = sum(i.count for i in self.topics.values())
        meta = {"rosbag2_bagfile_information": {
            "version": 9,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": total,
            "topics_with_message_count": topics,
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [self.file_name],
            "files": [{"path": self.file_name, "starting_time": {"nanoseconds_since_epoch": start},
                       "duration": {"nanoseconds": duration}, "message_count": total}],
            "custom_data": {k: str(v) for k, v in custom_data.items()},
            "ros_distro": "jazzy",
        }}
        write_text_atomic(self.path / "metadata.yaml", yaml.safe_dump(meta, sort_keys=False))
        self.closed = True


# -- reading ------------------------------------------------------------------------------------

class BagError(ValueError):
    """A bag is missing, unfinished or not a pdtm_ros bag."""


def find_bag(path: Path) -> Path | None:
    """The bag directory at ``path`` or in ``path/bag`` (a `pdtm rig` output), if any."""
    path = Path(path)
    for cand in (path, path / "bag"):
        if (cand / "metadata.yaml").is_file() or list(cand.glob("*.mcap")):
            return cand
    return None


def bag_metadata(path: Path) -> dict:
    meta = Path(path) / "metadata.yaml"
    if not meta.is_file():
        raise BagError(f"{path}: no metadata.yaml: the bag was not finalised (recorder killed?); "
                       "run `pdtm bag repair` on it")
    return yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]


def read_messages(path: Path, topics: list[str]):
    """Yield (topic, log_time_ns, cdr bytes) of the given topics, in log-time order (nothing for a topic the bag
    does not hold)."""
    from rosbags.highlevel import AnyReader

    bag_metadata(path)  # a clear error (and the repair hint) for a bag that was never finalised
    with AnyReader([Path(path)], default_typestore=typestore()) as reader:
        conns = [c for c in reader.connections if c.topic in topics]
        if not conns:
            return  # (rosbags reads every connection when it is given none)
        for conn, t, raw in reader.messages(connections=conns):
            yield conn.topic, t, raw


def deserialize(raw: bytes, msgtype: str):
    return typestore().deserialize_cdr(raw, msgtype)


def stamp_ns(raw: bytes) -> int:
    """header.stamp (ns) of a CDR message whose first field is a std_msgs/Header (little endian)."""
    sec, nsec = struct.unpack_from("<iI", raw, 4)
    return sec * 1_000_000_000 + nsec


class TickTime:
    """A recorder's bag time stamps in sim clock: a servo message's tick time (:func:`stamp_ns`:
    header.stamp, or /clock's time: the same place in the CDR bytes); one that arrives by callback gets the
    newest tick time recorded (``take_queued()`` records the servo messages before it first)."""

    def __init__(self, take_queued):
        self.take_queued, self.now_ns = take_queued, 0

    by = "stamp"  # (the time a compiled take reads: ros/compiled/recorder_take.py)
    of = staticmethod(lambda data, info: stamp_ns(data))

    def recorded(self, t: int) -> None:
        self.now_ns = max(self.now_ns, t)

    def receive_ns(self) -> int:
        self.take_queued()
        return self.now_ns


class ReceiveTime:
    """A recorder's bag time stamps in real clock: a servo message's DDS reception time; one that arrives
    by callback, the system clock's."""

    by = "received"
    of = staticmethod(lambda data, info: info["received_timestamp"])
    recorded = staticmethod(lambda t: None)
    receive_ns = staticmethod(time.time_ns)


def custom_data(path: Path) -> dict:
    return bag_metadata(path).get("custom_data") or {}



def repair(path: Path) -> dict:
    """Rebuild a bag whose recorder died: keep every message of every complete chunk, drop a torn
    tail, write a valid MCAP and a metadata.yaml that says the test was aborted.

    The damaged file is kept beside it as ``<name>.mcap.damaged``.  Returns a summary.
    """
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader

    path = Path(path)
    files = sorted(path.glob("*.mcap"))
    if not path.is_dir() or not files:
        raise BagError(f"{path}: no .mcap file to repair (is it a bag directory?)")
    src = files[0]
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    messages: list[Message] = []
    torn = None
    with open(src, "rb") as fh:
        try:
            for rec in StreamReader(fh, emit_chunks=False).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    messages.append(rec)
        except (McapError, EOFError, ValueError, struct.error, OSError) as exc:
            torn = f"{type(exc).__name__}: {exc}"
    if not channels:
        raise BagError(f"{src}: not a readable MCAP file ({torn or 'no channels'}); nothing to repair")
    damaged = src.with_name(src.name + ".damaged")
    src.replace(damaged)
    (path / "metadata.yaml").unlink(missing_ok=True)
    tmp = path.with_name(path.name + ".repairing")
    writer = BagWriter(tmp)
    by_channel = {}
    for cid, ch in channels.items():
        info = TopicInfo(ch.topic, schemas[ch.schema_id].name, qos_yaml=ch.metadata.get("offered_qos_profiles"))
        writer.add_topic(info)
        by_channel[cid] = ch.topic
    for m in sorted(messages, key=lambda m: m.log_time):
        if m.channel_id in by_channel:
            writer.add(by_channel[m.channel_id], m.data, m.log_time)
    reason = (f"the recorder did not finish this bag; repaired by pdtm bag repair: {len(messages)} messages of "
              f"complete chunks kept" + (f", torn tail dropped ({torn})" if torn else ""))
    writer.close({"pdtm.status": "aborted", "pdtm.reason": reason})
    (tmp / writer.file_name).replace(path / src.name)
    text = (tmp / "metadata.yaml").read_text().replace(writer.file_name, src.name)
    (path / "metadata.yaml").write_text(text)
    for leftover in tmp.iterdir():
        leftover.unlink()
    tmp.rmdir()
    return {"messages": len(messages), "topics": len(channels), "torn": torn, "damaged_copy": str(damaged)}

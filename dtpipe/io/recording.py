"""Mobile LiDAR recordings: point-cloud frames from ROS 2 MCAP files, ROS 2 bag folders and ROS 1 bags.

A recording holds many frames (one sensor revolution each) on one or more topics. dtpipe reads the
frames of one topic as scans, in log-time order, each with its acquisition time:

| container | read with | messages |
|---|---|---|
| `.mcap` | mcap, mcap-ros2-support (CDR), mcap-protobuf-support | `sensor_msgs/msg/PointCloud2`, `foxglove.PointCloud` |
| ROS 2 bag folder (`metadata.yaml` beside `.db3` or `.mcap` files) | rosbags | `sensor_msgs/msg/PointCloud2` |
| `.bag` (ROS 1) | rosbags | `sensor_msgs/PointCloud2` |

`topic` picks the topic; without one, the recording's only point-cloud topic, and an error listing
them where it has several. Frame k (from 1) of `walk.mcap` is the scan `walk_000001`; its `time` is
the header stamp in seconds (the log time where the stamp is zero). A foxglove.PointCloud's pose is
the scan's pose; a PointCloud2 records none (the points are in the sensor's frame).

Fields read: x, y, z (any numeric type; float64 stays float64), intensity (`intensity` or `i`), and
colour from a packed `rgb`/`rgba` field or from `r g b` / `red green blue`. Byte order comes from
`is_bigendian`, padding from point_step and row_step; other fields are skipped.

`write_recording` writes frames as PointCloud2 (x y z intensity float32, packed rgb when the frames
have colour) in any of the three containers: rosbags serializes the messages (CDR for ROS 2, ROS 1
for .bag) and mcap's writer makes the `.mcap` container, so the tests read them back through other
code than wrote them. `dtpipe synth scene --scanner mobile --format mcap|ros2|bag` uses it.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterable, Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np

from dtpipe.errors import BadInput
from dtpipe.io.optional import require
from dtpipe.io.poses import pose_from_quaternion, pose_or_none
from dtpipe.io.rawscan import RawScan, chunks

POINTCLOUD2 = ("sensor_msgs/msg/PointCloud2", "sensor_msgs/PointCloud2")
FOXGLOVE = "foxglove.PointCloud"
CLOUDS = (*POINTCLOUD2, FOXGLOVE)
TOPIC = "/points"  # what write_recording names the topic unless told

# The ros2msg schema text of PointCloud2 as rosbag2 writes it into an MCAP: the message, then each
# type it uses (rosbags' generate_msgdef writes ROS 1's `time`, which ROS 2 readers do not parse).
POINTCLOUD2_MSGDEF = """std_msgs/Header header
uint32 height
uint32 width
PointField[] fields
bool is_bigendian
uint32 point_step
uint32 row_step
uint8[] data
bool is_dense
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
================================================================================
MSG: sensor_msgs/PointField
uint8 INT8    = 1
uint8 UINT8   = 2
uint8 INT16   = 3
uint8 UINT16  = 4
uint8 INT32   = 5
uint8 UINT32  = 6
uint8 FLOAT32 = 7
uint8 FLOAT64 = 8
string name
uint32 offset
uint8  datatype
uint32 count
"""

# sensor_msgs/PointField datatypes and foxglove.PackedElementField types -> numpy kinds
ROS_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
FOXGLOVE_TYPES = {1: "u1", 2: "i1", 3: "u2", 4: "i2", 5: "u4", 6: "i4", 7: "f4", 8: "f8"}


def read_recording(path: Path, topic: str | None = None) -> list[RawScan]:
    """Every frame of the chosen topic of the recording `path`, whole, in log-time order."""
    return [next(iter(frame)) for frame in stream_recording(path, 1 << 62, topic)]


def stream_recording(path: Path, chunk: int, topic: str | None = None) -> Iterator[Iterator[RawScan]]:
    """[frame as RawScans of at most `chunk` points] for each frame of the chosen topic, one frame
    in memory at a time."""
    with _open(path) as source:
        chosen = choose(str(path), source.topics(), topic)
        for k, (stamp, msgtype, msg) in enumerate(source.frames(chosen), start=1):
            where = f"{path}: frame {k} of {chosen}"
            scan = (_foxglove if msgtype == FOXGLOVE else _pointcloud2)(msg, f"{_stem(path)}_{k:06d}", where)
            if scan.time is None:
                scan = replace(scan, time=stamp / 1e9)
            yield chunks(scan, chunk)


def topics(path: Path) -> dict[str, tuple[str, int]]:
    """{topic: (message type, messages)} of every topic in the recording `path`."""
    with _open(path) as source:
        return source.topics()


def choose(path: str, found: dict[str, tuple[str, int]], topic: str | None) -> str:
    """The point-cloud topic to read: `topic`, or the only one. Raises BadInput listing them."""
    clouds = {t: v for t, v in found.items() if v[0] in CLOUDS}
    listing = ", ".join(f"{t} ({v[0]}, {v[1]} messages)" for t, v in sorted(clouds.items())) or "none"
    if topic is not None:
        if topic not in found:
            raise BadInput(path, f"no topic {topic!r}", expected=f"a point-cloud topic: {listing}",
                           fix="set ingest.topic to one of them")  # fmt: skip
        if topic not in clouds:
            raise BadInput(path, f"topic {topic!r} carries {found[topic][0]}, not point clouds",
                           expected=f"a point-cloud topic: {listing}", fix="set ingest.topic to one of them")  # fmt: skip
        return topic
    if len(clouds) == 1:
        return next(iter(clouds))
    if not clouds:
        others = ", ".join(f"{t} ({v[0]})" for t, v in sorted(found.items())) or "no topics"
        raise BadInput(path, f"no PointCloud2 or foxglove.PointCloud topic (it has {others})",
                       fix="record the LiDAR's sensor_msgs/PointCloud2 topic")  # fmt: skip
    first = min(clouds)
    raise BadInput(path, f"{len(clouds)} point-cloud topics: {listing}",
                   expected="one, or ingest.topic naming one", fix=f"set ingest.topic (e.g. --set ingest.topic={first})")  # fmt: skip


def _open(path: Path) -> _Mcap | _Bag:
    """The container reader for `path`: an MCAP file, else a ROS 1 bag or ROS 2 bag folder."""
    return _Mcap(path) if path.suffix.lower() == ".mcap" else _Bag(path)


def _stem(path: Path) -> str:
    return path.name if path.is_dir() else path.stem


# ---------------------------------------------------------------------------------------------------
# containers


class _Mcap:
    """An MCAP file: ROS 2 PointCloud2 (CDR, ros2msg schemas) and foxglove.PointCloud (protobuf)."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __enter__(self) -> _Mcap:
        mcap = require("mcap.reader", "mcap")
        ros2 = require("mcap_ros2.decoder", "mcap-ros2-support")
        protobuf = require("mcap_protobuf.decoder", "mcap-protobuf-support")
        self.file = open(self.path, "rb")  # noqa: SIM115 (closed by __exit__)
        try:
            self.reader = mcap.make_reader(
                self.file, decoder_factories=[ros2.DecoderFactory(), protobuf.DecoderFactory()]
            )
        except Exception as err:
            self.file.close()
            raise _unreadable(self.path, err) from None
        return self

    def __exit__(self, *exc) -> None:
        self.file.close()

    def topics(self) -> dict[str, tuple[str, int]]:
        try:
            summary = self.reader.get_summary()
            if summary is not None and summary.statistics is not None:
                counts = summary.statistics.channel_message_counts
                return {c.topic: (summary.schemas[c.schema_id].name if c.schema_id in summary.schemas else "",
                                  counts.get(c.id, 0)) for c in summary.channels.values()}  # fmt: skip
            found: dict[str, tuple[str, int]] = {}  # no summary section (a recording cut short): one pass
            for schema, channel, _ in self.reader.iter_messages(log_time_order=False):
                kind, n = found.get(channel.topic, (schema.name if schema else "", 0))
                found[channel.topic] = (kind, n + 1)
            return found
        except BadInput:
            raise
        except Exception as err:
            raise _unreadable(self.path, err) from None

    def frames(self, topic: str) -> Iterator[tuple[int, str, object]]:
        messages = self.reader.iter_decoded_messages(topics=[topic], log_time_order=True)
        while True:
            try:
                item = next(messages, None)
            except Exception as err:
                raise _unreadable(self.path, err) from None
            if item is None:
                return
            schema, _, message, decoded = item
            name = schema.name if schema else ""
            yield _stamp(decoded, name) or message.log_time, name, decoded


class _Bag:
    """A ROS 2 bag folder (sqlite3 or mcap storage) or a ROS 1 .bag, through rosbags."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __enter__(self) -> _Bag:
        highlevel = require("rosbags.highlevel", "rosbags")
        typesys = require("rosbags.typesys", "rosbags")
        ros1 = self.path.suffix.lower() == ".bag"
        if self.path.is_dir():  # a FIFO or device among a bag's files would block the reader for ever
            for p in self.path.iterdir():
                if not (p.is_file() or p.is_dir()):
                    raise BadInput(str(self.path), f"'{p.name}' in the bag is not a regular file",
                                   fix="copy the bag's files as plain files")  # fmt: skip
        store = typesys.Stores.ROS1_NOETIC if ros1 else typesys.Stores.ROS2_HUMBLE
        try:  # bags without message definitions (before ROS 2 Iron) deserialize with the stock types
            self.reader = highlevel.AnyReader([self.path], default_typestore=typesys.get_typestore(store))
            self.reader.open()
        except Exception as err:
            raise _unreadable(self.path, err) from None
        return self

    def __exit__(self, *exc) -> None:
        self.reader.close()

    def topics(self) -> dict[str, tuple[str, int]]:
        return {t: (i.msgtype or "", i.msgcount) for t, i in self.reader.topics.items()}

    def frames(self, topic: str) -> Iterator[tuple[int, str, object]]:
        connections = [c for c in self.reader.connections if c.topic == topic]
        messages = self.reader.messages(connections=connections)
        while True:
            try:
                item = next(messages, None)
                if item is None:
                    return
                connection, log_time, raw = item
                msg = self.reader.deserialize(raw, connection.msgtype)
            except Exception as err:
                raise _unreadable(self.path, err) from None
            yield _stamp(msg, POINTCLOUD2[0]) or log_time, connection.msgtype, msg


def _stamp(msg, kind: str) -> int:
    """Acquisition time in nanoseconds from a message's header (0 where it has none)."""
    if kind == FOXGLOVE:
        t = getattr(msg, "timestamp", None)
        return int(t.seconds) * 1_000_000_000 + int(t.nanos) if t is not None else 0
    stamp = getattr(getattr(msg, "header", None), "stamp", None)
    if stamp is None:
        return 0
    nanos = getattr(stamp, "nanosec", None)
    if nanos is None:  # ROS 1 time: sec, nsec
        nanos = getattr(stamp, "nsec", 0)
    return int(stamp.sec) * 1_000_000_000 + int(nanos)


def _unreadable(path: Path, err: BaseException) -> BadInput:
    first = (str(err).strip().splitlines() or [type(err).__name__])[0]
    return BadInput(str(path), f"not a readable recording: {type(err).__name__}: {first}",
                    fix="check it with `mcap doctor` or `ros2 bag info` / `rosbag info`")  # fmt: skip


# ---------------------------------------------------------------------------------------------------
# messages -> RawScan


def _pointcloud2(msg, name: str, where: str) -> RawScan:
    order = ">" if msg.is_bigendian else "<"
    fields = {f.name: (int(f.offset), order + ROS_TYPES.get(int(f.datatype), "?")) for f in msg.fields}
    rows, width, step, row_step = int(msg.height), int(msg.width), int(msg.point_step), int(msg.row_step)
    data = np.frombuffer(bytes(msg.data) if not isinstance(msg.data, np.ndarray) else msg.data, np.uint8)
    if rows * width and row_step < width * step:
        raise BadInput(where, f"row_step {row_step} is less than width x point_step ({width} x {step})")
    need = (rows - 1) * row_step + width * step if rows else 0  # the last row's padding may be left out
    if len(data) < need:
        raise BadInput(where, f"{len(data)} bytes of data, {rows} rows of {row_step} need {need}",
                       fix="the message is truncated; check the recording")  # fmt: skip
    if rows and row_step != width * step:  # padded rows: drop each row's tail
        full = np.zeros(rows * row_step, np.uint8)
        full[:need] = data[:need]
        data = full.reshape(rows, row_step)[:, : width * step].reshape(-1)
    return _records(data[: rows * width * step], rows * width, step, fields, name, None, where)


def _foxglove(msg, name: str, where: str) -> RawScan:
    fields = {f.name: (int(f.offset), "<" + FOXGLOVE_TYPES.get(int(f.type), "?")) for f in msg.fields}
    step = int(msg.point_stride)
    if step <= 0:
        raise BadInput(where, f"point_stride {step}", expected="> 0")
    data = np.frombuffer(msg.data, np.uint8)
    n = len(data) // step
    pose = None
    if msg.HasField("pose"):
        p, q = msg.pose.position, msg.pose.orientation
        if (q.x, q.y, q.z, q.w) != (0, 0, 0, 0):
            pose = pose_or_none(pose_from_quaternion([q.w, q.x, q.y, q.z], [p.x, p.y, p.z]))
    return _records(data[: n * step], n, step, fields, name, pose, where)


def _records(data: np.ndarray, n: int, step: int, fields: dict[str, tuple[int, str]], name: str,
             pose: np.ndarray | None, where: str) -> RawScan:  # fmt: skip
    """RawScan of n packed records of `step` bytes, reading the named fields {name: (offset, dtype)}."""
    if not {"x", "y", "z"} <= set(fields):
        raise BadInput(where, f"no x, y, z fields (it has {', '.join(fields) or 'none'})")
    wanted = {k: v for k, v in fields.items() if k in ("x", "y", "z", "intensity", "i", "rgb", "rgba",
                                                         "r", "g", "b", "red", "green", "blue")}  # fmt: skip
    for k, (offset, kind) in wanted.items():
        if kind.endswith("?"):
            raise BadInput(where, f"field {k!r} has an unknown datatype")
        if k in ("rgb", "rgba"):
            wanted[k] = (offset, kind[0] + "u4")  # packed 0x00RRGGBB, whatever type the field claims
        if offset < 0 or offset + np.dtype(wanted[k][1]).itemsize > step:
            raise BadInput(where, f"field {k!r} at offset {offset} does not fit a point of {step} bytes")
    rec = np.ndarray(n, np.dtype({"names": list(wanted), "formats": [v[1] for v in wanted.values()],
                                  "offsets": [v[0] for v in wanted.values()], "itemsize": step}),
                     buffer=np.ascontiguousarray(data))  # fmt: skip
    points = np.column_stack([rec[c].astype(np.float64) for c in "xyz"]) if n else np.zeros((0, 3))
    intensity = next((rec[c].astype(np.float32) for c in ("intensity", "i") if c in wanted), None)
    return RawScan(points, intensity, _colors(rec, wanted), pose, name, None)


def _colors(rec: np.ndarray, wanted: dict) -> np.ndarray | None:
    packed = next((c for c in ("rgb", "rgba") if c in wanted), None)
    if packed:
        v = rec[packed].astype(np.uint32)
        return np.column_stack([(v >> 16) & 255, (v >> 8) & 255, v & 255]).astype(np.uint8)
    for names in (("r", "g", "b"), ("red", "green", "blue")):
        if set(names) <= set(wanted):
            c = np.column_stack([rec[k] for k in names]).astype(np.float64)
            if rec.dtype[names[0]].kind == "f" and (not c.size or c.max() <= 1.0):
                c = c * 255.0  # foxglove's float colours are 0-1
            elif c.size and c.max() > 255:
                c = c / 257.0  # 16-bit channels
            return np.clip(np.rint(c), 0, 255).astype(np.uint8)
    return None


# ---------------------------------------------------------------------------------------------------
# writing


def write_recording(path: str | Path, frames: Iterable[RawScan], topic: str = TOPIC, frame_id: str = "lidar",
                    storage: str = "sqlite3") -> int:  # fmt: skip
    """Write `frames` as sensor_msgs/PointCloud2 messages on `topic`, stamped with each frame's
    `time` (seconds; 0 where None), into the container `path` names: `.mcap` (ROS 2 MCAP), `.bag`
    (ROS 1), anything else a ROS 2 bag folder (`storage` "sqlite3" or "mcap"). Points are written
    float32 in the frame's own coordinates (the pose is not recorded: PointCloud2 has none).
    Written under a temporary name and renamed; returns the number of frames."""
    path = Path(path)
    work = path.with_name(f".tmp-{path.name}")  # a folder: a ROS 2 bag names its files after its own
    _remove(work)
    work.mkdir(parents=True)
    tmp = work / path.name
    suffix = path.suffix.lower()
    if suffix == ".mcap":
        n = _write_mcap(tmp, frames, topic, frame_id)
    elif suffix == ".bag":
        n = _write_bag(tmp, frames, topic, frame_id, ros1=True)
    else:
        n = _write_bag(tmp, frames, topic, frame_id, ros1=False, storage=storage)
    _remove(path)
    os.replace(tmp, path)
    work.rmdir()
    return n


def write_mcap(path: Path, scan: RawScan) -> None:
    """One scan as a one-frame ROS 2 MCAP (write_scan's writer for .mcap)."""
    write_recording(path, [scan])


def write_ros1(path: Path, scan: RawScan) -> None:
    """One scan as a one-frame ROS 1 bag (write_scan's writer for .bag)."""
    write_recording(path, [scan])


def _remove(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)


def _typestore(ros1: bool):
    typesys = require("rosbags.typesys", "rosbags")
    return typesys.get_typestore(typesys.Stores.ROS1_NOETIC if ros1 else typesys.Stores.ROS2_HUMBLE)


def _message(store, scan: RawScan, k: int, frame_id: str, ros1: bool):
    """(stamp ns, PointCloud2) of one frame: x y z intensity float32, then packed rgb if coloured."""
    t = store.types
    ns = int(round((scan.time or 0.0) * 1e9))
    names = ["x", "y", "z", "intensity"] + (["rgb"] if scan.colors is not None else [])
    rec = np.zeros(len(scan.points), [(c, "<f4") for c in names[:4]] + [(c, "<u4") for c in names[4:]])
    for i, c in enumerate("xyz"):
        rec[c] = scan.points[:, i]
    rec["intensity"] = 0.0 if scan.intensity is None else scan.intensity
    if scan.colors is not None:
        c = scan.colors.astype(np.uint32)
        rec["rgb"] = (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]
    F = t["sensor_msgs/msg/PointField"]
    fields = [F(name=c, offset=4 * i, datatype=7 if i < 4 else 6, count=1) for i, c in enumerate(names)]
    Time = t["builtin_interfaces/msg/Time"]
    stamp = Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
    Header = t["std_msgs/msg/Header"]
    header = Header(seq=k, stamp=stamp, frame_id=frame_id) if ros1 else Header(stamp=stamp, frame_id=frame_id)
    msg = t["sensor_msgs/msg/PointCloud2"](
        header=header, height=1, width=len(rec), fields=fields, is_bigendian=False,
        point_step=rec.dtype.itemsize, row_step=rec.dtype.itemsize * len(rec),
        data=rec.view(np.uint8).reshape(-1), is_dense=bool(np.isfinite(scan.points).all()),
    )  # fmt: skip
    return ns, msg


def _write_mcap(path: Path, frames: Iterable[RawScan], topic: str, frame_id: str) -> int:
    from mcap.writer import Writer

    from dtpipe import __version__

    store, kind = _typestore(False), POINTCLOUD2[0]
    n = 0
    with open(path, "wb") as f:
        writer = Writer(f)
        writer.start(profile="ros2", library=f"dtpipe {__version__}")
        schema = writer.register_schema(name=kind, encoding="ros2msg", data=POINTCLOUD2_MSGDEF.encode())
        channel = writer.register_channel(topic=topic, message_encoding="cdr", schema_id=schema)
        for n, scan in enumerate(frames, start=1):
            ns, msg = _message(store, scan, n, frame_id, ros1=False)
            writer.add_message(channel, log_time=ns, publish_time=ns, sequence=n,
                               data=bytes(store.serialize_cdr(msg, kind)))  # fmt: skip
        writer.finish()
    return n


def _write_bag(path: Path, frames: Iterable[RawScan], topic: str, frame_id: str, ros1: bool,
               storage: str = "sqlite3") -> int:  # fmt: skip
    store, kind = _typestore(ros1), POINTCLOUD2[0]
    n = 0
    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
        serialize = store.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}[storage]
        writer = Writer(path, version=9, storage_plugin=plugin)
        serialize = store.serialize_cdr
    with writer:
        connection = writer.add_connection(topic, kind, typestore=store)
        for n, scan in enumerate(frames, start=1):
            ns, msg = _message(store, scan, n, frame_id, ros1)
            writer.write(connection, ns, serialize(msg, kind))
    return n

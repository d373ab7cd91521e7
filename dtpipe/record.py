"""The MCAP record of a run (OUTPUT/run.mcap, zstd chunks), on Foxglove's well-known schemas.

This is the one module that knows topics:

    /dtpipe/<tag>/cloud          foxglove.PointCloud      a stage's cloud, in the world frame
    /dtpipe/<tag>/<item>/cloud   foxglove.PointCloud      one per item of a Collection of clouds
    /dtpipe/<tag>/mesh           foxglove.SceneUpdate     one entity (an embedded GLB) per mesh
    /dtpipe/<tag>/boxes          foxglove.SceneUpdate     a box per segmented object, labelled name: class
    /dtpipe/<tag>/tf             foxglove.FrameTransform  world -> each scanner that made a cloud
    /dtpipe/log                  foxglove.Log             run events, stage warnings, errors

and the metadata records:

    dtpipe         run id, pipeline, dtpipe and library versions, config hash, resolved config (YAML)
    stage/<tag>    type, status (run or cached), reason, key, seconds, counts, recorded/total points,
                   and the output's meta as JSON (registration's per-pair fitness and RMSE, poses)
    summary        the run's status and totals

A cloud with more points than `max_points` is recorded randomly downsampled (seeded, so a rerun
records the same points) and its `stage/<tag>` metadata and a log line say so. The file is written
under a temporary name and renamed when complete, so a reader never opens half a record.
"""

from __future__ import annotations

import contextlib
import functools
import importlib.metadata
import json
import logging
import os
import struct
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dtpipe import __version__
from dtpipe.artifacts import Artifact, Collection, Files, Mesh, PointCloud
from dtpipe.atomic import naming, temp_path
from dtpipe.errors import RecordError
from dtpipe.io import quaternion_from_pose

LOG_TOPIC = "/dtpipe/log"
# Version of what `encode` makes. A payload kept in a cache entry with another version is not
# replayed: the stage's output is encoded again (so a change here never needs a cache wipe).
PAYLOAD_FORMAT = 4
WORLD = "world"
_LIBS = ("numpy", "open3d", "torch", "usd-core", "kiss-icp", "trimesh", "fast-simplification", "mcap")


def _versions() -> dict[str, str]:
    out = {}
    for lib in _LIBS:
        try:
            out[lib] = importlib.metadata.version(lib)
        except importlib.metadata.PackageNotFoundError:
            out[lib] = "not installed"
    return out


def _pose_msg(T: np.ndarray):
    from foxglove_schemas_protobuf.Pose_pb2 import Pose
    from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
    from foxglove_schemas_protobuf.Vector3_pb2 import Vector3

    (w, x, y, z), _ = quaternion_from_pose(T)
    return Pose(position=Vector3(x=T[0, 3], y=T[1, 3], z=T[2, 3]), orientation=Quaternion(x=x, y=y, z=z, w=w))


def _timestamp(ns: int):
    from google.protobuf.timestamp_pb2 import Timestamp

    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def cloud_message(cloud: PointCloud, max_points: int | None, seed: int = 0):
    """foxglove.PointCloud of `cloud` (at most `max_points`, chosen at random with `seed`).

    Fields: x y z (float32), intensity (float32) if present, red green blue alpha (uint8) if present.
    """
    from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField as F
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud as PC

    n = len(cloud)
    idx = None
    if max_points is not None and n > max_points:
        idx = np.sort(np.random.default_rng(seed).choice(n, size=max_points, replace=False))
    pts = cloud.points if idx is None else cloud.points[idx]
    dtype = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    fields = [F(name=c, offset=4 * i, type=F.FLOAT32) for i, c in enumerate("xyz")]
    if cloud.intensity is not None:
        dtype.append(("intensity", "<f4"))
        fields.append(F(name="intensity", offset=12, type=F.FLOAT32))
    if cloud.colors is not None:
        off = 4 * len(dtype)
        for i, c in enumerate(("red", "green", "blue", "alpha")):
            dtype.append((c, "u1"))
            fields.append(F(name=c, offset=off + i, type=F.UINT8))
    buf = np.empty(len(pts), dtype=dtype)
    buf["x"], buf["y"], buf["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if cloud.intensity is not None:
        buf["intensity"] = cloud.intensity if idx is None else cloud.intensity[idx]
    if cloud.colors is not None:
        col = cloud.colors if idx is None else cloud.colors[idx]
        buf["red"], buf["green"], buf["blue"], buf["alpha"] = col[:, 0], col[:, 1], col[:, 2], 255
    msg = PC(
        frame_id=WORLD,
        pose=_pose_msg(cloud.pose),
        point_stride=buf.dtype.itemsize,
        fields=fields,
        data=buf.tobytes(),
    )
    return msg, len(pts)


def scene_message(meshes: Iterable[Mesh]):
    """foxglove.SceneUpdate with one entity per mesh, each an embedded GLB (Y-up, as glTF says;
    Foxglove turns glTF models to its Z-up frame) that carries the mesh's pose."""
    from foxglove_schemas_protobuf.Color_pb2 import Color
    from foxglove_schemas_protobuf.ModelPrimitive_pb2 import ModelPrimitive
    from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    from foxglove_schemas_protobuf.Vector3_pb2 import Vector3

    from dtpipe.io.gltf import glb_bytes

    entities = []
    for m in meshes:
        model = ModelPrimitive(
            pose=_pose_msg(np.eye(4)),
            scale=Vector3(x=1, y=1, z=1),
            color=Color(r=0.75, g=0.75, b=0.78, a=1),
            override_color=False,  # the GLB's own material: a colour per role and per object
            media_type="model/gltf-binary",
            data=glb_bytes([m]),
        )
        entities.append(SceneEntity(frame_id=WORLD, id=m.name, models=[model]))
    return SceneUpdate(entities=entities)


def boxes_message(clouds: Iterable[PointCloud]):
    """foxglove.SceneUpdate with a labelled box per cloud whose meta has an upright `bbox` (segment's objects)."""
    from foxglove_schemas_protobuf.Color_pb2 import Color
    from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
    from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    from foxglove_schemas_protobuf.TextPrimitive_pb2 import TextPrimitive
    from foxglove_schemas_protobuf.Vector3_pb2 import Vector3

    entities = []
    for c in clouds:
        box = c.meta.get("bbox")
        if not box:
            continue
        yaw = np.radians(box["yaw_deg"])
        T = np.eye(4)
        T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        T[:3, 3] = box["center"]
        top = T.copy()
        top[2, 3] += box["size"][2] / 2 + 0.15
        entities.append(SceneEntity(
            frame_id=WORLD, id=c.name,
            cubes=[CubePrimitive(pose=_pose_msg(T), size=Vector3(x=box["size"][0], y=box["size"][1], z=box["size"][2]),
                                 color=Color(r=1.0, g=0.6, b=0.1, a=0.25))],
            texts=[TextPrimitive(pose=_pose_msg(top), billboard=True, font_size=14, scale_invariant=True,
                                 color=Color(r=1, g=1, b=1, a=1), text=_label(c))],
        ))  # fmt: skip
    return SceneUpdate(entities=entities) if entities else None


def _label(c: PointCloud) -> str:
    """A box's label: the object's name, and its class where segment gave one ("object_01: tank")."""
    return f"{c.name}: {c.meta['class']}" if c.meta.get("class") else c.name


def frame_messages(cloud: PointCloud) -> list:
    """foxglove.FrameTransform world -> each scanner of `cloud` (child frame: the sensor's name)."""
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
    from foxglove_schemas_protobuf.Vector3_pb2 import Vector3

    out = []
    for name, S in zip(cloud.sensor_names, cloud.sensors, strict=True):
        T = cloud.pose @ S
        (w, x, y, z), _ = quaternion_from_pose(T)
        out.append(
            FrameTransform(
                parent_frame_id=WORLD,
                child_frame_id=name,
                translation=Vector3(x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                rotation=Quaternion(x=x, y=y, z=z, w=w),
            )
        )
    return out


@dataclass(frozen=True)
class Message:
    """One encoded message of a stage's record. `topic` is relative to /dtpipe/<tag>/; timestamps are
    zero and frame ids unprefixed until `Recorder.stage` stamps them."""

    topic: str
    schema: str
    data: bytes


@dataclass(frozen=True)
class Payload:
    """What the record holds of one artefact. Encoded once, when the stage runs, and kept in the
    cache entry, so a cached stage is recorded without loading or re-encoding its output."""

    messages: tuple[Message, ...]
    max_points: int
    recorded_points: int = 0
    total_points: int = 0
    notes: tuple[str, ...] = ()
    meta: dict[str, Any] = field(default_factory=dict)  # the artefact's meta (registration's report, ...)

    def to_bytes(self) -> bytes:
        head = json.dumps(
            {
                "format": PAYLOAD_FORMAT,
                "max_points": self.max_points,
                "recorded_points": self.recorded_points,
                "total_points": self.total_points,
                "notes": list(self.notes),
                "meta": self.meta,
                "messages": [[m.topic, m.schema, len(m.data)] for m in self.messages],
            }
        ).encode()
        return struct.pack("<I", len(head)) + head + b"".join(m.data for m in self.messages)

    @classmethod
    def from_bytes(cls, raw: bytes) -> Payload:
        (n,) = struct.unpack_from("<I", raw)
        head = json.loads(raw[4 : 4 + n])
        msgs, pos = [], 4 + n
        for topic, schema, size in head["messages"]:
            msgs.append(Message(topic, schema, raw[pos : pos + size]))
            pos += size
        if pos != len(raw) or head.get("format") != PAYLOAD_FORMAT:
            raise ValueError("record payload is truncated or of another format")
        return cls(
            tuple(msgs),
            head["max_points"],
            head["recorded_points"],
            head["total_points"],
            tuple(head["notes"]),
            head.get("meta", {}),
        )


def encode(art: Artifact, max_points: int) -> Payload:
    """Encode what the record shows of `art`: clouds (downsampled to `max_points` in all), scanner
    frames, meshes; for Files, one note per file."""
    msgs: list[Message] = []
    clouds: list[tuple[str, PointCloud]] = []
    meshes: list[Mesh] = []
    if isinstance(art, PointCloud):
        clouds = [("cloud", art)]
    elif isinstance(art, Mesh):
        meshes = [art]
    elif isinstance(art, Collection) and art.item_kind == "PointCloud":
        clouds = [(f"{_topic_part(c.name)}/cloud", c) for c in art]
    elif isinstance(art, Collection) and art.item_kind == "Mesh":
        meshes = list(art)
    total = sum(len(c) for _, c in clouds)
    recorded = 0
    frames: set[str] = set()  # the items of a collection share their scanners: one transform each
    for topic, c in clouds:
        budget = None if total <= max_points else max(1, int(max_points * len(c) / total))
        msg, n = cloud_message(c, budget)
        msgs.append(Message(topic, "foxglove.PointCloud", msg.SerializeToString()))
        recorded += n
        for f in frame_messages(c):
            if f.child_frame_id not in frames:
                frames.add(f.child_frame_id)
                msgs.append(Message("tf", "foxglove.FrameTransform", f.SerializeToString()))
    if meshes:
        msgs.append(Message("mesh", "foxglove.SceneUpdate", scene_message(meshes).SerializeToString()))
    boxes = boxes_message(c for _, c in clouds)
    if boxes is not None:
        msgs.append(Message("boxes", "foxglove.SceneUpdate", boxes.SerializeToString()))
    notes: list[str] = []
    if total > recorded:
        notes.append(f"cloud recorded downsampled, {recorded:,} of {total:,} points")
    if isinstance(art, Files):
        notes += [f"wrote {name} ({len(data):,} bytes)" for name, data in sorted(art.files.items())]
    meta = dict(art.meta) if isinstance(art, PointCloud | Mesh) and art.meta else {}
    return Payload(tuple(msgs), max_points, recorded, total, tuple(notes), meta)


def _message_class(schema: str):
    import importlib

    name = schema.removeprefix("foxglove.")
    return getattr(importlib.import_module(f"foxglove_schemas_protobuf.{name}_pb2"), name)


def _naming_the_record(method):
    """Make an OSError of a Recorder method (a full disk) name the record's file."""

    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        with naming(self.path):
            return method(self, *args, **kwargs)

    return wrapper


@dataclass
class Recorder:
    """Writes one run's record. Use start(), then stage()/log() as the run goes, then finish()."""

    path: Path
    max_points: int = 200_000
    _tmp: Path = field(init=False)
    _writer: Any = field(init=False, default=None)
    _schemas: dict[str, int] = field(init=False, default_factory=dict)
    _channels: dict[str, int] = field(init=False, default_factory=dict)
    _stream: Any = field(init=False, default=None)

    @_naming_the_record
    def open(self, name: str, meta: dict[str, str]) -> None:
        """Start the file (a temporary one beside `path`) with one metadata record; `close` renames it
        into place. For a record that holds only log events (`dtpipe batch`); runs use `start`."""
        from mcap.writer import CompressionType, Writer

        self._tmp = temp_path(self.path)
        self._stream = open(self._tmp, "wb")
        self._writer = Writer(self._stream, compression=CompressionType.ZSTD, chunk_size=4 << 20)
        self._writer.start(profile="", library=f"dtpipe {__version__}")
        self._writer.add_metadata(name, meta)

    @_naming_the_record
    def close(self) -> None:
        """Finish the file and move it into place (readers never see half of one)."""
        self._writer.finish()
        self._stream.flush()
        os.fsync(self._stream.fileno())
        self._stream.close()
        os.replace(self._tmp, self.path)

    @_naming_the_record
    def start(self, *, run_id: str, pipeline: Any, plan: Any, config_hash: str) -> None:
        import yaml

        meta = {
            "run_id": run_id,
            "pipeline": pipeline.name,
            "dtpipe": __version__,
            "config_hash": config_hash,
            "config": yaml.safe_dump(pipeline.resolved(portable=True), sort_keys=False),  # no absolute path
            "keys": json.dumps({s.tag: s.key for s in plan.steps}),
            "inputs": json.dumps([f.name for f in plan.scans.files]),
            "versions": json.dumps(_versions()),
        }
        self.open("dtpipe", meta)
        self.log(logging.INFO, f"run {run_id} of pipeline '{pipeline.name}' started", "dtpipe")

    def _write(self, topic: str, msg: Any, ns: int | None = None) -> None:
        from mcap.well_known import MessageEncoding
        from mcap_protobuf.schema import register_schema

        ns = ns or time.time_ns()
        name = type(msg).DESCRIPTOR.full_name
        if name not in self._schemas:
            self._schemas[name] = register_schema(self._writer, type(msg))
        if topic not in self._channels:
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding=MessageEncoding.Protobuf, schema_id=self._schemas[name]
            )
        self._writer.add_message(
            self._channels[topic], log_time=ns, data=msg.SerializeToString(), publish_time=ns
        )

    @_naming_the_record
    def log(self, level: int, message: str, name: str) -> None:
        from foxglove_schemas_protobuf.Log_pb2 import Log

        lv = Log.ERROR if level >= logging.ERROR else Log.WARNING if level >= logging.WARNING else Log.INFO
        ns = time.time_ns()
        self._write(LOG_TOPIC, Log(timestamp=_timestamp(ns), level=lv, message=message, name=name), ns)

    @_naming_the_record
    def stage(self, node: Any, payload: Payload, result: Any) -> None:
        """Record a stage's output (run or cached) and its metadata, stamped with the current time."""
        tag = node.tag
        ns = time.time_ns()
        ts = _timestamp(ns)
        for m in payload.messages:
            msg = _message_class(m.schema).FromString(m.data)
            if m.schema == "foxglove.SceneUpdate":
                for e in msg.entities:
                    e.timestamp.CopyFrom(ts)
            else:
                msg.timestamp.CopyFrom(ts)
            if m.schema == "foxglove.FrameTransform":
                msg.child_frame_id = f"{tag}/{msg.child_frame_id}"
            self._write(f"/dtpipe/{tag}/{m.topic}", msg, ns)
        for note in payload.notes:
            self.log(logging.INFO, f"{tag}: {note}", tag)
        status = result.status
        self.log(
            logging.INFO,
            f"{tag} ({node.stage.type}): {status}" + (f", {result.seconds:.2f} s" if status == "run" else ""),
            tag,
        )
        meta = {
            "type": node.stage.type,
            "status": status,
            "reason": result.reason or "",
            "key": result.key,
            "seconds": f"{result.seconds:.4f}",
            "compute_seconds": f"{result.computed if status == 'cached' else result.seconds:.4f}",
            "counts": json.dumps(result.counts),
            "recorded_points": str(payload.recorded_points),
            "total_points": str(payload.total_points),
            "downsampled": "true" if payload.total_points > payload.recorded_points else "false",
        }
        if payload.meta:  # what the stage reports about its output, e.g. registration's pairs and poses
            meta["meta"] = json.dumps(payload.meta)
        self._writer.add_metadata(f"stage/{tag}", meta)

    @_naming_the_record
    def finish(self, results: list[Any], summary: dict[str, Any]) -> None:
        status = summary["status"]
        self.log(
            logging.INFO if status == "ok" else logging.ERROR, f"run {summary['run_id']} {status}", "dtpipe"
        )
        self._writer.add_metadata(
            "summary",
            {
                "status": status,
                "seconds": str(summary["seconds"]),
                "error": summary.get("error") or "",
                "ran": json.dumps([r.tag for r in results if r.status == "run"]),
                "cached": json.dumps([r.tag for r in results if r.status == "cached"]),
            },
        )
        self.close()

    def abort(self) -> None:
        """Drop a record that cannot be finished (the previous run.mcap, if any, stays)."""
        with contextlib.suppress(Exception):
            self._stream.close()
        self._tmp.unlink(missing_ok=True)


def _topic_part(name: str) -> str:
    return "".join(c if c.isalnum() or c in "_-." else "_" for c in name) or "_"


# --------------------------------------------------------------------------- reading back


@dataclass
class Topic:
    topic: str
    schema: str
    messages: int


@dataclass
class RecordInfo:
    path: Path
    topics: list[Topic]
    metadata: dict[str, dict[str, str]]
    start_ns: int
    end_ns: int

    @property
    def stages(self) -> list[tuple[str, dict[str, str]]]:
        return [(k.removeprefix("stage/"), v) for k, v in self.metadata.items() if k.startswith("stage/")]

    def as_json(self) -> dict[str, Any]:
        """The record as `dtpipe inspect --json` prints it (docs/cli-json.md)."""
        return {
            "path": str(self.path),
            "start_ns": self.start_ns,
            "end_ns": self.end_ns,
            "topics": [{"topic": t.topic, "schema": t.schema, "messages": t.messages} for t in self.topics],
            "run": _typed(self.metadata.get("dtpipe", {})),
            "stages": [{"tag": tag, **_typed(m)} for tag, m in self.stages],
            "summary": _typed(self.metadata["summary"]) if "summary" in self.metadata else None,
        }


def _typed(meta: dict[str, str]) -> dict[str, Any]:
    """MCAP metadata (text only) with its numbers, flags and JSON as values again."""
    out: dict[str, Any] = {}
    for k, v in meta.items():
        if v in ("true", "false"):
            out[k] = v == "true"
        elif v[:1] in "[{":
            try:
                out[k] = json.loads(v)
            except ValueError:
                out[k] = v
        elif k in _COUNTS or k.endswith("seconds"):  # only these: a run id may be all digits
            try:
                out[k] = int(v) if k in _COUNTS else float(v)
            except ValueError:
                out[k] = v
        else:
            out[k] = v
    return out


_COUNTS = {"recorded_points", "total_points", "max_points"}


def read_info(path: Path | str) -> RecordInfo:
    """Topics, message counts, schema names and metadata of an MCAP file."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    path = Path(path)
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None or summary.statistics is None:
                raise RecordError(f"{path}: no summary section (was the run killed before it finished?)")
            counts = summary.statistics.channel_message_counts
            topics = [
                Topic(
                    ch.topic,
                    summary.schemas[ch.schema_id].name if ch.schema_id in summary.schemas else "",
                    counts.get(cid, 0),
                )
                for cid, ch in sorted(summary.channels.items())
            ]
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            st = summary.statistics
            return RecordInfo(path, topics, metadata, st.message_start_time, st.message_end_time)
    except FileNotFoundError:
        raise RecordError(f"{path}: no such file") from None
    except (McapError, ValueError, EOFError) as e:
        raise RecordError(f"{path}: not a readable MCAP file ({e})") from None

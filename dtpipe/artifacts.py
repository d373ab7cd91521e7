"""Artefacts: the typed values that flow between stages.

Each artefact is a frozen dataclass of numpy arrays plus a little metadata. It knows how to turn
itself into named blobs (arrays or bytes) and JSON-able meta (`dump`) and back (`load`); that is all
the cache needs. Stages build and return artefacts; they never see a file.

Coordinates are metres. A cloud or mesh lives in its own frame; `pose` maps that frame to the
pipeline's world frame, and `origin` is the world frame's offset in the source coordinate system
(georeferenced scans are re-centred on ingest and the offset is put back at export).
"""

from __future__ import annotations

import dataclasses
import json
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any, ClassVar, Generic, Literal, TypeVar

import numpy as np

# How artefacts are laid out in the cache. It is part of every cache key: bump it whenever `dump`
# or `load` of any artefact changes, so entries written the old way are never read the new way.
FORMAT = 2

Blob = np.ndarray | bytes
T = TypeVar("T", bound="Artifact")

_EYE4 = np.eye(4)
_ZERO3 = np.zeros(3)


def _array(name: str, value: Any, dtype: type, shape: tuple[int | None, ...], owner: str) -> np.ndarray:
    """Coerce `value` to `dtype` and check its shape; None in `shape` matches any length."""
    arr = np.asarray(value, dtype=dtype).view()
    arr.flags.writeable = False  # artefacts are immutable: a stage builds new arrays, fresh or cached alike
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape, strict=True)):
        want = "(" + ", ".join("n" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{owner}.{name}: expected shape {want}, got {arr.shape}")
    return arr


def _optional(name: str, value: Any, dtype: type, shape: tuple, owner: str, n: int) -> np.ndarray | None:
    if value is None:
        return None
    arr = _array(name, value, dtype, shape, owner)
    if arr.shape[0] != n:
        raise ValueError(f"{owner}.{name}: expected {n} rows (one per point), got {arr.shape[0]}")
    return arr


def _json_meta(meta: Mapping[str, Any], owner: str) -> dict[str, Any]:
    try:
        return json.loads(json.dumps(dict(meta), allow_nan=False))  # a private, plain copy
    except (TypeError, ValueError) as e:
        raise ValueError(
            f"{owner}.meta: expected JSON-able values (str, numbers, lists, dicts): {e}"
        ) from None


class Artifact:
    """Base class. Subclasses set `kind` and implement `dump`, `load` and `counts`."""

    kind: ClassVar[str]

    def dump(self) -> tuple[dict[str, Blob], dict[str, Any]]:
        """Return (blobs, meta): named arrays or bytes, and JSON-serialisable metadata."""
        raise NotImplementedError

    @classmethod
    def load(cls, blobs: Mapping[str, Blob], meta: Mapping[str, Any]) -> Artifact:
        raise NotImplementedError

    def counts(self) -> dict[str, int]:
        """Sizes worth showing in a summary, such as {"points": 1000000}."""
        raise NotImplementedError


@dataclass(frozen=True, eq=False)
class PointCloud(Artifact):
    """A point cloud.

    points : (n, 3) float32, in this cloud's frame
    colors : (n, 3) uint8 or None
    intensity : (n,) float32 or None
    normals : (n, 3) float32 or None, unit length
    sensor_index : (n,) uint16 or None, which of `sensors` captured each point
    sensors : (k, 4, 4) float64, scanner poses in this cloud's frame (k may be 0)
    sensor_names : k names, one per sensor
    pose : (4, 4) float64, this cloud's frame -> world
    origin : (3,) float64, world -> source coordinate system offset
    pose_source : where `pose` comes from: "unknown" (identity, nothing known), "file" (recorded by
        the scanner), "pipeline" (given in the pipeline file) or "registration" (estimated)
    meta : JSON-able facts about this cloud (a segmented object's class, bounding box, ...)
    """

    kind: ClassVar[str] = "PointCloud"
    POSE_SOURCES: ClassVar[tuple[str, ...]] = ("unknown", "file", "pipeline", "registration")
    _PER_POINT: ClassVar[tuple[str, ...]] = ("points", "colors", "intensity", "normals", "sensor_index")

    points: np.ndarray
    colors: np.ndarray | None = None
    intensity: np.ndarray | None = None
    normals: np.ndarray | None = None
    sensor_index: np.ndarray | None = None
    sensors: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    sensor_names: tuple[str, ...] = ()
    pose: np.ndarray = field(default_factory=lambda: _EYE4.copy())
    origin: np.ndarray = field(default_factory=lambda: _ZERO3.copy())
    name: str = "cloud"
    pose_source: str = "unknown"
    meta: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        own = f"PointCloud({self.name!r})"
        if self.pose_source not in self.POSE_SOURCES:
            raise ValueError(
                f"{own}.pose_source: expected one of {self.POSE_SOURCES}, got {self.pose_source!r}"
            )
        object.__setattr__(self, "meta", _json_meta(self.meta, own))
        pts = _array("points", self.points, np.float32, (None, 3), own)
        n = len(pts)
        set_ = object.__setattr__
        set_(self, "points", pts)
        set_(self, "colors", _optional("colors", self.colors, np.uint8, (None, 3), own, n))
        set_(self, "intensity", _optional("intensity", self.intensity, np.float32, (None,), own, n))
        set_(self, "normals", _optional("normals", self.normals, np.float32, (None, 3), own, n))
        set_(self, "sensor_index", _optional("sensor_index", self.sensor_index, np.uint16, (None,), own, n))
        set_(self, "sensors", _array("sensors", self.sensors, np.float64, (None, 4, 4), own))
        set_(self, "pose", _array("pose", self.pose, np.float64, (4, 4), own))
        set_(self, "origin", _array("origin", self.origin, np.float64, (3,), own))
        set_(self, "sensor_names", tuple(self.sensor_names))
        if len(self.sensor_names) != len(self.sensors):
            raise ValueError(f"{own}: {len(self.sensors)} sensors but {len(self.sensor_names)} sensor_names")

    def __len__(self) -> int:
        return len(self.points)

    def point_sensors(self) -> np.ndarray | None:
        """(n,) int64: which of `sensors` captured each point, or None when that is not known (no
        sensors, or several of them and no `sensor_index`)."""
        if not len(self.sensors) or (self.sensor_index is None and len(self.sensors) > 1):
            return None
        if self.sensor_index is None:
            return np.zeros(len(self), np.int64)
        return self.sensor_index.astype(np.int64)

    def replace(self, **changes: Any) -> PointCloud:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def select(self, index: np.ndarray) -> PointCloud:
        """The points picked by `index` ((m,) integer indices or (n,) bool mask), with all their attributes."""
        return self.replace(
            **{k: getattr(self, k)[index] for k in self._PER_POINT if getattr(self, k) is not None}
        )

    def world_points(self) -> np.ndarray:
        """points : (n, 3) float64 in the world frame."""
        return self.points.astype(np.float64) @ self.pose[:3, :3].T + self.pose[:3, 3]

    def dump(self) -> tuple[dict[str, Blob], dict[str, Any]]:
        blobs: dict[str, Blob] = {
            k: getattr(self, k) for k in self._PER_POINT if getattr(self, k) is not None
        }
        blobs.update(sensors=self.sensors, pose=self.pose, origin=self.origin)
        return blobs, {
            "name": self.name,
            "sensor_names": list(self.sensor_names),
            "pose_source": self.pose_source,
            "meta": dict(self.meta),
        }

    @classmethod
    def load(cls, blobs: Mapping[str, Blob], meta: Mapping[str, Any]) -> PointCloud:
        return cls(
            **blobs,  # type: ignore[arg-type]
            name=meta["name"],
            sensor_names=tuple(meta["sensor_names"]),
            pose_source=meta["pose_source"],
            meta=meta["meta"],
        )

    def counts(self) -> dict[str, int]:
        return {"points": len(self)}


@dataclass(frozen=True, eq=False)
class Mesh(Artifact):
    """A triangle mesh.

    vertices : (n, 3) float32, in this mesh's frame
    faces : (m, 3) int32, indices into `vertices`
    vertex_normals : (n, 3) float32 or None
    vertex_colors : (n, 3) uint8 or None
    pose : (4, 4) float64, this mesh's frame -> world
    origin : (3,) float64, world -> source coordinate system offset
    meta : JSON-able facts about this mesh (carried over from the cloud it was made from)
    """

    kind: ClassVar[str] = "Mesh"

    vertices: np.ndarray
    faces: np.ndarray
    vertex_normals: np.ndarray | None = None
    vertex_colors: np.ndarray | None = None
    pose: np.ndarray = field(default_factory=lambda: _EYE4.copy())
    origin: np.ndarray = field(default_factory=lambda: _ZERO3.copy())
    name: str = "mesh"
    meta: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        own = f"Mesh({self.name!r})"
        object.__setattr__(self, "meta", _json_meta(self.meta, own))
        v = _array("vertices", self.vertices, np.float32, (None, 3), own)
        f = _array("faces", self.faces, np.int32, (None, 3), own)
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError(f"{own}.faces: indices must lie in [0, {len(v)}), got [{f.min()}, {f.max()}]")
        set_ = object.__setattr__
        set_(self, "vertices", v)
        set_(self, "faces", f)
        set_(
            self,
            "vertex_normals",
            _optional("vertex_normals", self.vertex_normals, np.float32, (None, 3), own, len(v)),
        )
        set_(
            self,
            "vertex_colors",
            _optional("vertex_colors", self.vertex_colors, np.uint8, (None, 3), own, len(v)),
        )
        set_(self, "pose", _array("pose", self.pose, np.float64, (4, 4), own))
        set_(self, "origin", _array("origin", self.origin, np.float64, (3,), own))

    def replace(self, **changes: Any) -> Mesh:
        return dataclasses.replace(self, **changes)

    def dump(self) -> tuple[dict[str, Blob], dict[str, Any]]:
        blobs: dict[str, Blob] = {
            "vertices": self.vertices,
            "faces": self.faces,
            "pose": self.pose,
            "origin": self.origin,
        }
        for k in ("vertex_normals", "vertex_colors"):
            if getattr(self, k) is not None:
                blobs[k] = getattr(self, k)
        return blobs, {"name": self.name, "meta": dict(self.meta)}

    @classmethod
    def load(cls, blobs: Mapping[str, Blob], meta: Mapping[str, Any]) -> Mesh:
        return cls(**blobs, name=meta["name"], meta=meta["meta"])  # type: ignore[arg-type]

    def counts(self) -> dict[str, int]:
        return {"vertices": len(self.vertices), "triangles": len(self.faces)}


@dataclass(frozen=True, eq=False)
class Collection(Artifact, Generic[T]):
    """An ordered list of same-kind artefacts with unique names: the scans of a site, the objects of a
    segmented scene. A stage that takes one item runs once per item when given a collection.
    meta : JSON about the whole (e.g. what segmentation dropped, and why)."""

    kind: ClassVar[str] = "Collection"

    items: tuple[T, ...]
    item_kind: str
    meta: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "items", tuple(self.items))
        object.__setattr__(self, "meta", _json_meta(self.meta, "Collection"))
        if self.item_kind not in KINDS or self.item_kind == "Collection":
            raise ValueError(
                f"Collection.item_kind: expected one of {sorted(set(KINDS) - {'Collection'})}, got {self.item_kind!r}"
            )
        names = [getattr(it, "name", None) for it in self.items]
        for it in self.items:
            if it.kind != self.item_kind:
                raise ValueError(f"Collection of {self.item_kind}: got an item of kind {it.kind}")
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"Collection: item names must be unique, got duplicates {dup}")

    @classmethod
    def of(cls, items: Sequence[T], item_type: type[T], meta: Mapping[str, Any] | None = None) -> Collection[T]:
        return cls(items=tuple(items), item_kind=item_type.kind, meta=dict(meta or {}))

    def __len__(self) -> int:
        return len(self.items)

    def __iter__(self):
        return iter(self.items)

    @property
    def names(self) -> list[str]:
        return [it.name for it in self.items]  # type: ignore[attr-defined]

    def dump(self) -> tuple[dict[str, Blob], dict[str, Any]]:
        blobs: dict[str, Blob] = {}
        metas = []
        for i, item in enumerate(self.items):
            b, m = item.dump()
            blobs.update({f"{i}/{k}": v for k, v in b.items()})
            metas.append(m)
        out = {"item_kind": self.item_kind, "items": metas}
        return blobs, (out | {"meta": dict(self.meta)}) if self.meta else out

    @classmethod
    def load(cls, blobs: Mapping[str, Blob], meta: Mapping[str, Any]) -> Collection:
        item_cls = KINDS[meta["item_kind"]]
        per_item: list[dict[str, Blob]] = [{} for _ in meta["items"]]
        for k, v in blobs.items():
            i, _, name = k.partition("/")
            per_item[int(i)][name] = v
        items = tuple(item_cls.load(b, m) for b, m in zip(per_item, meta["items"], strict=True))
        return cls(items=items, item_kind=meta["item_kind"], meta=meta.get("meta", {}))

    def counts(self) -> dict[str, int]:
        total: dict[str, int] = {"items": len(self.items)}
        for it in self.items:
            for k, v in it.counts().items():
                total[k] = total.get(k, 0) + v
        return total


@dataclass(frozen=True, eq=False)
class Files(Artifact):
    """Finished files for the run's output folder: relative POSIX path -> content.

    The engine writes them under OUTPUT (atomically); stages that export build the bytes in memory.
    """

    kind: ClassVar[str] = "Files"

    files: Mapping[str, bytes]

    def __post_init__(self) -> None:
        for name, data in self.files.items():
            p = PurePosixPath(name)
            if p.is_absolute() or ".." in p.parts or not p.parts:
                raise ValueError(f"Files: expected a relative path inside the output folder, got {name!r}")
            if not isinstance(data, bytes | bytearray | memoryview):
                raise ValueError(f"Files[{name!r}]: expected bytes, got {type(data).__name__}")
        object.__setattr__(self, "files", {k: bytes(v) for k, v in self.files.items()})

    def dump(self) -> tuple[dict[str, Blob], dict[str, Any]]:
        names = sorted(self.files)
        return {f"f{i}": self.files[n] for i, n in enumerate(names)}, {"names": names}

    @classmethod
    def load(cls, blobs: Mapping[str, Blob], meta: Mapping[str, Any]) -> Files:
        return cls(files={n: bytes(blobs[f"f{i}"]) for i, n in enumerate(meta["names"])})

    def counts(self) -> dict[str, int]:
        return {"files": len(self.files), "bytes": sum(len(v) for v in self.files.values())}


@dataclass(frozen=True)
class ScanFile:
    """One input scan file. `name` is its path relative to the pipeline file (what users see);
    `path` is where to read it; only its file name and `sha256` enter cache keys."""

    name: str
    path: Path
    sha256: str
    size: int


@dataclass(frozen=True, eq=False)
class ScanFiles(Artifact):
    """The pipeline's `inputs`, resolved and hashed by the engine, with their declared `units`.

    Only a source stage (one that takes ScanFiles) sees them; it is the one kind of stage that reads
    files, and only these, which the engine has already hashed into its cache key."""

    kind: ClassVar[str] = "ScanFiles"

    files: tuple[ScanFile, ...]
    units: Literal["mm", "cm", "m", "in", "ft"] = "m"

    def dump(self) -> tuple[dict[str, Blob], dict[str, Any]]:
        return {}, {
            "units": self.units,
            "files": [[f.name, str(f.path), f.sha256, f.size] for f in self.files],
        }

    @classmethod
    def load(cls, blobs: Mapping[str, Blob], meta: Mapping[str, Any]) -> ScanFiles:
        files = tuple(ScanFile(n, Path(p), h, s) for n, p, h, s in meta["files"])
        return cls(files=files, units=meta["units"])

    def counts(self) -> dict[str, int]:
        return {"files": len(self.files), "bytes": sum(f.size for f in self.files)}


# The artefact kinds the cache can load back, by name.
KINDS: dict[str, type[Artifact]] = {
    "PointCloud": PointCloud,
    "Mesh": Mesh,
    "Collection": Collection,
    "Files": Files,
    "ScanFiles": ScanFiles,
}

ArtifactType = Any  # an Artifact subclass, or Collection[X] for an Artifact subclass X


def type_name(t: ArtifactType) -> str:
    """'PointCloud', 'Collection[Mesh]'."""
    if typing.get_origin(t) is Collection:
        return f"Collection[{typing.get_args(t)[0].kind}]"
    return t.kind


def is_collection(t: ArtifactType) -> bool:
    return typing.get_origin(t) is Collection or t is Collection


def item_type(t: ArtifactType) -> type[Artifact]:
    return typing.get_args(t)[0]


def connection(wants: ArtifactType, given: ArtifactType) -> Literal["direct", "map", "wrap"] | None:
    """How an output of type `given` feeds an input port of type `wants`.

    direct: same type. map: `given` is a Collection of what the port takes, so the stage runs once per
    item. wrap: the port takes a Collection and gets one item. None: incompatible.
    """
    if type_name(wants) == type_name(given):
        return "direct"
    if is_collection(given) and not is_collection(wants) and item_type(given) is wants:
        return "map"
    if is_collection(wants) and not is_collection(given) and item_type(wants) is given:
        return "wrap"
    return None


def type_of(artifact: Artifact) -> ArtifactType:
    if isinstance(artifact, Collection):
        return Collection[KINDS[artifact.item_kind]]  # type: ignore[valid-type]
    return type(artifact)

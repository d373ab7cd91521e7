"""E57 (ASTM E2807) files via pye57 / libE57.

Reading returns every scan in data3D. Writing uses libE57 directly rather than
`pye57.E57.write_scan_raw`, which stores coordinates as float32 (0.5 m steps at y ~ 5.7e6): here
coordinates are float64, so georeferenced scans survive. The file's and the scans' GUIDs are
name-based UUIDs (RFC 4122 version 5) of the content, not random ones, so writing the same scan
twice gives the same bytes.
"""

from __future__ import annotations

import hashlib
import uuid
from pathlib import Path

import numpy as np

from dtpipe.errors import BadInput
from dtpipe.io.optional import require
from dtpipe.io.poses import pose_from_quaternion, pose_or_none, quaternion_from_pose
from dtpipe.io.rawscan import RawScan

_CARTESIAN = ("cartesianX", "cartesianY", "cartesianZ")
_SPHERICAL = ("sphericalRange", "sphericalAzimuth", "sphericalElevation")
_COLOR = ("colorRed", "colorGreen", "colorBlue")


def read_e57(path: Path) -> list[RawScan]:
    """Read every scan of an E57 file, in the sensor frame, with its pose.

    Points flagged by cartesianInvalidState (or sphericalInvalidState) != 0 become NaN. Scans with
    rowIndex/columnIndex are organized: points are placed row-major in a (max row + 1, max column + 1)
    grid, pixels with no point being NaN (intensity and colour 0 there). Scans whose indices repeat
    (several returns) or fill under a quarter of the grid stay unorganized, in file order.
    """
    pye57 = require("pye57", "pye57")

    src = str(path)
    try:
        e57 = pye57.E57(src)
    except Exception as err:  # libE57 raises E57Exception / RuntimeError on anything not E57
        raise BadInput(
            src, f"not a readable E57 file: {_why(err)}", fix="check the file opens in CloudCompare"
        ) from None
    try:
        count = e57.scan_count
        scans = [_read_scan(e57, i, path, count) for i in range(count)]
    except BadInput:
        raise
    except Exception as err:  # damaged point data or XML section
        raise BadInput(src, f"cannot read E57 scan data: {_why(err)}") from None
    finally:
        e57.close()
    if not scans:
        raise BadInput(src, "the E57 file holds no scans (data3D is empty)")
    return scans


def write_e57(path: Path, scan: RawScan, name: str | None = None) -> None:
    """Write one scan: float64 cartesian x y z, [intensity], [colour], [row/column index], pose.

    Non-finite points are written as (0, 0, 0) with cartesianInvalidState = 2 (so the count, and an
    organized grid, survive). `name` defaults to `scan.name`.
    """
    pye57 = require("pye57", "pye57")

    pts = np.asarray(scan.points, dtype=np.float64)
    bad = ~np.isfinite(pts).all(axis=1)
    xyz = np.where(bad[:, None], 0.0, pts)
    fields: dict[str, np.ndarray] = dict(zip(_CARTESIAN, xyz.T, strict=True))
    if bad.any():
        fields["cartesianInvalidState"] = bad.astype(np.int8) * 2
    if scan.intensity is not None:
        fields["intensity"] = np.nan_to_num(scan.intensity.astype(np.float32))
    if scan.colors is not None:
        fields.update(zip(_COLOR, scan.colors.T, strict=True))
    if scan.grid is not None:
        index = np.arange(len(pts), dtype=np.int64)
        fields["rowIndex"], fields["columnIndex"] = index // scan.grid[1], index % scan.grid[1]
    q, t = quaternion_from_pose(scan.pose)
    name = name or scan.name
    digest = hashlib.sha256(name.encode() + np.asarray(q).tobytes() + np.asarray(t).tobytes())
    for key, values in fields.items():
        digest.update(key.encode() + np.ascontiguousarray(values).tobytes())
    guid = uuid.uuid5(_NAMESPACE, digest.hexdigest())
    with _writer(pye57)(str(path), guid) as e57:
        append_scan(e57, fields, name=name, rotation=q, translation=t)


_NAMESPACE = uuid.UUID("5f1d9a53-3f6e-4c1b-9a59-1d0c2f3e57e5")  # dtpipe's, for content-derived GUIDs


def _writer(pye57):
    """`pye57.E57` opened for writing with the file GUID given instead of a random one."""

    class Writer(pye57.E57):
        def __init__(self, path: str, guid: uuid.UUID) -> None:
            self._guid = guid
            super().__init__(path, mode="w")  # calls write_default_header

        def write_default_header(self) -> None:
            libe57 = pye57.libe57
            imf, root = self.image_file, self.image_file.root()
            imf.extensionsAdd("", libe57.E57_V1_0_URI)
            root.set("formatName", libe57.StringNode(imf, "ASTM E57 3D Imaging Data File"))
            root.set("guid", libe57.StringNode(imf, f"{{{self._guid}}}"))
            root.set("versionMajor", libe57.IntegerNode(imf, libe57.E57_FORMAT_MAJOR))
            root.set("versionMinor", libe57.IntegerNode(imf, libe57.E57_FORMAT_MINOR))
            root.set("e57LibraryVersion", libe57.StringNode(imf, libe57.E57_LIBRARY_ID))
            root.set("coordinateMetadata", libe57.StringNode(imf, ""))
            root.set("creationDateTime", _struct(imf, libe57, dateTimeValue=0.0, isAtomicClockReferenced=0))
            root.set("data3D", libe57.VectorNode(imf, True))
            root.set("images2D", libe57.VectorNode(imf, True))

    return Writer


def append_scan(e57, fields: dict[str, np.ndarray], name: str, rotation, translation) -> None:
    """Append one data3D scan to an open, writable `pye57.E57`.

    fields : {E57 point field name: (n,) array}; float64 -> double, float32 -> single precision,
      integers -> IntegerNode bounded by the data. rotation : (4,) quaternion w x y z; translation (3,).
    The scan's GUID is derived from the file's and the scan's position in it.
    """
    libe57 = require("pye57.libe57", "pye57")

    imf = e57.image_file
    node = libe57.StructureNode(imf)
    file_guid = uuid.UUID(imf.root()["guid"].value().strip("{}"))
    node.set("guid", libe57.StringNode(imf, f"{{{uuid.uuid5(file_guid, str(len(e57.data3d)))}}}"))
    node.set("name", libe57.StringNode(imf, name))
    node.set(
        "pose",
        _struct(
            imf,
            libe57,
            rotation=dict(zip("wxyz", rotation, strict=True)),
            translation=dict(zip("xyz", translation, strict=True)),
        ),
    )
    if "rowIndex" in fields:
        r, c = fields["rowIndex"], fields["columnIndex"]
        bounds = {
            "rowMinimum": r.min(),
            "rowMaximum": r.max(),
            "columnMinimum": c.min(),
            "columnMaximum": c.max(),
        }
        node.set("indexBounds", _struct(imf, libe57, **{k: int(v) for k, v in bounds.items()}))
    if "intensity" in fields and len(fields["intensity"]):
        i = fields["intensity"]
        node.set(
            "intensityLimits",
            _struct(imf, libe57, intensityMinimum=float(i.min()), intensityMaximum=float(i.max())),
        )
    if "colorRed" in fields:
        limits = {f"{c}{m}": v for c in _COLOR for m, v in (("Minimum", 0), ("Maximum", 255))}
        node.set("colorLimits", _struct(imf, libe57, **limits))

    prototype = libe57.StructureNode(imf)
    arrays = {}
    for key, values in fields.items():
        values = np.asarray(values)
        lo, hi = (values.min(), values.max()) if len(values) else (0, 0)
        if values.dtype.kind == "f":
            precision = libe57.E57_DOUBLE if values.dtype == np.float64 else libe57.E57_SINGLE
            arrays[key] = np.ascontiguousarray(
                values, dtype=np.float64 if values.dtype == np.float64 else np.float32
            )
            prototype.set(key, libe57.FloatNode(imf, float(lo), precision, float(lo), float(hi)))
        else:
            # pye57 reads a numpy int64 buffer (format 'l') as 32-bit; format 'q' is read as 64-bit.
            arrays[key] = memoryview(np.ascontiguousarray(values, dtype=np.int64)).cast("B").cast("q")
            prototype.set(key, libe57.IntegerNode(imf, int(lo), int(lo), int(hi)))
    points = libe57.CompressedVectorNode(imf, prototype, libe57.VectorNode(imf, True))
    node.set("points", points)
    e57.data3d.append(node)

    n = len(next(iter(arrays.values())))
    buffers = libe57.VectorSourceDestBuffer()
    for key, values in arrays.items():
        buffers.append(libe57.SourceDestBuffer(imf, key, values, n, True, True))
    writer = points.writer(buffers)
    try:
        if n:
            writer.write(n)
    finally:
        writer.close()


def _struct(imf, libe57, **children):
    """StructureNode of FloatNode/IntegerNode children (nested dicts -> nested structures)."""
    node = libe57.StructureNode(imf)
    for key, value in children.items():
        if isinstance(value, dict):
            child = _struct(imf, libe57, **value)
        elif isinstance(value, int):
            child = libe57.IntegerNode(imf, value)
        else:
            child = libe57.FloatNode(imf, float(value))
        node.set(key, child)
    return node


def _read_scan(e57, i: int, path: Path, count: int) -> RawScan:
    header = e57.get_header(i)
    if header.point_count:
        data = e57.read_scan_raw(i, ignore_unsupported_fields=True)
    else:  # libE57 cannot read an empty points vector: take the fields from the prototype
        data = {
            k: np.zeros(0, dtype="f8" if k.startswith(("cartesian", "spherical")) else "f4")
            for k in header.point_fields
        }
    xyz, intensity, colors = _fields(data, i, path)
    grid = None
    if "rowIndex" in data and "columnIndex" in data and len(xyz):
        rows, cols = data["rowIndex"].astype(np.int64), data["columnIndex"].astype(np.int64)
        shape = (int(rows.max()) + 1, int(cols.max()) + 1)
        flat = rows * shape[1] + cols
        if shape[0] * shape[1] <= 4 * len(xyz) and len(np.unique(flat)) == len(flat):
            grid = shape
            xyz = _scatter(xyz, flat, shape, np.nan)
            intensity = None if intensity is None else _scatter(intensity, flat, shape, 0)
            colors = None if colors is None else _scatter(colors, flat, shape, 0)
    return RawScan(points=xyz, intensity=intensity, colors=colors, pose=_pose(header),
                   name=_name(header, i, path, count), grid=grid)  # fmt: skip


def stream_e57(path: Path, chunk: int):
    """Per scan of an E57, its points as RawScans of at most `chunk` points, in file order (an
    organized scan's grid is not rebuilt: its points come as stored, NaN for invalid ones), read
    through libE57's compressed-vector reader with buffers of `chunk` records."""
    pye57 = require("pye57", "pye57")
    from pye57.e57 import SUPPORTED_POINT_FIELDS

    src = str(path)
    try:
        e57 = pye57.E57(src)
    except Exception as err:
        raise BadInput(
            src, f"not a readable E57 file: {_why(err)}", fix="check the file opens in CloudCompare"
        ) from None

    def scan(i: int, count: int):
        header = e57.get_header(i)
        name, pose = _name(header, i, path, count), _pose(header)
        fields = [f for f in header.point_fields if f in SUPPORTED_POINT_FIELDS]
        if not header.point_count:
            yield RawScan(np.zeros((0, 3)), None, None, pose, name, None)
            return
        data, buffers = e57.make_buffers(fields, min(chunk, header.point_count))
        reader = header.points.reader(buffers)
        try:
            while got := reader.read():
                xyz, intensity, colors = _fields({k: v[:got] for k, v in data.items()}, i, path)
                yield RawScan(points=xyz, intensity=intensity, colors=colors, pose=pose, name=name, grid=None)
        finally:
            reader.close()

    def scans():
        try:
            count = e57.scan_count
            if not count:
                raise BadInput(src, "the E57 file holds no scans (data3D is empty)")
            for i in range(count):
                yield _checked(src, scan(i, count))
        finally:
            e57.close()

    return scans()


def _checked(src: str, chunks):
    """The chunks of a scan, libE57's errors on damaged point data turned into BadInput."""
    while True:
        try:
            part = next(chunks, None)
        except BadInput:
            raise
        except Exception as err:
            raise BadInput(src, f"cannot read E57 scan data: {_why(err)}") from None
        if part is None:
            return
        yield part


def _name(header, i: int, path: Path, count: int) -> str:
    if header.node.isDefined("name") and header["name"].value().strip():
        return header["name"].value().strip()
    return path.stem if count == 1 else f"{path.stem}_{i}"


def _fields(data: dict[str, np.ndarray], i: int, path: Path):
    """(xyz (n, 3) float64 with NaN for invalid points, intensity or None, colours or None)."""
    if all(k in data for k in _CARTESIAN):
        xyz = np.column_stack([data[k] for k in _CARTESIAN]).astype(np.float64)
        invalid = data.get("cartesianInvalidState")
    elif all(k in data for k in _SPHERICAL):
        r, az, el = (data[k].astype(np.float64) for k in _SPHERICAL)
        xyz = np.column_stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)])
        invalid = data.get("sphericalInvalidState")
    else:
        raise BadInput(
            str(path), f"scan {i} has neither cartesian nor spherical coordinates (fields: {', '.join(data)})"
        )
    if invalid is not None:
        xyz[invalid != 0] = np.nan
    intensity = data["intensity"].astype(np.float32) if "intensity" in data else None
    colors = (
        np.column_stack([data[k] for k in _COLOR]).astype(np.uint8)
        if all(k in data for k in _COLOR)
        else None
    )
    return xyz, intensity, colors


def _why(err: BaseException) -> str:
    """First line of a libE57 message (they run over several lines of debug context)."""
    return (str(err).strip().splitlines() or [type(err).__name__])[0]


def _scatter(values: np.ndarray, flat: np.ndarray, shape: tuple[int, int], fill) -> np.ndarray:
    """Place `values` (n, ...) at row-major pixel indices `flat` (n,) of a `shape` grid."""
    out = np.full((shape[0] * shape[1], *values.shape[1:]), fill, dtype=values.dtype)
    out[flat] = values
    return out


def _pose(header) -> np.ndarray | None:
    """(4, 4) pose of a scan header, children read by name (w x y z / x y z); None if absent or identity."""
    if not header.has_pose():
        return None
    node = header["pose"]

    def values(key, names, default):
        if not node.isDefined(key):
            return default
        return [
            node[key][k].value() if node[key].isDefined(k) else d for k, d in zip(names, default, strict=True)
        ]

    q = values("rotation", "wxyz", [1.0, 0.0, 0.0, 0.0])
    t = values("translation", "xyz", [0.0, 0.0, 0.0])
    return pose_or_none(pose_from_quaternion(q, t))

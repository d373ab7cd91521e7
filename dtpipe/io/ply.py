"""PLY files, pure numpy: ascii, binary_little_endian and binary_big_endian.

Only the `vertex` element is read (x y z, optional intensity and red/green/blue); other elements
(faces, edges, ...) before or after it are skipped, so a mesh file reads as its vertices.
See https://paulbourke.net/dataformats/ply/.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from dtpipe.errors import BadInput
from dtpipe.io.rawscan import FLOAT32_TOLERANCE, RawScan, coordinate_dtype

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_FORMATS = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}
_INTENSITY = ("intensity", "scalar_intensity", "i")
_COLOR = (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue"))


def read_ply(path: Path) -> RawScan:
    """Read the vertices of a PLY file as a scan. Colours given as floats are taken as 0..1."""
    src = str(path)
    fmt, elements, body = _parse_header(path.read_bytes(), src)
    before, n, props, lower = _vertex_element(elements, src)
    if fmt == "ascii":
        v = _ascii_vertices(body, before, n, props, src)
    else:
        v = _binary_vertices(body, _FORMATS[fmt], before, n, props, src)
    return _scan(v, lower, path.stem)


def stream_ply(path: Path, chunk: int):
    """[the vertices of a binary PLY as RawScans of at most `chunk` points], read a chunk at a time;
    None for ASCII PLY and for list properties before the vertices (read whole instead)."""
    src = str(path)
    with open(path, "rb") as f:
        head = f.read(1 << 16)
        while b"end_header" not in head and len(head) < HEADER_LIMIT:
            more = f.read(1 << 16)
            if not more:
                break
            head += more
    fmt, elements, body = _parse_header(head, src)
    before, n, props, lower = _vertex_element(elements, src)
    if fmt == "ascii" or any(dt is None for _, _, eprops in before for _, dt, _ in eprops):
        return None
    order = _FORMATS[fmt]
    offset = (
        len(head)
        - len(body)
        + sum(
            count * np.dtype([(p, order + dt) for p, dt, _ in eprops]).itemsize for _, count, eprops in before
        )
    )
    dtype = np.dtype([(name, order + dt) for name, dt, _ in props])
    size = path.stat().st_size
    if size < offset + n * dtype.itemsize:
        raise BadInput(src, f"expected {offset + n * dtype.itemsize:,} bytes of binary data, file has {size:,}",
                       fix="the file is truncated")  # fmt: skip

    def chunks():
        wide = None  # 16-bit colours: decided on the first chunk, so that every chunk reads alike
        with open(path, "rb") as f:
            f.seek(offset)
            for i in range(0, max(n, 1), chunk):
                vertices = np.fromfile(f, dtype=dtype, count=min(chunk, n - i))
                scan, wide = _scan(vertices, lower, path.stem, wide, keep=True)
                yield scan

    return [chunks()]


HEADER_LIMIT = 16 << 20  # a PLY header longer than this (16 MiB of comments) is not one


def _vertex_element(elements: list, src: str):
    """The vertex element's (elements before it, count, properties, {lower-case name: name})."""
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise BadInput(src, f"no vertex element (elements: {', '.join(names) or 'none'})")
    before, (_, n, props) = elements[: names.index("vertex")], elements[names.index("vertex")]
    if any(dt is None for _, dt, _ in props):
        raise BadInput(
            src, "list property in the vertex element", fix="store per-vertex data as scalar properties"
        )
    lower = {p[0].lower(): p[0] for p in props}
    if not {"x", "y", "z"} <= set(lower):
        found = f"properties: {', '.join(lower)}" if lower else "no properties"
        raise BadInput(
            src,
            f"vertex element has no x, y, z ({found})",
            fix="re-export the scan with x, y, z vertex properties",
        )
    return before, n, props, lower


def _scan(v: np.ndarray, lower: dict[str, str], name: str, wide: bool | None = None, keep: bool = False):
    """RawScan of the structured vertex records `v` (a whole file's or a chunk's); integer colours
    are 16-bit (shifted to 8) where `wide`, or, where it is None, where a value exceeds 255.
    keep: return (scan, wide), the decision made, for the next chunk."""
    points = np.column_stack([v[lower[k]] for k in "xyz"]).astype(np.float64)
    key = next((lower[k] for k in _INTENSITY if k in lower), None)
    intensity = None if key is None else v[key].astype(np.float32)
    colors = None
    rgb = next((c for c in _COLOR if set(c) <= set(lower)), None)
    if rgb is not None:
        c = np.column_stack([v[lower[k]] for k in rgb])
        if c.dtype.kind == "f":
            c = np.rint(np.clip(c, 0.0, 1.0) * 255.0)
        else:
            wide = bool(c.size and c.max() > 255) if wide is None else wide
            if wide:  # 16-bit colours
                c = c.astype(np.int64) >> 8
        colors = np.clip(c, 0, 255).astype(np.uint8)
    scan = RawScan(points=points, intensity=intensity, colors=colors, pose=None, name=name, grid=None)
    return (scan, wide) if keep else scan


def write_ply(path: Path, scan: RawScan) -> None:
    """Write a binary_little_endian PLY with x y z [intensity] [red green blue].

    Coordinates are float32, or double where float32 would move them (georeferenced; `coordinate_dtype`).
    """
    Path(path).write_bytes(cloud_ply_bytes(scan.points, scan.intensity, scan.colors))


def cloud_ply_bytes(
    points: np.ndarray, intensity: np.ndarray | None = None, colors: np.ndarray | None = None
) -> bytes:
    """Binary little-endian PLY of a point cloud.

    points : (n, 3) float; written as float32, or double where float32 would move them by over 0.1 mm
    intensity : (n,) or None, written as float32
    colors : (n, 3) uint8 or None, written as uchar red green blue
    """
    fields = _coord_fields(points)
    if intensity is not None:
        fields.append(("intensity", "<f4"))
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    rec = np.empty(len(points), dtype=fields)
    rec["x"], rec["y"], rec["z"] = np.asarray(points).T
    if intensity is not None:
        rec["intensity"] = intensity
    if colors is not None:
        rec["red"], rec["green"], rec["blue"] = np.asarray(colors).T
    return _header(fields, len(rec)) + rec.tobytes()


def mesh_ply_bytes(
    vertices: np.ndarray,
    faces: np.ndarray,
    normals: np.ndarray | None = None,
    colors: np.ndarray | None = None,
) -> bytes:
    """Binary little-endian PLY of a triangle mesh.

    vertices : (n, 3) float; float32 where that holds them exactly, else double (a mesh's slivers,
        `dtpipe.meshes.MIN_HEIGHT` high, must keep their area)
    faces : (m, 3) int, indices into `vertices`, written as `list uchar int vertex_indices`
    normals : (n, 3) float or None, written as float nx ny nz
    colors : (n, 3) uint8 or None, written as uchar red green blue
    """
    fields = _coord_fields(vertices, tolerance=0.0)
    if normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    rec = np.empty(len(vertices), dtype=fields)
    rec["x"], rec["y"], rec["z"] = np.asarray(vertices).T
    if normals is not None:
        rec["nx"], rec["ny"], rec["nz"] = np.asarray(normals, np.float32).T
    if colors is not None:
        rec["red"], rec["green"], rec["blue"] = np.asarray(colors, np.uint8).T
    tri = np.empty(len(faces), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    tri["n"], tri["v"] = 3, faces
    face_header = [f"element face {len(tri)}", "property list uchar int vertex_indices"]
    return _header(fields, len(rec), face_header) + rec.tobytes() + tri.tobytes()


def _coord_fields(points: np.ndarray, tolerance: float = FLOAT32_TOLERANCE) -> list[tuple[str, str]]:
    coord = coordinate_dtype(points, tolerance)
    return [("x", coord), ("y", coord), ("z", coord)]


def _header(fields: list[tuple[str, str]], n: int, extra: list[str] = ()) -> bytes:
    ply_type = {"<f8": "double", "<f4": "float", "u1": "uchar"}
    lines = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    lines += [f"property {ply_type[dt]} {name}" for name, dt in fields]
    return "\n".join([*lines, *extra, "end_header\n"]).encode("ascii")


def _parse_header(raw: bytes, src: str):
    """-> (format, [(element, count, [(property, dtype or None for a list, (count, item) dtypes)])], body)."""
    if not raw.startswith(b"ply"):
        raise BadInput(src, "not a PLY file: it does not start with 'ply'")
    end = raw.find(b"end_header")
    if end < 0:
        raise BadInput(src, "not a PLY file: no end_header line")
    body_start = raw.find(b"\n", end) + 1 or len(raw)
    try:
        lines = raw[:end].decode("ascii").splitlines()[1:]
    except UnicodeDecodeError:
        raise BadInput(src, "bad PLY header: non-ASCII bytes") from None
    fmt, elements = None, []
    for number, line in enumerate(lines, start=2):
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        try:
            if words[0] == "format":
                fmt = words[1]
                if fmt not in _FORMATS:
                    raise BadInput(src, f"unknown PLY format '{fmt}'", expected=", ".join(_FORMATS))
            elif words[0] == "element":
                if int(words[2]) < 0:
                    raise ValueError
                elements.append((words[1], int(words[2]), []))
            elif words[0] == "property" and words[1] == "list":
                elements[-1][2].append((words[4], None, (_TYPES[words[2]], _TYPES[words[3]])))
            elif words[0] == "property":
                elements[-1][2].append((words[2], _TYPES[words[1]], None))
            else:
                raise ValueError
        except (IndexError, KeyError, ValueError):
            raise BadInput(src, f"bad PLY header line {number}: {line.strip()!r}") from None
    if fmt is None:
        raise BadInput(src, "bad PLY header: no format line")
    return fmt, elements, raw[body_start:]


def _ascii_vertices(body: bytes, before: list, n: int, props: list, src: str) -> np.ndarray:
    # In ASCII PLY every element instance is one line: skip the lines of the elements before vertex.
    skip = sum(count for _, count, _ in before)
    lines = body.decode("ascii", errors="replace").splitlines()[skip : skip + n]
    if len(lines) < n:
        raise BadInput(
            src, f"expected {n:,} vertex lines, file has {len(lines):,}", fix="the file is truncated"
        )
    dtype = np.dtype([(name, dt) for name, dt, _ in props])
    try:
        table = np.loadtxt(io.StringIO("\n".join(lines)), ndmin=2) if n else np.empty((0, len(props)))
    except ValueError as err:
        raise BadInput(src, f"bad ASCII vertex data: {err}") from None
    if table.shape[1] != len(props):
        raise BadInput(
            src, f"vertex lines have {table.shape[1]} values, header declares {len(props)} properties"
        )
    out = np.empty(n, dtype=dtype)
    for i, (name, _, _) in enumerate(props):
        out[name] = table[:, i]
    return out


def _binary_vertices(body: bytes, order: str, before: list, n: int, props: list, src: str) -> np.ndarray:
    offset = 0
    for name, count, eprops in before:
        if all(dt is not None for _, dt, _ in eprops):  # fixed-size records: skip in one step
            offset += count * np.dtype([(p, order + dt) for p, dt, _ in eprops]).itemsize
            continue
        for _ in range(count):  # list properties (rare before the vertices): walk record by record
            for _, dt, lst in eprops:
                if dt is not None:
                    offset += np.dtype(dt).itemsize
                    continue
                if offset + np.dtype(lst[0]).itemsize > len(body):
                    raise BadInput(
                        src, f"binary data ends inside element '{name}'", fix="the file is truncated"
                    )
                k = int(np.frombuffer(body, dtype=order + lst[0], count=1, offset=offset)[0])
                offset += np.dtype(lst[0]).itemsize + k * np.dtype(lst[1]).itemsize
    dtype = np.dtype([(name, order + dt) for name, dt, _ in props])
    need = offset + n * dtype.itemsize
    if len(body) < need:
        raise BadInput(
            src,
            f"expected {need:,} bytes of binary data, file has {len(body):,}",
            fix="the file is truncated",
        )
    return np.frombuffer(body, dtype=dtype, count=n, offset=offset)

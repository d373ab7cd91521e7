"""PCD (Point Cloud Library) files, pure numpy: DATA ascii, binary and binary_compressed.

Layout: a text header (VERSION, FIELDS, SIZE, TYPE, COUNT, WIDTH, HEIGHT, VIEWPOINT, POINTS, DATA),
then the points. `binary` is packed row-major records; `binary_compressed` is uint32 compressed size,
uint32 uncompressed size, then LZF data laid out field by field (all x, then all y, ...).
See https://pointclouds.org/documentation/tutorials/pcd_file_format.html.
"""

from __future__ import annotations

import io
import struct
from pathlib import Path

import numpy as np

from dtpipe.errors import BadInput
from dtpipe.io import lzf
from dtpipe.io.poses import pose_from_quaternion, pose_or_none, quaternion_from_pose
from dtpipe.io.rawscan import RawScan, coordinate_dtype

_DATA_MODES = ("ascii", "binary", "binary_compressed")
# (TYPE, SIZE) -> numpy dtype; PCD data is little-endian.
_TYPES = {("F", 4): "<f4", ("F", 8): "<f8"} | {(t, s): f"<{t.lower()}{s}" for t in "IU" for s in (1, 2, 4, 8)}


def read_pcd(path: Path) -> RawScan:
    """Read a PCD file. x y z are required; `intensity` and `rgb`/`rgba` are used, other fields skipped.

    Organized clouds (HEIGHT > 1) get ``grid=(HEIGHT, WIDTH)`` and keep their NaN pixels.
    A non-identity VIEWPOINT (tx ty tz qw qx qy qz) becomes `pose`.
    """
    src = str(path)
    header, body = _split_header(path.read_bytes(), src)
    fields = _fields(header, src)
    width, height, n = _size(header, src)

    cols = _read_body(header["DATA"][0].lower(), body, fields, n, src)
    return _scan(cols, _viewpoint(header, src), path.stem, (height, width) if height > 1 else None, src)


def _scan(cols: dict[str, np.ndarray], pose, name: str, grid, src: str) -> RawScan:
    """RawScan of the fields {name: (n, count) array} of a whole file or a chunk of one."""
    points = np.column_stack([cols[k][:, 0] for k in "xyz"]).astype(np.float64)
    intensity = cols["intensity"][:, 0].astype(np.float32) if "intensity" in cols else None
    rgb = cols.get("rgb", cols.get("rgba"))
    colors = None if rgb is None else _unpack_rgb(np.ascontiguousarray(rgb[:, 0]), src)
    return RawScan(points=points, intensity=intensity, colors=colors, pose=pose, name=name, grid=grid)


def stream_pcd(path: Path, chunk: int):
    """[a binary PCD's points as RawScans of at most `chunk` points], read a chunk at a time;
    None for ascii and binary_compressed PCD (read whole instead: LZF is one block)."""
    src = str(path)
    with open(path, "rb") as f:
        head = f.read(1 << 16)
        while not _has_data_line(head) and len(head) < HEADER_LIMIT:
            more = f.read(1 << 16)
            if not more:
                break
            head += more
    header, body = _split_header(head, src)
    if header["DATA"][0].lower() != "binary":
        return None
    fields = _fields(header, src)
    width, height, n = _size(header, src)
    rec = np.dtype([(name, dt, (count,)) for name, dt, count in fields])
    offset, size = len(head) - len(body), path.stat().st_size
    if size < offset + n * rec.itemsize:
        raise BadInput(src, f"expected {n * rec.itemsize:,} bytes of binary data, file has {size - offset:,}",
                       fix="the file is truncated")  # fmt: skip
    pose = _viewpoint(header, src)

    def chunks():
        with open(path, "rb") as f:
            f.seek(offset)
            for i in range(0, max(n, 1), chunk):
                part = np.fromfile(f, dtype=rec, count=min(chunk, n - i))
                yield _scan({name: part[name] for name, _, _ in fields}, pose, path.stem, None, src)

    return [chunks()]


HEADER_LIMIT = 16 << 20  # a PCD header longer than this is not one


def _has_data_line(head: bytes) -> bool:
    at = head.find(b"DATA") if head.startswith(b"DATA") else head.find(b"\nDATA")
    return at >= 0 and head.find(b"\n", at + 1) >= 0


def write_pcd(path: Path, scan: RawScan, data: str = "binary") -> None:
    """Write x y z [intensity] [rgb] as PCD with DATA `data` (ascii | binary | binary_compressed).

    Coordinates are float32, or float64 where float32 would move them by over 0.1 mm (georeferenced). rgb is packed
    0x00RRGGBB in a float32 field as PCL does (written as the uint32 integer in ascii, like PCL).
    VIEWPOINT comes from `scan.pose` (identity when None); WIDTH/HEIGHT from `scan.grid`.
    """
    if data not in _DATA_MODES:
        raise ValueError(f"data must be one of {_DATA_MODES}, got {data!r}")
    pts = scan.points
    n = len(pts)
    coord = coordinate_dtype(pts)
    fields = [("x", coord), ("y", coord), ("z", coord)]
    if scan.intensity is not None:
        fields.append(("intensity", "<f4"))
    if scan.colors is not None:
        fields.append(("rgb", "<f4"))
    rec = np.empty(n, dtype=fields)
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if scan.intensity is not None:
        rec["intensity"] = scan.intensity
    if scan.colors is not None:
        c = scan.colors.astype(np.uint32)
        rec["rgb"] = ((c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]).view(np.float32)

    height, width = scan.grid if scan.grid is not None else (1, n)
    q, t = quaternion_from_pose(scan.pose)
    header = "\n".join(
        [
            "# .PCD v0.7 - Point Cloud Data file format",
            "VERSION 0.7",
            "FIELDS " + " ".join(name for name, _ in fields),
            "SIZE " + " ".join(dt[-1] for _, dt in fields),
            "TYPE " + " ".join("F" for _ in fields),
            "COUNT " + " ".join("1" for _ in fields),
            f"WIDTH {width}",
            f"HEIGHT {height}",
            "VIEWPOINT " + " ".join(f"{v:.17g}" for v in (*t, *q)),
            f"POINTS {n}",
            f"DATA {data}\n",
        ]
    ).encode("ascii")

    if data == "binary":
        payload = rec.tobytes()
    elif data == "binary_compressed":
        raw = b"".join(rec[name].tobytes() for name, _ in fields)  # column-major
        comp = lzf.compress(raw) if raw else b""
        payload = struct.pack("<II", len(comp), len(raw)) + comp
    else:
        table = np.column_stack([rec[name].astype(np.float64) for name, _ in fields])
        fmt = ["%.17g" if dt == "<f8" else "%.9g" for _, dt in fields]
        if scan.colors is not None:
            table[:, -1] = rec["rgb"].view(np.uint32)
            fmt[-1] = "%d"
        buf = io.StringIO()
        np.savetxt(buf, table, fmt=fmt)
        payload = buf.getvalue().encode("ascii")
    Path(path).write_bytes(header + payload)


def _split_header(raw: bytes, src: str) -> tuple[dict[str, list[str]], bytes]:
    """Header as {KEY: [values]} and the bytes after the DATA line."""
    header: dict[str, list[str]] = {}
    pos = 0
    while pos < len(raw):
        end = raw.find(b"\n", pos)
        end = len(raw) if end < 0 else end
        try:
            line = raw[pos:end].decode("ascii").strip()
        except UnicodeDecodeError:
            raise BadInput(src, "not a PCD file: non-text bytes in the header before the DATA line") from None
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
        if key.upper() == "DATA":
            if not values:
                raise BadInput(
                    src, "bad header: DATA without a mode", expected="ascii, binary or binary_compressed"
                )
            return header, raw[pos:]
    raise BadInput(src, "not a PCD file: no DATA line in the header")


def _size(header: dict, src: str) -> tuple[int, int, int]:
    """(WIDTH, HEIGHT, POINTS) of a header, checked to agree."""
    width = _int(header, "WIDTH", src, default=None)
    height = _int(header, "HEIGHT", src, default=1)
    n = _int(header, "POINTS", src, default=width * height)
    if min(width, height, n) < 0 or width * height != n:
        raise BadInput(src, f"bad header: WIDTH {width} x HEIGHT {height} != POINTS {n}")
    return width, height, n


def _int(header: dict, key: str, src: str, default: int | None) -> int:
    if key not in header:
        if default is None:
            raise BadInput(src, f"bad header: no {key} line")
        return default
    try:
        (value,) = header[key]
        return int(value)
    except ValueError:
        raise BadInput(src, f"bad header: {key} {' '.join(header[key])!r} is not one integer") from None


def _fields(header: dict, src: str) -> list[tuple[str, str, int]]:
    """[(unique name, numpy dtype, count)] in file order; padding `_` fields get unique names."""
    names = header.get("FIELDS")
    if not names:
        raise BadInput(src, "bad header: no FIELDS line")
    sizes, types = header.get("SIZE", []), header.get("TYPE", [])
    counts = header.get("COUNT", ["1"] * len(names))
    if not len(names) == len(sizes) == len(types) == len(counts):
        raise BadInput(
            src,
            f"bad header: {len(names)} FIELDS but {len(sizes)} SIZE, {len(types)} TYPE, {len(counts)} COUNT",
        )
    out = []
    for i, (name, size, typ, count) in enumerate(zip(names, sizes, types, counts, strict=True)):
        dtype = _TYPES.get((typ.upper(), int(size) if size.isdigit() else -1))
        if dtype is None:
            raise BadInput(
                src,
                f"bad header: field '{name}' has TYPE {typ} SIZE {size}",
                expected="F 4/8, I or U 1/2/4/8",
            )
        if not count.isdigit() or int(count) < 1:
            raise BadInput(src, f"bad header: field '{name}' has COUNT {count!r}")
        unique = name if names.index(name) == i else f"{name}#{i}"
        out.append((unique, dtype, int(count)))
    if not {"x", "y", "z"} <= set(names):
        raise BadInput(src, f"no x, y, z fields (FIELDS {' '.join(names)})", expected="FIELDS x y z ...")
    return out


def _read_body(mode: str, body: bytes, fields: list, n: int, src: str) -> dict[str, np.ndarray]:
    """{field name: (n, count) array in the field's type}."""
    rec = np.dtype([(name, dt, (count,)) for name, dt, count in fields])  # packed, no alignment
    if mode == "binary":
        need = n * rec.itemsize
        if len(body) < need:
            raise BadInput(
                src,
                f"expected {need:,} bytes of binary data, file has {len(body):,}",
                fix="the file is truncated",
            )
        arr = np.frombuffer(body, dtype=rec, count=n)
        return {name: arr[name] for name, _, _ in fields}  # each (n, count)

    if mode == "binary_compressed":
        if len(body) < 8:
            raise BadInput(src, f"expected 8 bytes of compressed-size header, file has {len(body):,}")
        csize, usize = struct.unpack("<II", body[:8])
        if usize != n * rec.itemsize:
            raise BadInput(
                src,
                f"uncompressed size {usize:,} bytes in the file, "
                f"{n:,} points x {rec.itemsize} bytes need {n * rec.itemsize:,}",
            )
        if len(body) - 8 < csize:
            raise BadInput(
                src,
                f"expected {csize:,} bytes of compressed data, file has {len(body) - 8:,}",
                fix="the file is truncated",
            )
        raw = b""
        if usize:
            try:
                raw = lzf.decompress(body[8 : 8 + csize], usize)
            except ValueError as e:
                raise BadInput(src, f"corrupt LZF data in binary_compressed PCD ({e})") from None
        out, offset = {}, 0
        for name, dt, count in fields:  # column-major: all of field 0, then all of field 1, ...
            out[name] = np.frombuffer(raw, dtype=dt, count=n * count, offset=offset).reshape(n, count)
            offset += n * count * np.dtype(dt).itemsize
        return out

    if mode == "ascii":
        width = sum(count for _, _, count in fields)
        table = np.empty((0, width))
        if n:
            try:
                table = np.loadtxt(io.StringIO(body.decode("ascii", errors="replace")), ndmin=2, comments="#")
            except ValueError as err:
                raise BadInput(src, f"bad ASCII point data: {err}") from None
        if table.shape[0] < n or (n and table.shape[1] != width):
            raise BadInput(
                src,
                f"expected {n:,} rows of {width} values in ASCII data, "
                f"found {table.shape[0]:,} rows of {table.shape[1]}",
            )
        out, col = {}, 0
        for name, dt, count in fields:
            vals = table[:n, col : col + count]
            col += count
            out[name] = _ascii_rgb(vals) if name in ("rgb", "rgba") and dt == "<f4" else vals.astype(dt)
        return out

    raise BadInput(src, f"unknown DATA '{mode}'", expected="ascii, binary or binary_compressed")


def _ascii_rgb(vals: np.ndarray) -> np.ndarray:
    """Packed float rgb read from text -> float32 with the packed bits.

    PCL writes a float rgb field as its uint32 bit pattern (an integer); other writers print the
    float itself. A packed 0x00RRGGBB float is tiny, never a whole number above 0, so whole numbers
    in [0, 2**32) are taken as bit patterns and everything else as the float.
    """
    whole = np.isfinite(vals) & (vals == np.floor(vals)) & (vals >= 0) & (vals < 2**32)
    bits = np.where(whole, vals, 0).astype(np.uint32)
    floats = np.where(whole, 0, vals).astype(np.float32).view(np.uint32)
    return np.where(whole, bits, floats).view(np.float32)


def _unpack_rgb(packed: np.ndarray, src: str) -> np.ndarray:
    """(n,) rgb/rgba packed as float32 or integer 0x(AA)RRGGBB -> (n, 3) uint8."""
    if packed.dtype.itemsize != 4:
        raise BadInput(
            src, f"rgb field of {packed.dtype.itemsize} bytes", expected="a 4-byte packed rgb field"
        )
    u = np.ascontiguousarray(packed).view(np.uint32)
    return np.column_stack([(u >> 16) & 255, (u >> 8) & 255, u & 255]).astype(np.uint8)


def _viewpoint(header: dict, src: str) -> np.ndarray | None:
    if "VIEWPOINT" not in header:
        return None
    try:
        tx, ty, tz, qw, qx, qy, qz = (float(v) for v in header["VIEWPOINT"])
    except ValueError:
        raise BadInput(
            src, f"bad header: VIEWPOINT {' '.join(header['VIEWPOINT'])!r}", expected="tx ty tz qw qx qy qz"
        ) from None
    q = np.array([qw, qx, qy, qz])
    if not np.isfinite(q).all() or np.linalg.norm(q) < 1e-12:
        return None
    return pose_or_none(pose_from_quaternion(q, [tx, ty, tz]))

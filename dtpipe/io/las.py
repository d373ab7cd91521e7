"""LAS / LAZ files via laspy (LAZ through the lazrs backend)."""

from __future__ import annotations

import struct
from datetime import date
from pathlib import Path

import numpy as np

from dtpipe.errors import BadInput
from dtpipe.io.optional import require
from dtpipe.io.rawscan import RawScan


def read_las(path: Path) -> RawScan:
    """Read scaled x y z (float64), intensity (uint16 as float32, unchanged) and RGB when present.

    16-bit colours are reduced to 8 bits (>> 8) when any channel exceeds 255.
    """
    laspy = require("laspy", "'laspy[lazrs]'")

    _check_header(path)
    try:
        las = laspy.read(path)
    except (KeyboardInterrupt, SystemExit):
        raise
    except BaseException as err:  # LaspyException, ValueError, ...; lazrs panics are BaseExceptions
        raise _unreadable(path, err) from None
    return _scan(las, path.stem)


def _scan(points, name: str, wide: bool | None = None, keep: bool = False):
    """RawScan of laspy points (a whole file's or a chunk's). RGB is 16-bit (shifted to 8) where
    `wide`, or, where it is None, where a channel exceeds 255; keep: return (scan, wide)."""
    xyz = np.column_stack([np.asarray(points.x), np.asarray(points.y), np.asarray(points.z)]).astype(
        np.float64
    )
    colors = None
    if {"red", "green", "blue"} <= set(points.point_format.dimension_names):
        c = np.column_stack([np.asarray(points.red), np.asarray(points.green), np.asarray(points.blue)])
        wide = bool(c.size and c.max() > 255) if wide is None else wide
        colors = (c >> 8 if wide else c).astype(np.uint8)
    scan = RawScan(points=xyz, intensity=np.asarray(points.intensity).astype(np.float32), colors=colors,
                   pose=None, name=name, grid=None)  # fmt: skip
    return (scan, wide) if keep else scan


def stream_las(path: Path, chunk: int):
    """[the points of a LAS/LAZ as RawScans of at most `chunk` points], by laspy's chunk iterator
    (LAZ decompressed a chunk at a time). 16-bit colour is decided on the first chunk."""
    laspy = require("laspy", "'laspy[lazrs]'")

    _check_header(path)
    try:
        reader = laspy.open(path)
    except (KeyboardInterrupt, SystemExit):
        raise
    except BaseException as err:
        raise _unreadable(path, err) from None

    def chunks():
        wide, empty = None, True
        with reader:
            try:
                for points in reader.chunk_iterator(chunk):
                    scan, wide = _scan(points, path.stem, wide, keep=True)
                    empty = False
                    yield scan
            except (KeyboardInterrupt, SystemExit, GeneratorExit):
                raise
            except BaseException as err:
                raise _unreadable(path, err) from None
            if empty:  # a file of no points is still one (empty) scan, as read_las gives
                yield RawScan(np.zeros((0, 3)), np.zeros(0, np.float32), None, None, path.stem, None)

    return [chunks()]


def _unreadable(path: Path, err: BaseException) -> BadInput:
    first = (str(err).strip().splitlines() or [type(err).__name__])[0]
    return BadInput(
        str(path), f"not a readable LAS/LAZ file: {first}", fix="check the file with `pdal info` or lasinfo"
    )


def write_las(path: Path, scan: RawScan, created: date | None = None) -> None:
    """Write LAS 1.2 (LAZ when the suffix is .laz), point format 2 with RGB or 0 without.

    Coordinates are stored at 0.1 mm (coarser only when the extent exceeds what int32 can hold),
    offset at the floor of the minimum. Non-finite points are dropped: LAS cannot store NaN.
    Intensity is rounded and clipped to uint16; intensities normalised to 0..1 (as in E57) are
    first scaled to 0..65535, as the LAS specification asks. `created` is the header's creation
    date (default today); pass a fixed one for reproducible bytes.
    """
    laspy = require("laspy", "'laspy[lazrs]'")

    keep = np.isfinite(scan.points).all(axis=1)
    pts = scan.points[keep]
    header = laspy.LasHeader(point_format=2 if scan.colors is not None else 0, version="1.2")
    lo = np.floor(pts.min(axis=0)) if len(pts) else np.zeros(3)
    extent = float((pts.max(axis=0) - lo).max()) if len(pts) else 0.0
    scale = 1e-4
    while extent / scale > 2**31 - 2:
        scale *= 10
    header.offsets, header.scales = lo, np.full(3, scale)
    header.creation_date = created or date.today()
    las = laspy.LasData(header)
    las.x, las.y, las.z = pts[:, 0], pts[:, 1], pts[:, 2]
    if scan.intensity is not None:
        inten = scan.intensity[keep].astype(np.float64)
        if inten.size and np.nanmax(inten) <= 1.0 and (inten != np.floor(inten)).any():
            inten = inten * 65535.0
        las.intensity = np.clip(np.rint(np.nan_to_num(inten)), 0, 65535).astype(np.uint16)
    if scan.colors is not None:
        c = scan.colors[keep].astype(np.uint16) * 257  # 8 -> 16 bit, 255 -> 65535
        las.red, las.green, las.blue = c[:, 0], c[:, 1], c[:, 2]
    las.write(str(path))  # laspy picks LAZ compression from the .laz suffix


def _check_header(path: Path) -> None:
    """Reject what laspy / lazrs would choke on: no LASF signature, or counts the file cannot hold.

    laspy reads `number_of_vlrs` records without checking the file length (a damaged count loops for
    hours), and lazrs trusts the LAZ chunk size and chunk table (a damaged one aborts the process
    trying to allocate tens of GB). These checks read a few hundred bytes.
    """
    src, size = str(path), path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(375)
        if not head.startswith(b"LASF"):
            raise BadInput(src, "not a LAS/LAZ file: no LASF signature", fix="check the file is LAS or LAZ")
        if len(head) < 227:
            raise BadInput(
                src, f"LAS header needs 227 bytes, file has {len(head)}", fix="the file is truncated"
            )
        minor = head[25]
        header_size, point_offset, n_vlrs = struct.unpack_from("<HII", head, 94)
        if header_size + 54 * n_vlrs > min(point_offset, size):  # a VLR header alone is 54 bytes
            raise BadInput(
                src, f"bad LAS header: {n_vlrs:,} VLRs cannot fit before the points at byte {point_offset:,}"
            )
        if minor >= 4 and len(head) >= 247:
            evlr_start, n_evlrs = struct.unpack_from("<QI", head, 235)
            if n_evlrs and evlr_start + 60 * n_evlrs > size:  # an EVLR header is 60 bytes
                raise BadInput(src, f"bad LAS header: {n_evlrs:,} extended VLRs do not fit in {size:,} bytes")
        if head[104] & 0x80:  # compressed point format id: LAZ
            f.seek(header_size)
            _check_laz(src, f, f.read(point_offset - header_size), n_vlrs, point_offset, size, head)
            return
    (record_length,) = struct.unpack_from("<H", head, 105)
    need = point_offset + _point_count(head) * record_length
    if need > size:
        raise BadInput(
            src,
            f"expected {need:,} bytes (header and points), file has {size:,}",
            fix="the file is truncated",
        )


def _check_laz(src: str, f, vlrs: bytes, n_vlrs: int, point_offset: int, size: int, head: bytes) -> None:
    laszip, pos = None, 0
    for _ in range(n_vlrs):  # VLR: u16 reserved, 16 s user id, u16 record id, u16 length, 32 s text, data
        if pos + 54 > len(vlrs):
            break
        user = vlrs[pos + 2 : pos + 18].rstrip(b"\0")
        record, length = struct.unpack_from("<HH", vlrs, pos + 18)
        if user == b"laszip encoded" and record == 22204:
            laszip = vlrs[pos + 54 : pos + 54 + length]
        pos += 54 + length
    if laszip is None or len(laszip) < 34:
        raise BadInput(src, "LAZ file without a valid laszip VLR", fix="the file is truncated or corrupt")
    # laszip VLR: ... u32 chunk size at 12 (0xFFFFFFFF: variable), u16 item count at 32, 6-byte items
    (chunk_size,) = struct.unpack_from("<I", laszip, 12)
    (n_items,) = struct.unpack_from("<H", laszip, 32)
    n_items = min(n_items, (len(laszip) - 34) // 6)
    item_bytes = sum(struct.unpack_from("<H", laszip, 36 + 6 * i)[0] for i in range(n_items))
    n_points = _point_count(head)
    if item_bytes != struct.unpack_from("<H", head, 105)[0] or (
        chunk_size != 0xFFFFFFFF and chunk_size > max(n_points, 5_000_000)
    ):
        raise BadInput(src, f"damaged laszip VLR (chunk size {chunk_size:,}, {item_bytes} bytes a point)")
    # The points start with the int64 offset of the chunk table (-1: none), which starts with
    # uint32 version and uint32 number of chunks.
    f.seek(point_offset)
    raw = f.read(8)
    table = struct.unpack("<q", raw)[0] if len(raw) == 8 else 0
    chunks = 0
    if point_offset + 8 <= table <= size - 8:
        f.seek(table)
        chunks = struct.unpack("<II", f.read(8))[1]
    elif table != -1:
        chunks = -1
    if not 0 <= chunks <= min(size, n_points):
        raise BadInput(src, "damaged LAZ chunk table", fix="the file is truncated or corrupt")


def _point_count(head: bytes) -> int:
    """Number of points in a LAS header (the 64-bit field of LAS 1.4 when it is larger)."""
    (legacy,) = struct.unpack_from("<I", head, 107)
    if head[25] >= 4 and len(head) >= 255:
        return max(legacy, struct.unpack_from("<Q", head, 247)[0])
    return legacy

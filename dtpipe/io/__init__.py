"""Scan-file readers and writers: PLY, PCD, XYZ/PTS/TXT/CSV, LAS/LAZ, E57 and LiDAR recordings (MCAP, ROS bags).

`read_scans(path)` and `write_scan(path, scan)` dispatch on the lower-case suffix through `SUFFIXES`,
an explicit table of (module, reader, writer) names. `stream_scans(path, chunk)` reads a file a
chunk of points at a time, through the format's streaming reader where `STREAMS` names one (LAS/LAZ
by laspy's chunk iterator, E57 by libE57's reader, binary PLY and PCD by plain reads), else by
slicing the whole read. The format modules are imported only when a file of their type is read or
written, and they import laspy / pye57 / lzf inside the functions that need them, so
`import dtpipe.io` costs numpy only. What the format modules share lives beside them: `RawScan`
(`rawscan`), poses as quaternions (`poses`) and `require` for an optional dependency (`optional`);
this module re-exports them.

Every file that cannot be read raises `dtpipe.errors.BadInput` naming the file.
"""

from __future__ import annotations

import importlib
import struct
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from dtpipe.errors import BadInput
from dtpipe.io.optional import require
from dtpipe.io.poses import pose_from_quaternion, pose_or_none, quaternion_from_pose
from dtpipe.io.rawscan import RawScan, chunks, coordinate_dtype

__all__ = [
    "SUFFIXES",
    "RawScan",
    "coordinate_dtype",
    "count_points",
    "is_bag_folder",
    "is_recording",
    "pose_from_quaternion",
    "pose_or_none",
    "quaternion_from_pose",
    "STREAMS",
    "read_scans",
    "require",
    "stream_scans",
    "write_scan",
]


# suffix -> (module in dtpipe.io, reader, writer). Readers take a Path and return a RawScan or,
# for E57, a list of them; writers take (path, scan, **options).
SUFFIXES: dict[str, tuple[str, str, str]] = {
    ".ply": ("ply", "read_ply", "write_ply"),
    ".pcd": ("pcd", "read_pcd", "write_pcd"),
    ".xyz": ("text", "read_text", "write_text"),
    ".pts": ("text", "read_text", "write_text"),
    ".txt": ("text", "read_text", "write_text"),
    ".csv": ("text", "read_text", "write_text"),
    ".las": ("las", "read_las", "write_las"),
    ".laz": ("las", "read_las", "write_las"),
    ".e57": ("e57", "read_e57", "write_e57"),
    ".mcap": ("recording", "read_recording", "write_mcap"),
    ".bag": ("recording", "read_recording", "write_ros1"),
}
# Recordings (the suffixes above whose module is "recording", and ROS 2 bag folders) hold many
# frames of a moving LiDAR on topics; their readers take the topic to read (`dtpipe.io.recording`).


# suffix -> (module in dtpipe.io, streaming reader): readers that hold at most a chunk of points
# in memory. A streaming reader takes (Path, chunk) and yields, per scan, an iterator of RawScans of
# at most `chunk` points; it may hand a file it cannot stream (ASCII, compressed) back to the whole
# read by returning None before yielding anything.
STREAMS: dict[str, tuple[str, str]] = {
    ".ply": ("ply", "stream_ply"),
    ".pcd": ("pcd", "stream_pcd"),
    ".las": ("las", "stream_las"),
    ".laz": ("las", "stream_las"),
    ".e57": ("e57", "stream_e57"),
}
CHUNK_POINTS = 2_000_000  # a chunk's points: 48 MB of float64 coordinates


def is_bag_folder(path: Path) -> bool:
    """A ROS 2 bag: a folder with a metadata.yaml (one input, read as one recording)."""
    return path.is_dir() and (path / "metadata.yaml").is_file()


def is_recording(path: Path) -> bool:
    """An MCAP file, a ROS 1 bag or a ROS 2 bag folder."""
    return SUFFIXES.get(path.suffix.lower(), ("",))[0] == "recording" or is_bag_folder(path)


def _lookup(path: Path, which: int):
    if which == 1 and is_bag_folder(path):
        return importlib.import_module("dtpipe.io.recording").read_recording
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise BadInput(
            str(path),
            f"unsupported file type '{suffix or path.name}'",
            expected="one of " + ", ".join(SUFFIXES) + " or a ROS 2 bag folder",
            fix="convert to PLY, PCD, LAS/LAZ, E57 or XYZ",
        )
    module = importlib.import_module(f"dtpipe.io.{SUFFIXES[suffix][0]}")
    return getattr(module, SUFFIXES[suffix][which])


def read_scans(path: str | Path, topic: str | None = None) -> list[RawScan]:
    """Read every scan in `path`. E57 files may hold several scans, recordings (MCAP, ROS bags) a
    scan per frame of `topic` (None: their only point-cloud topic); other formats hold one.

    Raises `BadInput` for a missing, empty, unsupported or malformed file.
    """
    path = Path(path)
    reader = _lookup(path, 1)
    recording = is_recording(path)
    if not path.is_file() and not (recording and path.is_dir()):
        raise BadInput(str(path), "no such file", fix="check the path")
    if path.is_file() and path.stat().st_size == 0:
        raise BadInput(str(path), "empty file (0 bytes)")
    try:
        # NaN pixels, signalling NaNs in damaged data; numpy's "no data" warnings: the reader says more
        with np.errstate(invalid="ignore", over="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            out = reader(path, topic) if recording else reader(path)
    except BadInput:
        raise
    except (ValueError, IndexError, KeyError, OverflowError, struct.error, UnicodeDecodeError) as err:
        # Safety net: the readers check what they can, but a malformed file must never escape as a
        # raw parser traceback.
        raise BadInput(str(path), f"cannot parse file: {type(err).__name__}: {err}") from err
    return out if isinstance(out, list) else [out]


def _guarded(path: Path, read):
    """Call `read()` turning what a malformed file raises into BadInput naming it (as read_scans)."""
    try:
        with np.errstate(invalid="ignore", over="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return read()
    except BadInput:
        raise
    except (ValueError, IndexError, KeyError, OverflowError, struct.error, UnicodeDecodeError) as err:
        raise BadInput(str(path), f"cannot parse file: {type(err).__name__}: {err}") from err


def stream_scans(
    path: str | Path, chunk: int = CHUNK_POINTS, topic: str | None = None
) -> Iterator[Iterator[RawScan]]:
    """Every scan in `path`, each as an iterator of RawScans of at most `chunk` points in file order
    (same name and pose; grid None once a scan is split). Exhaust each scan's iterator before
    asking for the next scan. The same points as `read_scans`, in the same order, but for an
    organized E57 scan: its points as stored, not placed in its grid (the same valid points). A
    recording streams one frame of `topic` at a time.

    Raises `BadInput` for a missing, empty, unsupported or malformed file, while reading.
    """
    path = Path(path)
    _lookup(path, 1)  # an unsupported suffix fails here, as in read_scans
    if is_recording(path) and (path.is_dir() or (path.is_file() and path.stat().st_size)):
        from dtpipe.io.recording import stream_recording

        frames = _guarded(path, lambda: stream_recording(path, chunk, topic))
        for frame in _guarded_iter(path, frames):
            yield _guarded_iter(path, frame)
        return
    suffix = path.suffix.lower()
    if suffix in STREAMS and path.is_file() and path.stat().st_size:
        module, name = STREAMS[suffix]
        streamer = getattr(importlib.import_module(f"dtpipe.io.{module}"), name)
        scans = _guarded(path, lambda: streamer(path, chunk))
        if scans is not None:
            for scan in _guarded_iter(path, iter(scans)):
                yield _guarded_iter(path, scan)
            return
    for scan in read_scans(path):
        yield chunks(scan, chunk)


def _guarded_iter(path: Path, chunks: Iterator[RawScan]) -> Iterator[RawScan]:
    while True:
        part = _guarded(path, lambda: next(chunks, None))
        if part is None:
            return
        yield part


def count_points(path: str | Path) -> int | None:
    """The points `path` holds, from its header alone (PLY, PCD, LAS/LAZ, E57), or None where the
    header does not say (text, recordings) or cannot be read (the read itself will say why)."""
    import re

    path = Path(path)
    suffix = path.suffix.lower()
    try:
        if suffix in (".ply", ".pcd"):
            with open(path, "rb") as f:
                head = f.read(65536).decode("latin-1")
            pattern = r"^element vertex (\d+)" if suffix == ".ply" else r"^POINTS (\d+)"
            found = re.search(pattern, head, re.MULTILINE)
            return int(found.group(1)) if found else None
        if suffix in (".las", ".laz"):
            laspy = require("laspy", "'laspy[lazrs]'")
            with laspy.open(path) as f:
                return int(f.header.point_count)
        if suffix == ".e57":
            pye57 = require("pye57", "pye57")
            e57 = pye57.E57(str(path))
            try:
                return sum(int(e57.get_header(i).point_count) for i in range(e57.scan_count))
            finally:
                e57.close()
    except Exception:  # noqa: BLE001 (an estimate only: the reader reports a damaged file)
        return None
    return None


def write_scan(path: str | Path, scan: RawScan, **options) -> None:
    """Write `scan` to `path` in the format its suffix names; `options` go to the format's writer.

    e.g. ``write_scan("a.pcd", scan, data="binary_compressed")``.
    """
    path = Path(path)
    _lookup(path, 2)(path, scan, **options)

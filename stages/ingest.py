"""Read the pipeline's scan files into metric clouds: PLY, PCD, XYZ/PTS/TXT/CSV, LAS/LAZ, E57 and recordings.

Every scan of every file becomes one cloud (an E57 may hold several), with its intensity and colour
when the file has them and the scanner pose the file records. A mobile LiDAR recording (an MCAP
file, a ROS 2 bag folder or a ROS 1 bag: `dtpipe.io.recording`) gives one cloud per frame of
`topic`, in the order of their time stamps, with the stamp in the cloud's `meta["time"]` (seconds);
`register` then chains them with kiss-icp. Coordinates are converted from the
pipeline's `units` to metres. Georeferenced coordinates (say 500000, 5700000) are re-centred on one
local origin for the whole site, in float64, before anything becomes float32; the offset travels
with the data and export puts it back. NaN and infinite points (the empty pixels of organised
clouds) are dropped and counted.

Files are read a chunk of points at a time (`dtpipe.io.stream_scans`), and `voxel` and `max_points`
thin each scan while it streams, so that what ingest holds is bounded by what it keeps, not by the
files: a 40M-point station read with `voxel: 0.01` never holds more than its kept points and one
chunk. Kept points are the scan's own returns, in float64 until the site's origin is taken off.
Thinning keeps one point of each surface patch but every lone stray (an outlier has a voxel to
itself), so `drop_strays` drops a voxel's single return when the voxels around it hold no surface,
out to the range where the scan's rays are close enough to tell (`_Voxels.strays`): on a
300M-point site the strays had grown to a fog that denoise could not clear.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import Annotated, Literal

import numpy as np
from pydantic import Field

from dtpipe import progress
from dtpipe.artifacts import Collection, PointCloud, ScanFiles
from dtpipe.errors import BadInput
from dtpipe.stage import In, StageConfig

VERSION = 4
TAKES = (In(ScanFiles, "files"),)
GIVES = Collection[PointCloud]

UNIT_METRES = {"mm": 0.001, "cm": 0.01, "m": 1.0, "in": 0.0254, "ft": 0.3048}
RECENTRE_ABOVE = 1000.0  # metres; float32 resolves 0.06 mm at 1 km and 0.5 m at 5,700 km

log = logging.getLogger(__name__)


class Config(StageConfig):
    recenter: Literal["auto", "always", "never"] = Field(
        "auto",
        description="Shift the site to a local origin: auto (when a coordinate exceeds 1 km), always, never.",
    )
    sensor_at_origin: bool = Field(
        True,
        description="When a file records no scanner pose, assume the scanner stood at its origin (false for merged, pre-registered clouds).",
    )
    min_points: int = Field(1, ge=1, description="Fail on a scan with fewer valid points than this.")
    voxel: Annotated[float, Field(gt=0)] | Literal["auto"] | None = Field(
        None,
        description="Keep one point per cube of this size (m) of each scan, the first the scan returned, while reading it; auto: 2 cm in files of more than 2 million points (dense TLS stations), every point of smaller ones; null keeps every point.",
    )
    drop_strays: bool = Field(
        True,
        description="With voxel, for a scan seen from its scanner: drop a point that was the only return in its cube with none in the 26 cubes around it, out to the range where the scan's rays are half a cube apart, or none there with several, out to an eighth (outliers, mixed pixels: thinning would otherwise keep them all).",
    )
    max_points: int | None = Field(
        None,
        ge=1,
        description="Keep at most this many points of each scan (after voxel), drawn evenly at random while reading; null: no cap.",
    )
    seed: int = Field(0, description="Seed of the max_points draw.")
    topic: str | None = Field(
        None,
        description="Recordings (MCAP, ROS 2 bag folders, ROS 1 bags): the point-cloud topic to read; null: the only one there is.",
    )


KEPT_PER_POINT = 56  # bytes a kept point costs at ingest's peak (float64 while read, float32 given)
CHUNK_BYTES = 100  # bytes per point of the chunk being read


def memory(inputs: tuple[ScanFiles], config: Config) -> tuple[int, str, str]:
    """Bytes at the peak, from the files' headers: every point kept (no voxel or max_points), at
    most max_points of each scan, or, for a file thinned by voxel (whose yield no header tells; auto
    by its count), one chunk."""
    from dtpipe.io import CHUNK_POINTS

    (files,) = inputs
    known = [_points_in(f) for f in files.files]
    points = sum(known)
    chunk = min(CHUNK_POINTS, max(known, default=0)) * CHUNK_BYTES
    kept = 0
    for f, n in zip(files.files, known, strict=True):
        if _voxel_for(config, f, n) is not None:
            continue
        kept += n if config.max_points is None else min(n, config.max_points)  # several scans: at most
    return (kept * KEPT_PER_POINT + chunk, f"{points:,} points in {len(files.files)} file(s)",
            "set ingest.voxel (e.g. 0.01) or ingest.max_points to thin each scan while it is read")  # fmt: skip


# drop_strays: out to the range where a scan's rays are a voxel / ANY_NEIGHBOUR apart, a surface,
# however grazed, leaves a return in a voxel beside each of its returns; out to a voxel /
# SEVERAL_NEIGHBOUR, a voxel beside each with several returns
ANY_NEIGHBOUR, SEVERAL_NEIGHBOUR = 2.0, 8.0
STEP_SAMPLE = 1_000_000  # returns of a scan's first chunk that measure its angular step
VOXEL_BITS = 21  # per axis in a packed voxel key: a scan may span 2^21 voxels (21 km at 1 cm)
AUTO_ABOVE, AUTO_VOXEL = 2_000_000, 0.02  # voxel auto: files of more points are thinned at 2 cm


def _points_in(f) -> int:
    """Points in a scan file (a `ScanFile`), from its header; a text file's, its size / 12."""
    from dtpipe.io import count_points

    n = count_points(f.path)
    return n if n is not None else f.size // 12


def _voxel_for(config: Config, f, points: int | None = None) -> float | None:
    """The voxel the file `f` (of `points` points; None: counted from its header when needed) is
    thinned at (m), or None to keep every point. Auto thins big files, not a recording's frames
    (kiss-icp keeps its own voxel map)."""
    from dtpipe.io import is_recording

    if config.voxel != "auto":
        return config.voxel
    points = _points_in(f) if points is None else points
    return AUTO_VOXEL if points > AUTO_ABOVE and not is_recording(f.path) else None


def run(inputs: tuple[ScanFiles], config: Config) -> Collection[PointCloud]:
    from dtpipe.io import is_recording

    (files,) = inputs
    scale = UNIT_METRES[files.units]
    if config.topic is not None and not any(is_recording(f.path) for f in files.files):
        raise BadInput("ingest.topic", f"set to {config.topic!r}, but no input is a recording (MCAP or ROS bag)",
                       fix="remove ingest.topic, or add the recording to the inputs")  # fmt: skip
    raw = _read_all(files, scale, config)
    origin = _site_origin(raw, scale, config)
    clouds, names = [], set()
    for fname, s in raw:
        clouds.append(_cloud(fname, s, origin, scale, config, names))
    if origin.any():
        log.info("re-centred on local origin %s m", origin.tolist())
    return Collection.of(clouds, PointCloud)


def _read_all(files: ScanFiles, scale: float, config: Config) -> list[tuple[str, _Kept]]:
    """(file name, what ingest keeps of the scan) for every scan of every file, a recording's frames
    in the order they were taken."""
    from dtpipe.io import stream_scans

    raw: list[tuple[str, _Kept]] = []
    for f in progress.track(files.files, note="reading"):
        voxel = _voxel_for(config, f)
        if config.voxel == "auto" and voxel is not None:
            log.info(
                "%s: more than %s points: thinned at %g m (ingest.voxel auto)",
                f.name,
                f"{AUTO_ABOVE:,}",
                voxel,
            )
        scans = [_read(chunks, scale, config, voxel, seed=(config.seed, len(raw), k), source=f.name)
                 for k, chunks in enumerate(stream_scans(f.path, topic=config.topic))]  # fmt: skip
        if all(s.time is not None for s in scans):  # a recording's frames in the order they were taken
            scans.sort(key=lambda s: s.time)
        raw += [(f.name, s) for s in scans]
    return raw


def _site_origin(raw: list[tuple[str, _Kept]], scale: float, config: Config) -> np.ndarray:
    """One origin (3,) for the site, from the scanner positions or the data, rounded to whole
    metres; zero unless `recenter` asks for it (auto: coordinates past RECENTRE_ABOVE)."""
    anchors = []
    for _, s in raw:
        if s.pose is not None:
            anchors.append(s.pose[:3, 3] * scale)
        elif len(s.points):
            anchors.append(np.median(s.points[:: max(1, len(s.points) // 10000)], axis=0))
    anchor = np.median(np.array(anchors), axis=0) if anchors else np.zeros(3)
    big = bool(np.abs(anchor).max() > RECENTRE_ABOVE) if anchors else False
    origin = (
        np.round(anchor)
        if (config.recenter == "always" or (config.recenter == "auto" and big))
        else np.zeros(3)
    )
    if config.recenter == "never" and big:
        log.warning(
            "coordinates reach %.0f m but recenter is 'never': float32 keeps only ~%.2f m there",
            np.abs(anchor).max(),
            np.abs(anchor).max() * 2**-23,
        )
    return origin


def _cloud(
    fname: str, s: _Kept, origin: np.ndarray, scale: float, config: Config, names: set[str]
) -> PointCloud:
    """The PointCloud of scan `s` of file `fname`, relative to the site's `origin`, named uniquely
    among `names` (which it joins); its pose from the file, else identity with the scanner at the
    origin (sensor_at_origin) or unknown."""
    pts, dropped = s.points, s.dropped
    if len(pts) < config.min_points:
        raise BadInput(
            fname,
            f"scan '{s.name}' has {len(pts)} valid points ({dropped} NaN/Inf dropped)",
            expected=f">= {config.min_points}",
            fix="check the file, or lower ingest.min_points",
        )
    if s.pose is not None:
        pose = s.pose.copy()
        pose[:3, 3] = pose[:3, 3] * scale - origin
        sensors, local = np.eye(4)[None], pts
    else:
        pose, local = np.eye(4), pts - origin
        sensors = np.eye(4)[None].copy() if config.sensor_at_origin else np.zeros((0, 4, 4))
        if config.sensor_at_origin:
            sensors[0, :3, 3] = -origin
    name = s.name
    i = 2
    while name in names:
        name, i = f"{s.name}_{i}", i + 1
    names.add(name)
    thinned = f" of {s.read:,} read" if s.read - dropped != len(pts) else ""
    thinned += f", {s.strays:,} lone returns dropped" if s.strays else ""
    log.info("%s: scan '%s', %s points%s%s", fname, name, f"{len(pts):,}", thinned,
             f" ({dropped:,} NaN/Inf dropped)" if dropped else "")  # fmt: skip
    return PointCloud(
        points=local.astype(np.float32),
        intensity=s.intensity,
        colors=s.colors,
        sensors=sensors,
        sensor_names=(name,) * len(sensors),
        pose=pose,
        origin=origin,
        name=name,
        pose_source="file" if s.pose is not None else "unknown",
        meta={} if s.time is None else {"time": s.time},
    )


@dataclass(frozen=True)
class _Kept:
    """What ingest keeps of one scan, in scan order: finite points in metres (float64, the scan's
    frame), their attributes and, for max_points, each point's random draw, with the file's pose
    (file units), how many points were read and how many were not finite."""

    name: str
    pose: np.ndarray | None
    points: np.ndarray  # (n, 3) float64
    intensity: np.ndarray | None  # (n,) float32
    colors: np.ndarray | None  # (n, 3) uint8
    key: np.ndarray | None = None  # (n,) float64 draw in [0, 1), for max_points
    time: float | None = None  # a recording's frame: when it was taken, seconds
    read: int = 0
    dropped: int = 0
    strays: int = 0  # lone returns dropped (voxel with drop_strays)

    def take(self, index: np.ndarray) -> _Kept:
        pick = lambda a: None if a is None else a[index]  # noqa: E731
        return replace(self, points=self.points[index], intensity=pick(self.intensity), colors=pick(self.colors),
                       key=pick(self.key))  # fmt: skip

    @staticmethod
    def join(parts: list[_Kept]) -> _Kept:
        if len(parts) == 1:
            return parts[0]

        def cat(k: str) -> np.ndarray | None:
            return None if getattr(parts[0], k) is None else np.concatenate([getattr(p, k) for p in parts])

        return replace(parts[0], points=cat("points"), intensity=cat("intensity"), colors=cat("colors"),
                       key=cat("key"))  # fmt: skip

    def thin(self, max_points: int | None) -> _Kept:
        """The max_points points with the smallest draws (`key`), in scan order."""
        if max_points is None or self.key is None or len(self.key) <= max_points:
            return self
        return self.take(np.sort(np.argpartition(self.key, max_points - 1)[:max_points]))


def _read(
    chunks, scale: float, config: Config, voxel: float | None, seed: tuple[int, ...], source: str
) -> _Kept:
    """One scan, streamed: each chunk's finite points kept, thinned to the first point of each
    `voxel` (m; None: none), or to max_points, as it goes. Holds what is kept (and for max_points
    alone at most twice that, between thinnings), the voxels seen (9 bytes each) and a chunk."""
    draw = np.random.default_rng(list(seed))
    voxels = _Voxels(voxel, source) if voxel else None
    parts: list[_Kept] = []
    held = after_thinning = read = dropped = 0
    step = None  # the scan's angular step (radians), for drop_strays
    for raw in chunks:
        seen_from = config.drop_strays and (raw.pose is not None or config.sensor_at_origin)
        ok = np.isfinite(raw.points).all(axis=1)
        part = _Kept(raw.name, raw.pose, raw.points[ok] * scale, None if raw.intensity is None else raw.intensity[ok],
                     None if raw.colors is None else raw.colors[ok], time=raw.time)  # fmt: skip
        read, dropped = read + len(ok), dropped + int((~ok).sum())
        if voxels is not None:
            if step is None and seen_from and len(part.points) > 1:
                step = _angular_step(part.points[:STEP_SAMPLE])
            part = part.take(voxels.first(part.points, raw.name))
        elif config.max_points is not None:
            part = replace(part, key=draw.random(len(part.points))).thin(config.max_points)
        parts.append(part)
        held += len(part.points)
        if part.key is not None and held > 2 * after_thinning + len(ok):  # max_points: thin what is held
            parts = [_Kept.join(parts).thin(config.max_points)]
            held = after_thinning = len(parts[0].points)
    kept = _Kept.join(parts)
    if voxels is not None and step is not None and len(kept.points):
        stray = voxels.strays(kept.points, step)
        kept = replace(kept.take(np.flatnonzero(~stray)), strays=int(stray.sum()))
    if config.max_points is not None:
        if voxels is not None:  # the cap over what the voxels kept
            kept = replace(kept, key=draw.random(len(kept.points)))
        kept = kept.thin(config.max_points)
    return replace(kept, key=None, read=read, dropped=dropped)


# Packed-key steps to the 26 voxels around one (an axis's borrow at the grid's edge only ever
# finds a voxel that is not a neighbour, which keeps a point that might have gone).
_NEIGHBOURS = [
    (dx << (2 * VOXEL_BITS)) + (dy << VOXEL_BITS) + dz
    for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1) if dx or dy or dz
]  # fmt: skip


def _angular_step(points: np.ndarray) -> float | None:
    """A scan's angular step (radians) from points (n, 3) around its scanner at the origin: the
    median angle between consecutive returns, which a scanner writes ray after ray (returns in
    another order give a larger step: fewer points are tested). None when no two differ."""
    d = points / np.maximum(np.linalg.norm(points, axis=1, keepdims=True), 1e-12)
    gap = np.linalg.norm(np.diff(d, axis=0), axis=1)
    gap = gap[gap > 0]
    return float(np.median(gap)) if len(gap) else None


class _Voxels:
    """The voxels of one scan seen so far: which of a chunk's points is the first of its voxel, and
    how many returns each voxel has had (1, or 2 for more). A voxel's key is floor(p / size) per
    axis, relative to the scan's first voxel, VOXEL_BITS bits each, packed in one int64; the keys
    seen are held sorted (9 bytes a voxel with its count)."""

    def __init__(self, size: float, source: str) -> None:
        self.size, self.source, self.origin = size, source, None
        self.seen = np.zeros(0, np.int64)
        self.count = np.zeros(0, np.uint8)

    def first(self, points: np.ndarray, scan: str) -> np.ndarray:
        """(m,) sorted indices of the points whose voxel no earlier point (this chunk's or before) held."""
        key = self._keys(points, scan)
        unique, first, n = np.unique(key, return_index=True, return_counts=True)
        n = np.minimum(n, 2).astype(np.uint8)
        at = np.searchsorted(self.seen, unique)
        new = (
            self.seen[np.minimum(at, len(self.seen) - 1)] != unique
            if len(self.seen)
            else np.ones(len(unique), bool)
        )
        self.count[at[~new]] = 2  # seen before, and again now
        self.seen = np.insert(self.seen, at[new], unique[new])
        self.count = np.insert(self.count, at[new], n[new])
        return np.sort(first[new])

    def strays(self, points: np.ndarray, step: float) -> np.ndarray:
        """Which kept points (n, 3), each the first of its voxel, are strays -> bool (n,), for a scan
        whose rays are `step` radians apart from its scanner at the points' origin: the only
        return in their voxel with no return in the 26 voxels around it, out to the range where
        the rays are half a voxel apart, or with none there holding several, out to where they are
        an eighth of one. There a surface, however grazed, leaves returns beside its returns (and
        close in, several in each voxel); an outlier or a mixed pixel has none, or a fog of lone
        ones near the scanner, where strays are densest. Farther out every point counts."""
        key = self._keys(points, "")
        lone = self.count[np.searchsorted(self.seen, key)] == 1
        r = np.linalg.norm(points, axis=1)
        at = np.flatnonzero(lone & (r * step * ANY_NEIGHBOUR <= self.size))
        near_any, near_several = np.zeros(len(at), bool), np.zeros(len(at), bool)
        for offset in _NEIGHBOURS:
            q = key[at] + offset
            j = np.minimum(np.searchsorted(self.seen, q), len(self.seen) - 1)
            hit = self.seen[j] == q
            near_any |= hit
            near_several |= hit & (self.count[j] >= 2)
        close = r[at] * step * SEVERAL_NEIGHBOUR <= self.size
        stray = np.zeros(len(key), bool)
        stray[at[~near_any | (~near_several & close)]] = True
        return stray

    def _keys(self, points: np.ndarray, scan: str) -> np.ndarray:
        cell = np.floor(points / self.size).astype(np.int64)
        if self.origin is None and len(cell):
            self.origin = cell[0]
        half = 1 << (VOXEL_BITS - 1)
        d = cell - (self.origin if self.origin is not None else 0) + half
        if len(d) and (d.min() < 0 or d.max() >= 2 * half):
            raise BadInput(self.source, f"scan '{scan}' spans more than {2 * half:,} voxels of ingest.voxel "
                           f"{self.size} m along an axis", fix="raise ingest.voxel")  # fmt: skip
        return (d[:, 0] << (2 * VOXEL_BITS)) | (d[:, 1] << VOXEL_BITS) | d[:, 2]

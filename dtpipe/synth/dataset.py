"""Synthetic workshop data sets on disk: scans plus the ground truth they were made from.

`write_scene(out, spec)` makes a workshop (`scene.make_workshop`) and scans it, either with a
terrestrial scanner from stations (`scene.stations_for`, `scanner.scan`) or with a mobile LiDAR
walked round the equipment (`lidar.walk_path`, `lidar.sweep`), and writes::

    out/station_<i>.<format>         one scan per station, points in the scanner's frame; PCD and E57
    (or out/frame_<k>.<format>)      record the scanner pose (VIEWPOINT / pose), LAS, LAZ and PLY cannot,
                                     so a pipeline must register those from the points alone. Mobile
                                     frames are motion-compensated to the pose at the frame's start
                                     (as a driver with IMU deskewing delivers them)
    out/truth/<object id>.ply        every true mesh (equipment, floor, walls) in the world frame
    out/truth/station_<i>.labels.npy (n,) int32 per scan point, in file order: index into
                                     truth.json "objects", -1 floor/wall, -2 injected outlier, -3 mixed pixel
    out/truth.json                   written last: the spec, the scanner and noise model, station (frame)
                                     poses, the mobile trajectory, each object's id, class, source, pose
                                     and mesh (see TRUTH_FORMAT)

Everything is deterministic in `spec`: the same spec writes the same bytes (E57 GUIDs are derived
from content, LAS dates are fixed). Each file is written under a temporary name and renamed, and
truth.json comes last, so a folder with a truth.json is complete.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from datetime import date
from pathlib import Path

import numpy as np

from dtpipe.synth.library import MeshFile
from dtpipe.synth.lidar import MobileLidar
from dtpipe.synth.scanner import MIXED, OUTLIER, STRUCTURE, TLS, Noise, Scan, scan
from dtpipe.synth.scene import Scene, make_workshop, stations_for

TRUTH_FORMAT = 1
FORMATS = ("pcd", "e57", "las", "laz", "ply", "mcap", "ros2", "bag")
# mobile only: every frame in one recording on RECORDING_TOPIC (`dtpipe.io.recording`), named
# walk_<k:06d> as the reader names them; "ros2" is a ROS 2 bag folder
RECORDINGS = {"mcap": "walk.mcap", "ros2": "walk", "bag": "walk.bag"}
RECORDING_TOPIC = "/lidar/points"
SCANNERS = ("tls", "mobile")
POSE_FORMATS = ("pcd", "e57")  # formats that record the scanner pose
LAS_DATE = date(2000, 1, 1)  # fixed LAS creation date: reproducible bytes
LABELS = {str(STRUCTURE): "floor or wall", str(OUTLIER): "injected outlier", str(MIXED): "mixed pixel"}


@dataclass(frozen=True)
class SceneSpec:
    """Everything that defines a generated workshop; `write_scene` is a function of it alone.

    objects : number of procedural objects (kinds cycle through `kinds`, or are random when empty)
    meshes : CAD meshes placed after the procedural objects (`library.load_meshes`)
    room : (x, y) interior in metres, or None to size the room from the equipment's footprints
    near_wall : this many objects stand square to a wall, 0.3-0.7 m from it (`scene.make_workshop`)
    scanner : "tls" (`stations` scans with `tls`) or "mobile" (`lidar` walked at `speed` m/s;
        `frames` revolutions, None for one loop of the path)
    """

    seed: int = 0
    stations: int = 3
    objects: int = 5
    kinds: tuple[str, ...] = ()
    meshes: tuple[MeshFile, ...] = ()
    room: tuple[float, float] | None = None
    margin: float = 0.6
    near_wall: int = 0
    tls: TLS = TLS()
    noise: Noise = field(default_factory=Noise)
    format: str = "pcd"
    scanner: str = "tls"
    lidar: MobileLidar = MobileLidar()
    frames: int | None = None
    speed: float = 1.4

    def __post_init__(self) -> None:
        if self.scanner not in SCANNERS:
            raise ValueError(f"scanner must be one of {', '.join(SCANNERS)}, got {self.scanner!r}")
        if self.frames is not None and self.frames < 1:
            raise ValueError(f"frames must be None or >= 1, got {self.frames}")
        if self.format not in FORMATS:
            raise ValueError(f"format must be one of {', '.join(FORMATS)}, got {self.format!r}")
        if self.format in RECORDINGS and self.scanner != "mobile":
            raise ValueError(f"format {self.format!r} is a LiDAR recording: it needs scanner 'mobile'")
        if self.stations < 1 or self.objects < 0:
            raise ValueError(f"need stations >= 1 and objects >= 0, got {self.stations}, {self.objects}")
        if self.objects + len(self.meshes) == 0:
            raise ValueError("a scene needs at least one object: set objects > 0 or give meshes")
        if not 0 <= self.near_wall <= self.objects + len(self.meshes):
            raise ValueError(f"near_wall must be 0..{self.objects + len(self.meshes)} (the objects), got {self.near_wall}")


def _room_for(spec: SceneSpec, scene_try: int) -> tuple[float, float]:
    """A room with about 3x the equipment's expanded footprint area, aspect 1.4, growing 15% a try."""
    if spec.room is not None:
        return spec.room
    # Footprints of the procedural kinds are up to ~2.5 x 1.8 m; CAD meshes are measured.
    sides = [(2.0 + spec.margin) ** 2] * spec.objects
    longest = 2.5
    for m in spec.meshes:
        ext = m.part.vertices.max(0) - m.part.vertices.min(0)
        sides.append((ext[0] + spec.margin) * (ext[1] + spec.margin))
        longest = max(longest, float(ext[:2].max()))
    area = 3.0 * sum(sides) * 1.15 ** (2 * scene_try)
    x = max(math.sqrt(area * 1.4), longest + 2 * spec.margin + 2.0, 6.0)
    y = max(area / x, 5.0)
    return round(x, 1), round(y, 1)


def make_scene(spec: SceneSpec, tries: int = 8) -> tuple[Scene, np.ndarray]:
    """The workshop and its station poses (k, 4, 4) for `spec` (for a mobile scanner, none: (0, 4, 4)).
    An automatic room grows until everything fits; a given room that cannot hold the equipment
    raises ValueError."""
    for i in range(tries if spec.room is None else 1):
        size = _room_for(spec, i)
        try:
            scene = make_workshop(spec.seed, n_objects=spec.objects, size=size, kinds=spec.kinds or None,
                                  meshes=[m.part for m in spec.meshes], margin=spec.margin,
                                  near_wall=spec.near_wall)  # fmt: skip
            if spec.scanner == "mobile":
                return scene, np.zeros((0, 4, 4))
            return scene, stations_for(scene, spec.stations, spec.seed)
        except ValueError:
            if spec.room is not None or i == tries - 1:
                raise
    raise AssertionError("unreachable")


def _write(path: Path, writer: Callable[[Path], None]) -> None:
    """Write through a temporary name in the same folder, then rename."""
    tmp = path.with_name(f".tmp-{path.name}")  # keeps the suffix, which picks the writer
    writer(tmp)
    os.replace(tmp, path)


def _captures(
    scene: Scene, poses: np.ndarray, spec: SceneSpec
) -> tuple[Iterator[tuple[str, Scan]], int, dict]:
    """The scans to write, named and made one by one, how many, and the scanner's description."""
    if spec.scanner == "tls":
        scans = ((f"station_{i + 1}", scan(scene, pose, tls=spec.tls, noise=spec.noise, seed=spec.seed * 1000 + i))
                 for i, pose in enumerate(poses))  # fmt: skip
        return scans, len(poses), {"type": "tls", **_plain(spec.tls)}
    from dtpipe.synth.lidar import deskew, sweep, walk_path

    path = walk_path(scene, spec.seed, speed=spec.speed)
    frames = sweep(scene, path, lidar=spec.lidar, noise=spec.noise, seed=spec.seed, frames=spec.frames)
    described = {"type": "mobile", **_plain(spec.lidar), "speed": spec.speed, "deskewed": True,
                 "trajectory": path.waypoints.tolist()}  # fmt: skip
    name = "walk_{:06d}" if spec.format in RECORDINGS else "frame_{:04d}"
    return ((name.format(k + 1), deskew(f, path)) for k, f in enumerate(frames)), len(frames), described


def _clear(out: Path) -> None:
    """Remove what an earlier `write_scene` into `out` wrote, so no stale scan is globbed with new ones."""
    (out / "truth.json").unlink(missing_ok=True)  # first: the folder is incomplete until it is rewritten
    for p in out.glob("*"):
        stem, _, suffix = p.name.partition(".")
        if suffix in FORMATS and re.fullmatch(r"(station_\d+|frame_\d{4})", stem):
            p.unlink()
        elif p.name in RECORDINGS.values() and p.is_dir():
            shutil.rmtree(p)
        elif p.name in RECORDINGS.values():
            p.unlink()
    for p in (out / "truth").glob("*"):
        if p.name.endswith((".ply", ".labels.npy")):
            p.unlink()


def _plain(config) -> dict:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(config).items()}


def write_scene(out: str | Path, spec: SceneSpec, progress: Callable[[int, int], None] | None = None) -> dict:
    """Generate `spec` into `out` (created if needed); returns the truth.json content.

    progress : optional callable(done, total) after each scan written.
    """
    from dtpipe import __version__
    from dtpipe.io import RawScan, write_scan
    from dtpipe.io.ply import mesh_ply_bytes

    out = Path(out)
    scene, poses = make_scene(spec)  # first: a spec that does not fit changes nothing on disk
    _clear(out)
    (out / "truth").mkdir(parents=True, exist_ok=True)
    n_procedural = spec.objects

    objects = []
    for i, o in enumerate(scene.objects):
        mesh = f"truth/{o.id}.ply"
        _write(out / mesh, lambda p, o=o: p.write_bytes(mesh_ply_bytes(o.vertices, o.faces)))
        src = {"source": "procedural"}
        if i >= n_procedural:
            m = spec.meshes[i - n_procedural]
            src = {"source": "mesh", "file": m.path.name, "sha256": m.sha256}
        objects.append({
            "id": o.id, "class": o.cls, **src, "mesh": mesh, "pose": o.pose.tolist(),
            "bounds": [o.vertices.min(0).tolist(), o.vertices.max(0).tolist()],
            "reflectivity": o.reflectivity,
        })  # fmt: skip
    structure = []
    for o in scene.structure:
        mesh = f"truth/{o.id}.ply"
        _write(out / mesh, lambda p, o=o: p.write_bytes(mesh_ply_bytes(o.vertices, o.faces)))
        structure.append({"id": o.id, "class": o.cls, "mesh": mesh})

    stations = []
    options = {
        "pcd": {"data": "binary_compressed"},
        "las": {"created": LAS_DATE},
        "laz": {"created": LAS_DATE},
    }
    captures, total, scanner = _captures(scene, poses, spec)
    recording = RECORDINGS.get(spec.format)

    def written():
        """Each scan as a RawScan, once its labels and station entry are written."""
        for i, (name, s) in enumerate(captures):
            file = recording or f"{name}.{spec.format}"
            labels = f"truth/{name}.labels.npy"
            _write(out / labels, lambda p, s=s: np.save(p, s.object_index.astype(np.int32)))
            codes, counts = np.unique(s.object_index, return_counts=True)
            tally = dict(zip(codes.tolist(), counts.tolist(), strict=True))
            stations.append({
                "name": name, "file": file, "pose": s.pose.tolist(), "pose_in_file": spec.format in POSE_FORMATS,
                "rays": s.rays, "points": len(s.points), "labels": labels,
                "counts": {"objects": sum(v for k, v in tally.items() if k >= 0), "structure": tally.get(STRUCTURE, 0),
                           "outliers": tally.get(OUTLIER, 0), "mixed": tally.get(MIXED, 0)},
            })  # fmt: skip
            yield RawScan(points=s.points, intensity=s.intensity, colors=None, name=name, grid=None,
                          pose=s.pose if spec.format in POSE_FORMATS else None,
                          time=i / spec.lidar.rotation_hz if recording else None)  # fmt: skip
            if progress:
                progress(i + 1, total)

    if recording:
        from dtpipe.io.recording import write_recording

        write_recording(out / recording, written(), topic=RECORDING_TOPIC)  # itself through a temporary name
    else:
        for raw in written():
            file = f"{raw.name}.{spec.format}"
            _write(out / file, lambda p, raw=raw: write_scan(p, raw, **options.get(spec.format, {})))

    truth = {
        "format": TRUTH_FORMAT,
        "generator": f"dtpipe {__version__} synth scene",
        "units": "m",
        "frame": "world: metres, Z up, the floor's top at z = 0",
        "spec": {
            "seed": spec.seed, "stations": spec.stations, "objects": spec.objects, "kinds": list(spec.kinds),
            "meshes": [m.path.name for m in spec.meshes], "room": list(spec.room) if spec.room else "auto",
            "margin": spec.margin, "near_wall": spec.near_wall, "format": spec.format, "scanner": spec.scanner, "frames": spec.frames,
        },
        "room": {"bounds": scene.bounds.tolist(), "structure": structure},
        "scanner": scanner,
        "noise": asdict(spec.noise),
        "labels": {**LABELS, ">= 0": "index into objects"},
        "stations": stations,
        "objects": objects,
    }  # fmt: skip
    _write(out / "truth.json", lambda p: p.write_text(json.dumps(truth, indent=1) + "\n"))
    return truth


def read_truth(path: str | Path) -> dict:
    """truth.json as a dict, checked for the fields `dtpipe eval` needs; paths stay relative to it."""
    from dtpipe.errors import BadInput

    path = Path(path)
    if not path.is_file():
        raise BadInput(str(path), "no such file", fix="pass the truth.json that `dtpipe synth scene` wrote")
    try:
        truth = json.loads(path.read_text())
    except ValueError as err:
        raise BadInput(str(path), f"not JSON: {err}") from None
    missing = [k for k in ("format", "stations", "objects", "room") if k not in truth]
    if missing or truth.get("format") != TRUTH_FORMAT:
        raise BadInput(str(path), f"not a dtpipe truth file (missing {missing}, format {truth.get('format')})",
                       expected=f"truth format {TRUTH_FORMAT} from `dtpipe synth scene`")  # fmt: skip
    return truth

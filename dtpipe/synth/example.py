"""The shipped example: a small procedural workshop scanned from three stations.

    python -m dtpipe.synth.example examples/scans

writes `station_<i>.pcd` (binary_compressed; points in the scanner's frame, the station pose in the
PCD VIEWPOINT), which `examples/workshop.yaml` reads. Generation is deterministic: the committed
files are what this module writes, and a test checks that it still writes them.
"""

from __future__ import annotations

import sys
from pathlib import Path

SEED = 7
N_OBJECTS = 5
ROOM = (10.0, 7.0)
STATIONS = 3
RESOLUTION_DEG = 0.7  # coarser than a real TLS, to keep the committed scans small


def scans():
    """The example's scans as `dtpipe.io.RawScan`s, one per station."""
    import numpy as np

    from dtpipe.io import RawScan
    from dtpipe.synth.scanner import TLS, scan
    from dtpipe.synth.scene import make_workshop, stations_for

    scene = make_workshop(SEED, n_objects=N_OBJECTS, size=ROOM)
    tls = TLS(h_res_deg=RESOLUTION_DEG, v_res_deg=RESOLUTION_DEG, max_range=25.0)
    out = []
    for i, pose in enumerate(stations_for(scene, STATIONS, SEED)):
        s = scan(scene, pose, tls=tls, seed=SEED * 100 + i)
        out.append(
            RawScan(
                points=s.points,
                intensity=s.intensity,
                colors=None,
                pose=np.asarray(pose),
                name=f"station_{i + 1}",
                grid=None,
            )
        )
    return out


def write(folder: Path) -> list[Path]:
    """Write the example's scans into `folder`; returns their paths."""
    from dtpipe.io import write_scan

    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for s in scans():
        path = folder / f"{s.name}.pcd"
        write_scan(path, s, data="binary_compressed")
        paths.append(path)
    return paths


if __name__ == "__main__":
    for p in write(Path(sys.argv[1] if len(sys.argv) > 1 else "examples/scans")):
        print(p)  # noqa: T201

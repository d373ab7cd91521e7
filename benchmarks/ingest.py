"""Streaming ingest, by hand: peak memory and time of the ingest stage against the file's size.

    python benchmarks/ingest.py [--points 3e6,6e6,12e6,24e6] [--format ply] [--voxel 0.05] [--work DIR]

Writes one synthetic scan per size (a TLS-like station: points on the walls, floor and ceiling of a
20 x 15 x 5 m room, denser near the scanner), then runs ingest on it in a fresh process, with and
without `voxel`, and prints wall time, peak RSS and points kept. With streaming, peak memory with a
voxel stays flat as the file grows; without one it grows with the points kept.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

CHILD = """
import json, sys, time
from pathlib import Path
from dtpipe import registry
from dtpipe.artifacts import ScanFile, ScanFiles
from dtpipe.config import validated
path, params = Path(sys.argv[1]), json.loads(sys.argv[2])
stage = registry.get("ingest")
files = ScanFiles(files=(ScanFile(path.name, path, "0", path.stat().st_size),), units="m")
t = time.perf_counter()
(cloud,) = stage.run((files,), validated(stage.config, params))
hwm = next(int(ln.split()[1]) for ln in open("/proc/self/status") if ln.startswith("VmHWM"))
print(json.dumps({"seconds": time.perf_counter() - t, "kept": len(cloud), "peak_mb": hwm / 1024}))
"""
# VmHWM, not ru_maxrss: Linux carries ru_maxrss over fork and exec from the parent's high-water mark


def station(n: int, seed: int = 0):
    """(n, 3) float64: returns of a scanner at the middle of a 20 x 15 x 5 m room (rays evenly over
    the sphere, each to the first wall, floor or ceiling), with intensity."""
    import numpy as np

    from dtpipe.io import RawScan

    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    half = np.array([10.0, 7.5, 2.5])
    t = np.min(np.abs(half / np.where(np.abs(d) < 1e-9, 1e-9, d)), axis=1)
    points = d * t[:, None] + rng.normal(scale=0.002, size=(n, 3))
    return RawScan(points, rng.random(n).astype(np.float32), None, None, "station", None)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", default="3e6,6e6,12e6,24e6")
    ap.add_argument("--format", default="ply", choices=["ply", "pcd", "las", "laz", "e57"])
    ap.add_argument("--voxel", type=float, default=0.05)
    ap.add_argument("--work", type=Path)
    a = ap.parse_args()
    from dtpipe.io import write_scan

    work = a.work or Path(tempfile.mkdtemp(prefix="dtpipe-ingest-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    print(f"## ingest of one {a.format.upper()} station ({work})\n")
    print(
        "| points in the file | file MB | voxel | kept | seconds | peak RSS MB |\n|---|---|---|---|---|---|"
    )
    for n in (int(float(x)) for x in a.points.split(",")):
        path = work / f"station_{n}.{a.format}"
        if not path.is_file():
            write_scan(path, station(n))
        for voxel in (None, a.voxel):
            params = {"voxel": voxel} if voxel else {}
            out = subprocess.run([sys.executable, "-c", CHILD, str(path), json.dumps(params)], check=True,
                                 capture_output=True, text=True).stdout  # fmt: skip
            r = json.loads(out.strip().splitlines()[-1])
            print(f"| {n:,} | {path.stat().st_size / 1e6:.0f} | {voxel or '-'} | {r['kept']:,} | "
                  f"{r['seconds']:.1f} | {r['peak_mb']:.0f} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()

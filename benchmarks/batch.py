"""Batch benchmarks, run by hand (`python benchmarks/batch.py`); not tests.

24 small scan folders (`dtpipe synth scene`: three PCD stations at 0.5 degrees, three machines; the
pipeline ingests, registers, downsamples, denoises and exports the cloud), each way on an empty cache: `dtpipe batch --jobs 1` (in-process), `--jobs 2` (a process pool),
`--scheduler local --jobs 2` (a Dask LocalCluster of two workers), and `dtpipe run` by hand in a
shell loop, one process per folder. Prints wall seconds, speed-up over --jobs 1, and the overhead
per folder: wall time x workers / folders minus the mean time a folder's run took inside its
worker (batch.json), i.e. what scheduling, start-up and bookkeeping cost each folder.

Options: --folders N (24), --resolution DEG (0.5), --keep DIR (keep the work folder).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PIPELINE = """name: bench
inputs: [scans/*]
stages:
  - type: ingest
  - type: register
    on_failure: drop
  - type: downsample
    ratio: 0.5
  - type: denoise
    radius: 0.1
    min_neighbors: 4
  - type: export
    name: cloud
"""


def make(root: Path, folders: int, resolution: float) -> Path:
    """`folders` small workshops (`dtpipe synth scene`, 3 PCD stations with their poses, 3 machines)."""
    for i in range(folders):
        if (root / "archive" / f"site_{i:02d}" / "truth.json").is_file():  # kept from an earlier --keep run
            continue
        subprocess.run([sys.executable, "-m", "dtpipe", "synth", "scene", str(root / "archive" / f"site_{i:02d}"),
                        "--seed", str(i), "--stations", "3", "--objects", "3", "--resolution",
                        str(resolution)], check=True, capture_output=True)  # fmt: skip
    (root / "bench.yaml").write_text(PIPELINE)
    return root / "archive"


def timed(cmd: list[str], root: Path, cache: str) -> float:
    env = {**os.environ, "DTPIPE_CACHE": str(root / cache)}
    t = time.perf_counter()
    subprocess.run(cmd, cwd=root, env=env, check=True, capture_output=True)
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--folders", type=int, default=24)
    ap.add_argument("--resolution", type=float, default=0.5)
    ap.add_argument("--keep", type=Path, default=None)
    a = ap.parse_args()
    root = a.keep or Path(tempfile.mkdtemp(prefix="dtpipe-batch-bench-"))
    root.mkdir(parents=True, exist_ok=True)
    archive = make(root, a.folders, a.resolution)
    dt = [sys.executable, "-m", "dtpipe"]
    rows = []
    for label, extra, workers in (("batch --jobs 1", ["--jobs", "1"], 1), ("batch --jobs 2", ["--jobs", "2"], 2),
                                  ("batch --scheduler local --jobs 2", ["--scheduler", "local", "--jobs", "2"], 2)):  # fmt: skip
        out = f"out-{workers}-{len(rows)}"
        wall = timed(
            [*dt, "batch", str(archive), "-p", "bench.yaml", "-o", out, *extra], root, f"cache-{len(rows)}"
        )
        doc = json.loads((root / out / "batch.json").read_text())
        inside = sum(f["seconds"] for f in doc["folders"]) / a.folders
        rows.append((label, wall, workers * wall / a.folders - inside, inside))
    t = time.perf_counter()
    for d in sorted(archive.iterdir()):
        env = {**os.environ, "DTPIPE_CACHE": str(root / "cache-loop")}
        subprocess.run([*dt, "run", "bench.yaml", "--input", f"{d}/*.pcd", "--output", f"loop/{d.name}", "-q"],
                       cwd=root, env=env, check=True, capture_output=True)  # fmt: skip
    loop = time.perf_counter() - t
    rows.append(("shell loop of dtpipe run", loop, loop / a.folders - rows[0][3], rows[0][3]))
    base = rows[0][1]
    print(f"{a.folders} folders x 3 stations at {a.resolution} degrees, {os.cpu_count()} cores\n")
    print("| how | wall s | speed-up vs --jobs 1 | run inside worker, s/folder | overhead s/folder |")
    print("|---|---:|---:|---:|---:|")
    for label, wall, over, inside in rows:
        print(f"| {label} | {wall:.1f} | {base / wall:.2f} | {inside:.2f} | {over:.2f} |")
    if a.keep is None:
        shutil.rmtree(root)


if __name__ == "__main__":
    main()

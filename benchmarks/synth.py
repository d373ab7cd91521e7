"""Synthetic-data benchmarks, run by hand (`make bench` or `python benchmarks/synth.py`); not tests.

1. Rays per second of the virtual scanners, end to end (ray cast plus the noise model): the TLS
   (`scanner.scan`, 0.25 degree grid) on the example workshop, and the mobile LiDAR
   (`lidar.sweep`, 32 beams) along its walked loop.
2. Seconds to make the example: `dtpipe synth scene` with the Makefile's EXAMPLE_SCENE, as a process
   (imports included), and `write_scene` in-process.
3. Seconds to make 1,000 object pairs (125 procedural objects x 8 views, 2048 points each).

Prints Markdown tables. Options: --repeat N (default 3, medians), --pairs-objects N (default 125).
"""

from __future__ import annotations

import argparse
import re
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def rays(repeat: int) -> None:
    from dtpipe.synth.lidar import sweep, walk_path
    from dtpipe.synth.scanner import TLS, scan
    from dtpipe.synth.scene import make_workshop, stations_for

    scene = make_workshop(7, n_objects=5, size=(10.0, 7.0))
    pose = stations_for(scene, 1, 7)[0]
    tls = TLS()
    n_tls = scan(scene, pose, tls=tls).rays
    t_tls = statistics.median(timed(lambda: scan(scene, pose, tls=tls)) for _ in range(repeat))
    path = walk_path(scene, 7)
    frames = sweep(scene, path, frames=50)
    n_mob = sum(f.rays for f in frames)
    t_mob = statistics.median(timed(lambda: sweep(scene, path, frames=50)) for _ in range(repeat))
    print("## Virtual scanners: rays per second (cast and noise model)\n")
    print("| scanner | rays | seconds | M rays/s |\n|---|---:|---:|---:|")
    print(f"| TLS, 0.25 deg grid, one station | {n_tls:,} | {t_tls:.3f} | {n_tls / t_tls / 1e6:.2f} |")
    print(f"| mobile LiDAR, 32 beams, 50 frames | {n_mob:,} | {t_mob:.3f} | {n_mob / t_mob / 1e6:.2f} |\n")


def example(repeat: int) -> None:
    from dtpipe.synth.dataset import SceneSpec, write_scene
    from dtpipe.synth.scanner import TLS

    args = shlex.split(re.search(r"^EXAMPLE_SCENE := (.+)$", (REPO / "Makefile").read_text(), re.M).group(1))
    cli, lib = [], []
    for _ in range(repeat):
        with tempfile.TemporaryDirectory() as tmp:
            cmd = [sys.executable, "-m", "dtpipe", "synth", "scene", f"{tmp}/scans", *args]
            cli.append(timed(lambda: subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)))  # noqa: B023
    opts = dict(zip(args[::2], args[1::2], strict=True))
    res = float(opts["--resolution"])
    spec = SceneSpec(seed=int(opts["--seed"]), stations=int(opts["--stations"]), objects=int(opts["--objects"]),
                     room=tuple(float(v) for v in opts["--room"].split("x")), tls=TLS(h_res_deg=res, v_res_deg=res))  # fmt: skip
    for _ in range(repeat):
        with tempfile.TemporaryDirectory() as tmp:
            lib.append(timed(lambda: write_scene(tmp, spec)))  # noqa: B023
    print("## Making the example scene (`make demo`'s first step)\n")
    print("| how | seconds |\n|---|---:|")
    print(
        f"| `dtpipe synth scene examples/scans {' '.join(args)}` (process) | {statistics.median(cli):.2f} |"
    )
    print(f"| `write_scene` in-process | {statistics.median(lib):.2f} |\n")


def pairs(n_objects: int) -> None:
    import numpy as np

    from dtpipe.synth.objects import make_pairs
    from dtpipe.synth.shapes import KINDS

    rng = np.random.default_rng(0)
    kinds = list(KINDS)
    sources = [
        (f"{kinds[i % len(kinds)]}_{i:03d}", KINDS[kinds[i % len(kinds)]](rng)) for i in range(n_objects)
    ]
    with tempfile.TemporaryDirectory() as tmp:
        t = timed(lambda: make_pairs(tmp, sources, 8, 0))
    n = 8 * n_objects
    print("## Object pairs for completion (2048 points, 2 occluding neighbours)\n")
    print("| pairs | seconds | pairs/s | seconds per 1,000 |\n|---:|---:|---:|---:|")
    print(f"| {n:,} | {t:.1f} | {n / t:.1f} | {1000 * t / n:.1f} |\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--pairs-objects", type=int, default=125)
    a = ap.parse_args()
    rays(a.repeat)
    example(a.repeat)
    pairs(a.pairs_objects)


if __name__ == "__main__":
    main()

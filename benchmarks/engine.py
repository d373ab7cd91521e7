"""Engine benchmarks, run by hand (`make bench` or `python benchmarks/engine.py`); not part of the tests.

0. `dtpipe --help` wall time (the CLI imports heavy libraries only inside commands).
1. The shipped example: a cold run (empty cache) against a fully cached re-run, each as a separate
   `dtpipe run` process, wall time from process start to exit (imports included).
2. Engine overhead per stage on a 1M-point cloud: the cache write (persist) and the MCAP record of
   each stage's output, as a fraction of the stage's own compute, from summary.json.
3. The cost of checking cache entries on read (XXH3-128 of every file read): on the example's
   fully cached re-run (it reads each entry's record), for everything the example's entries hold,
   and for loading a 10M-point cloud entry. Files are in the page cache, as on a re-run.

Prints Markdown tables. Options: --repeat N (default 3, medians), --points N (default 1,000,000).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def dtpipe(*args: str, env: dict[str, str]) -> float:
    t = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "dtpipe", *args, "--quiet"], check=True, env=env, stdout=subprocess.DEVNULL
    )
    return time.perf_counter() - t


def example_scene(folder: Path, env: dict[str, str]) -> None:
    """`make demo`'s scene (EXAMPLE_SCENE in the Makefile) generated into folder/scans, with the example's pipeline."""
    import re
    import shlex
    import shutil

    args = shlex.split(re.search(r"^EXAMPLE_SCENE := (.+)$", (REPO / "Makefile").read_text(), re.M).group(1))
    subprocess.run([sys.executable, "-m", "dtpipe", "synth", "scene", str(folder / "scans"), *args], check=True,
                   env=env, stdout=subprocess.DEVNULL)  # fmt: skip
    shutil.copy(REPO / "examples/workshop.yaml", folder / "workshop.yaml")


def example(repeat: int) -> None:
    cold, warm = [], []
    for _ in range(repeat):
        with tempfile.TemporaryDirectory() as tmp:
            env = {**os.environ, "DTPIPE_CACHE": f"{tmp}/cache"}
            example_scene(Path(tmp), env)
            cold.append(dtpipe("run", f"{tmp}/workshop.yaml", "--output", f"{tmp}/out", env=env))
            for _ in range(3):
                warm.append(dtpipe("run", f"{tmp}/workshop.yaml", "--output", f"{tmp}/out", env=env))
            summary = json.loads(Path(f"{tmp}/out/summary.json").read_text())
            assert all(s["status"] == "cached" for s in summary["stages"]), "re-run was not fully cached"
    c, w = statistics.median(cold), statistics.median(warm)
    print("## Example: cold run vs fully cached re-run (wall seconds, `dtpipe run` process)\n")
    print("| run | median s | all runs |")
    print("|---|---:|---|")
    print(f"| cold (empty cache) | {c:.2f} | {', '.join(f'{x:.2f}' for x in cold)} |")
    print(f"| fully cached | {w:.2f} | {', '.join(f'{x:.2f}' for x in warm)} |")
    print(f"\ncached / cold = {100 * w / c:.1f} %\n")


def overhead(points: int, repeat: int) -> None:
    import numpy as np

    from dtpipe.io import RawScan, write_scan
    from dtpipe.synth.scanner import TLS, scan
    from dtpipe.synth.scene import make_workshop, stations_for

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        scene = make_workshop(3, n_objects=6, size=(14.0, 9.0))
        poses = stations_for(scene, 2, 3)
        # A resolution that gives about `points` points over the two stations.
        res = 0.25 * np.sqrt(2 * 500_000 / points)
        total = 0
        for i, pose in enumerate(poses):
            s = scan(scene, pose, tls=TLS(h_res_deg=res, v_res_deg=res), seed=i)
            write_scan(
                tmp / f"st{i}.pcd", RawScan(s.points, s.intensity, None, pose, f"st{i}", None), data="binary"
            )
            total += len(s.points)
        (tmp / "p.yaml").write_text(
            "name: overhead\ninputs: ['st*.pcd']\noutput: out\nstages:\n"
            "  - type: ingest\n  - type: register\n  - type: denoise\n    radius: 0.05\n    min_neighbors: 4\n"
            "  - type: downsample\n    ratio: 0.5\n  - type: mesh\n    depth: 9\n    normal_radius: 0.08\n"
            "  - type: decimate\n    target_reduction: 0.9\n  - type: export\n    inputs: [decimate, denoise]\n"
            "    formats: [glb]\n"
        )
        rows: dict[str, list[tuple[float, float, float, float, str]]] = {}
        totals = []
        for r in range(repeat):
            env = {**os.environ, "DTPIPE_CACHE": str(tmp / f"cache{r}")}
            dtpipe("run", str(tmp / "p.yaml"), env=env)
            summary = json.loads((tmp / "out" / "summary.json").read_text())
            compute = sum(s["seconds"] for s in summary["stages"])
            totals.append((summary["seconds"], compute, summary["drain_seconds"]))
            for s in summary["stages"]:
                counts = ", ".join(f"{v:,} {k}" for k, v in s["counts"].items())
                rows.setdefault(s["tag"], []).append(
                    (s["seconds"], s["persist_seconds"], s["record_seconds"], s["engine_seconds"], counts)
                )
    print(f"## Engine overhead per stage on a {total:,}-point cloud (median of {repeat} cold runs)\n")
    print("Cache write and record run on a writer thread while the next stage computes; the last two")
    print("columns are what the engine adds to the run's critical path.\n")
    print(
        "| stage | output | compute s | cache write s | record s | (write+record) / compute | critical path s | critical / compute |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for tag, rs in rows.items():
        comp, pers, rec, eng = (statistics.median(x[i] for x in rs) for i in range(4))
        print(
            f"| {tag} | {rs[0][4]} | {comp:.3f} | {pers:.3f} | {rec:.3f} | {100 * (pers + rec) / comp:.1f} % "
            f"| {eng:.4f} | {100 * eng / comp:.2f} % |"
        )
    wall, comp, drain = (statistics.median(t[i] for t in totals) for i in range(3))
    print(
        f"\nWhole run: {wall:.2f} s wall for {comp:.2f} s of stage compute ({100 * (wall - comp) / comp:.1f} % more),"
    )
    print(f"of which {drain:.3f} s waiting for the writer after the last stage.\n")


def integrity(repeat: int) -> None:
    import numpy as np

    from dtpipe.artifacts import PointCloud
    from dtpipe.cache import Cache

    def timed(fn) -> float:
        times = []
        for _ in range(repeat):
            t = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t)
        return statistics.median(times)

    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "DTPIPE_CACHE": f"{tmp}/cache"}
        example_scene(Path(tmp), env)
        cold = dtpipe("run", f"{tmp}/workshop.yaml", "--output", f"{tmp}/out", env=env)
        warm = statistics.median(
            dtpipe("run", f"{tmp}/workshop.yaml", "--output", f"{tmp}/out", env=env) for _ in range(repeat)
        )
        store = Cache(f"{tmp}/cache")
        summary = json.loads(Path(f"{tmp}/out/summary.json").read_text())
        entries = [store.lookup(s["type"], s["key"]) for s in summary["stages"]]
        records = [(e, "x-record.bin") for e in entries if "x-record.bin" in e.status["files"]]
        everything = [(e, f) for e in entries for f in e.status["files"]]
        rec_bytes = sum(e.status["files"][f][0] for e, f in records)
        all_bytes = sum(e.status["files"][f][0] for e, f in everything)
        t_rec = timed(lambda: [store.read(e, f, keep=False) for e, f in records])
        t_all = timed(lambda: [store.read(e, f, keep=False) for e, f in everything])
    print("## Checking cache entries on read (XXH3-128), the example workshop\n")
    print("| what | bytes | check s | share of the cold run |")
    print("|---|---:|---:|---:|")
    print(
        f"| fully cached re-run (each entry's record) | {rec_bytes / 1e6:.1f} MB | {t_rec:.4f} | {100 * t_rec / cold:.2f} % |"
    )
    print(
        f"| every file of the run's entries | {all_bytes / 1e6:.1f} MB | {t_all:.4f} | {100 * t_all / cold:.2f} % |"
    )
    print(f"\ncold run {cold:.2f} s, fully cached re-run {warm:.2f} s (wall, `dtpipe run` process)\n")

    n = 10_000_000
    rng = np.random.default_rng(0)
    cloud = PointCloud(
        points=rng.normal(size=(n, 3)).astype(np.float32),
        normals=rng.normal(size=(n, 3)).astype(np.float32),
        intensity=rng.random(n, dtype=np.float32),
        colors=rng.integers(0, 256, (n, 3), dtype=np.uint8),
    )
    with tempfile.TemporaryDirectory() as tmp:
        store = Cache(tmp)
        entry = store.put("bench", "0" * 64, cloud, {}, {})
        size = entry.size
        t_load = timed(lambda: np.asarray(store.load(entry).points).sum())
        t_check = timed(lambda: [store.read(entry, f, keep=False) for f in entry.status["files"]])
    print(f"## A {n:,}-point cloud entry ({size / 1e6:.0f} MB: points, normals, intensity, colours)\n")
    print("| what | s |")
    print("|---|---:|")
    print(f"| load, checked, and read every point | {t_load:.3f} |")
    print(f"| of which the check | {t_check:.3f} ({size / t_check / 1e9:.1f} GB/s) |\n")


def help_time(repeat: int) -> None:
    times = []
    for _ in range(max(repeat, 5)):
        t = time.perf_counter()
        subprocess.run([sys.executable, "-m", "dtpipe", "--help"], check=True, stdout=subprocess.DEVNULL)
        times.append(time.perf_counter() - t)
    print(f"## `dtpipe --help`: median {statistics.median(times):.2f} s over {len(times)} runs\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--only", choices=["help", "example", "overhead", "integrity"])
    a = ap.parse_args()
    if a.only in (None, "help"):
        help_time(a.repeat)
    if a.only in (None, "example"):
        example(a.repeat)
    if a.only in (None, "overhead"):
        overhead(a.points, a.repeat)
    if a.only in (None, "integrity"):
        integrity(a.repeat)


if __name__ == "__main__":
    main()

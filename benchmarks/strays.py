"""What ingest's `drop_strays` drops from labelled stations, by hand (`python benchmarks/strays.py`); not a test.

    python benchmarks/strays.py SITE [STATION ...] [--voxel 0.02]

SITE is a `dtpipe synth scene` folder (truth.json and truth/<station>.labels.npy, a label per point
in file order: >= 0 an object, -1 floor or wall, -2 an injected outlier, -3 a mixed pixel);
STATION the files to read (default: all of them). Each station is streamed through ingest's own
reader (`stages.ingest._read`) with `voxel` and with and without `drop_strays`, the labels riding
along as the points' intensity, and the table says, per kind of point, how many voxels thinning
kept and what share of them `drop_strays` dropped, with the scan's measured angular step and the
ranges out to which its two tests reach. docs/scale.md quotes these figures.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

KINDS = {"equipment": lambda k: k >= 0, "floor, walls": lambda k: k == -1, "outliers": lambda k: k == -2,
         "mixed pixels": lambda k: k == -3}  # fmt: skip


def labelled(path: Path, labels: np.ndarray):
    """The file's one scan as stream_scans gives it, each chunk's intensity replaced by its labels."""
    from dtpipe.io import stream_scans

    scans = stream_scans(path)  # held open while its first scan's chunks are read
    at = 0
    for c in next(scans):
        yield replace(c, intensity=labels[at : at + len(c.points)].astype(np.float32))
        at += len(c.points)


def kept_labels(path: Path, labels: np.ndarray, **config) -> tuple[np.ndarray, float | None]:
    """The labels of the points ingest keeps of the station, and its angular step (radians)."""
    from stages import ingest

    cfg = ingest.Config(**config)
    kept = ingest._read(labelled(path, labels), 1.0, cfg, cfg.voxel, seed=(0,), source=path.name)
    first = next(labelled(path, labels)).points
    first = first[np.isfinite(first).all(axis=1)][: ingest.STEP_SAMPLE]
    return kept.intensity.astype(np.int64), ingest._angular_step(first)


def main() -> None:
    from stages import ingest

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("site", type=Path)
    ap.add_argument("stations", nargs="*")
    ap.add_argument("--voxel", type=float, default=0.02)
    a = ap.parse_args()
    truth = json.loads((a.site / "truth.json").read_text())
    stations = [
        s for s in truth["stations"] if not a.stations or s["file"] in a.stations or s["name"] in a.stations
    ]
    print("| station | points | angular step deg | tested to m (any / several) | kind | kept | dropped |")
    print("|---|---:|---:|---:|---|---:|---:|")
    for s in stations:
        path, labels = a.site / s["file"], np.load(a.site / s["labels"])
        every, step = kept_labels(path, labels, voxel=a.voxel, drop_strays=False)
        left, _ = kept_labels(path, labels, voxel=a.voxel)
        reach = "-" if step is None else (f"{a.voxel / (ingest.ANY_NEIGHBOUR * step):.1f} / "
                                          f"{a.voxel / (ingest.SEVERAL_NEIGHBOUR * step):.1f}")  # fmt: skip
        deg = "-" if step is None else f"{np.degrees(step):.4f}"
        for kind, test in KINDS.items():
            n, m = int(test(every).sum()), int(test(left).sum())
            print(f"| {s['name']} | {len(labels):,} | {deg} | {reach} | {kind} | {n:,} | "
                  f"{(n - m) / n if n else 0:.1%} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()

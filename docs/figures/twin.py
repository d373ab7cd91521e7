"""docs/img/twin.png: the example workshop's twin, as scanned and as dtpipe completes it.

    python docs/figures/twin.py [--out docs/img/twin.png] [--work DIR]

Generates the example's scans (the Makefile's EXAMPLE_SCENE), runs examples/workshop.yaml twice
and draws both twins' meshes from the same viewpoint:
- left, "as scanned": fixed-radius denoise, floors and walls meshed by Poisson from their points,
  no completion (what the pipeline made before the twin-completeness work);
- right, "completed": the pipeline as shipped (range- and grazing-aware denoise, floors and walls
  flat to their full extent, thin parts ball-pivoted, each machine completed by FMPNet or a shape
  prior, as its self-check picks).
Each panel's title gives the share of the true equipment and structure surface within 5 cm
(`dtpipe eval run`).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
SCENE = ["--seed", "7", "--stations", "4", "--objects", "5", "--room", "10x7", "--resolution", "0.6"]
BEFORE = ["--set", "denoise.radius_per_m=null", "--set", "denoise.grazing_reach=null", "--set",
          "segment.fill_structure=false", "--set", "mesh.gap_fill=null", "--set", "complete.select=none"]  # fmt: skip


def dtpipe(*args: str, env: dict) -> None:
    r = subprocess.run([sys.executable, "-m", "dtpipe", *args], env=env, capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"dtpipe {' '.join(args)} failed:\n{r.stderr[-3000:]}")


def meshes(output: Path) -> list:
    from dtpipe.artifacts import Collection, Mesh
    from dtpipe.evaluate import _Run

    run = _Run(output, None)
    for s in run.inputs(run.stage("export")):
        art = run.load(s)
        if isinstance(art, Collection) and art.item_kind == Mesh.kind:
            return list(art.items)
    raise SystemExit(f"{output}: no meshes exported")


def draw(ax, items: list, title: str) -> None:
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    palette = np.array([[0.85, 0.37, 0.01], [0.46, 0.44, 0.70], [0.11, 0.62, 0.47], [0.91, 0.16, 0.54],
                        [0.40, 0.65, 0.12], [0.90, 0.67, 0.01], [0.65, 0.46, 0.11]])  # fmt: skip
    light = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    elev, azim = np.radians(38), np.radians(-60)
    camera = np.array(
        [np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)]
    )  # towards the viewer
    k = 0
    for m in sorted(items, key=lambda m: m.meta.get("kind") != "structure"):
        v = m.vertices @ m.pose[:3, :3].T + m.pose[:3, 3]
        tri = v[m.faces]
        if m.meta.get("kind") == "structure":
            if m.meta.get("role") == "wall" and np.asarray(m.meta["plane"][:3]) @ camera <= 0:
                continue  # a wall between the camera and the room: leave it out, as a cutaway
            base, alpha = np.array([0.80, 0.80, 0.82]), 1.0
        else:
            base, alpha = palette[k % len(palette)], 1.0
            k += 1
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        shade = 0.45 + 0.55 * np.abs(n @ light)
        colours = np.c_[np.clip(base[None] * shade[:, None], 0, 1), np.full(len(tri), alpha)]
        # matplotlib sorts whole collections by depth, which puts the floor over the machines:
        # draw in a fixed order instead, structure first
        order = 0 if m.meta.get("kind") == "structure" else 1 + k
        ax.add_collection3d(Poly3DCollection(tri, facecolors=colours, edgecolors="none", zorder=order))
    ax.computed_zorder = False
    every = np.concatenate([m.vertices @ m.pose[:3, :3].T + m.pose[:3, 3] for m in items])
    lo, hi = every.min(0), every.max(0)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(0, hi[2])
    ax.set_box_aspect(hi - [lo[0], lo[1], 0])
    ax.view_init(elev=np.degrees(elev), azim=np.degrees(azim))
    ax.set_axis_off()
    ax.set_title(title, fontsize=11)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "img" / "twin.png")
    ap.add_argument("--work", type=Path, default=None)
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="dtpipe-twin-figure-"))
    env = {**os.environ, "DTPIPE_CACHE": str(work / "cache")}
    scans = work / "scans"
    if not (scans / "truth.json").exists():
        dtpipe("synth", "scene", str(scans), *SCENE, "--force", env=env)
    pipeline = REPO / "examples" / "workshop.yaml"
    glob = str(scans / "station_*.pcd")
    runs = {"as scanned": (work / "before", BEFORE), "completed by dtpipe": (work / "after", [])}
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(14, 6.2))
    for i, (label, (out, extra)) in enumerate(runs.items()):
        dtpipe("run", str(pipeline), "--input", glob, "--output", str(out), *extra, env=env)
        dtpipe("eval", "run", str(out), "--truth", str(scans / "truth.json"), env=env)
        cov = json.loads((out / "eval.json").read_text())["coverage"]
        eq, st = cov["equipment"], cov["structure"]["all"]
        title = (f"{label}: equipment {100 * eq['all']['5cm']:.0f} % within 5 cm "
                 f"(hidden {100 * eq['hidden']['5cm']:.0f} %), floor and walls {100 * st['all']['5cm']:.0f} %")  # fmt: skip
        draw(fig.add_subplot(1, 2, i + 1, projection="3d"), meshes(out), title)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=80)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

"""Stage benchmarks, run by hand (`python benchmarks/stages.py --points 1000000 10000000`); not a test.

For each size, a synthetic workshop is scanned by the virtual TLS from enough stations to give about
that many points, written as PCD files with their station poses, and run through one pipeline in
which every stage reads the full merged scan (downsample and denoise take the
registered cloud; segment and mesh take the denoised one, which keeps ~99 % of it but not the stray
returns that would stretch Poisson's octree over the whole field of view), so each stage's figures
are for a scan of that size. Per stage it reports the
seconds and peak resident memory measured by dtpipe (summary.json), and the same library calls in a
bare script on the same cloud, in this process, and their ratio.

Prints Markdown tables.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

PIPELINE = """\
name: stages-{n}
inputs: ['scans/*.pcd']
output: out
stages:
  - type: ingest
  - type: register
    method: none
  - type: downsample
    inputs: [register]
    ratio: 0.5
  - type: denoise
    inputs: [register]
    radius: {radius}
    min_neighbors: 6
  - type: segment
    inputs: [denoise]
  - type: mesh
    inputs: [denoise]
    depth: 9
    normal_radius: {normal_radius}
  - type: decimate
    inputs: [mesh]
    target_reduction: 0.9
  - type: export
    inputs: [decimate, register]
    formats: [usdc, glb]
"""


def make_scans(folder: Path, points: int) -> tuple[int, int]:
    """Scan a workshop from as many stations as it takes to reach ~`points`; returns (points, stations)."""
    from dtpipe.io import RawScan, write_scan
    from dtpipe.synth.scanner import TLS, scan
    from dtpipe.synth.scene import make_workshop, stations_for

    folder.mkdir(parents=True)
    scene = make_workshop(5, n_objects=8, size=(18.0, 12.0))
    per_station = 500_000  # about what the default 0.25 degree grid returns in this room
    k = max(1, int(np.ceil(points / per_station)))
    res = 0.25 * np.sqrt(per_station * k / points)
    total = 0
    for i, pose in enumerate(stations_for(scene, k, 5)):
        s = scan(scene, pose, tls=TLS(h_res_deg=res, v_res_deg=res), seed=i)
        write_scan(
            folder / f"st{i:02d}.pcd",
            RawScan(s.points, s.intensity, None, pose, f"st{i:02d}", None),
            data="binary",
        )
        total += len(s.points)
    return total, k


def bare(folder: Path, summary: dict) -> dict[str, float]:
    """The stages' library calls in a plain script, on the same data; seconds per stage."""
    import fast_simplification
    import open3d as o3d

    from dtpipe.io import read_scans

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    params = {s["tag"]: s for s in summary["stages"]}
    out: dict[str, float] = {}
    t = time.perf_counter()
    scans = [read_scans(f)[0] for f in sorted(folder.glob("*.pcd"))]
    out["ingest"] = time.perf_counter() - t
    t = time.perf_counter()
    pts = np.concatenate([s.points @ s.pose[:3, :3].T + s.pose[:3, 3] for s in scans]).astype(np.float32)
    out["register"] = time.perf_counter() - t
    t = time.perf_counter()
    rng = np.random.default_rng(0)
    _ = pts[np.sort(rng.choice(len(pts), len(pts) // 2, replace=False))]
    out["downsample"] = time.perf_counter() - t
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
    t = time.perf_counter()
    pc, _ = pc.remove_radius_outlier(nb_points=6, radius=params["denoise"]["radius"])
    out["denoise"] = time.perf_counter() - t
    t = time.perf_counter()  # segment: planes on a 5 cm grid, then DBSCAN on what is left
    grid = pc.voxel_down_sample(0.05)
    rest = grid
    for _ in range(5):
        _, inl = rest.segment_plane(0.03, 3, 1000)
        rest = rest.select_by_index(inl, invert=True)
    rest.cluster_dbscan(0.2, 4)
    out["segment"] = time.perf_counter() - t
    t = time.perf_counter()
    pcn = o3d.geometry.PointCloud(pc)
    pcn.estimate_normals(
        o3d.geometry.KDTreeSearchParamHybrid(radius=params["mesh"]["normal_radius"], max_nn=30)
    )
    pcn.orient_normals_towards_camera_location([0.0, 0.0, 1.5])  # one station; dtpipe orients per station
    mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcn, depth=9, n_threads=1)
    low = np.asarray(dens) < np.quantile(np.asarray(dens), 0.05)
    spacing = np.median(np.asarray(pcn.compute_nearest_neighbor_distance()))
    far = np.asarray(o3d.geometry.PointCloud(mesh.vertices).compute_point_cloud_distance(pcn)) > 3 * spacing
    mesh.remove_vertices_by_mask(low | far)
    mesh.compute_vertex_normals()
    out["mesh"] = time.perf_counter() - t
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    t = time.perf_counter()
    fast_simplification.simplify(v, f.astype(np.int32), target_reduction=0.9, preserve_border=True)
    out["decimate"] = time.perf_counter() - t
    return out


def run(points: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        n, k = make_scans(tmp / "scans", points)
        spacing = 0.05 if n <= 2_000_000 else 0.025
        (tmp / "p.yaml").write_text(PIPELINE.format(n=n, radius=spacing, normal_radius=2 * spacing))
        env = {**os.environ, "DTPIPE_CACHE": str(tmp / "cache")}
        t = time.perf_counter()
        subprocess.run(
            [sys.executable, "-m", "dtpipe", "run", str(tmp / "p.yaml"), "--quiet"], check=True, env=env
        )
        wall = time.perf_counter() - t
        summary = json.loads((tmp / "out" / "summary.json").read_text())
        for s in summary["stages"]:  # the bare script needs the stage parameters
            s.update(radius=spacing, normal_radius=2 * spacing)
        base = bare(tmp / "scans", summary)
        print(f"## {n:,}-point merged scan ({k} stations); dtpipe run {wall:.1f} s wall\n")
        print("| stage | output | dtpipe s | peak memory | bare library calls s | dtpipe / bare |")
        print("|---|---|---:|---:|---:|---:|")
        for s in summary["stages"]:
            counts = ", ".join(f"{v:,} {key}" for key, v in s["counts"].items() if key != "bytes")
            mem = f"{s['peak_rss_bytes'] / 2**30:.2f} GiB" if s.get("peak_rss_bytes") else ""
            ours = s["seconds"] + s["engine_seconds"]
            b = base.get(s["tag"])
            ratio = f"{ours / b:.2f}" if b else ""
            print(
                f"| {s['tag']} | {counts} | {ours:.2f} | {mem} | {'' if b is None else f'{b:.2f}'} | {ratio} |"
            )
        print()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, nargs="+", default=[1_000_000, 10_000_000])
    for n in ap.parse_args().points:
        run(n)


if __name__ == "__main__":
    main()

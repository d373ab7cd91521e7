"""Draw docs/img/synthetic-vs-real.png: dtpipe's virtual TLS next to two real laser scans.

Panels: plan views (x-y from the scanner, points below the scanner's head, coloured by height) of one
synthetic station (`make_workshop(7)`, 3 stations, station 0, TLS at 0.25 deg x 0.25 deg), of the real
pumpA TLS scan (E57) and of the real room_scan1 360-degree laser scan (PCD); and, for all three, the
local surface density k / (pi d_k^2) (k = 16 nearest neighbours) against range from the scanner on
surfaces facing it (incidence < 45 deg from PCA normals), with each scanner's 1 / (Omega r^2) line,
Omega being its measured angular area per point. All clouds get the same treatment: returns nearer
than 0.3 m and exact repeats are dropped. Real files are read in place; only the PNG is written.

Run from the repository root (matplotlib is a dependency of dtpipe):

    .venv/bin/python docs/figures/scans.py [--data ../shared/data] [--out docs/img/synthetic-vs-real.png]

It prints the fitted density-vs-range exponent of each cloud. Deterministic.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
PUMP = "scans/pump_tls_e57/pumpAVisualReferenceImage.e57"
ROOM = "scans/pcl_room_laser_pair/room_scan1.pcd"
SEED, RES = 7, 0.25  # synthetic workshop / station / noise seed; TLS step in degrees
MIN_RANGE = 0.3  # m: nearer returns are dropped everywhere (room_scan1 has 18 % at 0.10-0.29 m)
K = 16  # neighbours for the local density k / (pi d_k^2) and the PCA normal
FACING = np.cos(np.radians(45))  # "facing the scanner": incidence below 45 deg
N_QUERY = 60_000  # density is evaluated at this many random points per cloud (against all of them)
BINS = np.geomspace(0.3, 16, 24)  # range bins, m
MIN_PER_BIN = 40


def load(data: Path) -> list[tuple[str, str, np.ndarray]]:
    """(short name, title, points (n, 3) in a frame with the scanner at the origin and world z up)."""
    from dtpipe.io import read_scans
    from dtpipe.synth.scanner import TLS, scan
    from dtpipe.synth.scene import make_workshop, stations_for

    scene = make_workshop(SEED, n_objects=5, size=(10.0, 7.0))
    pose = stations_for(scene, 3, SEED)[0]
    s = scan(scene, pose, tls=TLS(h_res_deg=RES, v_res_deg=RES), seed=SEED)
    title = f"synthetic: dtpipe TLS {RES}°×{RES}°, make_workshop({SEED}), station 0"
    out = [("synthetic (dtpipe TLS)", title, s.points @ pose[:3, :3].T)]
    for rel, what, short in ((PUMP, "real TLS", "pumpA .e57"), (ROOM, "real 360° laser", "room_scan1.pcd")):
        raw = read_scans(data / rel)[0]
        pts = raw.points if raw.pose is None else raw.points @ raw.pose[:3, :3].T
        out.append((f"{what} ({short})", f"{what}: {rel}", pts))
    return [(short, t, clean(p)) for short, t, p in out]


def clean(p: np.ndarray) -> np.ndarray:
    """Finite points at >= MIN_RANGE, exact repeats (to 0.1 mm) dropped: room_scan1 holds every sweep twice."""
    p = p[np.isfinite(p).all(1) & (np.linalg.norm(p, axis=1) >= MIN_RANGE)]
    return p[np.sort(np.unique(np.round(p, 4), axis=0, return_index=True)[1])]


def density(pts: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """At random query points: range (m), surface density k/(pi d_k^2) (points/m^2), facing mask."""
    import open3d as o3d

    q = pts[rng.choice(len(pts), min(N_QUERY, len(pts)), replace=False)]
    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(pts.astype(np.float32)))
    nns.knn_index()
    idx, d2 = (a.numpy() for a in nns.knn_search(o3d.core.Tensor(q.astype(np.float32)), K + 1))
    nb = pts[idx] - pts[idx].mean(1, keepdims=True)  # (m, K+1, 3), the query itself included
    normal = np.linalg.eigh(np.einsum("mki,mkj->mij", nb, nb))[1][:, :, 0]
    r = np.linalg.norm(q, axis=1)
    cos_i = np.abs(np.einsum("mi,mi->m", normal, q)) / r
    return r, K / (np.pi * np.maximum(d2[:, K], 1e-12)), cos_i > FACING


def binned(r: np.ndarray, rho: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bin centres and (3, bins) quartiles of rho per range bin, bins with MIN_PER_BIN points."""
    which = np.digitize(r, BINS) - 1
    keep = [b for b in range(len(BINS) - 1) if np.sum(which == b) >= MIN_PER_BIN]
    centres = np.sqrt(BINS[:-1] * BINS[1:])[keep]
    return centres, np.array([np.percentile(rho[which == b], [25, 50, 75]) for b in keep]).T


def slope(centres: np.ndarray, med: np.ndarray) -> float:
    """Least-squares exponent of median density against range, in log-log."""
    return float(np.polyfit(np.log(centres), np.log(med), 1)[0])


def step_deg2(pts: np.ndarray) -> float:
    """Angular area per point (deg^2, = azimuth step x elevation step on a scan grid): from the
    points per 5 x 5 deg (azimuth, elevation) cell, 75th percentile so part-filled edge cells count less."""
    az = np.degrees(np.arctan2(pts[:, 1], pts[:, 0]))
    el = np.degrees(np.arcsin(pts[:, 2] / np.linalg.norm(pts, axis=1)))
    h = np.histogram2d(az, el, bins=(np.arange(-180, 181, 5), np.arange(-90, 91, 5)))[0]
    return 25.0 / float(np.percentile(h[h > 0], 75))


def draw(clouds: list[tuple[str, str, np.ndarray]], out: Path) -> None:
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    fig, axes = plt.subplots(2, 2, figsize=(16, 13), dpi=100, layout="constrained")
    rng = np.random.default_rng(SEED)
    dens = axes[1, 1]
    for ax, (short, title, pts), c in zip(
        axes.flat, clouds, ("tab:blue", "tab:orange", "tab:green"), strict=False
    ):
        low = pts[pts[:, 2] < 0]  # below the scanner's head: drops ceilings from the plan view
        low = low[np.argsort(low[:, 2], kind="stable")]  # higher points drawn last, over the floor
        # sub-pixel points: how dark the floor is shows the point density; 16 height bands of 0.125 m
        kw = dict(c=low[:, 2], s=0.6, lw=0, cmap=plt.get_cmap("viridis", 16), vmin=-2, vmax=0)
        sc = ax.scatter(*low[:, :2].T, **kw)
        ax.plot(0, 0, marker="*", ms=18, mfc="red", mec="black", ls="none", label="scanner")
        lo, hi = np.percentile(low[:, :2], [1, 99], axis=0)  # outliers and far stray returns off-view
        ax.set(xlim=(lo[0] - 0.5, hi[0] + 0.5), ylim=(lo[1] - 0.5, hi[1] + 0.5), aspect="equal",
               xlabel="x from the scanner (m)", ylabel="y from the scanner (m)")  # fmt: skip
        ax.set_title(title, color=c, fontsize=12)
        ax.legend(loc="upper right", fontsize=10)

        r, rho, facing = density(pts, rng)
        centres, (q1, med, q3) = binned(r[facing], rho[facing])
        c_obl, q_obl = binned(r[~facing], rho[~facing])
        k, k_obl, omega = slope(centres, med), slope(c_obl, q_obl[1]), step_deg2(pts)
        msg = f"{short}: exponent {k:.2f} facing, {k_obl:.2f} oblique, over {centres[0]:.2f}-{centres[-1]:.2f} m"
        print(f"{msg}; {omega:.4f} deg^2 per point; {len(pts)} points")
        dens.fill_between(centres, q1, q3, color=c, alpha=0.15, lw=0)
        dens.plot(
            centres, med, "-o", ms=4, color=c, label=f"{short}: fit $r^{{{k:.2f}}}$, Ω = {omega:.2g} deg²"
        )
        rr = np.geomspace(0.3, 16, 2)
        dens.plot(rr, 1 / (np.radians(1) ** 2 * omega * rr**2), color=c, lw=0.9, ls="--", alpha=0.8)
    dens.plot(
        [], [], color="0.4", lw=0.9, ls="--", label="1 / (Ω r²): the grid's density at normal incidence"
    )
    fig.colorbar(
        sc, ax=axes[0, :], shrink=0.9, label="height relative to the scanner (m); higher points omitted"
    )
    dens.set(xscale="log", yscale="log", xlim=(0.3, 16), xlabel="range from the scanner r (m)",
             ylabel=f"local surface density from {K} nearest neighbours (points / m²)")  # fmt: skip
    dens.set_title("density vs range on surfaces facing the scanner (incidence < 45°)\n"
                   "median per range bin, band: quartiles; Ω: measured angular area per point", fontsize=12)  # fmt: skip
    dens.grid(True, which="both", color="0.9", lw=0.5)
    dens.legend(fontsize=10, loc="lower left")
    out.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    img = Image.open(buf).convert("RGB").quantize(256, method=Image.Quantize.FASTOCTREE)  # 1/4 the bytes
    img.save(out, optimize=True)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data", help="shared/data folder")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "img" / "synthetic-vs-real.png")
    args = ap.parse_args(argv)
    missing = [rel for rel in (PUMP, ROOM) if not (args.data / rel).is_file()]
    if missing:
        sys.exit(
            f"scans.py: data folder {args.data} lacks {', '.join(missing)}; pass --data PATH/TO/shared/data"
        )
    draw(load(args.data), args.out)


if __name__ == "__main__":
    main()

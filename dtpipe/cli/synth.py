"""`dtpipe synth scene|objects`: make synthetic scans and completion pairs with known ground truth."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer

from dtpipe.cli.common import SynthSeedOpt, bad, console, guarded, progress

app = typer.Typer(
    name="synth",
    help="Make synthetic scans and completion pairs with known ground truth.",
    no_args_is_help=True,
)

MeshesOpt = Annotated[
    Path | None,
    typer.Option(
        "--meshes",
        help="Folder of equipment meshes (.ply .obj .stl .off .glb); classes from its manifest.json, sub-folders or file names.",
        show_default=False,
    ),
]


def _meshes(folder: Path | None, pick: int | None, seed: int, only: list[str] | None = None):
    from dtpipe.synth.library import load_meshes

    if folder is None:
        if only:
            raise bad("--only", only[0], "a mesh name of --meshes, which is not given")
        return ()
    meshes = load_meshes(folder, only or None)
    if pick is not None:
        import numpy as np

        if not 0 < pick <= len(meshes):
            raise bad("--pick", str(pick), f"1..{len(meshes)} (meshes in {folder})")
        chosen = np.random.default_rng(seed).choice(len(meshes), pick, replace=False)
        meshes = [meshes[i] for i in sorted(chosen)]
    return tuple(meshes)


@app.command("scene")
@guarded
def synth_scene(
    out: Annotated[
        Path, typer.Argument(help="Folder to write the scans and truth.json into.", show_default=False)
    ],
    seed: SynthSeedOpt = 0,
    stations: Annotated[int, typer.Option("--stations", min=1, help="Scanner stations.")] = 3,
    objects: Annotated[int, typer.Option("--objects", min=0, help="Procedural pieces of equipment.")] = 5,
    kinds: Annotated[
        str,
        typer.Option("--kinds", help="Comma-separated procedural kinds to cycle through (default: random)."),
    ] = "",
    meshes: MeshesOpt = None,
    pick: Annotated[
        int | None,
        typer.Option("--pick", help="Place this many meshes of --meshes, chosen by the seed (default: all)."),
    ] = None,
    only: Annotated[
        list[str] | None,
        typer.Option(
            "--only",
            help="Place this mesh of --meshes, by file name without suffix (repeatable).",
            show_default=False,
        ),  # fmt: skip
    ] = None,
    room: Annotated[
        str, typer.Option("--room", help="Room interior 'XxY' in metres, or 'auto' to fit the equipment.")
    ] = "auto",
    near_wall: Annotated[
        int,
        typer.Option(
            "--near-wall", min=0, help="Stand this many objects square to a wall, 0.3-0.7 m from it."
        ),
    ] = 0,
    resolution: Annotated[
        float,
        typer.Option("--resolution", min=0.01, help="Angular step of the scanner, degrees (both axes)."),
    ] = 0.25,
    max_range: Annotated[float, typer.Option("--max-range", min=0.1, help="Farthest return, metres.")] = 40.0,
    outliers: Annotated[
        float,
        typer.Option("--outliers", min=0.0, max=1.0, help="Injected outliers, as a fraction of the returns."),
    ] = 0.005,
    ideal: Annotated[
        bool, typer.Option("--ideal", help="Exact hits: no noise, dropout, mixed pixels or outliers.")
    ] = False,
    scanner: Annotated[
        str,
        typer.Option(
            "--scanner",
            help="tls: a terrestrial scanner on --stations; mobile: a 32-beam LiDAR walked round the equipment.",
        ),
    ] = "tls",
    frames: Annotated[
        int | None,
        typer.Option(
            "--frames", min=1, help="mobile: revolutions (frames) to write (default: one loop of the path)."
        ),
    ] = None,
    fmt: Annotated[
        str,
        typer.Option(
            "--format",
            help="Scan file format: pcd, e57 (both record the pose), las, laz, ply; mobile also mcap, ros2 (a ROS 2 bag folder), bag (ROS 1): the walk as one recording.",
        ),
    ] = "pcd",
    force: Annotated[bool, typer.Option("--force", help="Replace a scene already in OUT.")] = False,
) -> None:
    """Generate a workshop, scan it from every station, and write the scans with their ground truth.

    OUT gets station_<i>.<format> (mobile: frame_<k>.<format>, or one walk.mcap, walk/ or walk.bag), truth.json (station poses; each object's id, class, pose and mesh;
    the scanner and noise model) and truth/ (true meshes, per-point labels).

    [bold]Examples[/]

      dtpipe synth scene site --seed 3 --stations 4
      dtpipe synth scene site --meshes ../shared/data/meshes --pick 4 --objects 2 --format e57
      dtpipe synth scene site --objects 4 --kinds cabinet,machine_tool --near-wall 1
    """
    from dataclasses import replace

    from dtpipe.synth.dataset import FORMATS, SCANNERS, SceneSpec, write_scene
    from dtpipe.synth.scanner import TLS, Noise
    from dtpipe.synth.shapes import ALL_KINDS

    if fmt not in FORMATS:
        raise bad("--format", fmt, ", ".join(FORMATS))
    if scanner not in SCANNERS:
        raise bad("--scanner", scanner, ", ".join(SCANNERS))
    names = tuple(k for k in kinds.split(",") if k)
    if set(names) - set(ALL_KINDS):
        raise bad("--kinds", kinds, "names from " + ", ".join(ALL_KINDS))
    size = _room_size(room)
    if (out / "truth.json").exists() and not force:
        raise bad(
            "OUT", str(out), "a folder without a scene; it holds truth.json already (pass --force to replace)"
        )
    noise = Noise.ideal() if ideal else replace(Noise(), outlier_fraction=outliers)
    chosen = _meshes(meshes, pick, seed, only)
    if near_wall > objects + len(chosen):
        raise bad("--near-wall", str(near_wall), f"at most the {objects + len(chosen)} objects placed")
    spec = SceneSpec(
        seed=seed, stations=stations, objects=objects, kinds=names, meshes=chosen, room=size, near_wall=near_wall,
        tls=TLS(h_res_deg=resolution, v_res_deg=resolution, max_range=max_range), noise=noise, format=fmt,
        scanner=scanner, frames=frames,
    )  # fmt: skip
    con = console()
    with progress(con, "scanning") as bar:
        task = bar.add_task("", total=stations if scanner == "tls" else frames)
        try:
            truth = write_scene(
                out, spec, progress=lambda done, total: bar.update(task, completed=done, total=total)
            )
        except ValueError as err:  # the equipment does not fit the room, stations find no free floor
            raise typer.BadParameter(str(err)) from None
    _print_scene(con, out, truth)


def _room_size(room: str) -> tuple[float, float] | None:
    """--room as (x, y) metres; None for 'auto'."""
    if room == "auto":
        return None
    try:
        size = tuple(float(v) for v in room.lower().split("x"))
    except ValueError:
        size = ()
    if len(size) != 2 or not all(math.isfinite(v) and v > 0 for v in size):
        raise bad("--room", room, "'auto' or 'XxY' in metres, e.g. 12x8")
    return size  # type: ignore[return-value]


def _print_scene(con, out: Path, truth: dict) -> None:
    """The written scene: per station (a long walk: its first and last five frames) the points by kind."""
    from rich.table import Table

    (x0, y0, _), (x1, y1, _) = truth["room"]["bounds"]
    t = Table(
        title=f"{out}: {len(truth['objects'])} objects in a {x1 - x0:g} x {y1 - y0:g} m room",
        title_justify="left",
    )
    for col in ("station", "file", "points", "equipment", "floor/walls", "outliers", "mixed"):
        t.add_column(col, justify="left" if col in ("station", "file") else "right")
    shown = (
        truth["stations"] if len(truth["stations"]) <= 12 else truth["stations"][:5] + truth["stations"][-5:]
    )
    for s in shown:
        c = s["counts"]
        t.add_row(s["name"], s["file"], f"{s['points']:,}", f"{c['objects']:,}", f"{c['structure']:,}",
                  f"{c['outliers']:,}", f"{c['mixed']:,}")  # fmt: skip
    con.print(t)
    if len(shown) < len(truth["stations"]):
        con.print(
            f"({len(truth['stations']) - len(shown)} more frames, {sum(s['points'] for s in truth['stations']):,} points in all)"
        )
    con.print(", ".join(f"{o['id']}" for o in truth["objects"]), soft_wrap=True)


@app.command("objects")
@guarded
def synth_objects(
    out: Annotated[
        Path, typer.Argument(help="Folder to write the pairs and index.json into.", show_default=False)
    ],
    meshes: MeshesOpt = None,
    objects: Annotated[
        int | None,
        typer.Option(
            "--objects", min=0, help="Procedural objects to make (default: 0 with --meshes, else 100)."
        ),
    ] = None,
    views: Annotated[int, typer.Option("--views", min=1, help="Partial scans (views) per object.")] = 8,
    seed: SynthSeedOpt = 0,
    points: Annotated[
        int, typer.Option("--points", min=16, help="Points per partial and per complete cloud.")
    ] = 2048,
    neighbours: Annotated[
        int,
        typer.Option(
            "--neighbours",
            min=0,
            help="Random procedural objects placed around each view's object, to occlude it.",
        ),
    ] = 2,
    kinds: Annotated[
        str,
        typer.Option(
            "--kinds",
            help="Comma-separated kinds of the procedural objects, taken in turn (default: the scenes' seven).",
        ),
    ] = "",
    force: Annotated[bool, typer.Option("--force", help="Replace pairs already in OUT.")] = False,
) -> None:
    """Write object-level (partial, complete) point-cloud pairs for learning completion.

    For each object and view: what one scanner sees of it (occluded by its own parts and its
    neighbours) and its complete outer surface, both in the object's frame, as (points, 3) float32
    .npy files, listed in OUT/index.json.

    [bold]Examples[/]

      dtpipe synth objects pairs --objects 125 --views 8
      dtpipe synth objects cad-pairs --meshes ../shared/data/meshes --views 16
    """
    import numpy as np

    from dtpipe.synth.objects import make_pairs, write_index
    from dtpipe.synth.shapes import ALL_KINDS, KINDS

    chosen = [k for k in kinds.split(",") if k] or list(KINDS)
    if set(chosen) - set(ALL_KINDS):
        raise bad("--kinds", kinds, "names from " + ", ".join(ALL_KINDS))
    if (out / "index.json").exists() and not force:
        raise bad(
            "OUT", str(out), "a folder without pairs; it holds index.json already (pass --force to replace)"
        )
    n = objects if objects is not None else (0 if meshes else 100)
    sources = [(m.name, m.part) for m in _meshes(meshes, None, seed)]
    rng = np.random.default_rng(seed)
    counts: dict[str, int] = {}
    for i in range(n):
        kind = chosen[i % len(chosen)]
        counts[kind] = counts.get(kind, -1) + 1
        sources.append((f"{kind}_{counts[kind]:03d}", ALL_KINDS[kind](rng)))
    if not sources:
        raise bad("--objects", "0", "at least one object: give --objects N or --meshes DIR")
    con = console()
    with progress(con, "pairs") as bar:
        task = bar.add_task("", total=len(sources) * views)
        entries = make_pairs(out, sources, views, seed, n_points=points, neighbours=neighbours,
                             progress=lambda done, total: bar.update(task, completed=done))  # fmt: skip
    meta = {"seed": seed, "n_points": points, "views": views, "neighbours": neighbours,
            "meshes": str(meshes) if meshes else None, "procedural": n}  # fmt: skip
    write_index(out, entries, meta)
    classes: dict[str, int] = {}
    for e in entries:
        classes[e["class"]] = classes.get(e["class"], 0) + 1
    con.print(f"{len(entries)} pairs of {len(sources)} objects in {out}/index.json: "
              + ", ".join(f"{k} {v}" for k, v in sorted(classes.items())), soft_wrap=True)  # fmt: skip

"""`dtpipe synth ...` and `dtpipe eval ...`: make synthetic data with ground truth, score runs on it."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from dtpipe.cli import JsonOpt, _console, _json, guarded

synth_app = typer.Typer(
    help="Make synthetic scans and completion pairs with known ground truth.", no_args_is_help=True
)
eval_app = typer.Typer(help="Score results against ground truth.", no_args_is_help=True)

SeedOpt = Annotated[int, typer.Option("--seed", help="Random seed: the same seed writes the same bytes.")]
MeshesOpt = Annotated[
    Path | None,
    typer.Option(
        "--meshes",
        help="Folder of equipment meshes (.ply .obj .stl .off .glb); classes from its manifest.json, sub-folders or file names.",
        show_default=False,
    ),
]


def _bad(option: str, found: str, expected: str) -> typer.BadParameter:
    return typer.BadParameter(f"got {found!r}; expected {expected}", param_hint=option)


def _progress(con, label: str):
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(TextColumn(label), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(), console=con,
                    transient=True)  # fmt: skip


def _meshes(folder: Path | None, pick: int | None, seed: int, only: list[str] | None = None):
    from dtpipe.synth.library import load_meshes

    if folder is None:
        if only:
            raise _bad("--only", only[0], "a mesh name of --meshes, which is not given")
        return ()
    meshes = load_meshes(folder, only or None)
    if pick is not None:
        import numpy as np

        if not 0 < pick <= len(meshes):
            raise _bad("--pick", str(pick), f"1..{len(meshes)} (meshes in {folder})")
        chosen = np.random.default_rng(seed).choice(len(meshes), pick, replace=False)
        meshes = [meshes[i] for i in sorted(chosen)]
    return tuple(meshes)


@synth_app.command("scene")
@guarded
def synth_scene(
    out: Annotated[
        Path, typer.Argument(help="Folder to write the scans and truth.json into.", show_default=False)
    ],
    seed: SeedOpt = 0,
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
        typer.Option("--only", help="Place this mesh of --meshes, by file name without suffix (repeatable).",
                     show_default=False),  # fmt: skip
    ] = None,
    room: Annotated[
        str, typer.Option("--room", help="Room interior 'XxY' in metres, or 'auto' to fit the equipment.")
    ] = "auto",
    near_wall: Annotated[
        int,
        typer.Option("--near-wall", min=0, help="Stand this many objects square to a wall, 0.3-0.7 m from it."),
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
        typer.Option("--format", help="Scan file format: pcd, e57 (both record the pose), las, laz, ply; mobile also mcap, ros2 (a ROS 2 bag folder), bag (ROS 1): the walk as one recording."),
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
        raise _bad("--format", fmt, ", ".join(FORMATS))
    if scanner not in SCANNERS:
        raise _bad("--scanner", scanner, ", ".join(SCANNERS))
    names = tuple(k for k in kinds.split(",") if k)
    if set(names) - set(ALL_KINDS):
        raise _bad("--kinds", kinds, "names from " + ", ".join(ALL_KINDS))
    size = None
    if room != "auto":
        try:
            size = tuple(float(v) for v in room.lower().split("x"))
            assert len(size) == 2 and min(size) > 0
        except (ValueError, AssertionError):
            raise _bad("--room", room, "'auto' or 'XxY' in metres, e.g. 12x8") from None
    if (out / "truth.json").exists() and not force:
        raise _bad(
            "OUT", str(out), "a folder without a scene; it holds truth.json already (pass --force to replace)"
        )
    noise = Noise.ideal() if ideal else replace(Noise(), outlier_fraction=outliers)
    chosen = _meshes(meshes, pick, seed, only)
    if near_wall > objects + len(chosen):
        raise _bad("--near-wall", str(near_wall), f"at most the {objects + len(chosen)} objects placed")
    spec = SceneSpec(
        seed=seed, stations=stations, objects=objects, kinds=names, meshes=chosen, room=size, near_wall=near_wall,
        tls=TLS(h_res_deg=resolution, v_res_deg=resolution, max_range=max_range), noise=noise, format=fmt,
        scanner=scanner, frames=frames,
    )  # fmt: skip
    con = _console()
    with _progress(con, "scanning") as bar:
        task = bar.add_task("", total=stations if scanner == "tls" else frames)
        try:
            truth = write_scene(
                out, spec, progress=lambda done, total: bar.update(task, completed=done, total=total)
            )
        except ValueError as err:  # the equipment does not fit the room, stations find no free floor
            raise typer.BadParameter(str(err)) from None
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


@synth_app.command("objects")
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
    seed: SeedOpt = 0,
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
        typer.Option("--kinds", help="Comma-separated kinds of the procedural objects, taken in turn (default: the scenes' seven)."),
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
        raise _bad("--kinds", kinds, "names from " + ", ".join(ALL_KINDS))
    if (out / "index.json").exists() and not force:
        raise _bad(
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
        raise _bad("--objects", "0", "at least one object: give --objects N or --meshes DIR")
    con = _console()
    with _progress(con, "pairs") as bar:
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


def _fmt(v, spec: str = ".3f") -> str:
    return "-" if v is None else format(v, spec)


@eval_app.command("run")
@guarded
def eval_run(
    output: Annotated[
        Path, typer.Argument(help="Output folder of a finished `dtpipe run`.", show_default=False)
    ],
    truth: Annotated[
        Path, typer.Option("--truth", help="truth.json of the scene the run processed.", show_default=False)
    ],
    cache: Annotated[
        Path | None,
        typer.Option(
            "--cache",
            help="Cache the run used (default: the one its summary.json names).",
            show_default=False,
        ),
    ] = None,
    compare: Annotated[
        Path | None,
        typer.Option(
            "--compare",
            help="Output folder of another run of the same scene, scored too and shown side by side.",
            show_default=False,
        ),
    ] = None,
    as_json: JsonOpt = False,
) -> None:
    """Score a run of a synthetic scene against its truth and write OUTPUT/eval.json.

    Registration error per station, outliers removed and surface kept by denoise, objects found by
    segment, per object the distances between its mesh and the true mesh, and coverage: the share
    of each true surface within 2 and 5 cm of the twin's meshes, split into what some station saw
    and what none did (hidden: completion's part), with the twin's accuracy (metres).

    [bold]Examples[/]

      dtpipe eval run examples/out --truth examples/scans/truth.json
      dtpipe eval run site/twin --truth site/truth.json --compare site/twin-without-complete
    """
    from dtpipe.evaluate import evaluate

    surfaces = None
    if compare is not None:  # one scene, two runs: sample and split its true surface once
        from dtpipe.synth.dataset import read_truth
        from dtpipe.synth.visibility import true_surfaces

        surfaces = true_surfaces(read_truth(truth), truth.parent)
    result = evaluate(output, truth, cache, surfaces)
    other = evaluate(compare, truth, cache, surfaces) if compare is not None else None
    if other is not None:
        result["compared_with"] = {"output": str(compare), "run": other.get("run"), "coverage": _summary(other)}
        _write_eval(compare, other)
    _write_eval(output, result)
    refreshed = [d for d in (output, compare) if d is not None and _refresh_report(d, cache)]
    if as_json:  # what eval.json holds, on stdout
        _json(result)
        return

    con = _console()
    _print_run(con, result)
    if other is not None:
        _print_compare(con, result, other, output, compare)
    for note in result.get("skipped", []):
        con.print(f"[yellow]skipped[/] {note}")
    con.print(f"Wrote [bold]{output / 'eval.json'}[/]" + (f" and [bold]{compare / 'eval.json'}[/]" if compare else ""))
    for d in refreshed:
        con.print(f"Updated [bold]{d / 'report.html'}[/] with the scores")


def _write_eval(output: Path, result: dict) -> None:
    from dtpipe.atomic import write_atomic

    write_atomic(output / "eval.json", (json.dumps(result, indent=1) + "\n").encode())


def _refresh_report(output: Path, cache: Path | None) -> bool:
    """Rewrite the run's report.html, where it has one, so that it shows the new scores."""
    from dtpipe import report
    from dtpipe.cache import Cache

    if not (output / "report.html").is_file():
        return False
    try:
        report.write(output, Cache(cache) if cache is not None else None)
    except Exception as e:  # the scores are written; the page is extra
        warning = f"[yellow]warning[/] report.html not updated: {type(e).__name__}: {e}"
        _console(stderr=True).print(warning, soft_wrap=True)
        return False
    return True


def _summary(result: dict) -> dict:
    """The headline coverage figures of one eval.json (for a comparison)."""
    cov = result.get("coverage")
    if not cov:
        return {}
    eq, st = cov.get("equipment", {}), cov.get("structure", {})
    return {"equipment": {k: eq.get(k) for k in ("seen", "hidden", "all", "mean_over_objects")},
            "structure": {k: v.get("all") for k, v in st.items()},
            "accuracy": {k: cov["accuracy"][k] for k in ("equipment", "structure", "all")},
            "surfaces": {r["surface"]: {p: r[p] for p in ("seen", "hidden", "all")} for r in cov["surfaces"]}}  # fmt: skip


def _pct(v) -> str:
    return "-" if v is None else f"{v:.1%}"


def _cm(v) -> str:
    return "-" if v is None else f"{100 * v:.1f}"


def _print_run(con, result: dict) -> None:
    from rich.table import Table

    reg = result.get("registration")
    if reg:
        t = Table(title=f"registration (anchored on {reg['anchor']})", title_justify="left")
        for col in ("station", "rotation °", "translation m"):
            t.add_column(col, justify="left" if col == "station" else "right")
        rows = reg["stations"]
        if len(rows) > 12:  # a mobile recording's frames: the first and last five, and the worst
            worst = max(rows[5:-5], key=lambda r: r.get("translation_m") or 0.0)
            rows = [*rows[:5], worst, *rows[-5:]]
        for r in rows:
            t.add_row(r["station"], _fmt(r.get("rotation_deg")), _fmt(r.get("translation_m"), ".4f"))
        con.print(t)
        if len(rows) < len(reg["stations"]) and any(r.get("registered") for r in reg["stations"]):
            done = [r for r in reg["stations"] if r.get("registered")]
            con.print(f"{len(reg['stations'])} stations, {len(done)} registered, at worst "
                      f"{max(r['rotation_deg'] for r in done):.3f} deg and {max(r['translation_m'] for r in done):.4f} m"
                      " (eval.json lists them all)")  # fmt: skip
    den = result.get("denoise")
    if den:
        con.print(f"denoise: {_fmt(den['outliers_removed'], '.1%')} of {den['outliers']['before']:,} outliers removed, "
                  f"{_fmt(den['surface_kept'], '.1%')} of {den['surface']['before']:,} surface points kept, "
                  f"{_fmt(den['mixed_removed'], '.1%')} of mixed pixels removed")  # fmt: skip
    seg = result.get("segmentation")
    if seg:
        mesh_rows = {m["object"]: m for m in result.get("meshes", {}).get("objects", [])}
        cov_rows = {r["surface"]: r for r in result.get("coverage", {}).get("surfaces", [])}
        t = Table(title=f"objects: {seg['found']} of {seg['placed']} found ({seg['segments']} segments)",
                  title_justify="left")  # fmt: skip
        for col in ("object", "class", "segment", "recall", "seen", "seen 5cm", "hidden 5cm", "p95 cm"):
            t.add_column(col, justify="left" if col in ("object", "class", "segment") else "right")
        for r in seg["objects"]:
            m, c = mesh_rows.get(r["object"], {}), cov_rows.get(r["object"], {})
            t.add_row(r["object"], r["class"], r["segment"] or "[red]not found[/]", _fmt(r["recall"], ".2f"),
                      _pct(c.get("seen_share")), _pct(c.get("seen", {}).get("5cm")),
                      _pct(c.get("hidden", {}).get("5cm")), _cm(m.get("p95_mesh_to_truth")))  # fmt: skip
        con.print(t)
    cov = result.get("coverage")
    if cov:
        t = Table(title="coverage: true surface within 2 / 5 cm of the twin", title_justify="left")
        for col in ("surface", "area m²", "seen", "seen", "hidden", "all", "twin p95 cm"):
            t.add_column(col, justify="left" if col == "surface" else "right")

        def row(name: str, g: dict, acc: dict | None = None) -> None:
            if not g:
                return
            two = [f"{_pct(g[p]['2cm'])} / {_pct(g[p]['5cm'])}" for p in ("seen", "hidden", "all")]
            t.add_row(name, f"{g['area_m2']:.1f}", _pct(g["seen_share"]), *two, _cm((acc or {}).get("p95_m")))

        row("equipment", cov["equipment"], cov["accuracy"]["equipment"])
        for c, g in cov["classes"].items():
            row(f"  {c}", g)
        for role, g in cov["structure"].items():
            row("structure" if role == "all" else f"  {role}", g,
                cov["accuracy"]["structure"] if role == "all" else None)  # fmt: skip
        con.print(t)
        mean = cov["equipment"].get("mean_over_objects", {})
        f = cov["f_score"]
        con.print(f"mean over objects, within 5 cm: seen {_pct(mean.get('seen', {}).get('5cm'))}, hidden "
                  f"{_pct(mean.get('hidden', {}).get('5cm'))}. F-score 2 / 5 cm: equipment {_pct(f['equipment']['2cm'])} / "
                  f"{_pct(f['equipment']['5cm'])}, structure {_pct(f['structure']['2cm'])} / {_pct(f['structure']['5cm'])}")  # fmt: skip
        con.print("seen: share of the surface some station could return; hidden: the rest (what completion must "
                  "supply); twin p95: 95th-percentile distance from the twin's meshes to the true surface")  # fmt: skip


def _print_compare(con, a: dict, b: dict, name_a: Path, name_b: Path) -> None:
    from rich.table import Table

    ca, cb = a.get("coverage"), b.get("coverage")
    if not ca or not cb:
        con.print("[yellow]compare[/]: one of the runs has no coverage (no exported meshes)")
        return
    t = Table(title=f"within 5 cm: A = {name_a}, B = {name_b}", title_justify="left")
    for col in ("surface", "seen A", "seen B", "hidden A", "hidden B", "all A", "all B", "Δ all"):
        t.add_column(col, justify="left" if col == "surface" else "right")

    def row(name: str, ga: dict, gb: dict) -> None:
        va, vb = ga.get("all", {}).get("5cm"), gb.get("all", {}).get("5cm")
        delta = "-" if va is None or vb is None else f"{100 * (va - vb):+.1f}"
        t.add_row(name, _pct(ga.get("seen", {}).get("5cm")), _pct(gb.get("seen", {}).get("5cm")),
                  _pct(ga.get("hidden", {}).get("5cm")), _pct(gb.get("hidden", {}).get("5cm")), _pct(va), _pct(vb),
                  delta)  # fmt: skip

    rows_b = {r["surface"]: r for r in cb["surfaces"]}
    for r in ca["surfaces"]:
        row(r["surface"], r, rows_b.get(r["surface"], {}))
    row("equipment", ca["equipment"], cb["equipment"])
    row("structure", ca["structure"].get("all", {}), cb["structure"].get("all", {}))
    con.print(t)



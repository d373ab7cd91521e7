"""`dtpipe eval run|completion|classes`: score a run of a synthetic scene against its truth, a
completion model against its pairs, the equipment classifier against views of known class."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from dtpipe.cli.common import (
    DataArg,
    JsonOpt,
    PerObjectOpt,
    TrainSeedOpt,
    ViewsArg,
    bad,
    console,
    guarded,
    print_json,
    progress,
)

app = typer.Typer(name="eval", help="Score results against ground truth.", no_args_is_help=True)


def _fmt(v, spec: str = ".3f") -> str:
    return "-" if v is None else format(v, spec)


@app.command("run")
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
        result["compared_with"] = {
            "output": str(compare),
            "run": other.get("run"),
            "coverage": _summary(other),
        }
        _write_eval(compare, other)
    _write_eval(output, result)
    refreshed = [d for d in (output, compare) if d is not None and _refresh_report(d, cache)]
    if as_json:  # what eval.json holds, on stdout
        print_json(result)
        return

    con = console()
    _print_run(con, result)
    if other is not None:
        _print_compare(con, result, other, output, compare)
    for note in result.get("skipped", []):
        con.print(f"[yellow]skipped[/] {note}")
    con.print(
        f"Wrote [bold]{output / 'eval.json'}[/]"
        + (f" and [bold]{compare / 'eval.json'}[/]" if compare else "")
    )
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
        console(stderr=True).print(warning, soft_wrap=True)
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
    """The scores of one run, a table or a line per part the run has."""
    if result.get("registration"):
        _print_registration(con, result["registration"])
    if result.get("denoise"):
        _print_denoise(con, result["denoise"])
    if result.get("segmentation"):
        _print_segmentation(con, result)
    if result.get("coverage"):
        _print_coverage(con, result["coverage"])


def _print_registration(con, reg: dict) -> None:
    from rich.table import Table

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


def _print_denoise(con, den: dict) -> None:
    con.print(f"denoise: {_fmt(den['outliers_removed'], '.1%')} of {den['outliers']['before']:,} outliers removed, "
              f"{_fmt(den['surface_kept'], '.1%')} of {den['surface']['before']:,} surface points kept, "
              f"{_fmt(den['mixed_removed'], '.1%')} of mixed pixels removed")  # fmt: skip


def _print_segmentation(con, result: dict) -> None:
    from rich.table import Table

    seg = result["segmentation"]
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


def _print_coverage(con, cov: dict) -> None:
    from rich.table import Table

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


def _fmt_row(m: dict) -> list[str]:
    return [f"{m['cd_l2']:.1f}", f"{m['cd_l1']:.1f}", f"{m['ucd_l2']:.1f}"]


def _change(name: str, value: float, baseline: float) -> str:
    """'CD-l2 42.0% lower' (or higher) of a model's mean against a baseline's."""
    gain = 1 - value / baseline if baseline else 0.0
    return f"{name} {abs(gain):.1%} {'lower' if gain >= 0 else 'higher'}"


@app.command("completion")
@guarded
def eval_completion(
    data: DataArg,
    model: Annotated[
        str, typer.Option("--model", help="A trained model (its .json/.safetensors or folder), or 'shipped'.")
    ] = "shipped",
    json_out: Annotated[
        Path | None, typer.Option("--json", help="Also write the table as JSON here.", show_default=False)
    ] = None,
    save: Annotated[
        Path | None, typer.Option("--save", help="Write each prediction as DIR/<i>.npy.", show_default=False)
    ] = None,
    only: Annotated[
        list[str],
        typer.Option("--only", help="Score only this object's pairs (repeatable).", show_default=False),
    ] = [],  # noqa: B006
) -> None:
    """Score a completion model per class (CD-l2, CD-l1, UCD-l2 x 1e4) next to the identity and mirror baselines.

    "model" is the completion as the complete stage adds it (the scan, plus the predicted points
    its scanner could not have seen); "network" is the network's output as it stands.

    [bold]Example[/]

      dtpipe eval completion test-pairs --model models/finetuned --json table.json
    """
    from rich import box
    from rich.table import Table

    from dtpipe.completion import checkpoint
    from dtpipe.completion.data import PairSet
    from dtpipe.completion.evaluate import WHO, score

    pairs = PairSet.load(data, set(only) if only else None)
    path = Path(model)
    if model == "shipped":
        from dtpipe.completion.shipped import SHIPPED

        path = SHIPPED
        if not SHIPPED.with_suffix(".json").is_file():
            raise bad(
                "--model",
                "shipped",
                "a model you trained: no model is shipped in this installation yet (make weights trains one)",
            )
    net, doc = checkpoint.load(path / "model" if path.is_dir() else path)
    con = console()
    with progress(con, "completing") as bar:
        task = bar.add_task("", total=len(pairs))
        result = score(net, pairs, save=save, progress=lambda done, total: bar.update(task, completed=done))
    result["model"] = {"path": str(path), "weights_sha256": doc["weights_sha256"]}
    t = Table(
        title=f"{data} ({result['pairs']} pairs), x 1e4",
        caption=result["convention"],
        title_justify="left",
        caption_justify="left",
        box=box.SIMPLE_HEAD,
        pad_edge=False,
    )
    for name, justify in (("class", "left"), ("n", "right"), ("", "left"), ("CD-l2", "right"),
                          ("CD-l1", "right"), ("UCD-l2", "right")):  # fmt: skip
        t.add_column(name, justify=justify, no_wrap=True)
    whos = [w for w in WHO if w in result["mean"]]
    for r in [*result["rows"], {"class": "[bold]mean[/]", "n": result["pairs"], **result["mean"]}]:
        if r is not result["rows"][0]:
            t.add_section()
        for i, who in enumerate(whos):
            t.add_row(r["class"] if i == 0 else "", str(r["n"]) if i == 0 else "", who, *_fmt_row(r[who]))
    con.print(t)
    mean = result["mean"]
    for who in ("identity", "mirror"):
        con.print(f"model against the {who} baseline: " + ", ".join(
            _change(name, mean["model"][k], mean[who][k])
            for name, k in (("CD-l2", "cd_l2"), ("CD-l1", "cd_l1"), ("UCD-l2", "ucd_l2"))
        ))  # fmt: skip
    if json_out:
        from dtpipe.atomic import write_atomic

        write_atomic(json_out, (json.dumps(result, indent=1) + "\n").encode())


def _aliases(values: list[str]) -> dict[str, str]:
    out = {}
    for v in values:
        theirs, sep, ours = v.partition("=")
        if not sep or not theirs or not ours:
            raise bad("--alias", v, "THEIRS=OURS, e.g. robot_arm=robot")
        out[theirs] = ours
    return out


@app.command("classes")
@guarded
def eval_classes(
    data: ViewsArg,
    classifier: Annotated[
        str, typer.Option("--classifier", help="A model file (dtpipe train-classifier), or 'shipped'.")
    ] = "shipped",
    alias: Annotated[
        list[str],
        typer.Option(
            "--alias",
            help="THEIRS=OURS: a data set's class that is the model's OURS (repeatable).",
            show_default=False,
        ),
    ] = [],  # noqa: B006
    per_object: PerObjectOpt = 6,
    seed: TrainSeedOpt = 0,
    json_out: Annotated[bool, typer.Option("--json", help="Print the scores as one JSON document.")] = False,
) -> None:
    """Score the equipment classifier on views of objects of known class.

    Per class, how many samples it names right, leaves 'unknown' or names wrong. A class the model
    does not know (after --alias) is right when it is left 'unknown'.

    [bold]Example[/]

      dtpipe synth objects cad-views --meshes ../shared/data/meshes --views 6
      dtpipe eval classes cad-views --alias robot_arm=robot --alias table_workbench=table
    """
    from rich import box
    from rich.table import Table

    from dtpipe.stages._classes import SHIPPED, UNKNOWN, Classifier, training_set

    model = Classifier.load(SHIPPED if classifier == "shipped" else classifier)
    same = _aliases(alias)
    feats, labels, names = training_set(data, per_object=per_object, seed=seed)
    probs = model.probabilities(feats)
    best = probs.argmax(1)
    said = [model.classes[b] if probs[i, b] >= model.min_score else UNKNOWN for i, b in enumerate(best)]
    rows = []
    for c in sorted(set(labels)):
        want = same.get(c, c) if same.get(c, c) in model.classes else UNKNOWN
        got = [s for s, y in zip(said, labels, strict=True) if y == c]
        wrong = {s: got.count(s) for s in sorted(set(got)) if s not in (want, UNKNOWN)}
        rows.append({"class": c, "expected": want, "samples": len(got), "objects": len({n for n, y in zip(names, labels, strict=True) if y == c}),
                     "right": got.count(want), "unknown": got.count(UNKNOWN) if want != UNKNOWN else 0,
                     "wrong": dict(sorted(wrong.items(), key=lambda kv: -kv[1]))})  # fmt: skip
    total = sum(r["samples"] for r in rows)
    result = {"classifier": str(SHIPPED if classifier == "shipped" else classifier), "classes": list(model.classes),
              "min_score": model.min_score, "samples": total, "right": sum(r["right"] for r in rows),
              "unknown": sum(r["unknown"] for r in rows), "rows": rows}  # fmt: skip
    if json_out:
        typer.echo(json.dumps(result, indent=1))
        return
    t = Table(
        title=f"{', '.join(map(str, data))}: {total} samples", title_justify="left", box=box.SIMPLE_HEAD
    )
    for col in ("class", "expected", "objects", "samples", "right", "unknown", "wrong"):
        t.add_column(
            col, justify="left" if col in ("class", "expected", "wrong") else "right", no_wrap=col != "wrong"
        )
    for r in rows:
        t.add_row(r["class"], r["expected"], str(r["objects"]), str(r["samples"]), f"{r['right'] / r['samples']:.0%}",
                  f"{r['unknown'] / r['samples']:.0%}", ", ".join(f"{k} {v}" for k, v in r["wrong"].items()))  # fmt: skip
    con = console()
    con.print(t)
    con.print(f"right {result['right'] / max(total, 1):.1%}, unknown {result['unknown'] / max(total, 1):.1%} "
              f"of {total} samples")  # fmt: skip

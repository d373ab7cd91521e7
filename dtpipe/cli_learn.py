"""The learned models' commands: `dtpipe train`, `dtpipe finetune`, `dtpipe objects` and `dtpipe eval
completion` for completion; `dtpipe train-classifier` and `dtpipe eval classes` for equipment classes."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from dtpipe.cli import _console, guarded
from dtpipe.cli_data import _bad, _progress, eval_app
from dtpipe.completion import ABLATIONS

DataArg = Annotated[
    Path,
    typer.Argument(
        help="Folder of pairs with index.json (`dtpipe synth objects`), or of partial scans (`dtpipe objects`).",
        show_default=False,
    ),
]
OutOpt = Annotated[
    Path, typer.Option("--out", "-o", help="Folder for the model, its training state and loss curves.")
]
StepsOpt = Annotated[
    int, typer.Option("--steps", min=1, help="Optimiser steps (a rerun with more steps resumes).")
]
BatchOpt = Annotated[int, typer.Option("--batch", min=1, help="Clouds a step (the paper: 8).")]
SeedOpt = Annotated[
    int, typer.Option("--seed", help="Seed of initialisation, batches, splits and augmentation.")
]
SidedOpt = Annotated[
    float,
    typer.Option(
        "--sided",
        min=0.0,
        max=1.0,
        help="Share of the samples whose hidden patches are one side or the top of the scan, not a random "
        "pick: the model learns to extend a scan beyond its edge, as completion must.",
    ),
]
ExcludeOpt = Annotated[
    list[str],
    typer.Option(
        "--exclude",
        help="Leave out the pairs of this object (repeatable): a held-out test set.",
        show_default=False,
    ),
]


def _pairs(data: Path, exclude: list[str]):
    from dtpipe.completion.data import PairSet

    pairs = PairSet.load(data)
    if exclude:
        unknown = sorted(set(exclude) - set(pairs.objects))
        if unknown:
            raise _bad("--exclude", ", ".join(unknown), f"objects of {data}/index.json")
        pairs, _ = pairs.split(set(exclude))
    return pairs


def _run(pairs, out: Path, config, label: str) -> None:
    from dtpipe.completion.train import train

    con = _console()
    con.print(
        f"[bold]{label}[/] · {len(pairs)} pairs · {config.steps} steps of {config.batch} · out {out}",
        soft_wrap=True,
    )
    with _progress(con, "training") as bar:
        task = bar.add_task("", total=config.steps)

        def progress(step: int, total: int, parts: dict) -> None:
            bar.update(task, completed=step, description=" ".join(f"{k} {v:.4g}" for k, v in parts.items()))

        desc = train(pairs, out, config, progress=progress)
    last = desc["final_loss"] or {}
    con.print(f"{desc['steps']} steps in {desc['seconds']:.0f} s; last losses " +
              ", ".join(f"{k} {v:.4g}" for k, v in last.items() if k not in ("step", "epoch", "lr", "seconds")))  # fmt: skip
    con.print(
        f"Model in [bold]{out}/model.safetensors[/] (+ model.json); curves in {out}/curves.png and curves.mcap"
    )


def train_command(
    data: DataArg,
    out: OutOpt = Path("model"),
    preset: Annotated[str, typer.Option("--preset", help="Network size: small (CPU) or paper.")] = "small",
    self_supervised: Annotated[
        bool,
        typer.Option(
            "--self-supervised/--supervised",
            help="Learn from the partial scans alone (the paper), or against the complete shapes (a comparison).",
        ),
    ] = True,
    steps: StepsOpt = 10_000,
    batch: BatchOpt = 8,
    lr: Annotated[float, typer.Option("--lr", min=0.0, help="AdamW learning rate.")] = 1e-4,
    seed: SeedOpt = 0,
    sided: SidedOpt = 0.0,
    exclude: ExcludeOpt = [],  # noqa: B006
    without: Annotated[
        list[str],
        typer.Option(
            "--without",
            help="Ablation (repeatable, paper Table 7): "
            + "; ".join(f"{k}: {v}" for k, v in ABLATIONS.items())
            + ".",
            show_default=False,
        ),
    ] = [],  # noqa: B006
) -> None:
    """Train FMPNet on partial/complete pairs; rerun the same command to resume.

    [bold]Example[/]

      dtpipe synth objects pairs --objects 140 --views 8
      dtpipe train pairs --preset small --self-supervised --out models/pretrain
    """
    from dtpipe.completion.losses import LossConfig
    from dtpipe.completion.train import TrainConfig

    try:
        config = TrainConfig(preset=preset, mode="self-supervised" if self_supervised else "supervised", steps=steps,
                             batch=batch, lr=lr, seed=seed, without=tuple(without), loss=LossConfig(sided=sided))  # fmt: skip
    except ValueError as err:
        raise typer.BadParameter(str(err)) from None
    label = f"train {preset} ({config.mode})" + (f" without {', '.join(without)}" if without else "")
    _run(_pairs(data, exclude), out, config, label)


def _levels(text: str) -> tuple[int, ...]:
    out: list[int] = []
    for part in filter(None, text.split(",")):
        a, _, b = part.partition("-")
        out += range(int(a), int(b or a) + 1)
    if any(not 1 <= v <= 6 for v in out):
        raise ValueError
    return tuple(sorted(set(out)))


def finetune_command(
    data: DataArg,
    init: Annotated[
        Path,
        typer.Option(
            "--from",
            help="The pretrained model (model.json / model.safetensors, or their folder).",
            show_default=False,
        ),
    ],
    out: OutOpt = Path("model-finetuned"),
    freeze: Annotated[
        str, typer.Option("--freeze", help="Encoder levels to keep fixed, e.g. 1-3 or 1,2 ('' for none).")
    ] = "1-3",
    level_lr: Annotated[
        str,
        typer.Option("--level-lr", help="Per-level learning rates: LEVELS=LR,... with levels 1-6 or fpn."),
    ] = "4-5=1e-5,6=1e-4,fpn=1e-4",
    lr: Annotated[
        float,
        typer.Option(
            "--lr", min=0.0, help="Learning rate of the decoder and of levels --level-lr leaves out."
        ),
    ] = 1e-4,
    steps: StepsOpt = 2000,
    batch: BatchOpt = 8,
    seed: SeedOpt = 0,
    sided: SidedOpt = 0.0,
    exclude: ExcludeOpt = [],  # noqa: B006
) -> None:
    """Fine-tune a pretrained FMPNet on the target domain (paper 4.5, Table 4's defaults).

    [bold]Example[/]

      dtpipe finetune cad-pairs --from models/pretrain --out models/finetuned --exclude ur10e
    """
    from dtpipe.completion.losses import LossConfig
    from dtpipe.completion.train import TrainConfig

    try:
        frozen = _levels(freeze)
    except ValueError:
        raise _bad("--freeze", freeze, "levels 1-6 as a list or ranges, e.g. 1-3") from None
    rates: dict[str, float] = {}
    try:
        for item in filter(None, level_lr.split(",")):
            key, _, value = item.partition("=")
            for lvl in ["fpn"] if key == "fpn" else _levels(key):
                rates[str(lvl)] = float(value)
    except ValueError:
        raise _bad("--level-lr", level_lr, "LEVELS=LR pairs, e.g. 4-5=1e-5,6=1e-4,fpn=1e-4") from None
    stem = init / "model" if init.is_dir() else init
    try:
        config = TrainConfig(
            init=str(stem), steps=steps, batch=batch, lr=lr, seed=seed, freeze=frozen, level_lr=rates,
            loss=LossConfig(sided=sided),
        )  # fmt: skip
    except ValueError as err:
        raise typer.BadParameter(str(err)) from None
    _run(_pairs(data, exclude), out, config, f"fine-tune {stem}")


def _fmt_row(m: dict) -> list[str]:
    return [f"{m['cd_l2']:.1f}", f"{m['cd_l1']:.1f}", f"{m['ucd_l2']:.1f}"]


def _change(name: str, value: float, baseline: float) -> str:
    """'CD-l2 42.0% lower' (or higher) of a model's mean against a baseline's."""
    gain = 1 - value / baseline if baseline else 0.0
    return f"{name} {abs(gain):.1%} {'lower' if gain >= 0 else 'higher'}"


@eval_app.command("completion")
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
            raise _bad(
                "--model",
                "shipped",
                "a model you trained: no model is shipped in this installation yet (make weights trains one)",
            )
    net, doc = checkpoint.load(path / "model" if path.is_dir() else path)
    con = _console()
    with _progress(con, "completing") as bar:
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


def objects_command(
    runs: Annotated[
        list[Path],
        typer.Argument(
            help="OUTPUT folders of finished runs (`dtpipe run`), or of a `dtpipe batch` (its folders that succeeded).",
            show_default=False,
        ),
    ],
    out: Annotated[
        Path, typer.Option("--out", "-o", help="Folder to write the partial scans and index.json into.")
    ],
    points: Annotated[
        int, typer.Option("--points", min=16, help="Points per object (the model's n_points).")
    ] = 2048,
    min_points: Annotated[
        int, typer.Option("--min-points", min=1, help="Leave out objects the scans caught with fewer points.")
    ] = 200,
    seed: SeedOpt = 0,
    cache: Annotated[
        Path | None,
        typer.Option(
            "--cache",
            help="Cache the runs used (default: the one each run's summary.json names).",
            show_default=False,
        ),
    ] = None,
    force: Annotated[bool, typer.Option("--force", help="Replace the partial scans already in OUT.")] = False,
) -> None:
    """Collect the segmented objects of finished runs as partial scans, to fine-tune FMPNet on a
    plant's own equipment (self-supervised: no complete shapes needed, paper 3.1 and 4.5).

    Each object of each run's segment stage, resampled to --points in the frame the `complete`
    stage gives the model, is written to OUT/<run>_<object>.npy and listed in OUT/index.json.

    [bold]Example[/]

      dtpipe batch archive/ -p pipelines/workshop.yaml -o twins/ --jobs 2
      dtpipe objects twins --out plant-objects
      dtpipe finetune plant-objects --from dtpipe/completion/weights/fmpnet-small --out models/plant
    """
    from rich.table import Table

    from dtpipe.completion.data import objects_of_run, write_partials

    if (out / "index.json").exists() and not force:
        raise _bad(
            "--out", str(out), "a folder without partial scans; it holds index.json already (pass --force)"
        )
    found: list[tuple[str, list]] = []
    for label, run in _runs(runs):
        if any(label == seen for seen, _ in found):
            raise _bad("RUNS", str(run), f"runs of distinct names; '{label}' comes twice")
        found.append((label, objects_of_run(run, cache)))
    doc = write_partials(out, found, n_points=points, min_points=min_points, seed=seed)
    con = _console()
    t = Table(title=f"{len(doc['pairs'])} partial scans in {out}", title_justify="left", show_edge=False)
    for col in ("run", "objects", "kept", "left out (< --min-points)"):
        t.add_column(col, justify="left" if col == "run" else "right")
    for label, clouds in found:
        kept = sum(p["object"].startswith(f"{label}/") for p in doc["pairs"])
        t.add_row(label, str(len(clouds)), str(kept), str(len(clouds) - kept))
    con.print(t)
    con.print(
        f"Fine-tune with: dtpipe finetune {out} --from <pretrained model> --out <folder>", soft_wrap=True
    )


def _runs(paths: list[Path]):
    """(label, run OUTPUT folder) for each path: a run's folder (it holds summary.json), or a batch's
    output (it holds batch.json: each of its folders that succeeded, labelled by its name)."""
    from dtpipe.batch import STATE
    from dtpipe.engine import SUMMARY

    for path in paths:
        if (path / SUMMARY).is_file():
            yield path.resolve().name, path
        elif (path / STATE).is_file():
            doc = json.loads((path / STATE).read_text())
            for f in doc.get("folders", []):
                if f.get("status") in ("ok", "cached"):
                    yield f["name"], path / f["name"]
        else:
            raise _bad("RUNS", str(path), f"the OUTPUT folder of a run ({SUMMARY}) or of a batch ({STATE})")


ViewsArg = Annotated[
    list[Path],
    typer.Argument(help="Folders of views with index.json (`dtpipe synth objects`).", show_default=False),
]
PerObjectOpt = Annotated[
    int, typer.Option("--per-object", min=1, help="Samples an object gives: 1-4 of its views merged, thinned, turned.")
]


def train_classifier_command(
    data: ViewsArg,
    out: Annotated[Path, typer.Option("--out", "-o", help="The model file to write (JSON).")] = Path("classes.json"),
    per_object: PerObjectOpt = 6,
    members: Annotated[int, typer.Option("--members", min=1, help="Networks in the ensemble.")] = 5,
    epochs: Annotated[int, typer.Option("--epochs", min=1, help="Full-batch steps per network.")] = 300,
    min_score: Annotated[
        float,
        typer.Option("--min-score", min=0.0, max=1.0, help="Below this probability an object's class is 'unknown'."),
    ] = 0.5,
    seed: SeedOpt = 0,
) -> None:
    """Train the equipment classifier that segment's `classifier` parameter takes.

    On views of objects whose classes are known: procedural ones, or your own CAD meshes (`dtpipe
    synth objects --meshes`, a mesh's class from its manifest, sub-folder or file name).

    [bold]Example[/]

      dtpipe synth objects views --objects 420 --views 4
      dtpipe synth objects plant-views --meshes plant-cad/ --views 8
      dtpipe train-classifier views plant-views --out plant-classes.json
    """
    from dtpipe.stages._classes import train, training_set

    con = _console()
    with _progress(con, "features") as bar:
        task = bar.add_task("", total=None)
        feats, labels, names = training_set(data, per_object=per_object, seed=seed,
                                            progress=lambda d, t: bar.update(task, completed=d, total=t))  # fmt: skip
    counts = {c: labels.count(c) for c in sorted(set(labels))}
    if len(counts) < 2:
        raise _bad("DATA", " ".join(map(str, data)), f"views of at least two classes (found {', '.join(counts)})")
    trained = {"data": [p.name for p in data], "objects": len(set(names)), "samples": counts,
               "per_object": per_object, "members": members, "epochs": epochs, "seed": seed}  # fmt: skip
    with _progress(con, "training") as bar:
        task = bar.add_task("", total=members * epochs)
        model = train(feats, labels, members=members, epochs=epochs, seed=seed, min_score=min_score,
                      trained=trained, progress=lambda d, t: bar.update(task, completed=d))  # fmt: skip
    model.save(out)
    con.print(f"{len(set(names))} objects, {len(labels)} samples of {len(counts)} classes "
              f"({', '.join(f'{c} {n}' for c, n in counts.items())}); model in [bold]{out}[/]", soft_wrap=True)  # fmt: skip


def _aliases(values: list[str]) -> dict[str, str]:
    out = {}
    for v in values:
        theirs, sep, ours = v.partition("=")
        if not sep or not theirs or not ours:
            raise _bad("--alias", v, "THEIRS=OURS, e.g. robot_arm=robot")
        out[theirs] = ours
    return out


@eval_app.command("classes")
@guarded
def eval_classes(
    data: ViewsArg,
    classifier: Annotated[
        str, typer.Option("--classifier", help="A model file (dtpipe train-classifier), or 'shipped'.")
    ] = "shipped",
    alias: Annotated[
        list[str],
        typer.Option("--alias", help="THEIRS=OURS: a data set's class that is the model's OURS (repeatable).",
                     show_default=False),
    ] = [],  # noqa: B006
    per_object: PerObjectOpt = 6,
    seed: SeedOpt = 0,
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
    t = Table(title=f"{', '.join(map(str, data))}: {total} samples", title_justify="left", box=box.SIMPLE_HEAD)
    for col in ("class", "expected", "objects", "samples", "right", "unknown", "wrong"):
        t.add_column(col, justify="left" if col in ("class", "expected", "wrong") else "right", no_wrap=col != "wrong")
    for r in rows:
        t.add_row(r["class"], r["expected"], str(r["objects"]), str(r["samples"]), f"{r['right'] / r['samples']:.0%}",
                  f"{r['unknown'] / r['samples']:.0%}", ", ".join(f"{k} {v}" for k, v in r["wrong"].items()))  # fmt: skip
    con = _console()
    con.print(t)
    con.print(f"right {result['right'] / max(total, 1):.1%}, unknown {result['unknown'] / max(total, 1):.1%} "
              f"of {total} samples")  # fmt: skip

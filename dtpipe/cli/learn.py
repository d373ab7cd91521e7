"""The learned models' commands: `dtpipe train`, `dtpipe finetune` and `dtpipe objects` for completion,
`dtpipe train-classifier` for equipment classes (`dtpipe eval` scores both)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from dtpipe.cli.common import DataArg, PerObjectOpt, TrainSeedOpt, ViewsArg, bad, console, guarded, progress
from dtpipe.completion import ABLATIONS

app = typer.Typer()  # no name: its commands join dtpipe's top level

OutOpt = Annotated[
    Path, typer.Option("--out", "-o", help="Folder for the model, its training state and loss curves.")
]
StepsOpt = Annotated[
    int, typer.Option("--steps", min=1, help="Optimiser steps (a rerun with more steps resumes).")
]
BatchOpt = Annotated[int, typer.Option("--batch", min=1, help="Clouds a step (the paper: 8).")]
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
            raise bad("--exclude", ", ".join(unknown), f"objects of {data}/index.json")
        pairs, _ = pairs.split(set(exclude))
    return pairs


def _run(pairs, out: Path, config, label: str) -> None:
    from dtpipe.completion.train import train

    con = console()
    con.print(
        f"[bold]{label}[/] · {len(pairs)} pairs · {config.steps} steps of {config.batch} · out {out}",
        soft_wrap=True,
    )
    with progress(con, "training") as bar:
        task = bar.add_task("", total=config.steps)

        def on_step(step: int, total: int, parts: dict) -> None:
            bar.update(task, completed=step, description=" ".join(f"{k} {v:.4g}" for k, v in parts.items()))

        desc = train(pairs, out, config, progress=on_step)
    last = desc["final_loss"] or {}
    con.print(f"{desc['steps']} steps in {desc['seconds']:.0f} s; last losses " +
              ", ".join(f"{k} {v:.4g}" for k, v in last.items() if k not in ("step", "epoch", "lr", "seconds")))  # fmt: skip
    con.print(
        f"Model in [bold]{out}/model.safetensors[/] (+ model.json); curves in {out}/curves.png and curves.mcap"
    )


@app.command("train")
@guarded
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
    seed: TrainSeedOpt = 0,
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


@app.command("finetune")
@guarded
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
    seed: TrainSeedOpt = 0,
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
        raise bad("--freeze", freeze, "levels 1-6 as a list or ranges, e.g. 1-3") from None
    rates: dict[str, float] = {}
    try:
        for item in filter(None, level_lr.split(",")):
            key, _, value = item.partition("=")
            for lvl in ["fpn"] if key == "fpn" else _levels(key):
                rates[str(lvl)] = float(value)
    except ValueError:
        raise bad("--level-lr", level_lr, "LEVELS=LR pairs, e.g. 4-5=1e-5,6=1e-4,fpn=1e-4") from None
    stem = init / "model" if init.is_dir() else init
    try:
        config = TrainConfig(
            init=str(stem), steps=steps, batch=batch, lr=lr, seed=seed, freeze=frozen, level_lr=rates,
            loss=LossConfig(sided=sided),
        )  # fmt: skip
    except ValueError as err:
        raise typer.BadParameter(str(err)) from None
    _run(_pairs(data, exclude), out, config, f"fine-tune {stem}")


@app.command("objects")
@guarded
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
    seed: TrainSeedOpt = 0,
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
        raise bad(
            "--out", str(out), "a folder without partial scans; it holds index.json already (pass --force)"
        )
    found: list[tuple[str, list]] = []
    for label, run in _runs(runs):
        if any(label == seen for seen, _ in found):
            raise bad("RUNS", str(run), f"runs of distinct names; '{label}' comes twice")
        found.append((label, objects_of_run(run, cache)))
    doc = write_partials(out, found, n_points=points, min_points=min_points, seed=seed)
    con = console()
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
            raise bad("RUNS", str(path), f"the OUTPUT folder of a run ({SUMMARY}) or of a batch ({STATE})")


@app.command("train-classifier")
@guarded
def train_classifier_command(
    data: ViewsArg,
    out: Annotated[Path, typer.Option("--out", "-o", help="The model file to write (JSON).")] = Path(
        "classes.json"
    ),
    per_object: PerObjectOpt = 6,
    members: Annotated[int, typer.Option("--members", min=1, help="Networks in the ensemble.")] = 5,
    epochs: Annotated[int, typer.Option("--epochs", min=1, help="Full-batch steps per network.")] = 300,
    min_score: Annotated[
        float,
        typer.Option(
            "--min-score", min=0.0, max=1.0, help="Below this probability an object's class is 'unknown'."
        ),
    ] = 0.5,
    seed: TrainSeedOpt = 0,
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

    con = console()
    with progress(con, "features") as bar:
        task = bar.add_task("", total=None)
        feats, labels, names = training_set(data, per_object=per_object, seed=seed,
                                            progress=lambda d, t: bar.update(task, completed=d, total=t))  # fmt: skip
    counts = {c: labels.count(c) for c in sorted(set(labels))}
    if len(counts) < 2:
        raise bad(
            "DATA", " ".join(map(str, data)), f"views of at least two classes (found {', '.join(counts)})"
        )
    trained = {"data": [p.name for p in data], "objects": len(set(names)), "samples": counts,
               "per_object": per_object, "members": members, "epochs": epochs, "seed": seed}  # fmt: skip
    with progress(con, "training") as bar:
        task = bar.add_task("", total=members * epochs)
        model = train(feats, labels, members=members, epochs=epochs, seed=seed, min_score=min_score,
                      trained=trained, progress=lambda d, t: bar.update(task, completed=d))  # fmt: skip
    model.save(out)
    con.print(f"{len(set(names))} objects, {len(labels)} samples of {len(counts)} classes "
              f"({', '.join(f'{c} {n}' for c, n in counts.items())}); model in [bold]{out}[/]", soft_wrap=True)  # fmt: skip

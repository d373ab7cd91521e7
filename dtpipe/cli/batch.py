"""`dtpipe batch`: one pipeline run per scan folder, in parallel, with one shared cache."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dtpipe.cli.common import CacheOpt, SetOpt, console, guarded, open_cache

FAILED_EXIT = 3

app = typer.Typer()  # no name: its commands join dtpipe's top level


@app.command()
@guarded
def batch(
    root: Annotated[Path, typer.Argument(help="The folder that holds the scan folders.", show_default=False)],
    pipeline: Annotated[
        Path,
        typer.Option("--pipeline", "-p", help="The pipeline file every folder runs.", show_default=False),
    ],
    output: Annotated[
        Path,
        typer.Option(
            "--output", "-o", help="Each folder's outputs go to OUTPUT/<folder>/.", show_default=False
        ),
    ],
    pattern: Annotated[
        str | None,
        typer.Option(
            "--pattern",
            help="Glob of folders under ROOT, e.g. 'site_*' or '*/2026-*' (default: every folder holding scan files).",
            show_default=False,
        ),
    ] = None,
    jobs: Annotated[
        int,
        typer.Option(
            "--jobs",
            "-j",
            min=1,
            help="Folders run at once, each in a worker process, so a crash costs that folder only (with --scheduler local: its workers).",
        ),
    ] = 1,
    scheduler: Annotated[
        str | None,
        typer.Option(
            "--scheduler",
            help="Run on Dask: a scheduler address (tcp://host:8786), or 'local' for a LocalCluster of --jobs workers.",
            show_default=False,
        ),
    ] = None,
    retries: Annotated[
        int, typer.Option("--retries", min=0, help="Times a failed folder is run again (not for bad input).")
    ] = 1,
    set_: SetOpt = [],  # noqa: B006 (typer needs a literal default)
    cache: CacheOpt = None,
    dry_run: Annotated[
        bool,
        typer.Option(
            "--dry-run", "-n", help="Say per folder 'up to date' or what would run and why; run nothing."
        ),
    ] = False,
    no_report: Annotated[
        bool, typer.Option("--no-report", help="Do not write each folder's report.html.")
    ] = False,
) -> None:
    """Reprocess every scan folder under ROOT with one pipeline: failures are isolated and retried,
    folders already up to date are not run again, OUTPUT/batch.json (and batch.html, linking each
    folder's report.html) says what became of each.

    Exit codes: 0 every folder succeeded, 3 some failed (the rest finished), 2 a usage error.

    [bold]Examples[/]

      dtpipe batch archive/ --pipeline pipelines/workshop.yaml --output twins/ --jobs 2
      dtpipe batch archive/ -p workshop.yaml -o twins/ --pattern 'hall_*/2026-*' --retries 2
      dtpipe batch archive/ -p workshop.yaml -o twins/ --scheduler tcp://scheduler:8786
      dtpipe batch archive/ -p workshop.yaml -o twins/ --set mesh.depth=10 --dry-run
    """
    import shlex
    import sys
    from dataclasses import replace

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from dtpipe import batch as b
    from dtpipe import config
    from dtpipe.display import batch_table, preview_table

    con = console()
    command = shlex.join(["dtpipe", *sys.argv[1:]]) if sys.argv[1:2] == ["batch"] else "dtpipe batch"
    found = b.jobs(root, pipeline, output, Path("."), pattern=pattern, overrides=set_, command=command)
    first = next((j for j in found if j.inputs), found[0])  # the pipeline checked once, on real scans
    pipe = config.load(pipeline, overrides=set_, output=first.output, inputs=first.inputs or None)
    store = open_cache(cache, pipe.cache)  # the pipeline may name the cache: known only now
    todo = [replace(j, cache=str(store.root), report=not no_report) for j in found]
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    if dry_run:
        with Progress(*columns, console=con, transient=True) as bar:
            looks = [b.preview(j) for j in bar.track(todo, description="planning")]
        con.print(preview_table(looks, pipe.name))
        fresh = sum(p.up_to_date for p in looks)
        con.print(f"{len(looks) - fresh} would run, {fresh} up to date; nothing was run", soft_wrap=True)
        return
    if scheduler:
        executor: b.Executor = b.Dask(scheduler, jobs, gpu=b.needs_gpu(pipe))
        kind = f"Dask {scheduler} ({executor.slots} worker threads)"
    else:
        executor = b.Processes(jobs)  # never this process: a native crash must not end the batch
        kind = f"{jobs} process{'es' if jobs > 1 else ''}"
    state = b.Batch(str(pipeline.resolve()), str(root.resolve()), str(output.resolve()), kind)
    con.print(f"[bold]{pipe.name}[/] · {len(todo)} folder(s) · {kind} · output {output} · cache {store.root}",
              soft_wrap=True)  # fmt: skip
    with Progress(*columns, console=con, transient=True) as bar:
        task = bar.add_task("folders", total=len(todo))

        def on_event(kind: str, outcome: b.Outcome, st: b.Batch) -> None:
            c = st.counts()
            finished = c["ok"] + c["cached"] + c["failed"]
            desc = f"ok {c['ok']} · cached {c['cached']} · failed {c['failed']} · running {c['running']}"
            bar.update(task, completed=finished, description=desc)
            if kind == "failed":
                bar.console.print(f"[red]failed[/] {outcome.name}: {outcome.error}", soft_wrap=True)

        try:
            b.run_batch(todo, executor, state, retries=retries, on_event=on_event)
        finally:
            executor.close()
    con.print(batch_table(state))
    c = state.counts()
    con.print(f"{c['ok']} ran, {c['cached']} up to date, {c['failed']} failed in {state.seconds:.1f} s; "
              f"{Path(state.output) / b.STATE}", soft_wrap=True)  # fmt: skip
    if c["failed"]:
        raise typer.Exit(FAILED_EXIT)

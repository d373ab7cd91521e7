"""`dtpipe run` and the commands around one run: validate its pipeline file, list the stages, write
and serve its report, inspect its record."""

from __future__ import annotations

import functools
import sys
from pathlib import Path
from typing import Annotated

import typer

from dtpipe.cli.common import CacheOpt, JsonOpt, PipelineArg, SetOpt, console, guarded, open_cache, print_json

app = typer.Typer()  # no name: its commands join dtpipe's top level


@app.command()
@guarded
def run(
    pipeline: PipelineArg,
    output: Annotated[
        Path | None,
        typer.Option(
            "--output", "-o", help="Output folder (overrides the file's 'output').", show_default=False
        ),
    ] = None,
    set_: SetOpt = [],  # noqa: B006 (typer needs a literal default)
    input_: Annotated[
        list[str],
        typer.Option(
            "--input",
            "-i",
            help="Scan files or globs to use instead of the file's 'inputs' (repeatable).",
            show_default=False,
        ),
    ] = [],  # noqa: B006
    force: Annotated[
        list[str],
        typer.Option(
            "--force", "-f", help="Rerun this stage even if cached (repeatable).", show_default=False
        ),
    ] = [],  # noqa: B006
    from_: Annotated[
        str | None,
        typer.Option("--from", help="Rerun this stage and everything downstream of it.", show_default=False),
    ] = None,
    until: Annotated[
        str | None,
        typer.Option("--until", help="Stop after this stage (runs only what it needs).", show_default=False),
    ] = None,
    dry_run: Annotated[
        bool, typer.Option("--dry-run", "-n", help="Say per stage 'cached' or why it would run; run nothing.")
    ] = False,
    cache: CacheOpt = None,
    memory: Annotated[
        str | None,
        typer.Option(
            "--memory",
            help="Memory budget, e.g. 8G: a stage that would need more stops before it starts (overrides the pipeline's memory).",
            show_default=False,
        ),
    ] = None,
    no_record: Annotated[bool, typer.Option("--no-record", help="Do not write run.mcap.")] = False,
    no_report: Annotated[bool, typer.Option("--no-report", help="Do not write report.html.")] = False,
    quiet: Annotated[
        bool, typer.Option("--quiet", "-q", help="Print only errors and the output folder.")
    ] = False,
) -> None:
    """Run a pipeline: reuse every cached stage, run the rest, write the models, run.mcap, summary.json and report.html.

    [bold]Examples[/]

      dtpipe run examples/workshop.yaml
      dtpipe run workshop.yaml --set denoise.radius=0.08 --dry-run
      dtpipe run workshop.yaml --from mesh --output /tmp/twin
      dtpipe run pipelines/scan-to-mesh.yaml --input 'site/*.e57' --output site/twin
    """
    from rich.markup import escape

    from dtpipe import config, engine
    from dtpipe.display import Display, dry_run_table, summary_table

    pipe = config.load(pipeline, overrides=set_, output=output, inputs=input_ or None, memory=memory)
    store = open_cache(cache, pipe.cache)
    p = engine.plan(pipe, store, force=force, from_=from_, until=until)
    con = console()
    if dry_run:
        con.print(dry_run_table(p))
        n = len(p.to_run)
        con.print(f"{n} of {sum(s.selected for s in p.steps)} stage(s) would run; cache {store.root}")
        return
    if not quiet:
        con.print(
            f"[bold]{pipe.name}[/] · {len(pipe.inputs)} input file(s) · output {pipe.output} · cache {store.root}",
            soft_wrap=True,
        )
    import shlex

    command = shlex.join(
        [
            "dtpipe",
            "run",
            str(pipeline),
            *(["--output", str(output)] if output else []),
            *(a for i in input_ for a in ("--input", i)),
            *(a for s in set_ for a in ("--set", s)),
            *(["--cache", str(cache)] if cache else []),  # a resume must find the stages already cached
            *(["--memory", memory] if memory else []),
            *(["--no-record"] if no_record else []),
            *(["--no-report"] if no_report else []),
        ]
    )
    with Display(con, quiet=quiet) as display:
        result = engine.execute(p, store, observer=display, record=not no_record, command=command)
    if not quiet:
        con.print(summary_table(result.summary))
    written = [engine.SUMMARY, engine.RESOLVED]
    if not no_report:
        written.append(_report(con, result.output, store))
    names = ", ".join([*(o["path"] for o in result.summary["outputs"]), *filter(None, written)])
    con.print(f"Outputs in [bold]{escape(str(result.output))}[/]: {escape(names)}", soft_wrap=True)


def _report(con, output: Path, store) -> str | None:
    """Write OUTPUT/report.html after a run; a report that fails costs the run nothing (a warning)."""
    from dtpipe import report

    try:
        path, _ = report.write(output, store)
    except Exception as e:  # the run's results are written; the page is extra
        con.print(f"[yellow]warning[/] report.html not written: {type(e).__name__}: {e}", soft_wrap=True)
        return None
    return path.name


@app.command("report")
@guarded
def report_cmd(
    output: Annotated[Path, typer.Argument(help="Output folder of a `dtpipe run`.", show_default=False)],
    cache: CacheOpt = None,
) -> None:
    """Write OUTPUT/report.html: the run, registration, cleaning, segments, completion, the twin in 3D
    and the scores, as one page that opens offline.

    [bold]Examples[/]

      dtpipe report examples/out
      dtpipe report site/twin --cache /data/dtpipe-cache
    """
    from rich.markup import escape

    from dtpipe import report
    from dtpipe.cache import Cache

    path, notes = report.write(output, Cache(cache) if cache is not None else None)
    con = console()
    for note in notes:
        con.print(f"[yellow]left out[/] {escape(note)}", soft_wrap=True)
    con.print(f"Wrote [bold]{escape(str(path))}[/]", soft_wrap=True)


@app.command()
@guarded
def view(
    output: Annotated[Path, typer.Argument(help="Output folder of a `dtpipe run`.", show_default=False)],
    port: Annotated[
        int, typer.Option("--port", min=0, max=65535, help="Port on 127.0.0.1 (0: any free one).")
    ] = 8765,
    browser: Annotated[
        bool, typer.Option("--browser/--no-browser", help="Open the page in the browser, where there is one.")
    ] = True,
    cache: CacheOpt = None,
) -> None:
    """Serve OUTPUT's report and twin on 127.0.0.1 and open them in the browser (Ctrl-C stops).

    Writes report.html first when the folder has none or the run, its twin or its scores are newer.
    Only this machine can connect.

    [bold]Examples[/]

      dtpipe view examples/out
      dtpipe view site/twin --port 9000 --no-browser
    """
    import errno
    import http.server
    import webbrowser

    from rich.markup import escape

    from dtpipe import report
    from dtpipe.cache import Cache
    from dtpipe.errors import BadInput, FileSystemError

    if report.stale(output):
        report.write(output, Cache(cache) if cache is not None else None)

    class Quiet(http.server.SimpleHTTPRequestHandler):
        def log_message(self, *args) -> None:  # the terminal shows the URL, not every request
            pass

    handler = functools.partial(Quiet, directory=str(output))
    try:
        server = http.server.ThreadingHTTPServer(("127.0.0.1", port), handler)
    except OSError as e:
        if e.errno == errno.EADDRINUSE:
            raise BadInput(
                "--port",
                f"port {port} on 127.0.0.1 is in use",
                fix="give another --port, or 0 for any free one",
            ) from None
        raise FileSystemError(e) from None
    url = f"http://127.0.0.1:{server.server_address[1]}/report.html"
    con = console()
    con.print(f"Serving [bold]{escape(str(output))}[/] at {url} (Ctrl-C stops)", soft_wrap=True)
    sys.stdout.flush()
    if browser:
        try:
            webbrowser.get().open(url)
        except webbrowser.Error:  # no browser on this machine (a server, a container): the URL is printed
            pass
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()


@app.command()
@guarded
def validate(pipeline: PipelineArg, set_: SetOpt = []) -> None:  # noqa: B006
    """Check a pipeline file (keys, types, bounds, stage wiring, input files) without running it."""
    from dtpipe import config

    pipe = config.load(pipeline, overrides=set_)
    chain = " -> ".join(n.tag for n in pipe.nodes)
    console().print(
        f"[green]ok[/] {pipeline}: '{pipe.name}', {len(pipe.inputs)} input file(s), {len(pipe.nodes)} stages: {chain}",
        soft_wrap=True,  # one line however long the path: scripts grep it
    )


@app.command()
@guarded
def stages(
    name: Annotated[
        str | None, typer.Argument(help="A stage type; omit to list every stage.", show_default=False)
    ] = None,
    markdown: Annotated[
        bool,
        typer.Option("--markdown", help="Print the pipeline-file reference (docs/pipeline-reference.md)."),
    ] = False,
    as_json: JsonOpt = False,
) -> None:
    """Every stage with every parameter: type, default, bounds and help."""
    from dtpipe import reference, registry
    from dtpipe.display import stage_table

    if markdown:
        typer.echo(reference.markdown(), nl=False)
        return
    if name is not None and name not in registry.names():
        from dtpipe.config import did_you_mean
        from dtpipe.errors import ConfigError

        raise ConfigError(
            f"unknown stage type '{name}'{did_you_mean(name, registry.names())}; stage types are: {', '.join(registry.names())}"
        )
    types = [name] if name else registry.names()
    if as_json:
        print_json({"stages": [reference.stage_json(registry.get(t)) for t in types]})
        return
    con = console()
    for t in types:
        con.print(stage_table(registry.get(t), full=name is not None))


@app.command()
@guarded
def inspect(
    record: Annotated[Path, typer.Argument(help="An MCAP record, e.g. out/run.mcap.", show_default=False)],
    as_json: JsonOpt = False,
) -> None:
    """Topics, message counts, schemas and stage timings of a run record (a cached stage shows the
    time it took when it ran)."""
    import json

    from rich.table import Table

    from dtpipe.record import read_info

    info = read_info(record)
    if as_json:
        print_json(info.as_json())
        return
    con = console()
    meta = info.metadata.get("dtpipe", {})
    if meta:
        con.print(
            f"[bold]{meta.get('pipeline')}[/] · run {meta.get('run_id')} · dtpipe {meta.get('dtpipe')} · config {meta.get('config_hash')}"
        )
    t = Table(title="topics", title_justify="left")
    t.add_column("topic")
    t.add_column("schema")
    t.add_column("messages", justify="right")
    for tp in info.topics:
        t.add_row(tp.topic, tp.schema, str(tp.messages))
    con.print(t)
    s = Table(title="stages", title_justify="left")
    for col in ("stage", "type", "status", "compute s", "recorded points", "key"):
        s.add_column(col, justify="right" if col in ("compute s", "recorded points") else "left")
    for tag, m in info.stages:
        pts = ""
        if int(m.get("total_points", 0)):
            pts = f"{int(m['recorded_points']):,}" + (
                f" of {int(m['total_points']):,}" if m.get("downsampled") == "true" else ""
            )
        secs = f"{float(m.get('compute_seconds', m.get('seconds', 0))):.2f}"
        s.add_row(tag, m.get("type", ""), m.get("status", ""), secs, pts, m.get("key", "")[:12])
    con.print(s)
    summ = info.metadata.get("summary")
    if summ:
        con.print(
            f"status {summ['status']}, {summ['seconds']} s; ran {', '.join(json.loads(summ['ran'])) or 'nothing'}"
        )

"""The `dtpipe` command line.

Each command imports what it needs inside itself, so `dtpipe --help` answers at once. Library code
raises typed errors (dtpipe.errors); this module alone prints them, as one line, and maps them to exit
codes: 0 ok, 1 a stage failed, 2 usage, configuration or input error, 130 interrupted.
"""

from __future__ import annotations

import functools
import os
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from dtpipe import __version__

app = typer.Typer(
    name="dtpipe",
    help="Factory scans to digital twins: register, clean, segment, complete, mesh and export, every step cached and recorded.",
    rich_markup_mode="rich",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=True,  # --install-completion, --show-completion (bash, zsh, fish, PowerShell)
    context_settings={"help_option_names": ["-h", "--help"]},
)
cache_app = typer.Typer(help="Inspect and trim the artefact cache.", no_args_is_help=True)
app.add_typer(cache_app, name="cache")

_state = {"debug": bool(os.environ.get("DTPIPE_DEBUG"))}


def _console(stderr: bool = False):
    from rich.console import Console

    return Console(stderr=stderr, highlight=False)


def _fail(message: str, code: int) -> typer.Exit:
    _console(stderr=True).print(f"[bold red]error[/] {message}", soft_wrap=True)
    return typer.Exit(code)


def _json(doc: Any) -> None:
    """Print `doc` as JSON on stdout, for scripts: nothing else goes there."""
    import json

    typer.echo(json.dumps(doc, indent=1))


def guarded(fn):
    """Turn dtpipe errors into one line on stderr and an exit code; --debug shows the traceback."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        from dtpipe.errors import DtpipeError, FileSystemError

        try:
            return fn(*args, **kwargs)
        except (typer.Exit, typer.Abort, typer.BadParameter):  # typer prints usage errors, exit 2
            raise
        except DtpipeError as e:
            if _state["debug"]:
                raise
            raise _fail(str(e), e.exit_code) from None
        except OSError as e:  # permissions, a full or read-only disk: the file and what to do
            if _state["debug"]:
                raise
            raise _fail(str(FileSystemError(e)), FileSystemError.exit_code) from None
        except KeyboardInterrupt:
            raise _fail("interrupted; finished stages are cached", 130) from None
        except Exception as e:
            if _state["debug"]:
                raise
            raise _fail(
                f"internal error: {type(e).__name__}: {e} (run with --debug for the traceback)", 1
            ) from None

    return wrapper


def _version(value: bool) -> None:
    if not value:
        return
    import importlib
    import importlib.metadata

    typer.echo(f"dtpipe {__version__} (Python {sys.version.split()[0]})")
    ok = True
    for module, label in (("open3d", "open3d"), ("torch", "torch"), ("pxr.Usd", "usd-core (pxr)")):
        try:
            mod = importlib.import_module(module)
            version = getattr(mod, "__version__", None) or importlib.metadata.version("usd-core")
            extra = ""
            if module == "torch":
                extra = f", CUDA {'available: ' + mod.cuda.get_device_name(0) if mod.cuda.is_available() else 'not available'}"
            typer.echo(f"  {label:<16} {version} ok{extra}")
        except Exception as e:  # report every broken native part, then fail
            ok = False
            hint = " (install the system library: apt-get install libusb-1.0-0)" if "libusb" in str(e) else ""
            typer.echo(f"  {label:<16} FAILED to load: {e}{hint}", err=True)
    raise typer.Exit(0 if ok else 1)


@app.callback()
def _main(
    version: Annotated[
        bool,
        typer.Option(
            "--version",
            callback=_version,
            is_eager=True,
            help="Show versions, check that open3d, torch and pxr load, and exit.",
        ),
    ] = False,
    debug: Annotated[
        bool,
        typer.Option(
            "--debug", help="Show full tracebacks instead of one-line errors (also after the command)."
        ),
    ] = False,
) -> None:
    if debug:
        _state["debug"] = True


PipelineArg = Annotated[Path, typer.Argument(help="Pipeline file (YAML).", show_default=False)]
SetOpt = Annotated[
    list[str],
    typer.Option(
        "--set", "-s", help="Override a parameter: TAG.PARAM=VALUE (repeatable).", show_default=False
    ),
]
JsonOpt = Annotated[
    bool, typer.Option("--json", help="Print JSON for scripts instead of tables (schemas: docs/cli-json.md).")
]
CacheOpt = Annotated[
    Path | None,
    typer.Option(
        "--cache",
        help="Cache folder (default: $DTPIPE_CACHE, the pipeline's 'cache', or ~/.cache/dtpipe).",
        show_default=False,
    ),
]


def _open_cache(flag: Path | None, pipeline_cache: Path | None = None):
    from dtpipe.cache import Cache

    if flag is not None:
        return Cache(flag)
    if os.environ.get("DTPIPE_CACHE"):
        return Cache()
    return Cache(pipeline_cache)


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
    store = _open_cache(cache, pipe.cache)
    p = engine.plan(pipe, store, force=force, from_=from_, until=until)
    con = _console()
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
    con = _console()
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
    con = _console()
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
    _console().print(
        f"[green]ok[/] {pipeline}: '{pipe.name}', {len(pipe.inputs)} input file(s), {len(pipe.nodes)} stages: {chain}"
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
        _json({"stages": [reference.stage_json(registry.get(t)) for t in types]})
        return
    con = _console()
    for t in types:
        con.print(stage_table(registry.get(t), full=name is not None))


@cache_app.command("ls")
@guarded
def cache_ls(cache: CacheOpt = None, as_json: JsonOpt = False) -> None:
    """List cache entries: stage, key, size, created and last use."""
    import time

    from rich.table import Table

    from dtpipe.cache import human_size

    store = _open_cache(cache)
    entries = sorted(store.entries(), key=lambda e: e.last_used, reverse=True)
    if as_json:
        _json(
            {
                "root": str(store.root),
                "bytes": sum(e.size for e in entries),
                "entries": [e.as_json() for e in entries],
            }
        )
        return
    t = Table(
        title=f"{store.root}: {len(entries)} entries, {human_size(sum(e.size for e in entries))}",
        title_justify="left",
    )
    for col in ("stage", "tag", "key", "size", "created", "last used"):
        t.add_column(col, justify="right" if col == "size" else "left")
    fmt = "%Y-%m-%d %H:%M"
    for e in entries:
        t.add_row(
            e.stage,
            e.status.get("tag", ""),
            e.key[:12],
            human_size(e.size),
            time.strftime(fmt, time.localtime(e.created)),
            time.strftime(fmt, time.localtime(e.last_used)),
        )
    _console().print(t)


@cache_app.command("gc")
@guarded
def cache_gc(
    keep_last: Annotated[
        int | None,
        typer.Option(
            "--keep-last", help="Keep entries used by the last N runs; delete the rest.", show_default=False
        ),
    ] = None,
    max_size: Annotated[
        str | None,
        typer.Option(
            "--max-size",
            help="Then delete least recently used entries until the cache fits, e.g. 20G.",
            show_default=False,
        ),
    ] = None,
    cache: CacheOpt = None,
) -> None:
    """Delete cache entries: those no recent run used, or the least recently used beyond a size."""
    from dtpipe.cache import human_size, parse_size

    store = _open_cache(cache)
    removed, freed = store.gc(keep_last=keep_last, max_size=parse_size(max_size) if max_size else None)
    left = store.entries()
    _console().print(
        f"removed {len(removed)} entries ({human_size(freed)}); {len(left)} left ({human_size(sum(e.size for e in left))})"
    )


@cache_app.command("verify")
@guarded
def cache_verify(cache: CacheOpt = None) -> None:
    """Re-hash every entry. A corrupt entry is reported and dropped with every entry built from it,
    so the next run recomputes them."""
    from rich.markup import escape
    from rich.progress import track

    store = _open_cache(cache)
    entries = store.entries()
    bad = []
    con = _console()
    for e in track(
        entries, description="verifying", console=con, transient=True, disable=not con.is_terminal
    ):
        problem = store.verify(e)
        if problem:
            bad.append(e)
            con.print(
                f"[red]corrupt[/] {e.stage}/{e.key[:12]} ({e.status.get('tag', '')}): {escape(problem)}; it will be recomputed"
            )
    built = store.downstream(e.key for e in bad)
    for e in built:
        con.print(
            f"[yellow]dropped[/] {e.stage}/{e.key[:12]} ({e.status.get('tag', '')}): built from a corrupt entry"
        )
    for e in bad + built:
        store.invalidate(e)
    con.print(f"{len(entries)} entries checked, {len(bad)} corrupt, {len(built)} built from them dropped")
    if bad:
        raise typer.Exit(1)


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
        _json(info.as_json())
        return
    con = _console()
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


import dtpipe.cli_batch  # noqa: E402, F401 (registers `dtpipe batch`; uses `guarded` above)
from dtpipe.cli_data import eval_app, synth_app  # noqa: E402 (they use `guarded` above)
from dtpipe.cli_learn import finetune_command, objects_command, train_classifier_command, train_command  # noqa: E402

app.command("train")(guarded(train_command))
app.command("finetune")(guarded(finetune_command))
app.command("objects")(guarded(objects_command))
app.command("train-classifier")(guarded(train_classifier_command))
app.add_typer(synth_app, name="synth")
app.add_typer(eval_app, name="eval")


def main() -> None:
    # --debug may come anywhere on the line (dtpipe run x.yaml --debug), not only before the command.
    if "--debug" in sys.argv[1:]:
        _state["debug"] = True
        sys.argv = [a for a in sys.argv if a != "--debug"]
    app(prog_name="dtpipe")  # also under `python -m dtpipe`: help, errors and completion say dtpipe


if __name__ == "__main__":
    main()

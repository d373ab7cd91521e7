"""`dtpipe cache ls|gc|verify`: inspect and trim the artefact cache."""

from __future__ import annotations

from typing import Annotated

import typer

from dtpipe.cli.common import CacheOpt, JsonOpt, console, guarded, open_cache, print_json

app = typer.Typer(name="cache", help="Inspect and trim the artefact cache.", no_args_is_help=True)


@app.command("ls")
@guarded
def cache_ls(cache: CacheOpt = None, as_json: JsonOpt = False) -> None:
    """List cache entries: stage, key, size, created and last use."""
    import time

    from rich.table import Table

    from dtpipe.cache import human_size

    store = open_cache(cache)
    entries = sorted(store.entries(), key=lambda e: e.last_used, reverse=True)
    if as_json:
        print_json(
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
    console().print(t)


@app.command("gc")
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

    store = open_cache(cache)
    removed, freed = store.gc(keep_last=keep_last, max_size=parse_size(max_size) if max_size else None)
    left = store.entries()
    console().print(
        f"removed {len(removed)} entries ({human_size(freed)}); {len(left)} left ({human_size(sum(e.size for e in left))})"
    )


@app.command("verify")
@guarded
def cache_verify(cache: CacheOpt = None) -> None:
    """Re-hash every entry. A corrupt entry is reported and dropped with every entry built from it,
    so the next run recomputes them."""
    from rich.markup import escape
    from rich.progress import track

    store = open_cache(cache)
    entries = store.entries()
    bad = []
    con = console()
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

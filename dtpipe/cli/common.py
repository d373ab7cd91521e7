"""What every command group shares: the options several commands take, the console, the error guard
that maps dtpipe errors to exit codes, and small output helpers.

This module imports only typer and the standard library; rich and dtpipe's library modules load when a
command runs.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path
from typing import Annotated, Any

import typer

# Shared by `guarded` and the --debug flag (which may come anywhere on the command line).
state = {"debug": bool(os.environ.get("DTPIPE_DEBUG"))}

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
# --seed says what it drives: the bytes `dtpipe synth` writes, or a learned model's training and sampling.
SynthSeedOpt = Annotated[
    int, typer.Option("--seed", help="Random seed: the same seed writes the same bytes.")
]
TrainSeedOpt = Annotated[
    int, typer.Option("--seed", help="Seed of initialisation, batches, splits and augmentation.")
]
DataArg = Annotated[
    Path,
    typer.Argument(
        help="Folder of pairs with index.json (`dtpipe synth objects`), or of partial scans (`dtpipe objects`).",
        show_default=False,
    ),
]
ViewsArg = Annotated[
    list[Path],
    typer.Argument(help="Folders of views with index.json (`dtpipe synth objects`).", show_default=False),
]
PerObjectOpt = Annotated[
    int,
    typer.Option(
        "--per-object", min=1, help="Samples an object gives: 1-4 of its views merged, thinned, turned."
    ),
]


def console(stderr: bool = False):
    """A rich console for tables and messages, on stdout (or stderr)."""
    from rich.console import Console

    return Console(stderr=stderr, highlight=False)


def fail(message: str, code: int) -> typer.Exit:
    """Print `message` as one error line on stderr; raise the returned exit."""
    console(stderr=True).print(f"[bold red]error[/] {message}", soft_wrap=True)
    return typer.Exit(code)


def print_json(doc: Any) -> None:
    """Print `doc` as JSON on stdout, for scripts: nothing else goes there."""
    import json

    typer.echo(json.dumps(doc, indent=1))


def bad(option: str, found: str, expected: str) -> typer.BadParameter:
    """A usage error (exit 2) naming the option, the value given and what it takes."""
    return typer.BadParameter(f"got {found!r}; expected {expected}", param_hint=option)


def progress(con, label: str):
    """A transient progress bar on `con`: label, bar, done of total, time left."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(TextColumn(label), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(), console=con,
                    transient=True)  # fmt: skip


def open_cache(flag: Path | None, pipeline_cache: Path | None = None):
    """The cache a command uses: --cache, else $DTPIPE_CACHE, else the pipeline's, else the default."""
    from dtpipe.cache import Cache

    if flag is not None:
        return Cache(flag)
    if os.environ.get("DTPIPE_CACHE"):
        return Cache()
    return Cache(pipeline_cache)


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
            if state["debug"]:
                raise
            raise fail(str(e), e.exit_code) from None
        except OSError as e:  # permissions, a full or read-only disk: the file and what to do
            if state["debug"]:
                raise
            raise fail(str(FileSystemError(e)), FileSystemError.exit_code) from None
        except KeyboardInterrupt:
            raise fail("interrupted; finished stages are cached", 130) from None
        except Exception as e:
            if state["debug"]:
                raise
            raise fail(
                f"internal error: {type(e).__name__}: {e} (run with --debug for the traceback)", 1
            ) from None

    return wrapper

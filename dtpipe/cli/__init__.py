"""The `dtpipe` command line.

Each command group is a module with its own `typer.Typer`; `GROUPS` mounts them, in the order
`dtpipe --help` lists them (a group without a name adds its commands at the top level). Each command
imports what it needs inside itself, so `dtpipe --help` answers at once. Library code raises typed
errors (dtpipe.errors); the CLI alone prints them, as one line, and maps them to exit codes: 0 ok,
1 a stage failed, 2 usage, configuration or input error, 130 interrupted.
"""

from __future__ import annotations

import sys
from typing import Annotated

import typer

from dtpipe import __version__
from dtpipe.cli import batch, cache, learn, run, synth
from dtpipe.cli import eval as eval_group  # `dtpipe eval` (the name `eval` is Python's)
from dtpipe.cli.common import state

app = typer.Typer(
    name="dtpipe",
    help="Factory scans to digital twins: register, clean, segment, complete, mesh and export, every step cached and recorded.",
    rich_markup_mode="rich",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=True,  # --install-completion, --show-completion (bash, zsh, fish, PowerShell)
    context_settings={"help_option_names": ["-h", "--help"]},
)

# run/report/view/validate/stages/inspect, batch, train/finetune/objects/train-classifier, then the groups
GROUPS = (run.app, batch.app, learn.app, cache.app, synth.app, eval_group.app)
for group in GROUPS:
    app.add_typer(group)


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
        state["debug"] = True


def main() -> None:
    # --debug may come anywhere on the line (dtpipe run x.yaml --debug), not only before the command.
    if "--debug" in sys.argv[1:]:
        state["debug"] = True
        sys.argv = [a for a in sys.argv if a != "--debug"]
    app(prog_name="dtpipe")  # also under `python -m dtpipe`: help, errors and completion say dtpipe


__all__ = ["app", "main"]

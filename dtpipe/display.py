"""What a person sees while dtpipe runs: one line per stage with a bar, warnings above, a table at the end.

On a terminal this is a live rich display; in a log file (CI, cluster jobs) it is one plain line per
finished stage. Only the CLI uses this module; the engine reports through `engine.Observer`.
"""

from __future__ import annotations

import logging
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, Progress, SpinnerColumn, TaskID, TextColumn, TimeElapsedColumn
from rich.table import Table
from rich.text import Text

from dtpipe.cache import human_size
from dtpipe.engine import Observer, Plan, StageResult, Step

STATUS_STYLE = {"run": "green", "cached": "cyan", "failed": "bold red", "skipped": "dim"}


def counts_text(counts: dict[str, int]) -> str:
    keys = [k for k in ("items", "points", "triangles", "files") if k in counts]
    return ", ".join(f"{counts[k]:,} {k}" for k in keys)


class _Bar(BarColumn):
    """A bar only for stages that have started; waiting and skipped stages show none."""

    def render(self, task):  # type: ignore[no-untyped-def]
        return super().render(task) if task.started else Text(" " * (self.bar_width or 0))


class _Spinner(SpinnerColumn):
    def render(self, task):  # type: ignore[no-untyped-def]
        return super().render(task) if task.started else Text(" ")


class Display(Observer):
    """Live progress for `dtpipe run`."""

    def __init__(self, console: Console, *, quiet: bool = False) -> None:
        self.console = console
        self.quiet = quiet
        self.live = console.is_terminal and not quiet
        self.progress = Progress(
            _Spinner(finished_text=" "),
            TextColumn("{task.fields[tag]:<14} [dim]{task.fields[type]:<11}[/]"),
            _Bar(bar_width=28),
            TextColumn("{task.fields[state]}"),
            TimeElapsedColumn(),
            console=console,
            transient=False,
            disable=not self.live,
        )
        self.tasks: dict[str, TaskID] = {}

    def __enter__(self) -> Display:
        self.progress.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.progress.__exit__(*exc)

    def planned(self, plan: Plan) -> None:
        for s in plan.steps:
            state = "[dim]waiting[/]" if s.selected else "[dim]skipped[/]"
            self.tasks[s.tag] = self.progress.add_task(
                s.tag, total=1.0, start=False, tag=s.tag, type=s.node.stage.type, state=state
            )

    def started(self, step: Step) -> None:
        tid = self.tasks[step.tag]
        self.progress.start_task(tid)
        self.progress.update(tid, state="loading" if step.reason is None else "[yellow]running[/]")
        self.progress.refresh()

    def progressed(self, step: Step, fraction: float, note: str) -> None:
        self.progress.update(
            self.tasks[step.tag], completed=fraction, state=f"[yellow]{note or 'running'}[/]"
        )
        # Native code (open3d) can hold the GIL for seconds and starve rich's refresh thread: draw now.
        self.progress.refresh()

    def logged(self, step: Step | None, level: int, message: str) -> None:
        if level >= logging.WARNING:
            where = f"{step.tag}: " if step else ""
            self.console.print(f"[yellow]warning[/] {where}{message}", highlight=False)

    def finished(self, step: Step, result: StageResult) -> None:
        tid = self.tasks[step.tag]
        style = STATUS_STYLE.get(result.status, "")
        text = f"[{style}]{result.status}[/]"
        if result.status in ("run", "cached"):
            text += f" [dim]{counts_text(result.counts)}[/]"
        self.progress.update(tid, completed=1.0, state=text)
        self.progress.stop_task(tid)
        if not self.live and not self.quiet:
            secs = f"{result.seconds:7.2f} s" if result.status == "run" else " " * 9
            self.console.print(
                f"  {result.tag:<14} {result.type:<11} {result.status:<7} {secs}  {counts_text(result.counts)}",
                highlight=False,
            )


def summary_table(summary: dict[str, Any]) -> Table:
    t = Table(
        title=f"{summary['pipeline']} · run {summary['run_id']} · {summary['seconds']:.1f} s",
        title_justify="left",
        caption="(seconds): what a cached stage took when it ran; memory: the process's peak while it ran"
        if any(s["status"] == "cached" for s in summary["stages"])
        else None,
        caption_justify="left",
    )
    for col, just in (
        ("stage", "left"),
        ("status", "left"),
        ("seconds", "right"),
        ("memory", "right"),
        ("output", "left"),
        ("key", "left"),
    ):
        t.add_column(col, justify=just)  # type: ignore[arg-type]
    for s in summary["stages"]:
        style = STATUS_STYLE.get(s["status"], "")
        secs = f"{s['seconds']:.2f}" if s["status"] == "run" else ""
        if s["status"] == "cached" and s.get("compute_seconds"):
            secs = f"[dim]({s['compute_seconds']:.2f})[/]"
        mem = human_size(s["peak_rss_bytes"]) if s.get("peak_rss_bytes") else ""
        name = s["tag"] if s["tag"] == s["type"] else f"{s['tag']} [dim]{s['type']}[/]"
        t.add_row(name, f"[{style}]{s['status']}[/]", secs, mem, counts_text(s["counts"]), s["key"][:8])
    return t


def _short(text: str, n: int) -> str:
    return text if len(text) <= n else text[: n - 1] + "…"


def batch_table(batch: Any, max_rows: int = 50) -> Table:
    """One row per folder of a `dtpipe.batch.Batch`: status, attempts, seconds, stages run, error
    (paths below the batch's root shortened, its first 100 characters: the whole message is in
    batch.json). Beyond `max_rows` folders only the ones that did not succeed are listed."""
    c = batch.counts()
    rows = list(batch.outcomes.values())
    if len(rows) > max_rows:
        rows = [o for o in rows if o.status not in ("ok", "cached")]
    hidden = len(batch.outcomes) - len(rows)
    root = batch.root.rstrip("/") + "/"
    t = Table(title=f"batch · {len(batch.outcomes)} folders · {batch.executor} · {batch.seconds:.1f} s · "
              f"ok {c['ok']}, up to date {c['cached']}, failed {c['failed']}", title_justify="left",
              caption=f"{hidden} folders that succeeded are not listed (all are in batch.json)" if hidden else None,
              caption_justify="left")  # fmt: skip
    for col, just in (("folder", "left"), ("status", "left"), ("attempts", "right"), ("seconds", "right"),
                      ("stages run", "right"), ("error", "left")):  # fmt: skip
        t.add_column(col, justify=just)  # type: ignore[arg-type]
    for o in rows:
        style = {"ok": "green", "cached": "cyan", "failed": "bold red"}.get(o.status, "default")
        label = "up to date" if o.status == "cached" else o.status
        t.add_row(o.name, f"[{style}]{label}[/]", str(o.attempts or ""), f"{o.seconds:.1f}" if o.attempts else "",
                  str(o.stages_run) if o.status == "ok" else "", _short((o.error or "").replace(root, ""), 100))  # fmt: skip
    return t


def preview_table(looks: list[Any], name: str, max_rows: int = 50) -> Table:
    """`dtpipe batch --dry-run`: per folder (a `dtpipe.batch.Preview`) its scans, the stages that
    would run and why the first does. Beyond `max_rows` folders only those that would run are
    listed, the first `max_rows` of them."""
    rows = looks if len(looks) <= max_rows else [p for p in looks if not p.up_to_date]
    hidden = len(looks) - len(rows[:max_rows])
    t = Table(title=f"{name}: dry run of {len(looks)} folders", title_justify="left", show_edge=False,
              caption=f"{hidden} more folders not listed" if hidden else None, caption_justify="left")  # fmt: skip
    for col, just in (("folder", "left"), ("scans", "right"), ("plan", "left")):
        t.add_column(col, justify=just)  # type: ignore[arg-type]
    for p in rows[:max_rows]:
        if p.up_to_date:
            what = "[cyan]up to date[/]"
        elif p.stages:
            what = f"[yellow]runs {p.to_run} of {p.stages} stages: {p.why}[/]"
        else:
            what = f"[red]cannot run: {p.why}[/]"
        t.add_row(p.name, str(p.scans), what)
    return t


def dry_run_table(plan: Plan) -> Table:
    t = Table(title=f"{plan.pipeline.name}: dry run", title_justify="left", show_edge=False)
    t.add_column("stage")
    t.add_column("type", style="dim")
    t.add_column("plan")
    for s in plan.steps:
        if not s.selected:
            what = "[dim]skipped (after --until)[/]"
        elif s.reason is None:
            what = "[cyan]cached[/]"
        else:
            what = f"[yellow]will run because {s.reason}[/]"
        t.add_row(s.tag, s.node.stage.type, what)
    return t


def stage_table(stage: Any, *, full: bool = False) -> Table:
    """A stage's parameters as `dtpipe stages` shows them (the same facts as docs/pipeline-reference.md)."""
    from rich.markup import escape
    from rich.text import Text

    from dtpipe.reference import default_text

    t = Table(  # the stage's own words are text, not markup: "[0.1, 10]" and "[...]" stay as written
        title=f"[bold]{stage.type}[/] v{stage.version}  [dim]{escape(stage.signature())}[/]\n{escape(stage.doc)}",
        title_justify="left",
        caption=Text(unwrap(stage.details)) if full and stage.details else None,
        caption_justify="left",
        expand=True,
    )
    t.add_column("parameter", style="bold", no_wrap=True)
    t.add_column("type", ratio=1)
    t.add_column("default", no_wrap=True)
    t.add_column("description", ratio=3)
    for p in stage.parameters():
        t.add_row(p.name, Text(p.type + (f" ({p.bounds})" if p.bounds else "")),
                  Text("required" if p.required else default_text(p.default)), Text(p.doc))  # fmt: skip
    return t


def unwrap(text: str) -> str:
    """Join hard-wrapped lines into paragraphs (docstrings are wrapped for the source, not the screen)."""
    return "\n\n".join(" ".join(par.split()) for par in text.split("\n\n"))

"""Typed errors. Each carries what was expected and what was found, and renders as one line.

The library raises these and never prints or exits; `dtpipe.cli` maps them to exit codes:
0 ok, 1 a stage failed, 2 usage, configuration or bad input data.
"""

from __future__ import annotations

from pathlib import Path


class DtpipeError(Exception):
    """Base of every error dtpipe raises on purpose. `str(err)` is the one-line message."""

    exit_code = 1


class ConfigError(DtpipeError):
    """A pipeline file, override or command-line value is wrong.

    Rendered as ``workshop.yaml:14: stages[3] (denoise): unknown key 'radus'; did you mean 'radius'?``.
    """

    exit_code = 2

    def __init__(
        self,
        message: str,
        *,
        file: str | Path | None = None,
        line: int | None = None,
        where: str | None = None,
    ) -> None:
        self.message = message
        self.file = str(file) if file is not None else None
        self.line = line
        self.where = where
        super().__init__(self.render())

    def render(self) -> str:
        parts = []
        if self.file is not None:
            parts.append(f"{self.file}:{self.line}" if self.line else self.file)
        if self.where:
            parts.append(self.where)
        parts.append(self.message)
        return ": ".join(parts)


class BadInput(DtpipeError):
    """A stage was given data it cannot use (an unreadable scan, an empty cloud, ...).

    `source` names the file or upstream artefact, `found` says what is wrong and `fix` what to do.
    """

    exit_code = 2

    def __init__(self, source: str, found: str, *, expected: str | None = None, fix: str | None = None):
        self.source, self.found, self.expected, self.fix = source, found, expected, fix
        msg = f"{source}: {found}"
        if expected:
            msg += f" (expected {expected})"
        if fix:
            msg += f"; {fix}"
        super().__init__(msg)


class MissingDependency(DtpipeError):
    """An optional package a feature needs is not installed; the message says what to install."""

    exit_code = 2


class StageContractError(DtpipeError):
    """A stage module (built-in or plugin) does not follow the stage contract."""

    exit_code = 2


class StageFailed(DtpipeError):
    """A stage raised while running. Finished stages are cached; the message says how to resume."""

    def __init__(self, tag: str, stage_type: str, inputs: list[str], cause: BaseException, resume: str):
        self.tag, self.stage_type, self.inputs, self.cause, self.resume = (
            tag,
            stage_type,
            inputs,
            cause,
            resume,
        )
        self.exit_code = cause.exit_code if isinstance(cause, DtpipeError) else 1
        self.reason = str(cause) if isinstance(cause, DtpipeError) else f"{type(cause).__name__}: {cause}"
        src = ", ".join(inputs) if inputs else "the pipeline inputs"
        super().__init__(f"stage '{tag}' ({stage_type}) failed on {src}: {self.reason}. {resume}")


class CacheError(DtpipeError):
    """The cache folder cannot be used (not writable, not a dtpipe cache, bad gc arguments)."""

    exit_code = 2


class RecordError(DtpipeError):
    """An MCAP file cannot be read back (missing, truncated, not MCAP)."""

    exit_code = 2


class CorruptEntry(CacheError):
    """A cache entry's files do not hold what was written (a flipped byte, a truncated or missing
    file, an index naming a file outside the entry). The engine recomputes such an entry."""

    def __init__(self, stage: str, key: str, found: str) -> None:
        self.stage, self.key, self.found = stage, key, found
        super().__init__(
            f"cache entry {stage}/{key[:12]} is damaged: {found}; "
            "`dtpipe cache verify` drops it and what was built from it, and the next run recomputes them"
        )

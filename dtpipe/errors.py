"""Typed errors. Each carries what was expected and what was found, and renders as one line.

The library raises these and never prints or exits; `dtpipe.cli` maps them to exit codes:
0 ok, 1 a stage failed, 2 usage, configuration or bad input data.
"""

from __future__ import annotations

import errno
import os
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


class OverBudget(DtpipeError):
    """A stage would need more memory than the run's budget allows: said before the stage starts,
    from its estimate (`memory(inputs, config)` in the stage contract)."""

    exit_code = 2

    def __init__(self, stage: str, need: int, allowed: int, budget: int, what: str, fix: str):
        self.stage, self.need, self.allowed, self.budget, self.fix = stage, need, allowed, budget, fix
        gib = 1 << 30
        super().__init__(
            f"{stage} would need about {need / gib:.1f} GiB for {what} (expected at most "
            f"{allowed / gib:.1f} GiB: the memory budget {budget / gib:.1f} GiB less the "
            f"{(budget - allowed) / gib:.1f} GiB the run holds); {fix}"
        )


class MissingDependency(DtpipeError):
    """An optional package a feature needs is not installed; the message says what to install."""

    exit_code = 2


class StageContractError(DtpipeError):
    """A stage module (built-in or plugin) does not follow the stage contract."""

    exit_code = 2


_FULL = "free space (`dtpipe cache gc --max-size 20G` trims the cache) or use a folder on another disk"
# What to do about an operating-system error, by errno; the message also names the file and the error.
_OS_FIXES = {
    errno.ENOSPC: _FULL,
    errno.EDQUOT: _FULL,
    errno.EFBIG: "the file is larger than this file system or `ulimit -f` allows; use another disk",
    errno.EROFS: "use a writable folder (--output DIR, --cache DIR)",
    errno.EACCES: "check the permissions of the file and its folders (or use others: --output DIR, --cache DIR)",
    errno.EPERM: "check the permissions of the file and its folders (or use others: --output DIR, --cache DIR)",
    errno.EEXIST: "a file stands where a folder must be; move it or choose another path",
    errno.ENOENT: "check the path",
    errno.EISDIR: "it is a folder; name a file",
    errno.ENOTDIR: "a part of the path is a file, not a folder; check the path",
    errno.ELOOP: "check the symbolic links on the path",
    errno.ENAMETOOLONG: "use a shorter path",
    errno.EIO: "the disk or network share failed; check it, then run again",
    errno.EMFILE: "raise the open-file limit (`ulimit -n 4096`)",
    errno.ENFILE: "raise the open-file limit (`ulimit -n 4096`)",
    errno.ENXIO: "dtpipe reads regular files only",
}


def shown(path: str | bytes | os.PathLike) -> str:
    """A path as text, its undecodable bytes as \\xNN (a file name that is not UTF-8)."""
    raw = os.fsencode(path)
    return raw.decode("utf-8", "backslashreplace")


class FileSystemError(DtpipeError):
    """The operating system refused a file operation (permissions, a full or read-only disk, a
    missing file). Rendered as the file, the system's words and what to do; exit code 2."""

    exit_code = 2

    def __init__(self, err: OSError, path: str | os.PathLike | None = None, doing: str | None = None) -> None:
        self.err = err
        path = path if path is not None else err.filename
        self.path = shown(path) if path is not None else None
        what = err.strerror or str(err) or type(err).__name__
        what = f"cannot {doing} ({what})" if doing else what
        fix = _OS_FIXES.get(err.errno or -1, "check the file and the disk, then run again")
        super().__init__(f"{self.path}: {what}; {fix}" if self.path else f"{what}; {fix}")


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
        if isinstance(cause, OSError):  # the stage's files or disk, not its code
            cause = FileSystemError(cause)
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

"""The output folder of a run: the names of what every run leaves there, what the last run left, the
files a Files stage owes it, and the run's summary and resolved configuration.

    OUTPUT/summary.json          the run: status, error, stages, inputs, outputs (SUMMARY)
    OUTPUT/config.resolved.yaml  the pipeline with every default filled in (RESOLVED)
    OUTPUT/run.mcap              the record (RECORD)
    OUTPUT/<name>                the files of Files stages (exports), each listed in the summary
"""

from __future__ import annotations

import contextlib
import hashlib
import json
from pathlib import Path
from typing import Any

import yaml

from dtpipe import __version__
from dtpipe.artifacts import Files
from dtpipe.atomic import orphans, write_atomic
from dtpipe.config import Pipeline
from dtpipe.errors import FileSystemError

SUMMARY = "summary.json"
RESOLVED = "config.resolved.yaml"
RECORD = "run.mcap"


def previous_summary(output: Path) -> dict[str, Any] | None:
    """The last run's summary.json in `output`, or None; entries of the wrong shape (a damaged or
    foreign file) are left out, so that nothing later trips on them."""
    try:
        doc = json.loads((output / SUMMARY).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(doc, dict):
        return None
    lists = {"stages": ("tag", "key"), "outputs": ("path", "sha256", "size", "mtime_ns")}
    for name, fields in lists.items():
        items = doc.get(name) if isinstance(doc.get(name), list) else []
        doc[name] = [it for it in items if isinstance(it, dict) and all(f in it for f in fields)]
    return doc


def cleanup_output(output: Path) -> None:
    """Remove the temporary files that dead dtpipe processes on this host left in `output` (a live
    run's, another host's and every file of the user's stay)."""
    for f in list(orphans(output)) if output.is_dir() else []:
        with contextlib.suppress(OSError):
            f.unlink()


def manifest(files: Files) -> dict[str, list]:
    """{name: [size, sha256]} of a Files artefact's files."""
    return {n: [len(d), hashlib.sha256(d).hexdigest()] for n, d in files.files.items()}


class OutputFolder:
    """OUTPUT as one run finds and leaves it.

    previous : {name: entry} of the files the last run's summary lists (size, sha256, mtime_ns)
    written  : {name: entry} of the files this run's stages own, as the summary will list them
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.previous = {o["path"]: o for o in (previous_summary(path) or {}).get("outputs", [])}
        self.written: dict[str, dict[str, Any]] = {}

    @classmethod
    def open(cls, path: Path) -> OutputFolder:
        """Create `path` if needed and clear what dead runs left in it."""
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise FileSystemError(e, path, "create the output folder") from None
        cleanup_output(path)
        return cls(path)

    def stale(self, wanted: dict[str, list] | None) -> bool:
        """True if some file of `wanted` ({name: [size, sha256]}, None: unknown) is missing from OUTPUT
        or is not the file the last run wrote there."""
        if wanted is None:
            return True
        for name, (size, digest) in wanted.items():
            old, dest = self.previous.get(name), self.path / name
            st = dest.stat() if dest.exists() else None
            if not (
                old
                and st
                and old["sha256"] == digest
                and old["size"] == st.st_size == size
                and old["mtime_ns"] == st.st_mtime_ns
            ):
                return True
        return False

    def write(self, files: Files) -> None:
        """Write every file of `files` under OUTPUT, each atomically."""
        for name, data in sorted(files.files.items()):
            (self.path / name).parent.mkdir(parents=True, exist_ok=True)
            write_atomic(self.path / name, data)

    def own(self, tag: str, wanted: dict[str, list]) -> None:
        """List the files of `wanted` (now on disk) as stage `tag`'s in this run's summary."""
        for name, (_, digest) in sorted(wanted.items()):
            st = (self.path / name).stat()
            self.written[name] = {
                "path": name,
                "stage": tag,
                "size": st.st_size,
                "sha256": digest,
                "mtime_ns": st.st_mtime_ns,
            }

    def listing(self) -> list[dict[str, Any]]:
        """The files this run owns, as summary.json's `outputs`."""
        return sorted(self.written.values(), key=lambda o: o["path"])

    def write_summary(self, summary: dict[str, Any]) -> None:
        write_atomic(self.path / SUMMARY, json.dumps(summary, indent=1).encode())

    def write_resolved(self, pipeline: Pipeline, run_id: str) -> None:
        header = f"# Resolved by dtpipe {__version__}, run {run_id}. Every default is filled in.\n"
        text = header + yaml.safe_dump(pipeline.resolved(), sort_keys=False)
        write_atomic(self.path / RESOLVED, text.encode())

"""The on-disk cache: one folder per stage output, keyed by content and versions, written atomically.

    <root>/entries/<stage type>/<key>/   one entry: its files and status marker (store.py)
    <root>/locks/<key>.lock              held while an entry is computed and written (store.py)
    <root>/hashes/<digest>.json          size, mtime, ctime, inode of an input file -> its SHA-256 (keys.py)
    <root>/runs/<time>-<run id>.json     the keys each run used, for `gc --keep-last` (maintenance.py)

keys.py computes keys and digests (canonical JSON, no absolute path, so a cache folder can move
between machines); store.py writes and reads entries (written under a temporary name, renamed into
place, marked last; every file checked against its digest when read); maintenance.py verifies, lists
runs and collects garbage. `Cache` is the one object callers use.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dtpipe.cache import maintenance
from dtpipe.cache.keys import HashingWriter, canonical, content_digest, hash_input, make_key, sha256_file
from dtpipe.cache.maintenance import human_size, parse_size
from dtpipe.cache.store import FORMAT, STATUS, Entry, Store, default_root


class Cache(Store):
    """A cache folder: its entries (`Store`), the hashes of input files, and its upkeep. Safe to
    share between processes: entries are immutable once marked, and writers of one key serialise
    on a file lock."""

    def file_hash(self, path: Path) -> str:
        """SHA-256 of an input file, re-read when its size, mtime, ctime or inode changed. A file
        rewritten in place with its mtime set back still has a new ctime (which no user can set).
        A folder input (a ROS 2 bag) hashes its files' names and hashes, in name order."""
        return hash_input(path, self.root / "hashes")

    def verify(self, entry: Entry) -> str | None:
        """Re-hash every file of `entry` and load its index; None if all is well, else what is wrong."""
        return maintenance.verify(self, entry)

    def leftovers(self) -> list[Path]:
        """Folders that are not complete entries: interrupted writes, replaced or invalidated entries."""
        return maintenance.leftovers(self)

    def remove(self, entry: Entry) -> bool:
        """Delete an entry unless a process holds its lock (it may be about to use it)."""
        return maintenance.remove(self, entry)

    def record_run(self, run_id: str, pipeline: str, keys: list[tuple[str, str]]) -> None:
        """Keep the (stage, key) pairs a run used, for `gc --keep-last`."""
        maintenance.record_run(self, run_id, pipeline, keys)

    def runs(self) -> list[dict[str, Any]]:
        """Recorded runs, newest first."""
        return maintenance.runs(self)

    def gc(self, *, keep_last: int | None = None, max_size: int | None = None) -> tuple[list[Entry], int]:
        """Delete entries not used by the last `keep_last` runs, then least recently used ones until the
        cache holds at most `max_size` bytes. Also clears interrupted writes older than an hour.
        Returns (removed entries, bytes freed)."""
        return maintenance.gc(self, keep_last=keep_last, max_size=max_size)


__all__ = [
    "FORMAT",
    "STATUS",
    "Cache",
    "Entry",
    "HashingWriter",
    "Store",
    "canonical",
    "content_digest",
    "default_root",
    "human_size",
    "make_key",
    "parse_size",
    "sha256_file",
]

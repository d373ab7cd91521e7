"""Keeping a cache folder in shape: re-hashing its entries, removing what is no longer used, and the
record of runs that `gc --keep-last` keeps.

    <root>/runs/<time>-<run id>.json   the keys each run used

`verify` re-hashes every file of an entry; the CLI strips the marker from a corrupt one and from
everything built from it, so the next run recomputes them. `gc` removes entries no recent run used,
then the least recently used ones down to a size, and interrupted writes.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Any

from dtpipe.artifacts import KINDS
from dtpipe.atomic import owner_alive, write_atomic
from dtpipe.cache.store import Entry, Store, plain_name
from dtpipe.errors import CacheError, CorruptEntry

_STALE_SECONDS = 3600.0  # a folder nobody here can tell the owner of is stale after this long


def parse_size(text: str) -> int:
    """'500M', '20G', '1.5GB', '1024' -> bytes."""
    t = text.strip().upper().removesuffix("B").removesuffix("I")
    mult = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}
    try:
        if t and t[-1] in mult:
            return int(float(t[:-1]) * mult[t[-1]])
        return int(float(t))
    except ValueError:
        raise CacheError(f"cannot read size {text!r}; write it like 500M, 20G or 1.5T") from None


def human_size(n: float) -> str:
    """Bytes as `dtpipe cache ls` prints them: '512 B', '1.5 MiB', '20.0 GiB'."""
    for unit in ("B", "KiB", "MiB", "GiB"):
        if abs(n) < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TiB"


def verify(store: Store, entry: Entry) -> str | None:
    """Re-hash every file of `entry` and load its index; None if all is well, else what is wrong."""
    try:
        for name in entry.status["files"]:
            if name != "artifact.json":
                store.read(entry, name, keep=False)
        index = json.loads(store.read(entry, "artifact.json"))  # type: ignore[arg-type]
        if index["kind"] not in KINDS:
            return f"artifact.json: unknown kind {index['kind']!r}"
        for spec in index["blobs"].values():
            if spec["file"] not in entry.status["files"] or not plain_name(spec["file"]):
                return f"artifact.json: blob {spec['file']!r} is not a file of the entry"
    except CorruptEntry as e:
        return e.found
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
        return f"artifact.json: {type(e).__name__}: {e}"
    return None


def leftovers(store: Store) -> list[Path]:
    """Folders that are not complete entries: interrupted writes, replaced or invalidated entries."""
    out = []
    for stage_dir in (store.root / "entries").iterdir():
        if stage_dir.is_dir():
            out += [
                d
                for d in stage_dir.iterdir()
                if d.name.startswith(".") or store.lookup(stage_dir.name, d.name) is None
            ]
    return sorted(out)


def remove(store: Store, entry: Entry) -> bool:
    """Delete an entry unless a process holds its lock (it may be about to use it)."""
    with store.lock(entry.key, blocking=False) as got:
        if not got:
            return False
        store.invalidate(entry)
        shutil.rmtree(entry.path, ignore_errors=True)
        return True


# ---------------------------------------------------------------------- runs


def record_run(store: Store, run_id: str, pipeline: str, keys: list[tuple[str, str]]) -> None:
    """Keep the (stage, key) pairs a run used, for `gc --keep-last`."""
    stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
    doc = {"run": run_id, "pipeline": pipeline, "time": time.time(), "keys": [list(k) for k in keys]}
    write_atomic(store.root / "runs" / f"{stamp}-{run_id}.json", json.dumps(doc).encode())


def runs(store: Store) -> list[dict[str, Any]]:
    """Recorded runs, newest first; each one's file under "_file"."""
    out = []
    for f in (store.root / "runs").glob("*.json"):
        try:
            doc = json.loads(f.read_text())
        except (OSError, ValueError):
            continue
        if (
            isinstance(doc, dict)
            and isinstance(doc.get("time"), int | float)
            and isinstance(doc.get("keys"), list)
            and all(isinstance(k, list) and len(k) == 2 for k in doc["keys"])
        ):  # a damaged or foreign file is not a run
            out.append(doc | {"_file": f})
    return sorted(out, key=lambda r: r["time"], reverse=True)


# ---------------------------------------------------------------------- gc


def gc(store: Store, *, keep_last: int | None = None, max_size: int | None = None) -> tuple[list[Entry], int]:
    """Delete entries not used by the last `keep_last` runs, then least recently used ones until the
    cache holds at most `max_size` bytes. Also clears interrupted writes older than an hour.
    Returns (removed entries, bytes freed)."""
    if keep_last is None and max_size is None:
        raise CacheError("cache gc needs --keep-last N or --max-size SIZE (or both)")
    if keep_last is not None and keep_last < 0:
        raise CacheError(f"--keep-last must be >= 0, got {keep_last}")
    entries = store.entries()
    removed = _drop_unused(store, entries, keep_last) if keep_last is not None else []
    if max_size is not None:
        removed += _trim(store, [e for e in entries if e not in removed], max_size)
    _clear_interrupted(store)
    return removed, sum(e.size for e in removed)


def _drop_unused(store: Store, entries: list[Entry], keep_last: int) -> list[Entry]:
    """Remove the entries the last `keep_last` runs did not use, and forget the older runs."""
    recorded = runs(store)
    keep = {tuple(k) for r in recorded[:keep_last] for k in r["keys"]}
    removed = []
    for e in entries:
        if (e.stage, e.key) not in keep and remove(store, e):
            removed.append(e)
    for r in recorded[keep_last:]:
        r["_file"].unlink(missing_ok=True)
    return removed


def _trim(store: Store, entries: list[Entry], max_size: int) -> list[Entry]:
    """Remove the least recently used of `entries` until the rest hold at most `max_size` bytes."""
    alive = sorted(entries, key=lambda e: e.last_used)
    total = sum(e.size for e in alive)
    removed = []
    for e in alive:
        if total <= max_size:
            break
        if remove(store, e):
            removed.append(e)
            total -= e.size
    return removed


def _clear_interrupted(store: Store) -> None:
    """Remove the temporaries of dead processes on this host, and leftovers nobody here owns
    (invalidated entries, a share's temporaries) once they are an hour old."""
    now = time.time()
    for d in leftovers(store):
        alive = owner_alive(d.name)  # None: not a temporary of this host's (invalidated, or a share's)
        try:
            if alive is False or (alive is None and now - d.stat().st_mtime > _STALE_SECONDS):
                shutil.rmtree(d, ignore_errors=True)
        except FileNotFoundError:
            pass

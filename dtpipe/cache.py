"""The on-disk cache: one folder per stage output, keyed by content and versions, written atomically.

    <root>/entries/<stage type>/<key>/
        key.json        what the key was computed from (to explain reruns)
        artifact.json   the artefact's kind, metadata and blob index
        b0000.npy ...   its arrays (.npy) and byte blobs (.bin)
        x-record.bin    extras derived from it (the stage's encoded MCAP messages)
        status.json     the marker, written last: sizes and SHA-256 of every file above
        used            touched on every hit (its mtime is the entry's last use)
    <root>/runs/<time>-<run id>.json   the keys each run used (for `gc --keep-last`)
    <root>/hashes/<digest>.json        size + mtime of an input file -> its SHA-256 (skip re-hashing)
    <root>/locks/<key>.lock            held while an entry is computed and written

A key is the SHA-256 of canonical JSON holding the stage type, stage version, dtpipe version, the
artefact format, the stage's full config, the upstream keys and the content hashes of input files
and model weights (engine.plan builds it). No absolute path enters a key, so a cache folder can move
between machines.

An entry is written under a temporary name, every file fsynced, renamed into place, and only then
given its status marker. An entry without a marker is never read; `verify` re-hashes entries and
strips the marker from a corrupt one, so the next run recomputes it.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import shutil
import time
import uuid
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from dtpipe.artifacts import KINDS, Artifact
from dtpipe.errors import CacheError

FORMAT = 1
STATUS = "status.json"
_CHUNK = 1 << 22
_STALE_SECONDS = 3600.0


def default_root() -> Path:
    """$DTPIPE_CACHE, else $XDG_CACHE_HOME/dtpipe, else ~/.cache/dtpipe."""
    env = os.environ.get("DTPIPE_CACHE")
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "dtpipe"


def canonical(obj: Any) -> bytes:
    """Canonical JSON bytes: sorted keys, no whitespace, floats as Python's shortest repr."""
    return json.dumps(
        obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False
    ).encode()


def make_key(components: Mapping[str, Any]) -> str:
    return hashlib.sha256(canonical(components)).hexdigest()


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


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
    for unit in ("B", "KiB", "MiB", "GiB"):
        if abs(n) < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TiB"


class _HashingWriter:
    """A write-only file wrapper that hashes and counts what passes through."""

    def __init__(self, f: BinaryIO) -> None:
        self.f, self.h, self.n = f, hashlib.sha256(), 0

    def write(self, b: bytes | memoryview) -> int:
        self.h.update(b)
        self.n += len(b)
        return self.f.write(b)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_file(path: Path, writer) -> tuple[int, str]:
    with open(path, "wb") as f:
        hw = _HashingWriter(f)
        writer(hw)
        f.flush()
        os.fsync(f.fileno())
    return hw.n, hw.h.hexdigest()


def write_atomic(path: Path, data: bytes) -> None:
    """Write `data` to `path` so that readers see the old file or the whole new one, never a part."""
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        _write_file(tmp, lambda w: w.write(data))
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    _fsync_dir(path.parent)


@dataclass(frozen=True)
class Entry:
    """A complete cache entry (one with a valid marker)."""

    stage: str
    key: str
    path: Path
    status: dict[str, Any]

    @property
    def size(self) -> int:
        return sum(s for s, _ in self.status["files"].values())

    @property
    def created(self) -> float:
        return float(self.status["created"])

    @property
    def last_used(self) -> float:
        try:
            return (self.path / "used").stat().st_mtime
        except FileNotFoundError:
            return self.created


class Cache:
    """A cache folder. Safe to share between processes: entries are immutable once marked, and
    writers of one key serialise on a file lock."""

    def __init__(self, root: Path | str | None = None) -> None:
        self.root = Path(root).expanduser().resolve() if root is not None else default_root().resolve()
        for sub in ("entries", "runs", "hashes", "locks"):
            try:
                (self.root / sub).mkdir(parents=True, exist_ok=True)
            except OSError as e:
                raise CacheError(
                    f"{self.root}: cannot create the cache folder ({e.strerror}); pass --cache DIR"
                ) from None
        if not os.access(self.root / "entries", os.W_OK):
            raise CacheError(
                f"{self.root}: the cache folder is not writable; pass --cache DIR or set DTPIPE_CACHE"
            )

    # ------------------------------------------------------------------ entries

    def _dir(self, stage: str, key: str) -> Path:
        return self.root / "entries" / stage / key

    def lookup(self, stage: str, key: str) -> Entry | None:
        """The complete entry for (stage, key), or None. Checks the marker and every file's size."""
        path = self._dir(stage, key)
        try:
            status = json.loads((path / STATUS).read_text())
        except (OSError, ValueError):
            return None
        if (
            status.get("format") != FORMAT
            or status.get("key") != key
            or not isinstance(status.get("files"), dict)
        ):
            return None
        for name, (size, _) in status["files"].items():
            try:
                if (path / name).stat().st_size != size:
                    return None
            except OSError:
                return None
        return Entry(stage, key, path, status)

    def state(self, stage: str, key: str) -> str:
        """'complete', 'corrupt' (invalidated by verify), 'incomplete' (no marker) or 'absent'."""
        if self.lookup(stage, key) is not None:
            return "complete"
        path = self._dir(stage, key)
        if (path / "status.invalid.json").exists():
            return "corrupt"
        return "incomplete" if path.exists() else "absent"

    def components(self, stage: str, key: str) -> dict[str, Any] | None:
        """What `key` was computed from, if its entry (complete or not) kept it."""
        try:
            return json.loads((self._dir(stage, key) / "key.json").read_text())
        except (OSError, ValueError):
            return None

    def load(self, entry: Entry) -> Artifact:
        """Read an entry's artefact back (arrays memory-mapped, read-only)."""
        index = json.loads((entry.path / "artifact.json").read_text())
        blobs: dict[str, Any] = {}
        for name, spec in index["blobs"].items():
            f = entry.path / spec["file"]
            if spec["type"] == "array":
                arr = np.load(f, mmap_mode="r", allow_pickle=False)
                blobs[name] = np.asarray(arr) if arr.size == 0 else arr
            else:
                blobs[name] = f.read_bytes()
        return KINDS[index["kind"]].load(blobs, index["meta"])

    def extra(self, entry: Entry, name: str) -> bytes | None:
        """An extra stored with the entry by `put`, or None."""
        fname = f"x-{name}.bin"
        if fname not in entry.status["files"]:
            return None
        try:
            return (entry.path / fname).read_bytes()
        except OSError:
            return None

    def touch(self, entry: Entry) -> None:
        used = entry.path / "used"
        try:
            used.touch()
        except OSError:
            pass

    def put(
        self,
        stage: str,
        key: str,
        artifact: Artifact,
        components: Mapping[str, Any],
        info: Mapping[str, Any],
        extras: Mapping[str, bytes] | None = None,
    ) -> Entry:
        """Write `artifact` as the entry (stage, key), replacing any existing one.

        info : JSON-able facts kept in the marker (seconds, counts, ...).
        extras : named byte strings derived from the artefact (its encoded record), read with `extra`.
        Callers that may race with other processes hold `lock(key)` around compute and put.
        """
        final = self._dir(stage, key)
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = final.parent / f".tmp-{key}-{uuid.uuid4().hex[:8]}"
        tmp.mkdir()
        old: Path | None = None
        try:
            blobs, meta = artifact.dump()
            files: dict[str, list] = {}
            index: dict[str, dict[str, str]] = {}
            for i, (name, blob) in enumerate(blobs.items()):
                if isinstance(blob, bytes | bytearray | memoryview):
                    fname, kind = f"b{i:04d}.bin", "bytes"
                    size, digest = _write_file(tmp / fname, lambda w, b=blob: w.write(b))
                else:
                    fname, kind = f"b{i:04d}.npy", "array"
                    arr = np.ascontiguousarray(blob)
                    size, digest = _write_file(
                        tmp / fname, lambda w, a=arr: np.lib.format.write_array(w, a, allow_pickle=False)
                    )
                files[fname] = [size, digest]
                index[name] = {"file": fname, "type": kind}
            for name, data in (extras or {}).items():
                files[f"x-{name}.bin"] = list(
                    _write_file(tmp / f"x-{name}.bin", lambda w, d=data: w.write(d))
                )
            doc = {"kind": artifact.kind, "meta": meta, "blobs": index}
            for fname, obj in (("artifact.json", doc), ("key.json", dict(components))):
                data = json.dumps(obj, indent=1, sort_keys=True).encode()
                files[fname] = list(_write_file(tmp / fname, lambda w, d=data: w.write(d)))
            _fsync_dir(tmp)
            if final.exists():
                old = final.parent / f".old-{key}-{uuid.uuid4().hex[:8]}"
                os.rename(final, old)
            os.rename(tmp, final)
            _fsync_dir(final.parent)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        clash = {"format", "stage", "key", "created", "files"} & set(info)
        if clash:
            raise ValueError(f"Cache.put: info may not set the marker's own keys {sorted(clash)}")
        status = {
            **info,
            "format": FORMAT,
            "stage": stage,
            "key": key,
            "created": time.time(),
            "files": files,
        }
        write_atomic(final / STATUS, json.dumps(status, indent=1, sort_keys=True).encode())
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        return Entry(stage, key, final, status)

    @contextlib.contextmanager
    def lock(self, key: str, *, blocking: bool = True) -> Iterator[bool]:
        """Hold the lock of `key` (an exclusive flock). Yields False if not blocking and it is taken."""
        fd = os.open(self.root / "locks" / f"{key}.lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
            except BlockingIOError:
                yield False
                return
            yield True
        finally:
            os.close(fd)

    def entries(self) -> list[Entry]:
        """Every complete entry."""
        out = []
        for stage_dir in sorted((self.root / "entries").iterdir()):
            if not stage_dir.is_dir():
                continue
            for d in sorted(stage_dir.iterdir()):
                if d.name.startswith("."):
                    continue
                e = self.lookup(stage_dir.name, d.name)
                if e is not None:
                    out.append(e)
        return out

    def leftovers(self) -> list[Path]:
        """Folders that are not complete entries: interrupted writes, replaced or invalidated entries."""
        out = []
        for stage_dir in (self.root / "entries").iterdir():
            if stage_dir.is_dir():
                out += [
                    d
                    for d in stage_dir.iterdir()
                    if d.name.startswith(".") or self.lookup(stage_dir.name, d.name) is None
                ]
        return sorted(out)

    def invalidate(self, entry: Entry) -> None:
        """Make an entry incomplete so no run reads it again (it is recomputed, then replaced)."""
        with contextlib.suppress(FileNotFoundError):
            os.replace(entry.path / STATUS, entry.path / "status.invalid.json")

    # ------------------------------------------------------------------ verify / gc

    def verify(self, entry: Entry) -> str | None:
        """Re-hash every file of `entry`; None if all match, else what is wrong."""
        for name, (size, digest) in entry.status["files"].items():
            f = entry.path / name
            try:
                if f.stat().st_size != size:
                    return f"{name}: size {f.stat().st_size}, expected {size}"
                if sha256_file(f) != digest:
                    return f"{name}: content does not match its SHA-256"
            except OSError as e:
                return f"{name}: {e.strerror}"
        try:
            index = json.loads((entry.path / "artifact.json").read_text())
            if index["kind"] not in KINDS:
                return f"artifact.json: unknown kind {index['kind']!r}"
        except (OSError, ValueError, KeyError) as e:
            return f"artifact.json: {e}"
        return None

    def record_run(self, run_id: str, pipeline: str, keys: list[tuple[str, str]]) -> None:
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
        doc = {"run": run_id, "pipeline": pipeline, "time": time.time(), "keys": [list(k) for k in keys]}
        write_atomic(self.root / "runs" / f"{stamp}-{run_id}.json", json.dumps(doc).encode())

    def runs(self) -> list[dict[str, Any]]:
        """Recorded runs, newest first."""
        out = []
        for f in (self.root / "runs").glob("*.json"):
            try:
                out.append(json.loads(f.read_text()) | {"_file": f})
            except (OSError, ValueError):
                continue
        return sorted(out, key=lambda r: r["time"], reverse=True)

    def remove(self, entry: Entry) -> bool:
        """Delete an entry unless a process holds its lock (it may be about to use it)."""
        with self.lock(entry.key, blocking=False) as got:
            if not got:
                return False
            self.invalidate(entry)
            shutil.rmtree(entry.path, ignore_errors=True)
            return True

    def gc(self, *, keep_last: int | None = None, max_size: int | None = None) -> tuple[list[Entry], int]:
        """Delete entries not used by the last `keep_last` runs, then least recently used ones until the
        cache holds at most `max_size` bytes. Also clears interrupted writes older than an hour.
        Returns (removed entries, bytes freed)."""
        if keep_last is None and max_size is None:
            raise CacheError("cache gc needs --keep-last N or --max-size SIZE (or both)")
        if keep_last is not None and keep_last < 0:
            raise CacheError(f"--keep-last must be >= 0, got {keep_last}")
        entries = self.entries()
        removed: list[Entry] = []
        if keep_last is not None:
            runs = self.runs()
            keep = {tuple(k) for r in runs[:keep_last] for k in r["keys"]}
            for e in entries:
                if (e.stage, e.key) not in keep and self.remove(e):
                    removed.append(e)
            for r in runs[keep_last:]:
                r["_file"].unlink(missing_ok=True)
        if max_size is not None:
            alive = sorted((e for e in entries if e not in removed), key=lambda e: e.last_used)
            total = sum(e.size for e in alive)
            for e in alive:
                if total <= max_size:
                    break
                if self.remove(e):
                    removed.append(e)
                    total -= e.size
        now = time.time()
        for d in self.leftovers():
            try:
                if now - d.stat().st_mtime > _STALE_SECONDS:
                    shutil.rmtree(d, ignore_errors=True)
            except FileNotFoundError:
                pass
        return removed, sum(e.size for e in removed)

    # ------------------------------------------------------------------ input file hashes

    def file_hash(self, path: Path) -> str:
        """SHA-256 of an input file, re-read only when its size, mtime or inode changed."""
        st = path.stat()
        stamp = [st.st_size, st.st_mtime_ns, st.st_ino]
        memo = (
            self.root / "hashes" / (hashlib.sha256(str(path.resolve()).encode()).hexdigest()[:32] + ".json")
        )
        try:
            doc = json.loads(memo.read_text())
            if doc["stamp"] == stamp:
                return doc["sha256"]
        except (OSError, ValueError, KeyError):
            pass
        digest = sha256_file(path)
        with contextlib.suppress(OSError):
            write_atomic(memo, json.dumps({"path": str(path), "stamp": stamp, "sha256": digest}).encode())
        return digest

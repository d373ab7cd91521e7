"""The on-disk cache: one folder per stage output, keyed by content and versions, written atomically.

    <root>/entries/<stage type>/<key>/
        key.json        what the key was computed from (to explain reruns)
        artifact.json   the artefact's kind, metadata and blob index
        b0000.npy ...   its arrays (.npy) and byte blobs (.bin)
        x-record.bin    extras derived from it (the stage's encoded MCAP messages)
        status.json     the marker, written last: size and XXH3-128 digest of every file above, the
                        artefact's content digest and the content digests of the inputs it was built from
        used            touched on every hit (its mtime is the entry's last use)
    <root>/runs/<time>-<run id>.json   the keys each run used (for `gc --keep-last`)
    <root>/hashes/<digest>.json        size, mtime, ctime, inode of an input file -> its SHA-256
    <root>/locks/<key>.lock            held while an entry is computed and written

A key is the SHA-256 of canonical JSON holding the stage type, stage version, dtpipe version, the
artefact format, the stage's full config, the upstream keys and the content hashes of input files
and model weights (engine.plan builds it). No absolute path enters a key, so a cache folder can move
between machines.

An entry is written under a temporary name, every file fsynced, renamed into place, and only then
given its status marker. An entry without a marker is never read. Every file is checked against
its digest when it is read (`load`, `extra`; XXH3 reads at about 9 GB/s), and only files the marker
lists, inside the entry, are read: damage raises CorruptEntry, and the engine then recomputes the
entry and what was built from it. `verify` re-hashes every entry and strips the marker from a
corrupt one and from everything built from it, so the next run recomputes them.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import shutil
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import xxhash

from dtpipe.artifacts import KINDS, Artifact
from dtpipe.atomic import fsync_dir, owner_alive, temp_path, write_atomic, write_file
from dtpipe.errors import CacheError, CorruptEntry, FileSystemError

FORMAT = 2  # of the entries' layout and marker: bump it when either changes
# Types of the marker's other fields (each may be absent): a marker of another shape is no entry.
_NUMBER = (int, float)
_SHAPE = {"created": _NUMBER, "content": str, "counts": dict, "seconds": _NUMBER, "outputs": dict,
          "inputs_content": list, "tag": str}  # fmt: skip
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
    """A file wrapper that digests (XXH3-128) and counts what is written through it; `f` None
    digests without writing."""

    def __init__(self, f: BinaryIO | None = None) -> None:
        self.f, self.h, self.n = f, xxhash.xxh3_128(), 0

    def write(self, b: bytes | memoryview) -> int:
        self.h.update(b)
        self.n += len(b)
        return self.f.write(b) if self.f is not None else len(b)

    def hexdigest(self) -> str:
        return self.h.hexdigest()


def _serialise(blob: Any, out: _HashingWriter) -> None:
    """Write a blob as the cache stores it: bytes as they are, an array as .npy."""
    if isinstance(blob, bytes | bytearray | memoryview):
        out.write(blob)
    else:
        np.lib.format.write_array(out, np.ascontiguousarray(blob), allow_pickle=False)


def _compose(kind: str, meta: Any, digests: Mapping[str, str]) -> str:
    return xxhash.xxh3_128(canonical({"kind": kind, "meta": meta, "blobs": dict(digests)})).hexdigest()


def content_digest(artifact: Artifact) -> str:
    """A digest of what `artifact` holds (its kind, meta and every blob as stored): equal digests,
    equal artefacts. The marker of an entry keeps the digest of its artefact, and of its inputs."""
    blobs, meta = artifact.dump()
    digests = {}
    for name, blob in blobs.items():
        w = _HashingWriter()
        _serialise(blob, w)
        digests[name] = w.hexdigest()
    return _compose(artifact.kind, meta, digests)


def _write_file(path: Path, writer: Callable[[_HashingWriter], object]) -> tuple[int, str]:
    """Create `path` through `writer`; (bytes written, their digest)."""
    hw = _HashingWriter()

    def fill(f: BinaryIO) -> None:
        hw.f = f
        writer(hw)

    write_file(path, fill)
    return hw.n, hw.hexdigest()


def _plain(name: str) -> bool:
    """A file name that stays inside its entry folder."""
    return isinstance(name, str) and name not in ("", ".", "..") and os.path.basename(name) == name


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

    def as_json(self) -> dict[str, Any]:
        """The entry as `dtpipe cache ls --json` prints it (docs/cli-json.md)."""
        return {"stage": self.stage, "key": self.key, "tag": self.status.get("tag"), "bytes": self.size,
                "created": self.created, "last_used": self.last_used, "seconds": self.status.get("seconds"),
                "counts": self.status.get("counts", {}), "content": self.status.get("content")}  # fmt: skip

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
                raise FileSystemError(e, self.root, "create the cache folder") from None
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
            not isinstance(status, dict)
            or status.get("format") != FORMAT
            or status.get("key") != key
            or not isinstance(status.get("files"), dict)
            or not all(k not in status or isinstance(status[k], t) for k, t in _SHAPE.items())
        ):
            return None
        for name, spec in status["files"].items():
            try:
                size, _ = spec
                if not _plain(name) or name == STATUS or (path / name).stat().st_size != size:
                    return None
            except (OSError, TypeError, ValueError):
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
            doc = json.loads((self._dir(stage, key) / "key.json").read_text())
        except (OSError, ValueError):
            return None
        return doc if isinstance(doc, dict) else None

    def _read(self, entry: Entry, name: str, *, keep: bool = True) -> bytes | None:
        """The bytes of one file the marker lists, checked against its digest (None if `keep` is
        False: checked only). Raises CorruptEntry when it is not listed or does not match."""
        spec = entry.status["files"].get(name) if _plain(name) else None
        if spec is None:
            raise CorruptEntry(entry.stage, entry.key, f"{name!r} is not a file of the entry")
        size, digest = spec
        h, parts, n = xxhash.xxh3_128(), [], 0
        try:
            with open(entry.path / name, "rb") as f:
                while chunk := f.read(_CHUNK):
                    h.update(chunk)
                    n += len(chunk)
                    if keep:
                        parts.append(chunk)
        except OSError as e:
            raise CorruptEntry(entry.stage, entry.key, f"{name}: {e.strerror}") from None
        if n != size:
            raise CorruptEntry(entry.stage, entry.key, f"{name}: {n} bytes, {size} written")
        if h.hexdigest() != digest:
            raise CorruptEntry(entry.stage, entry.key, f"{name}: content does not match its digest")
        return b"".join(parts) if keep else None

    def load(self, entry: Entry) -> Artifact:
        """Read an entry's artefact back (arrays memory-mapped, read-only), every file checked first.

        Raises CorruptEntry if any file is damaged or missing, or the artefact does not load."""
        try:
            index = json.loads(self._read(entry, "artifact.json"))  # type: ignore[arg-type]
            blobs: dict[str, Any] = {}
            for name, spec in index["blobs"].items():
                fname = spec["file"]
                if spec["type"] == "array":
                    self._read(entry, fname, keep=False)
                    arr = np.load(entry.path / fname, mmap_mode="r", allow_pickle=False)
                    blobs[name] = np.asarray(arr) if arr.size == 0 else arr
                else:
                    blobs[name] = self._read(entry, fname)
            return KINDS[index["kind"]].load(blobs, index["meta"])
        except CorruptEntry:
            raise
        except (OSError, ValueError, KeyError, TypeError, AttributeError, IndexError) as e:
            raise CorruptEntry(
                entry.stage, entry.key, f"its artefact does not load ({type(e).__name__}: {e})"
            ) from None

    def extra(self, entry: Entry, name: str) -> bytes | None:
        """An extra stored with the entry by `put` (checked), or None if it has none.
        Raises CorruptEntry if it is damaged."""
        fname = f"x-{name}.bin"
        if fname not in entry.status["files"]:
            return None
        return self._read(entry, fname)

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
        try:
            return self._put(stage, key, artifact, components, info, extras)
        except OSError as e:  # a full or read-only cache: name the folder, not a temporary in it
            where = Path(e.filename) if isinstance(e.filename, str) else self.root
            while ".dtpipe-" in where.name:
                where = where.parent
            raise FileSystemError(e, where, f"write the cache entry of {stage}") from None

    def _put(self, stage, key, artifact, components, info, extras) -> Entry:
        final = self._dir(stage, key)
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = temp_path(final, "")
        tmp.mkdir()
        old: Path | None = None
        try:
            blobs, meta = artifact.dump()
            files: dict[str, list] = {}
            index: dict[str, dict[str, str]] = {}
            for i, (name, blob) in enumerate(blobs.items()):
                is_bytes = isinstance(blob, bytes | bytearray | memoryview)
                fname = f"b{i:04d}.bin" if is_bytes else f"b{i:04d}.npy"
                files[fname] = list(_write_file(tmp / fname, lambda w, b=blob: _serialise(b, w)))
                index[name] = {"file": fname, "type": "bytes" if is_bytes else "array"}
            content = _compose(artifact.kind, meta, {n: files[index[n]["file"]][1] for n in index})
            for name, data in (extras or {}).items():
                files[f"x-{name}.bin"] = list(
                    _write_file(tmp / f"x-{name}.bin", lambda w, d=data: w.write(d))
                )
            doc = {"kind": artifact.kind, "meta": meta, "blobs": index}
            for fname, obj in (("artifact.json", doc), ("key.json", dict(components))):
                data = json.dumps(obj, indent=1, sort_keys=True).encode()
                files[fname] = list(_write_file(tmp / fname, lambda w, d=data: w.write(d)))
            fsync_dir(tmp)
            if final.exists():
                old = temp_path(final, "")
                os.rename(final, old)
            os.rename(tmp, final)
            fsync_dir(final.parent)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        clash = {"format", "stage", "key", "created", "files", "content"} & set(info)
        if clash:
            raise ValueError(f"Cache.put: info may not set the marker's own keys {sorted(clash)}")
        status = {
            **info,
            "format": FORMAT,
            "stage": stage,
            "key": key,
            "created": time.time(),
            "content": content,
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
        """Re-hash every file of `entry` and load its index; None if all is well, else what is wrong."""
        try:
            for name in entry.status["files"]:
                if name != "artifact.json":
                    self._read(entry, name, keep=False)
            index = json.loads(self._read(entry, "artifact.json"))  # type: ignore[arg-type]
            if index["kind"] not in KINDS:
                return f"artifact.json: unknown kind {index['kind']!r}"
            for spec in index["blobs"].values():
                if spec["file"] not in entry.status["files"] or not _plain(spec["file"]):
                    return f"artifact.json: blob {spec['file']!r} is not a file of the entry"
        except CorruptEntry as e:
            return e.found
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
            return f"artifact.json: {type(e).__name__}: {e}"
        return None

    def downstream(self, keys: Iterable[str]) -> list[Entry]:
        """Complete entries built, directly or through others, from any entry of `keys`."""
        children: dict[str, list[Entry]] = {}
        for e in self.entries():
            inputs = (self.components(e.stage, e.key) or {}).get("inputs")
            for k in inputs if isinstance(inputs, list) else []:
                if isinstance(k, str):
                    children.setdefault(k, []).append(e)
        todo = list(keys)
        seen, out = set(todo), []
        while todo:
            for e in children.get(todo.pop(), []):
                if e.key not in seen:
                    seen.add(e.key)
                    out.append(e)
                    todo.append(e.key)
        return out

    def record_run(self, run_id: str, pipeline: str, keys: list[tuple[str, str]]) -> None:
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
        doc = {"run": run_id, "pipeline": pipeline, "time": time.time(), "keys": [list(k) for k in keys]}
        write_atomic(self.root / "runs" / f"{stamp}-{run_id}.json", json.dumps(doc).encode())

    def runs(self) -> list[dict[str, Any]]:
        """Recorded runs, newest first."""
        out = []
        for f in (self.root / "runs").glob("*.json"):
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
            alive = owner_alive(d.name)  # None: not a temporary of this host's (invalidated, or a share's)
            try:
                if alive is False or (alive is None and now - d.stat().st_mtime > _STALE_SECONDS):
                    shutil.rmtree(d, ignore_errors=True)
            except FileNotFoundError:
                pass
        return removed, sum(e.size for e in removed)

    # ------------------------------------------------------------------ input file hashes

    def file_hash(self, path: Path) -> str:
        """SHA-256 of an input file, re-read when its size, mtime, ctime or inode changed. A file
        rewritten in place with its mtime set back still has a new ctime (which no user can set).
        A folder input (a ROS 2 bag) hashes its files' names and hashes, in name order."""
        if path.is_dir():
            inside = sorted(f for f in path.rglob("*") if f.is_file())
            return hashlib.sha256(
                canonical([[f.relative_to(path).as_posix(), self.file_hash(f)] for f in inside])
            ).hexdigest()
        st = path.stat()
        stamp = [st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino]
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

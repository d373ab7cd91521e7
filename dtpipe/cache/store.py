"""Entries on disk: one folder per stage output, written atomically, every file checked when read.

    <root>/entries/<stage type>/<key>/
        key.json        what the key was computed from (to explain reruns)
        artifact.json   the artefact's kind, metadata and blob index
        b0000.npy ...   its arrays (.npy) and byte blobs (.bin)
        x-record.bin    extras derived from it (the stage's encoded MCAP messages)
        status.json     the marker, written last: size and XXH3-128 digest of every file above, the
                        artefact's content digest and the content digests of the inputs it was built from
        used            touched on every hit (its mtime is the entry's last use)
    <root>/locks/<key>.lock            held while an entry is computed and written

An entry is written under a temporary name, every file fsynced, renamed into place, and only then
given its status marker. An entry without a marker is never read. Every file is checked against
its digest when it is read (`load`, `extra`; XXH3 reads at about 9 GB/s), and only files the marker
lists, inside the entry, are read: damage raises CorruptEntry, and the engine then recomputes the
entry and what was built from it.
"""

from __future__ import annotations

import contextlib
import fcntl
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
from dtpipe.atomic import fsync_dir, temp_path, write_atomic, write_file
from dtpipe.cache.keys import CHUNK, HashingWriter, compose_digest, is_bytes, serialise
from dtpipe.errors import CacheError, CorruptEntry, FileSystemError

FORMAT = 2  # of the entries' layout and marker: bump it when either changes
STATUS = "status.json"
FOLDERS = ("entries", "runs", "hashes", "locks")  # the cache folder's subfolders
# Types of the marker's other fields (each may be absent): a marker of another shape is no entry.
_NUMBER = (int, float)
_SHAPE = {"created": _NUMBER, "content": str, "counts": dict, "seconds": _NUMBER, "outputs": dict,
          "inputs_content": list, "tag": str}  # fmt: skip
_OWN = {"format", "stage", "key", "created", "files", "content"}  # the marker's keys `info` may not set
_INVALID = "status.invalid.json"  # the marker of an invalidated entry, kept to say why it reruns


def default_root() -> Path:
    """$DTPIPE_CACHE, else $XDG_CACHE_HOME/dtpipe, else ~/.cache/dtpipe."""
    env = os.environ.get("DTPIPE_CACHE")
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "dtpipe"


def plain_name(name: str) -> bool:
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


class Store:
    """The entries of a cache folder. Safe to share between processes: entries are immutable once
    marked, and writers of one key serialise on a file lock."""

    def __init__(self, root: Path | str | None = None) -> None:
        self.root = Path(root).expanduser().resolve() if root is not None else default_root().resolve()
        for sub in FOLDERS:
            try:
                (self.root / sub).mkdir(parents=True, exist_ok=True)
            except OSError as e:
                raise FileSystemError(e, self.root, "create the cache folder") from None
        if not os.access(self.root / "entries", os.W_OK):
            raise CacheError(
                f"{self.root}: the cache folder is not writable; pass --cache DIR or set DTPIPE_CACHE"
            )

    def _dir(self, stage: str, key: str) -> Path:
        return self.root / "entries" / stage / key

    # ------------------------------------------------------------------ reading

    def lookup(self, stage: str, key: str) -> Entry | None:
        """The complete entry for (stage, key), or None. Checks the marker and every file's size."""
        path = self._dir(stage, key)
        try:
            status = json.loads((path / STATUS).read_text())
        except (OSError, ValueError):
            return None
        if not _well_formed(status, key) or not _sizes_match(path, status["files"]):
            return None
        return Entry(stage, key, path, status)

    def state(self, stage: str, key: str) -> str:
        """'complete', 'corrupt' (invalidated by verify), 'incomplete' (no marker) or 'absent'."""
        if self.lookup(stage, key) is not None:
            return "complete"
        path = self._dir(stage, key)
        if (path / _INVALID).exists():
            return "corrupt"
        return "incomplete" if path.exists() else "absent"

    def components(self, stage: str, key: str) -> dict[str, Any] | None:
        """What `key` was computed from, if its entry (complete or not) kept it."""
        try:
            doc = json.loads((self._dir(stage, key) / "key.json").read_text())
        except (OSError, ValueError):
            return None
        return doc if isinstance(doc, dict) else None

    def read(self, entry: Entry, name: str, *, keep: bool = True) -> bytes | None:
        """The bytes of one file the marker lists, checked against its digest (None if `keep` is
        False: checked only). Raises CorruptEntry when it is not listed or does not match."""
        spec = entry.status["files"].get(name) if plain_name(name) else None
        if spec is None:
            raise CorruptEntry(entry.stage, entry.key, f"{name!r} is not a file of the entry")
        size, digest = spec
        h, parts, n = xxhash.xxh3_128(), [], 0
        try:
            with open(entry.path / name, "rb") as f:
                while chunk := f.read(CHUNK):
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
            index = json.loads(self.read(entry, "artifact.json"))  # type: ignore[arg-type]
            blobs: dict[str, Any] = {}
            for name, spec in index["blobs"].items():
                fname = spec["file"]
                if spec["type"] == "array":
                    self.read(entry, fname, keep=False)
                    arr = np.load(entry.path / fname, mmap_mode="r", allow_pickle=False)
                    blobs[name] = np.asarray(arr) if arr.size == 0 else arr
                else:
                    blobs[name] = self.read(entry, fname)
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
        return self.read(entry, fname)

    def touch(self, entry: Entry) -> None:
        """Mark the entry used now (its last use orders `gc --max-size`)."""
        used = entry.path / "used"
        try:
            used.touch()
        except OSError:
            pass

    # ------------------------------------------------------------------ writing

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
            return self._put(stage, key, artifact, components, info, extras or {})
        except OSError as e:  # a full or read-only cache: name the folder, not a temporary in it
            raise FileSystemError(e, _folder_of(e, self.root), f"write the cache entry of {stage}") from None

    def _put(
        self,
        stage: str,
        key: str,
        artifact: Artifact,
        components: Mapping[str, Any],
        info: Mapping[str, Any],
        extras: Mapping[str, bytes],
    ) -> Entry:
        """Write the files under a temporary name, rename them into place, then mark the entry."""
        final = self._dir(stage, key)
        final.parent.mkdir(parents=True, exist_ok=True)
        tmp = temp_path(final, "")
        tmp.mkdir()
        try:
            files, content = _write_entry(tmp, artifact, components, extras)
            old = _swap_in(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        status = _marker(stage, key, info, content, files)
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

    def invalidate(self, entry: Entry) -> None:
        """Make an entry incomplete so no run reads it again (it is recomputed, then replaced)."""
        with contextlib.suppress(FileNotFoundError):
            os.replace(entry.path / STATUS, entry.path / _INVALID)

    # ------------------------------------------------------------------ the entries together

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


# ---------------------------------------------------------------------- the steps of lookup


def _well_formed(status: Any, key: str) -> bool:
    """A marker of this format for `key` that lists its files, every other field of its type."""
    return (
        isinstance(status, dict)
        and status.get("format") == FORMAT
        and status.get("key") == key
        and isinstance(status.get("files"), dict)
        and all(k not in status or isinstance(status[k], t) for k, t in _SHAPE.items())
    )


def _sizes_match(path: Path, files: Mapping[str, Any]) -> bool:
    """Every file the marker lists is inside the entry folder `path` and has the size it was
    written with."""
    for name, spec in files.items():
        try:
            size, _ = spec
            if not plain_name(name) or name == STATUS or (path / name).stat().st_size != size:
                return False
        except (OSError, TypeError, ValueError):
            return False
    return True


# ---------------------------------------------------------------------- the steps of put


def _write_file(path: Path, writer: Callable[[HashingWriter], object]) -> list:
    """Create `path` through `writer`; [bytes written, their digest] (as the marker lists them)."""
    hw = HashingWriter()

    def fill(f: BinaryIO) -> None:
        hw.f = f
        writer(hw)

    write_file(path, fill)
    return [hw.n, hw.hexdigest()]


def _write_blobs(tmp: Path, blobs: Mapping[str, Any]) -> tuple[dict[str, list], dict[str, dict[str, str]]]:
    """Each blob as b0000.npy (an array) or b0000.bin (bytes) in `tmp`; (files, blob index)."""
    files: dict[str, list] = {}
    index: dict[str, dict[str, str]] = {}
    for i, (name, blob) in enumerate(blobs.items()):
        raw = is_bytes(blob)
        fname = f"b{i:04d}.bin" if raw else f"b{i:04d}.npy"
        files[fname] = _write_file(tmp / fname, lambda w, b=blob: serialise(b, w))
        index[name] = {"file": fname, "type": "bytes" if raw else "array"}
    return files, index


def _write_entry(
    tmp: Path, artifact: Artifact, components: Mapping[str, Any], extras: Mapping[str, bytes]
) -> tuple[dict[str, list], str]:
    """Every file of the entry but its marker, in `tmp`, fsynced; (files, the artefact's content digest)."""
    blobs, meta = artifact.dump()
    files, index = _write_blobs(tmp, blobs)
    content = compose_digest(artifact.kind, meta, {n: files[spec["file"]][1] for n, spec in index.items()})
    for name, data in extras.items():
        files[f"x-{name}.bin"] = _write_file(tmp / f"x-{name}.bin", lambda w, d=data: w.write(d))
    doc = {"kind": artifact.kind, "meta": meta, "blobs": index}
    for fname, obj in (("artifact.json", doc), ("key.json", dict(components))):
        data = json.dumps(obj, indent=1, sort_keys=True).encode()
        files[fname] = _write_file(tmp / fname, lambda w, d=data: w.write(d))
    fsync_dir(tmp)
    return files, content


def _swap_in(tmp: Path, final: Path) -> Path | None:
    """Rename the written folder `tmp` to `final`. An entry already there is first renamed to a
    temporary, whose path is returned (the caller removes it once the new entry is marked)."""
    old = None
    if final.exists():
        old = temp_path(final, "")
        os.rename(final, old)
    os.rename(tmp, final)
    fsync_dir(final.parent)
    return old


def _marker(
    stage: str, key: str, info: Mapping[str, Any], content: str, files: dict[str, list]
) -> dict[str, Any]:
    """The status marker of a written entry: `info` and what the cache itself records."""
    clash = _OWN & set(info)
    if clash:
        raise ValueError(f"Cache.put: info may not set the marker's own keys {sorted(clash)}")
    return {
        **info,
        "format": FORMAT,
        "stage": stage,
        "key": key,
        "created": time.time(),
        "content": content,
        "files": files,
    }


def _folder_of(e: OSError, root: Path) -> Path:
    """The folder an OSError names, above any temporary in it (or the cache's `root`)."""
    where = Path(e.filename) if isinstance(e.filename, str) else root
    while ".dtpipe-" in where.name:
        where = where.parent
    return where

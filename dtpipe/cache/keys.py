"""Keys and digests: canonical JSON, cache keys, artefact content digests and input file hashes.

A key is the SHA-256 of canonical JSON holding the stage type, stage version, dtpipe version, the
artefact format, the stage's full config, the upstream keys and the content hashes of input files
and model weights (engine.plan builds it). No absolute path enters a key, so a cache folder can move
between machines.

Input files are hashed with SHA-256; the hash is kept in a memo (`<root>/hashes/`) and re-read only
when the file's size, mtime, ctime or inode changed.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import xxhash

from dtpipe.artifacts import Artifact
from dtpipe.atomic import write_atomic

CHUNK = 1 << 22  # bytes read at a time when hashing a file


def canonical(obj: Any) -> bytes:
    """Canonical JSON bytes: sorted keys, no whitespace, floats as Python's shortest repr."""
    return json.dumps(
        obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False
    ).encode()


def make_key(components: Mapping[str, Any]) -> str:
    """The key (64 hex digits) of what an entry is computed from."""
    return hashlib.sha256(canonical(components)).hexdigest()


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(CHUNK):
            h.update(chunk)
    return h.hexdigest()


class HashingWriter:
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


def is_bytes(blob: Any) -> bool:
    """A blob stored as it is (.bin), not as an array (.npy)."""
    return isinstance(blob, bytes | bytearray | memoryview)


def serialise(blob: Any, out: HashingWriter) -> None:
    """Write a blob as the cache stores it: bytes as they are, an array as .npy."""
    if is_bytes(blob):
        out.write(blob)
    else:
        np.lib.format.write_array(out, np.ascontiguousarray(blob), allow_pickle=False)


def compose_digest(kind: str, meta: Any, digests: Mapping[str, str]) -> str:
    """The content digest of an artefact from its kind, meta and the digest of each stored blob."""
    return xxhash.xxh3_128(canonical({"kind": kind, "meta": meta, "blobs": dict(digests)})).hexdigest()


def content_digest(artifact: Artifact) -> str:
    """A digest of what `artifact` holds (its kind, meta and every blob as stored): equal digests,
    equal artefacts. The marker of an entry keeps the digest of its artefact, and of its inputs."""
    blobs, meta = artifact.dump()
    digests = {}
    for name, blob in blobs.items():
        w = HashingWriter()
        serialise(blob, w)
        digests[name] = w.hexdigest()
    return compose_digest(artifact.kind, meta, digests)


def hash_input(path: Path, memo_dir: Path) -> str:
    """SHA-256 of an input file, re-read when its size, mtime, ctime or inode changed since the
    hash was kept in `memo_dir`. A file rewritten in place with its mtime set back still has a new
    ctime (which no user can set). A folder input (a ROS 2 bag) hashes its files' names and
    hashes, in name order."""
    if path.is_dir():
        inside = sorted(f for f in path.rglob("*") if f.is_file())
        return hashlib.sha256(
            canonical([[f.relative_to(path).as_posix(), hash_input(f, memo_dir)] for f in inside])
        ).hexdigest()
    st = path.stat()
    stamp = [st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino]
    memo = memo_dir / (hashlib.sha256(str(path.resolve()).encode()).hexdigest()[:32] + ".json")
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

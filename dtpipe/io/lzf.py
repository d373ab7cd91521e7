"""LZF (liblzf's format, used by PCD binary_compressed): the C module `lzf` when installed, else Python.

python-lzf compiles a small C extension, which a machine without a compiler cannot build. Without
it, `decompress` runs liblzf's decoder in Python (tens of MB/s: fine for scans of a few million
points) and `compress` writes a valid stream of literal runs only (no compression, ~3 % larger).
"""

from __future__ import annotations

try:
    import lzf as _c  # python-lzf
except ImportError:  # pragma: no cover - depends on the machine
    _c = None


def decompress(data: bytes, size: int) -> bytes:
    """Decode an LZF stream that expands to exactly `size` bytes; ValueError if it does not."""
    if _c is not None:
        out = _c.decompress(data, size)
        if out is None or len(out) != size:
            raise ValueError(f"LZF data expands to {0 if out is None else len(out)} bytes, expected {size}")
        return out
    return _decompress(data, size)


def compress(data: bytes) -> bytes:
    """An LZF stream of `data`."""
    if _c is not None and data:
        out = _c.compress(data, len(data) + len(data) // 16 + 64)
        if out is not None:
            return out
    return _literals(data)


def _decompress(data: bytes, size: int) -> bytes:
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        ctrl = data[i]
        i += 1
        if ctrl < 32:  # a literal run of ctrl + 1 bytes
            end = i + ctrl + 1
            if end > n:
                raise ValueError("LZF literal run past the end of the data")
            out += data[i:end]
            i = end
            continue
        length = ctrl >> 5  # a back reference: copy length + 2 bytes from `back` bytes ago
        if length == 7:
            if i >= n:
                raise ValueError("LZF back reference past the end of the data")
            length += data[i]
            i += 1
        if i >= n:
            raise ValueError("LZF back reference past the end of the data")
        ref = len(out) - ((ctrl & 0x1F) << 8) - data[i] - 1
        i += 1
        length += 2
        if ref < 0:
            raise ValueError("LZF back reference before the start of the output")
        if ref + length <= len(out):
            out += out[ref : ref + length]
        else:  # the copy overlaps what it writes: repeat the pattern
            for k in range(length):
                out.append(out[ref + k])
        if len(out) > size:
            raise ValueError(f"LZF data expands beyond {size} bytes")
    if len(out) != size:
        raise ValueError(f"LZF data expands to {len(out)} bytes, expected {size}")
    return bytes(out)


def _literals(data: bytes) -> bytes:
    out = bytearray()
    for i in range(0, len(data), 32):
        chunk = data[i : i + 32]
        out.append(len(chunk) - 1)
        out += chunk
    return bytes(out)

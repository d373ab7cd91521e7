"""Text point files: .xyz, .txt, .csv and Leica .pts.

Values are separated by whitespace or commas. A `.pts` file starts with a line holding the point
count. Columns are taken by position -- 3: x y z, 4: x y z intensity, 6: x y z r g b,
7: x y z intensity r g b -- unless an optional first header line names them (x, y, z, intensity,
red, green, blue, in any order; other named columns are ignored).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from dtpipe.errors import BadInput
from dtpipe.io.rawscan import RawScan

# column count -> names, when no header names the columns
_POSITIONAL = {
    3: ("x", "y", "z"),
    4: ("x", "y", "z", "intensity"),
    6: ("x", "y", "z", "red", "green", "blue"),
    7: ("x", "y", "z", "intensity", "red", "green", "blue"),
}
_ALIASES = {"i": "intensity", "scalar_intensity": "intensity", "r": "red", "g": "green", "b": "blue"}


def read_text(path: Path) -> RawScan:
    """Read a whitespace- or comma-separated point file (see the module docstring for the columns)."""
    src = str(path)
    lines = path.read_bytes().decode("utf-8", errors="replace").splitlines()
    body = [i for i, line in enumerate(lines) if line.strip() and not line.lstrip().startswith("#")]
    if not body:
        raise BadInput(src, "no point rows in the file")
    first, count, names = body[0], None, None
    if path.suffix.lower() == ".pts":  # Leica: the first line is the point count
        try:
            count = int(lines[first].strip())
        except ValueError:
            raise BadInput(
                src,
                f"line {first + 1}: {lines[first].strip()[:40]!r} is not a point count",
                expected="a Leica PTS file starting with the number of points",
            ) from None
        body = body[1:]
    elif not _numeric(lines[first]):  # one optional header line
        names = [
            _ALIASES.get(w, w) for w in (t.strip().strip("/#").lower() for t in _split(lines[first])) if w
        ]
        body = body[1:]
    if not body:
        raise BadInput(src, "no point rows in the file")

    delimiter = "," if "," in lines[body[0]] else None
    try:
        table = np.loadtxt(
            io.StringIO("\n".join(lines[body[0] :])), delimiter=delimiter, ndmin=2, comments="#"
        )
    except ValueError:
        raise _bad_row(src, lines, body, delimiter) from None
    if count is not None and count != len(table):
        raise BadInput(src, f"the first line says {count:,} points, the file has {len(table):,} rows")

    if names is None or not {"x", "y", "z"} <= set(names):
        names = _POSITIONAL.get(table.shape[1])
        if names is None:
            raise BadInput(
                src,
                f"{table.shape[1]} columns",
                expected="3 (x y z), 4 (x y z intensity), 6 (x y z r g b) or 7 (x y z intensity r g b)",
                fix="add a header line naming the columns, e.g. x,y,z,intensity,red,green,blue",
            )
    elif len(names) != table.shape[1]:
        raise BadInput(src, f"the header names {len(names)} columns, the rows have {table.shape[1]}")
    col = {name: table[:, i] for i, name in reversed(list(enumerate(names)))}  # first of duplicates wins

    colors = None
    if {"red", "green", "blue"} <= set(col):
        c = np.column_stack([col["red"], col["green"], col["blue"]])
        if c.size and c.max() <= 1.0 and (c != np.floor(c)).any():  # colours as floats in 0..1
            c = c * 255.0
        colors = np.clip(np.rint(c), 0, 255).astype(np.uint8)
    return RawScan(
        points=np.column_stack([col["x"], col["y"], col["z"]]),
        intensity=col["intensity"].astype(np.float32) if "intensity" in col else None,
        colors=colors,
        pose=None,
        name=path.stem,
        grid=None,
    )


def write_text(path: Path, scan: RawScan) -> None:
    """Write x y z [intensity] [r g b], one point a line, coordinates with 6 decimals (1 um).

    `.csv` gets commas and a header line; `.pts` gets the point count as its first line.
    """
    path = Path(path)
    names, fmt, cols = ["x", "y", "z"], ["%.6f"] * 3, [scan.points]
    if scan.intensity is not None:
        names.append("intensity")
        fmt.append("%.9g")  # round-trips float32
        cols.append(scan.intensity[:, None])
    if scan.colors is not None:
        names += ["red", "green", "blue"]
        fmt += ["%d"] * 3
        cols.append(scan.colors)
    table = np.column_stack([np.asarray(c, dtype=np.float64) for c in cols])
    suffix = path.suffix.lower()
    header = {".csv": ",".join(names), ".pts": str(len(table))}.get(suffix, "")
    buf = io.StringIO()
    np.savetxt(buf, table, fmt=fmt, delimiter="," if suffix == ".csv" else " ", header=header, comments="")
    path.write_text(buf.getvalue())


def _split(line: str) -> list[str]:
    return line.split(",") if "," in line else line.split()


def _is_float(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _numeric(line: str) -> bool:
    return all(_is_float(t) for t in _split(line))


def _bad_row(src: str, lines: list[str], body: list[int], delimiter: str | None) -> BadInput:
    """Find the first row np.loadtxt rejected (slow path, only on error) and say what is wrong."""
    width = None
    for i in body:
        values = lines[i].split(delimiter)
        bad = next((t for t in values if not _is_float(t)), None)
        if bad is not None:
            return BadInput(src, f"line {i + 1}: non-numeric value {bad.strip()[:40]!r}")
        width = width or len(values)
        if len(values) != width:
            return BadInput(src, f"line {i + 1}: {len(values)} values, line {body[0] + 1} has {width}")
    return BadInput(src, "cannot parse the point rows")

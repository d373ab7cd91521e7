"""Equipment meshes from a folder of files (CAD exports, e.g. `../shared/data/meshes/`).

`load_meshes(folder)` reads every mesh file trimesh can open (PLY, OBJ, STL, OFF, GLB) into a
`shapes.Part` in metres, Z up, base on z=0 and xy bounding box centred, as the procedural
generators make them. A mesh's class label comes from, in this order:

1. a ``manifest.json`` in `folder` or its parent, of the form ``{"meshes": {"<stem>": {"file": "...", "cls": "..."}}}``
   (``"class"`` is accepted for ``"cls"``);
2. the name of its sub-folder, for a layout ``folder/<class>/<name>.ply``;
3. its file stem.

The part's `kind` is the class; its `name` (returned alongside) is the file stem, unique in the
folder. Files are read in sorted path order, so the result is deterministic.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dtpipe.errors import BadInput
from dtpipe.synth.shapes import Part

MESH_SUFFIXES = (".ply", ".obj", ".stl", ".off", ".glb")


@dataclass(frozen=True, eq=False)
class MeshFile:
    """A loaded mesh file: `part` (re-based as above), its `name` (file stem), `path` and `sha256`."""

    name: str
    part: Part
    path: Path
    sha256: str


def _classes(folder: Path) -> dict[str, str]:
    manifest = next(
        (m for m in (folder / "manifest.json", folder.parent / "manifest.json") if m.is_file()), None
    )
    if manifest is None:
        return {}
    try:
        entries = json.loads(manifest.read_text())["meshes"]
        return {Path(e["file"]).stem: str(e.get("cls", e.get("class"))) for e in entries.values()}
    except (ValueError, KeyError, TypeError, AttributeError) as err:
        raise BadInput(str(manifest), f"not a mesh manifest ({type(err).__name__}: {err})",
                       expected='{"meshes": {"<name>": {"file": "<path>", "cls": "<class>"}}}',
                       fix="fix or remove manifest.json; classes then come from sub-folders or file names") from None  # fmt: skip


def load_meshes(folder: str | Path, names: list[str] | None = None) -> list[MeshFile]:
    """Every mesh file under `folder` (recursively), or only those whose stem is in `names`.

    Raises `BadInput` for a missing folder, a folder without meshes, an unknown name or a file
    that holds no triangles.
    """
    import hashlib

    import trimesh

    folder = Path(folder)
    if not folder.is_dir():
        raise BadInput(str(folder), "no such folder", fix="pass a folder of .ply/.obj/.stl/.glb meshes")
    paths = sorted(p for p in folder.rglob("*") if p.suffix.lower() in MESH_SUFFIXES and p.is_file())
    if names is not None:
        missing = sorted(set(names) - {p.stem for p in paths})
        if missing:
            raise BadInput(str(folder), f"no mesh named {missing}",
                           expected=f"names from {sorted(p.stem for p in paths)}")  # fmt: skip
        paths = [p for p in paths if p.stem in set(names)]
    if not paths:
        raise BadInput(str(folder), "no mesh files", expected="files ending in " + ", ".join(MESH_SUFFIXES))
    classes = _classes(folder)
    out, seen = [], set()
    for p in paths:
        if p.stem in seen:
            raise BadInput(str(p), f"a second mesh named {p.stem!r}", fix="rename one of them")
        seen.add(p.stem)
        data = p.read_bytes()
        try:
            m = trimesh.load(p, force="mesh", process=False)
        except Exception as err:  # trimesh raises many types for damaged files
            raise BadInput(str(p), f"cannot read mesh ({type(err).__name__}: {err})") from err
        v, f = np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int32)
        if len(f) == 0 or not np.all(np.isfinite(v)):
            raise BadInput(str(p), f"{len(f)} triangles, finite vertices: {bool(np.all(np.isfinite(v)))}",
                           expected="a triangle mesh with finite vertices")  # fmt: skip
        rel = p.relative_to(folder)
        cls = classes.get(p.stem) or (rel.parts[0] if len(rel.parts) > 1 else p.stem)
        lo, hi = v.min(0), v.max(0)
        v = v - [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]]
        out.append(MeshFile(p.stem, Part(cls, v, f), p, hashlib.sha256(data).hexdigest()))
    return out

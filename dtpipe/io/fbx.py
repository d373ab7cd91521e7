"""Binary FBX 7.4 of meshes: one Model per mesh with its Geometry, its Material and its meta, Y-up, metres.

Written here with struct, zlib and numpy (there is no FBX SDK on PyPI), checked by two independent
readers in the tests: ufbx and Blender's importer.

Format (little-endian throughout):

    file    = "Kaydara FBX Binary  \\0" 0x1A 0x00, u32 version (7400), top-level records, null record, footer
    record  = u32 end offset (absolute), u32 property count, u32 property bytes, u8 name length, name,
              properties, [child records, null record]    (null record: 13 zero bytes; 7.4 has 32-bit offsets)
    property = type code + value:  Y i16, C bool (1 byte), I i32, F f32, D f64, L i64,
              S string / R raw (u32 length + bytes), f d l i b arrays (u32 count, u32 encoding 0 raw / 1 zlib,
              u32 byte length, data)
    footer  = 16-byte id, 4 zero bytes, 1..16 zero bytes to a 16-byte boundary, u32 version,
              120 zero bytes, 16-byte magic

A record has a child list (and its closing null record) when it has children or no properties. FileId,
CreationTime and the footer id are the fixed triple that strict readers (the FBX SDK) accept together;
no clock is read, object ids count up from a constant, so the same meshes give the same bytes.

Axes and units: dtpipe's world is Z-up metres; the file is Y-up like the project's glTF (UpAxis 1,
FrontAxis 2, CoordAxis 0, all signs +1; OriginalUpAxis 2 says where it came from) and counts metres
(UnitScaleFactor 100: FBX counts centimetres per unit). `Z_UP_TO_Y_UP @ pose` is baked into each mesh's
vertices (float64) and normals (inverse transpose, renormalised; a mirroring pose also reverses the
winding), and every Model keeps the identity transform: what readers do with Lcl Rotation, pivots and
pre-rotations differs; what they do with plain vertices does not. `origin` (the georeferenced offset) is
not applied, as in the GLB; it goes with the Model as the user property dtpipe_origin.

Each Model carries the mesh's meta as user properties (flag "U"; Blender shows them as custom
properties): dtpipe_<key> for each top-level str/number/bool entry (kind, role, class, ...) and the whole
meta as JSON in dtpipe_meta. A mesh without faces becomes a Model of type "Null" (no Geometry, no
Material): FBX has no empty mesh. `info` (run provenance) goes into the header's SceneInfo: user
properties dtpipe_<key>, all of it as JSON in dtpipe_info and in MetaData/Comment.
"""

from __future__ import annotations

import json
import math
import struct
import zlib
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from dtpipe import __version__
from dtpipe import meshes as _meshes
from dtpipe.artifacts import Mesh
from dtpipe.io.gltf import Z_UP_TO_Y_UP

VERSION = 7400
_MAGIC = b"Kaydara FBX Binary  \x00\x1a\x00"
_NULL = bytes(13)
_HEAD = struct.Struct("<IIIB")  # end offset, property count, property bytes, name length
_FILE_ID = b"\x28\xb3\x2a\xeb\xb6\x24\xcc\xc2\xbf\xc8\xb0\x2a\xa9\x2b\xfc\xf1"
_CREATION_TIME = "1970-01-01 10:00:00:000"
_FOOTER_ID = b"\xfa\xbc\xab\x09\xd0\xc8\xd4\x66\xb1\x76\xfb\x83\x1c\xf7\x26\x7e"
_FOOTER_MAGIC = b"\xf8\x5a\x8c\x6a\xde\xf5\xd9\x7e\xec\xe9\x0c\xe3\x75\x8f\x29\x0b"
_ARRAYS = {np.dtype("<f8"): b"d", np.dtype("<f4"): b"f", np.dtype("<i4"): b"i", np.dtype("<i8"): b"l",
           np.dtype(bool): b"b"}  # fmt: skip
_COMPRESS_ABOVE = 256  # bytes: smaller arrays stay raw
_FIRST_ID = 1_000_000  # object ids count up from here; 0 is the scene root
_RESERVED = {"dtpipe_meta", "dtpipe_origin", "dtpipe_info"}

Node = tuple[str, tuple, "list[Node] | None"]  # (name, properties, children)


class _I64(int):
    """An int written as L (64-bit), as object ids are."""


def fbx_bytes(meshes: Sequence[Mesh], info: Mapping[str, Any] | None = None) -> bytes:
    """Binary FBX 7.4 of `meshes` (dtpipe.artifacts.Mesh): one Model node per mesh, named after it, with
    a Geometry (vertices in world coordinates, Y-up, float64; normals by vertex; vertex colours when the
    mesh has them) and a Phong Material of `dtpipe.meshes.color`; meta as user properties; `info` (str
    and number values) in the header's SceneInfo. A mesh without faces becomes an empty ("Null") Model.

    Raises ValueError for a mesh with non-finite vertices or pose, or an output past 4 GiB (7.4's
    32-bit offsets)."""
    ids = iter(range(_FIRST_ID, 2**62))
    objects: list[Node] = []
    links: list[Node] = []
    counts = {"Model": 0, "Geometry": 0, "Material": 0}
    for m in meshes:
        name = _clean(m.name)
        model_id = _I64(next(ids))
        props = [_p("Lcl Translation", "Lcl Translation", "", "A", 0.0, 0.0, 0.0),
                 _p("Lcl Rotation", "Lcl Rotation", "", "A", 0.0, 0.0, 0.0),
                 _p("Lcl Scaling", "Lcl Scaling", "", "A", 1.0, 1.0, 1.0),
                 _p("DefaultAttributeIndex", "int", "Integer", "", 0 if len(m.faces) else -1),
                 _p("InheritType", "enum", "", "", 1), *_user_props(m)]  # fmt: skip
        kind = "Mesh" if len(m.faces) else "Null"
        objects.append(("Model", (model_id, f"{name}\x00\x01Model", kind), [
            ("Version", (232,), None), ("Properties70", (), props), ("MultiLayer", (0,), None),
            ("MultiTake", (0,), None), ("Shading", (True,), None), ("Culling", ("CullingOff",), None)]))  # fmt: skip
        links.append(("C", ("OO", model_id, _I64(0)), None))
        counts["Model"] += 1
        if not len(m.faces):
            continue
        geometry_id, material_id = _I64(next(ids)), _I64(next(ids))
        objects.append(("Geometry", (geometry_id, f"{name}\x00\x01Geometry", "Mesh"), _geometry(m)))
        objects.append(("Material", (material_id, f"{name}\x00\x01Material", ""), _material(m)))
        links += [("C", ("OO", geometry_id, model_id), None), ("C", ("OO", material_id, model_id), None)]
        counts["Geometry"] += 1
        counts["Material"] += 1

    definitions: list[Node] = [("Version", (100,), None), ("Count", (1 + sum(counts.values()),), None),
                               ("ObjectType", ("GlobalSettings",), [("Count", (1,), None)])]  # fmt: skip
    definitions += [("ObjectType", (t,), [("Count", (n,), None)]) for t, n in counts.items() if n]
    document_id = _I64(next(ids))
    document = [("Properties70", (), [_p("SourceObject", "object", "", ""),
                                      _p("ActiveAnimStackName", "KString", "", "", "")]),
                ("RootNode", (_I64(0),), None)]  # fmt: skip
    nodes: list[Node] = [
        _header(info or {}),
        ("FileId", (_FILE_ID,), None),
        ("CreationTime", (_CREATION_TIME,), None),
        ("Creator", (f"dtpipe {__version__}",), None),
        ("GlobalSettings", (), [("Version", (1000,), None), ("Properties70", (), _settings())]),
        ("Documents", (), [("Count", (1,), None), ("Document", (document_id, "Scene", "Scene"), document)]),
        ("References", (), None),
        ("Definitions", (), definitions),
        ("Objects", (), objects),
        ("Connections", (), links),
        ("Takes", (), [("Current", ("",), None)]),
    ]
    out = bytearray(_MAGIC + struct.pack("<I", VERSION))
    for node in nodes:
        _emit(out, node)
    out += _NULL + _FOOTER_ID + bytes(4)
    out += bytes(16 - len(out) % 16) + struct.pack("<I", VERSION) + bytes(120) + _FOOTER_MAGIC
    return bytes(out)


def _geometry(m: Mesh) -> list[Node]:
    """The Geometry's children: world (Y-up) vertices, triangles, normals, colours, material layer."""
    matrix = Z_UP_TO_Y_UP @ np.asarray(m.pose, np.float64)
    v = np.asarray(m.vertices, np.float64)
    if not (np.isfinite(v).all() and np.isfinite(matrix).all()):
        bad = int((~np.isfinite(v)).any(axis=1).sum())
        raise ValueError(f"Mesh {m.name!r}: {bad} vertices not finite (or its pose is not); FBX needs finite")
    linear = matrix[:3, :3]
    v = v @ linear.T + matrix[:3, 3]
    f = np.asarray(m.faces, np.int32)
    if np.linalg.det(linear) < 0:  # a mirroring pose: keep the faces facing out
        f = f[:, ::-1]
    if m.vertex_normals is not None:
        n = np.asarray(m.vertex_normals, np.float64) @ np.linalg.inv(linear)  # (L^-1)^T applied to rows
        length = np.linalg.norm(n, axis=1, keepdims=True)
        n = n / np.where(length > 0, length, 1.0)
    else:
        n = _meshes.vertex_normals(v, f).astype(np.float64)
    index = f.astype(np.int32)  # copy
    index[:, 2] = ~index[:, 2]  # the last index of each polygon is stored as -(i + 1)
    layer = [_entry("LayerElementNormal")]
    children: list[Node] = [
        ("GeometryVersion", (124,), None),
        ("Vertices", (v.ravel(),), None),
        ("PolygonVertexIndex", (index.ravel(),), None),
        ("LayerElementNormal", (0,), _layer("", "ByVertice", "Direct", [("Normals", (n.ravel(),), None)])),
    ]
    if m.vertex_colors is not None:
        rgba = np.ones((len(v), 4))
        rgba[:, :3] = np.asarray(m.vertex_colors, np.float64) / 255.0
        children.append(("LayerElementColor", (0,), _layer("Col", "ByVertice", "Direct",
                                                            [("Colors", (rgba.ravel(),), None)])))  # fmt: skip
        layer.append(_entry("LayerElementColor"))
    materials = [("Materials", (np.zeros(1, np.int32),), None)]
    children.append(("LayerElementMaterial", (0,), _layer("", "AllSame", "IndexToDirect", materials)))
    layer.append(_entry("LayerElementMaterial"))
    children.append(("Layer", (0,), [("Version", (100,), None), *layer]))
    return children


def _entry(kind: str) -> Node:
    """A Layer's reference to its layer element `kind` number 0."""
    return ("LayerElement", (), [("Type", (kind,), None), ("TypedIndex", (0,), None)])


def _layer(name: str, mapping: str, reference: str, data: list[Node]) -> list[Node]:
    return [("Version", (101,), None), ("Name", (name,), None),
            ("MappingInformationType", (mapping,), None), ("ReferenceInformationType", (reference,), None),
            *data]  # fmt: skip


def _material(m: Mesh) -> list[Node]:
    """Phong: DiffuseColor from dtpipe.meshes.color; dull (SpecularFactor 0.1, ShininessExponent 9, which
    Blender's importer reads as roughness 0.7, the GLB's)."""
    r, g, b = (float(c) for c in _meshes.color(m.name, m.meta))
    props = [_p("AmbientColor", "Color", "", "A", 0.0, 0.0, 0.0),
             _p("DiffuseColor", "Color", "", "A", r, g, b),
             _p("DiffuseFactor", "Number", "", "A", 1.0),
             _p("SpecularColor", "Color", "", "A", 1.0, 1.0, 1.0),
             _p("SpecularFactor", "Number", "", "A", 0.1),
             _p("ShininessExponent", "Number", "", "A", 9.0),
             _p("Shininess", "Number", "", "A", 9.0),
             _p("EmissiveColor", "Color", "", "A", 0.0, 0.0, 0.0),
             _p("TransparencyFactor", "Number", "", "A", 0.0),
             _p("Opacity", "Number", "", "A", 1.0)]  # fmt: skip
    return [("Version", (102,), None), ("ShadingModel", ("phong",), None), ("MultiLayer", (0,), None),
            ("Properties70", (), props)]  # fmt: skip


def _user_props(m: Mesh) -> list[Node]:
    """The Model's user properties: dtpipe_<key> per scalar meta entry, the origin, all meta as JSON."""
    out = [_p(f"dtpipe_{_clean(k)}", *_typed(v)) for k, v in m.meta.items()
           if isinstance(v, str | int | float) and f"dtpipe_{_clean(k)}" not in _RESERVED]  # fmt: skip
    out.append(_p("dtpipe_origin", "Vector3D", "Vector", "U", *(float(c) for c in m.origin)))
    out.append(_p("dtpipe_meta", "KString", "", "U", _json(m.meta)))
    return out


def _typed(value: Any) -> tuple:
    """(type, label, flags, value...) of a user property holding `value` (flags "U")."""
    if isinstance(value, bool):
        return ("bool", "", "U", int(value))
    if isinstance(value, int) and -(2**31) <= value < 2**31:
        return ("int", "Integer", "U", value)
    if isinstance(value, float) and math.isfinite(value):
        return ("double", "Number", "U", value)
    return ("KString", "", "U", _clean(value if isinstance(value, str) else _json(value)))


def _header(info: Mapping[str, Any]) -> Node:
    """FBXHeaderExtension, with `info` in SceneInfo (user properties, and JSON in MetaData/Comment)."""
    creator = f"dtpipe {__version__}"
    text = _json(dict(info)) if info else ""
    scene = [_p("DocumentUrl", "KString", "Url", "", "dtpipe.fbx"),
             _p("SrcDocumentUrl", "KString", "Url", "", "dtpipe.fbx"),
             _p("Original", "Compound", "", ""),
             _p("Original|ApplicationVendor", "KString", "", "", "dtpipe"),
             _p("Original|ApplicationName", "KString", "", "", "dtpipe"),
             _p("Original|ApplicationVersion", "KString", "", "", __version__),
             _p("Original|DateTime_GMT", "DateTime", "", "", "01/01/1970 10:00:00.000"),
             _p("LastSaved", "Compound", "", ""),
             _p("LastSaved|ApplicationVendor", "KString", "", "", "dtpipe"),
             _p("LastSaved|ApplicationName", "KString", "", "", "dtpipe"),
             _p("LastSaved|ApplicationVersion", "KString", "", "", __version__),
             _p("LastSaved|DateTime_GMT", "DateTime", "", "", "01/01/1970 10:00:00.000")]  # fmt: skip
    named = {f"dtpipe_{_clean(k)}": v for k, v in info.items()}
    scene += [_p(k, *_typed(v)) for k, v in named.items() if k not in _RESERVED]
    if info:
        scene.append(_p("dtpipe_info", "KString", "", "U", text))
    meta = [("Version", (100,), None)] + [(k, (v,), None) for k, v in (
        ("Title", "dtpipe digital twin"), ("Subject", ""), ("Author", creator), ("Keywords", ""),
        ("Revision", ""), ("Comment", text))]  # fmt: skip
    stamp = [("Version", (1000,), None)] + [(k, (v,), None) for k, v in (
        ("Year", 1970), ("Month", 1), ("Day", 1), ("Hour", 10), ("Minute", 0), ("Second", 0), ("Millisecond", 0))]  # fmt: skip
    return ("FBXHeaderExtension", (), [
        ("FBXHeaderVersion", (1003,), None), ("FBXVersion", (VERSION,), None), ("EncryptionType", (0,), None),
        ("CreationTimeStamp", (), stamp), ("Creator", (creator,), None),
        ("SceneInfo", ("GlobalInfo\x00\x01SceneInfo", "UserData"), [
            ("Type", ("UserData",), None), ("Version", (100,), None), ("MetaData", (), meta),
            ("Properties70", (), scene)])])  # fmt: skip


def _settings() -> list[Node]:
    """GlobalSettings: Y-up right-handed (X right, Z front), metres, 30 fps, no animation."""
    ints = (("UpAxis", 1), ("UpAxisSign", 1), ("FrontAxis", 2), ("FrontAxisSign", 1), ("CoordAxis", 0),
            ("CoordAxisSign", 1), ("OriginalUpAxis", 2), ("OriginalUpAxisSign", 1))  # fmt: skip
    return [*(_p(k, "int", "Integer", "", v) for k, v in ints),
            _p("UnitScaleFactor", "double", "Number", "", 100.0),
            _p("OriginalUnitScaleFactor", "double", "Number", "", 100.0),
            _p("AmbientColor", "ColorRGB", "Color", "", 0.0, 0.0, 0.0),
            _p("DefaultCamera", "KString", "", "", "Producer Perspective"),
            _p("TimeMode", "enum", "", "", 6),  # 30 fps
            _p("TimeProtocol", "enum", "", "", 2),
            _p("SnapOnFrameMode", "enum", "", "", 0),
            _p("TimeSpanStart", "KTime", "Time", "", _I64(0)),
            _p("TimeSpanStop", "KTime", "Time", "", _I64(46186158000)),  # 1 s in FBX ticks
            _p("CustomFrameRate", "double", "Number", "", -1.0)]  # fmt: skip


def _p(name: str, kind: str, label: str, flags: str, *values: Any) -> Node:
    """A Properties70 entry: P: name, type, label, flags, value..."""
    return ("P", (name, kind, label, flags, *values), None)


def _clean(text: Any) -> str:
    """`text` as a string any reader takes: valid UTF-8 (lone surrogates become '?'), no NUL (which would
    end C strings and could fake the Name\\x00\\x01Class separator)."""
    return str(text).encode("utf-8", "replace").decode("utf-8").replace("\x00", "")


def _json(value: Any) -> str:
    return json.dumps(value, ensure_ascii=True, separators=(",", ":"), default=str)


def _emit(out: bytearray, node: Node) -> None:
    """Append `node`'s record to `out` (which holds the file so far, for absolute offsets)."""
    name, props, children = node
    start = len(out)
    body = b"".join(_prop(p) for p in props)
    label = name.encode("ascii")
    out += bytes(_HEAD.size) + label + body
    if children is not None or not props:
        for child in children or ():
            _emit(out, child)
        out += _NULL
    if len(out) >= 2**32:
        raise ValueError("FBX 7.4 has 32-bit offsets: this scene passes 4 GiB; write it in parts")
    _HEAD.pack_into(out, start, len(out), len(props), len(body), len(label))


def _prop(value: Any) -> bytes:
    """One property: its type code and value."""
    if isinstance(value, np.ndarray):
        a = np.ascontiguousarray(value.ravel(), value.dtype.newbyteorder("<"))
        raw, encoding = a.tobytes(), 0
        if len(raw) > _COMPRESS_ABOVE and len(packed := zlib.compress(raw, 1)) < len(raw):
            raw, encoding = packed, 1
        return _ARRAYS[a.dtype] + struct.pack("<III", len(a), encoding, len(raw)) + raw
    if isinstance(value, bool):
        return b"C" + bytes((value,))
    if isinstance(value, _I64):
        return b"L" + struct.pack("<q", value)
    if isinstance(value, int):
        return b"I" + struct.pack("<i", value)
    if isinstance(value, float):
        return b"D" + struct.pack("<d", value)
    if isinstance(value, str):
        data = value.encode("utf-8")
        return b"S" + struct.pack("<I", len(data)) + data
    if isinstance(value, bytes):
        return b"R" + struct.pack("<I", len(value)) + value
    raise TypeError(f"no FBX property type for {type(value).__name__}")

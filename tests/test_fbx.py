"""dtpipe.io.fbx: binary FBX 7.4, read back by ufbx (quick) and by Blender's importer (slow), and walked
record by record here (offsets, null records, footer, Definitions counts, connections)."""

from __future__ import annotations

import json
import struct
import zlib

import numpy as np
import pytest
from validators import blender_read, ufbx_read

from dtpipe import meshes
from dtpipe.artifacts import Mesh
from dtpipe.io.fbx import fbx_bytes
from dtpipe.io.gltf import Z_UP_TO_Y_UP

MM = 1e-3
INFO = {"run_id": "run-7f3a", "config_hash": "c0ffee", "dtpipe_version": "0.1.0", "seed": 7, "scale": 0.5}


def _rotation(axis: str, degrees: float) -> np.ndarray:
    c, s = np.cos(np.radians(degrees)), np.sin(np.radians(degrees))
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    r = np.eye(4)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


def _box(size=(1.0, 1.0, 1.0), at=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    v = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)], np.float64) * size + at
    f = [[0, 2, 3], [0, 3, 1], [4, 5, 7], [4, 7, 6], [0, 1, 5], [0, 5, 4],
         [1, 3, 7], [1, 7, 5], [3, 2, 6], [3, 6, 7], [2, 0, 4], [2, 4, 6]]  # fmt: skip
    return v.astype(np.float32), np.array(f, np.int32)


def _cylinder(radius: float, height: float, segments: int = 24) -> tuple[np.ndarray, np.ndarray]:
    a = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([radius * np.cos(a), radius * np.sin(a), np.zeros(segments)], 1)
    v = np.concatenate([ring, ring + (0, 0, height), [(0, 0, 0), (0, 0, height)]])
    k, n = np.arange(segments), (np.arange(segments) + 1) % segments
    s = segments
    f = np.concatenate([np.stack([k, n, n + s], 1), np.stack([k, n + s, k + s], 1),
                        np.stack([np.full(s, 2 * s), n, k], 1), np.stack([np.full(s, 2 * s + 1), k + s, n + s], 1)])  # fmt: skip
    return v.astype(np.float32), f.astype(np.int32)


def _grid(nx: int, ny: int, step: float) -> tuple[np.ndarray, np.ndarray]:
    x, y = np.meshgrid(np.arange(nx) * step, np.arange(ny) * step)
    v = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], 1)
    i = (np.arange(ny - 1)[:, None] * nx + np.arange(nx - 1)).ravel()
    f = np.concatenate([np.stack([i, i + 1, i + nx + 1], 1), np.stack([i, i + nx + 1, i + nx], 1)])
    return v.astype(np.float32), f.astype(np.int32)


def _mesh(name: str, v, f, pose=None, **kw) -> Mesh:
    pose = np.eye(4) if pose is None else pose
    return Mesh(vertices=v, faces=f, vertex_normals=meshes.vertex_normals(v, f), pose=pose, name=name, **kw)


def _scene() -> list[Mesh]:
    """A box, a tilted cylinder, a coloured floor, a mirrored box: the Z-up world of a small plant."""
    box_v, box_f = _box((2.0, 3.0, 4.0), (10.0, 20.0, 30.0))
    cyl_v, cyl_f = _cylinder(0.4, 1.5)
    tilt = _rotation("z", 30) @ _rotation("x", 20)
    tilt[:3, 3] = (3.0, -2.0, 0.5)
    floor_v, floor_f = _grid(6, 5, 0.8)
    rgb = np.stack([np.arange(30) * 8, 255 - np.arange(30) * 8, np.full(30, 40)], 1).astype(np.uint8)
    mirror = np.diag([-1.0, 1.0, 1.0, 1.0])
    mirror[:3, 3] = (-5.0, 1.0, 0.0)
    small_v, small_f = _box((0.3, 0.2, 0.1))
    return [
        _mesh("object_03", box_v, box_f, meta={"kind": "equipment", "class": "pump", "bbox": [1, 2, 3]}),
        _mesh("object_07", cyl_v, cyl_f, tilt, meta={"kind": "equipment", "class": "tank", "completion": {}}),
        _mesh("floor", floor_v, floor_f, vertex_colors=rgb, meta={"kind": "structure", "role": "floor"}),
        _mesh("object_11", small_v, small_f, mirror, meta={"kind": "equipment", "class": "valve"}),
    ]


def _world(m: Mesh, up_y: bool = False) -> np.ndarray:
    """(n, 3) float64: `m`'s vertices in dtpipe's world (Z-up), or in the file's Y-up."""
    t = (Z_UP_TO_Y_UP if up_y else np.eye(4)) @ m.pose
    return np.asarray(m.vertices, np.float64) @ t[:3, :3].T + t[:3, 3]


# -- a minimal reader of the binary layout, independent of both readers below ------------------------------

_SCALARS = {b"Y": "<h", b"C": "<?", b"I": "<i", b"F": "<f", b"D": "<d", b"L": "<q"}
_ARRAYS = {b"f": "<f4", b"d": "<f8", b"l": "<i8", b"i": "<i4", b"b": "?"}


def _parse(data: bytes) -> list[tuple]:
    """The record tree [(name, props, children)], checking every offset, null record and the footer."""
    assert data[:23] == b"Kaydara FBX Binary  \x00\x1a\x00"
    assert struct.unpack_from("<I", data, 23)[0] == 7400

    def record(pos: int) -> tuple[tuple | None, int]:
        end, count, size, length = struct.unpack_from("<IIIB", data, pos)
        if end == 0:
            assert data[pos : pos + 13] == bytes(13), "a null record is 13 zero bytes"
            return None, pos + 13
        assert pos < end <= len(data)
        name = data[pos + 13 : pos + 13 + length].decode("ascii")
        p = start = pos + 13 + length
        props = []
        for _ in range(count):
            code, p = data[p : p + 1], p + 1
            if code in _SCALARS:
                props.append(struct.unpack_from(_SCALARS[code], data, p)[0])
                p += struct.calcsize(_SCALARS[code])
            elif code in (b"S", b"R"):
                (n,) = struct.unpack_from("<I", data, p)
                raw = data[p + 4 : p + 4 + n]
                props.append(raw.decode("utf-8") if code == b"S" else raw)
                p += 4 + n
            else:
                n, encoding, size_ = struct.unpack_from("<III", data, p)
                raw = data[p + 12 : p + 12 + size_]
                assert encoding in (0, 1)
                a = np.frombuffer(zlib.decompress(raw) if encoding else raw, _ARRAYS[code])
                assert len(a) == n
                props.append(a)
                p += 12 + size_
        assert p - start == size, f"{name}: property bytes"
        children = []
        if p < end:  # a child list, closed by a null record
            while True:
                child, p = record(p)
                if child is None:
                    break
                children.append(child)
        assert p == end, f"{name}: end offset"
        return (name, props, children), end

    nodes, pos = [], 27
    while True:
        node, pos = record(pos)
        if node is None:
            break
        nodes.append(node)
    pad = len(data) - pos - (16 + 4 + 4 + 120 + 16)  # footer: id, 4 zeros, padding, version, 120 zeros, magic
    assert 1 <= pad <= 16 and (pos + 20 + pad) % 16 == 0
    assert data[pos + 16 : pos + 20 + pad] == bytes(4 + pad)
    assert struct.unpack_from("<I", data, pos + 20 + pad)[0] == 7400
    assert data[pos + 24 + pad : -16] == bytes(120)
    return nodes


def _find(nodes: list[tuple], name: str) -> list[tuple]:
    return [n for n in nodes if n[0] == name]


def test_layout_definitions_and_connections():
    scene = [*_scene(), Mesh(vertices=np.zeros((0, 3)), faces=np.zeros((0, 3)), name="nothing")]
    nodes = _parse(fbx_bytes(scene, INFO))
    assert [n[0] for n in nodes] == ["FBXHeaderExtension", "FileId", "CreationTime", "Creator", "GlobalSettings",
                                     "Documents", "References", "Definitions", "Objects", "Connections", "Takes"]  # fmt: skip
    (objects,) = _find(nodes, "Objects")
    kinds = [o[0] for o in objects[2]]
    (definitions,) = _find(nodes, "Definitions")
    declared = {t[1][0]: _find(t[2], "Count")[0][1][0] for t in _find(definitions[2], "ObjectType")}
    assert declared == {"GlobalSettings": 1, "Model": 5, "Geometry": 4, "Material": 4}
    assert declared == {"GlobalSettings": 1, **{k: kinds.count(k) for k in set(kinds)}}
    assert _find(definitions[2], "Count")[0][1][0] == sum(declared.values())
    ids = {o[1][0]: o[1][1].split("\x00\x01") for o in objects[2]}
    assert len(ids) == len(objects[2]) and 0 not in ids
    (connections,) = _find(nodes, "Connections")
    for _, (kind, child, parent), _ in connections[2]:
        assert kind == "OO" and child in ids and (parent == 0 or ids[parent][1] == "Model")
    roots = sorted(ids[c[1][1]][0] for c in connections[2] if c[1][2] == 0)
    assert roots == sorted(m.name for m in scene)
    geometry = next(o for o in objects[2] if o[1][1] == "object_07\x00\x01Geometry")
    index = _find(geometry[2], "PolygonVertexIndex")[0][1][0]
    assert index.dtype == np.int32 and (index[2::3] < 0).all() and (index[0::3] >= 0).all()
    assert np.array_equal(np.where(index < 0, ~index, index).reshape(-1, 3), scene[1].faces)
    (settings,) = _find(nodes, "GlobalSettings")
    values = {p[1][0]: p[1][4] for p in _find(settings[2], "Properties70")[0][2] if len(p[1]) > 4}
    assert {k: values[k] for k in ("UpAxis", "UpAxisSign", "FrontAxis", "FrontAxisSign", "CoordAxis",
                                   "CoordAxisSign", "UnitScaleFactor", "OriginalUnitScaleFactor")} == {
        "UpAxis": 1, "UpAxisSign": 1, "FrontAxis": 2, "FrontAxisSign": 1, "CoordAxis": 0,
        "CoordAxisSign": 1, "UnitScaleFactor": 100.0, "OriginalUnitScaleFactor": 100.0}  # fmt: skip


def test_ufbx_reads_names_counts_coordinates_materials_props():
    ufbx = pytest.importorskip("ufbx")
    scene = _scene()
    got = ufbx_read(fbx_bytes(scene, INFO), strict=True)
    assert got["version"] == 7400 and got["warnings"] == 0
    assert got["axes"] == ("POSITIVE_X", "POSITIVE_Y", "POSITIVE_Z") and got["unit_meters"] == 1.0
    assert sorted(got["nodes"]) == sorted(m.name for m in scene)
    for m in scene:
        node = got["nodes"][m.name]
        mesh = node["mesh"]
        assert mesh["counts"] == (len(m.vertices), 3 * len(m.faces), len(m.faces), len(m.faces))
        assert np.allclose(node["geometry_to_world"], np.eye(4))  # baked: the Models are identity
        v, want = mesh["vertices"], _world(m, up_y=True)
        assert np.abs(v - want).max() < 1e-9  # float64 in the file
        assert np.abs(v.min(0) - want.min(0)).max() < MM and np.abs(v.max(0) - want.max(0)).max() < MM
        ((name, colour),) = mesh["materials"]
        assert name == m.name and np.allclose(colour, meshes.color(m.name, m.meta), atol=1e-6)
        props = node["props"]
        assert json.loads(props["dtpipe_meta"][0]) == m.meta
        for key in ("kind", "role", "class"):
            if key in m.meta:
                value, _, flags = props[f"dtpipe_{key}"]
                assert value == m.meta[key] and flags & ufbx.PropFlags.USER_DEFINED
        # normals: unit, the rotated input ones, and on the side the winding says is out (the mirror too)
        normals, idx = mesh["normals"], mesh["index"]
        assert np.allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-6)
        rotated = np.asarray(m.vertex_normals, np.float64) @ np.linalg.inv((Z_UP_TO_Y_UP @ m.pose)[:3, :3])
        rotated /= np.linalg.norm(rotated, axis=1, keepdims=True)
        assert np.allclose(normals, rotated[idx], atol=1e-6)
        tri = v[idx].reshape(-1, 3, 3)
        face_normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        assert (np.einsum("ij,ij->i", face_normals, normals.reshape(-1, 3, 3).mean(1)) > 0).all()
        if m.vertex_colors is None:
            assert mesh["colors"] is None
        else:
            want = np.asarray(m.vertex_colors, np.float64)[idx] / 255
            assert np.allclose(mesh["colors"][:, :3], want) and np.allclose(mesh["colors"][:, 3], 1.0)
    info = got["info"]
    assert json.loads(info["dtpipe_info"][0]) == INFO
    assert info["dtpipe_run_id"][0] == "run-7f3a" and info["dtpipe_seed"][1] == 7


@pytest.mark.parametrize("unit", [1.0, 0.01])
def test_ufbx_declared_axes_and_unit_give_back_the_z_up_world(unit):
    """Converted on load to right-handed Z-up in metres (or centimetres), the file is dtpipe's world."""
    pytest.importorskip("ufbx")
    scene = _scene()
    got = ufbx_read(fbx_bytes(scene), target_axes="axes_right_handed_z_up", target_unit_meters=unit)
    for m in scene:
        node = got["nodes"][m.name]
        t = node["geometry_to_world"]
        world = node["mesh"]["vertices"] @ t[:3, :3].T + t[:3, 3]
        assert np.abs(world * unit - _world(m)).max() < MM


def test_empty_scene_and_empty_mesh():
    data = fbx_bytes([])
    _parse(data)
    got = ufbx_read(data, strict=True)
    assert got["nodes"] == {} and got["counts"] == (0, 0)
    hollow = Mesh(vertices=np.ones((4, 3)), faces=np.zeros((0, 3)), name="object_05", meta={"kind": "tank"})
    nothing = Mesh(vertices=np.zeros((0, 3)), faces=np.zeros((0, 3)), name="nothing")
    data = fbx_bytes([hollow, nothing, _scene()[0]])
    _parse(data)
    got = ufbx_read(data, strict=True)
    nodes = got["nodes"]
    assert nodes["object_05"]["mesh"] is None and nodes["nothing"]["mesh"] is None
    assert nodes["object_05"]["props"]["dtpipe_kind"][0] == "tank"
    assert got["counts"] == (1, 1) and nodes["object_03"]["mesh"]["counts"][2] == 12


def test_odd_strings_survive():
    """Non-ASCII, NUL, a fake class separator, lone surrogates, newlines: the file still reads."""
    v, f = _box()
    odd = _mesh("Pumpe_ä_\x00\x01Model_✓", v, f, meta={"kind": "équipement", "note": "a\nb\x00c"})
    info = {"run_id": "run\x00\udcff", "operator": "Jürgen 東京", "n": 2**40, "x": float("nan")}
    data = fbx_bytes([odd], info)
    _parse(data)
    got = ufbx_read(data, strict=True)
    ((name, node),) = got["nodes"].items()
    assert name == "Pumpe_ä_\x01Model_✓" and node["mesh"]["counts"][2] == 12
    assert node["props"]["dtpipe_kind"][0] == "équipement"
    assert json.loads(node["props"]["dtpipe_meta"][0]) == odd.meta
    props = got["info"]
    assert props["dtpipe_operator"][0] == "Jürgen 東京" and props["dtpipe_n"][0] == str(2**40)
    assert props["dtpipe_run_id"][0] == "run?"
    assert json.loads(props["dtpipe_info"][0])["operator"] == "Jürgen 東京"


def test_deterministic():
    a, b = fbx_bytes(_scene(), INFO), fbx_bytes(_scene(), dict(INFO))
    assert a == b
    assert fbx_bytes(_scene(), {**INFO, "run_id": "other"}) != a


def test_non_finite_vertices_raise():
    v, f = _box()
    v[3, 1] = np.nan
    with pytest.raises(ValueError, match="not finite"):
        fbx_bytes([Mesh(vertices=v, faces=f, name="bad")])


@pytest.mark.slow
def test_blender_imports_it(tmp_path):
    scene = [*_scene(), Mesh(vertices=np.zeros((0, 3)), faces=np.zeros((0, 3)), name="nothing")]
    path = tmp_path / "scene.fbx"
    path.write_bytes(fbx_bytes(scene, INFO))
    objects = blender_read(path)
    assert sorted(objects) == sorted(m.name for m in scene)
    assert objects["nothing"]["type"] == "EMPTY"
    for m in scene[:-1]:
        o = objects[m.name]
        assert o["type"] == "MESH" and (o["vertices"], o["polygons"]) == (len(m.vertices), len(m.faces))
        world = _world(m)  # Blender turns the file's Y-up back into Z-up
        assert np.abs(np.array(o["lo"]) - world.min(0)).max() < MM
        assert np.abs(np.array(o["hi"]) - world.max(0)).max() < MM
        assert np.allclose(o["materials"], [meshes.color(m.name, m.meta)], atol=1e-5)
        assert json.loads(o["props"]["dtpipe_meta"]) == m.meta
        assert o["props"]["dtpipe_kind"] == m.meta["kind"]
        assert bool(o["colors"]) == (m.vertex_colors is not None)

"""Independent validators the tests run on what dtpipe writes (installed by scripts/setup.sh)."""

from __future__ import annotations

import json
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
GLTF_VALIDATOR = REPO / ".venv" / "node" / "node_modules" / "gltf-validator"

_SCRIPT = """
const v = require(process.argv[1]);
const data = new Uint8Array(require('fs').readFileSync(process.argv[2]));
v.validateBytes(data).then(r => console.log(JSON.stringify(r.issues)),
                           e => { console.error(String(e)); process.exit(3); });
"""


def gltf_issues(data: bytes) -> dict:
    """The Khronos glTF-Validator's report on a GLB: {numErrors, numWarnings, numInfos, numHints,
    messages: [{code, message, severity, pointer}]}. Skips the test where Node.js or the
    validator is missing (scripts/setup.sh installs it)."""
    node = shutil.which("node")
    if node is None or not GLTF_VALIDATOR.is_dir():
        pytest.skip("the glTF validator is not installed (scripts/setup.sh installs it with npm)")
    with tempfile.NamedTemporaryFile(suffix=".glb") as f:
        f.write(data)
        f.flush()
        r = subprocess.run([node, "-e", _SCRIPT, str(GLTF_VALIDATOR), f.name], capture_output=True, text=True,
                           timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def assert_valid_glb(data: bytes, what: str = "GLB") -> None:
    """0 errors and 0 warnings (infos and hints are reported, not failed)."""
    issues = gltf_issues(data)
    bad = [m for m in issues["messages"] if m["severity"] <= 1]
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, (what, bad[:10])


def record_glbs(path: Path) -> list[tuple[str, bytes]]:
    """Every GLB embedded in an MCAP record's foxglove.SceneUpdate messages: (topic/entity, bytes)."""
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    from mcap.reader import make_reader

    out = []
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if schema is not None and schema.name == "foxglove.SceneUpdate":
                update = SceneUpdate.FromString(message.data)
                for e in update.entities:
                    out += [
                        (f"{channel.topic}/{e.id}", bytes(m.data))
                        for m in e.models
                        if m.media_type == "model/gltf-binary"
                    ]
    return out


def gltf_json(data: bytes) -> dict:
    """The JSON chunk of a GLB."""
    import struct

    length, kind = struct.unpack_from("<II", data, 12)
    assert kind == 0x4E4F534A, "the first chunk of a GLB is JSON"
    return json.loads(data[20 : 20 + length])


# -- FBX: ufbx (PyPI) and Blender's importer (Debian's blender) ----------------------------------------


_UFBX_SCRIPT = r"""
import gc, os, pickle, sys
import numpy as np
import ufbx

gc.disable()  # ufbx 0.0.5's wrappers crash when the cyclic collector frees them mid-read

def matrix(m):
    out = np.eye(4)
    out[:3] = np.array([[c.x, c.y, c.z] for c in (m.c0, m.c1, m.c2, m.c3)]).T
    return out

data = sys.stdin.buffer.read()
opts = {k: getattr(ufbx, v) if isinstance(v, str) and hasattr(ufbx, v) else v
        for k, v in pickle.loads(bytes.fromhex(sys.argv[1])).items()}
fs = ufbx.load_memory(data, **opts)
a = fs.settings.axes
out = {"axes": (a.right.name, a.up.name, a.front.name), "unit_meters": fs.settings.unit_meters,
       "version": fs.metadata.version, "warnings": len(fs.metadata.warnings),
       "counts": (len(fs.meshes), len(fs.materials)), "nodes": {},
       "info": {p.name: (p.value_str, p.value_int) for p in fs.metadata.scene_props.props}}
for node in fs.nodes:
    if node.is_root:
        continue
    d = {"props": {p.name: (p.value_str, p.value_int, int(p.flags)) for p in node.props.props},
         "geometry_to_world": matrix(node.geometry_to_world), "mesh": None}
    mesh = node.mesh
    if mesh is not None:
        materials = list(mesh.materials)
        d["mesh"] = {
            "counts": (mesh.num_vertices, mesh.num_indices, mesh.num_faces, mesh.num_triangles),
            "vertices": np.array(mesh.vertices, np.float64),
            "index": np.array(mesh.vertex_indices, np.int64),
            "normals": np.array(mesh.vertex_normal.values, np.float64)[np.array(mesh.vertex_normal.indices)],
            "colors": np.array(mesh.vertex_color.values, np.float64)[np.array(mesh.vertex_color.indices)]
            if mesh.vertex_color.exists else None,
            "materials": [(m.name, tuple((lambda c: (c.x, c.y, c.z))(m.fbx.diffuse_color.value_vec4)))
                          for m in materials],
        }
    out["nodes"][node.name] = d
sys.stdout.buffer.write(pickle.dumps(out))
sys.stdout.flush()
os._exit(0)  # ufbx 0.0.5 can crash while it frees a scene: leave without freeing it
"""


def ufbx_read(data: bytes, **opts) -> dict:
    """What ufbx reads from FBX `data`, as plain values: {axes (right, up, front names), unit_meters,
    version, warnings, counts (meshes, materials), info (scene props), nodes: {name: {props,
    geometry_to_world (4, 4), mesh: {counts, vertices, index, normals, colors, materials} or None}}}.
    `opts` go to ufbx.load_memory (a string value names a ufbx constant: "axes_right_handed_z_up").

    Read in a child process that never frees what ufbx gave it (no cyclic collection, os._exit):
    ufbx 0.0.5 can crash the interpreter when it frees a scene or its elements' wrappers. Skips the
    test where ufbx is missing."""
    import pickle
    import sys

    pytest.importorskip("ufbx")
    r = subprocess.run([sys.executable, "-c", _UFBX_SCRIPT, pickle.dumps(opts).hex()], input=data,
                       capture_output=True, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr.decode(errors="replace")[-3000:]
    return pickle.loads(r.stdout)


_BLENDER_SCRIPT = """
import bpy, json, sys
bpy.ops.wm.read_factory_settings(use_empty=True)
result = bpy.ops.import_scene.fbx(filepath=sys.argv[sys.argv.index("--") + 1])
out = {"result": sorted(result), "version": bpy.app.version_string, "objects": {}}
for o in bpy.data.objects:
    d = {"type": o.type, "props": {k: v if isinstance(v, (str, int, float)) else list(v) for k, v in o.items()}}
    if o.type == "MESH":
        w = [o.matrix_world @ v.co for v in o.data.vertices]
        d.update(vertices=len(o.data.vertices), polygons=len(o.data.polygons),
                 lo=[min(p[i] for p in w) for i in range(3)], hi=[max(p[i] for p in w) for i in range(3)],
                 materials=[list(m.diffuse_color)[:3] for m in o.data.materials],
                 colors=[a.name for a in o.data.color_attributes])
    out["objects"][o.name] = d
print("DTPIPE_JSON " + json.dumps(out))
"""


def blender_read(path: Path) -> dict:
    """What Blender's own FBX importer makes of `path`: {object name: {type, props, vertices, polygons,
    lo, hi (world, Z-up), materials, colors}}. Skips the test where `blender` is not on PATH."""
    blender = shutil.which("blender")
    if blender is None:
        pytest.skip(
            "blender is not on PATH (scripts/setup.sh installs it with BLENDER=1; Debian: apt-get install blender)"
        )
    run = subprocess.run([blender, "-b", "--factory-startup", "--python-exit-code", "1",
                          "--python-expr", _BLENDER_SCRIPT, "--", str(path)],
                         capture_output=True, text=True, timeout=600)  # fmt: skip
    lines = [x for x in run.stdout.splitlines() if x.startswith("DTPIPE_JSON ")]
    assert run.returncode == 0 and lines, run.stdout[-3000:] + run.stderr[-3000:]
    got = json.loads(lines[-1].removeprefix("DTPIPE_JSON "))
    assert got["result"] == ["FINISHED"]
    return got["objects"]


# -- every file of a twin, each by an independent reader ----------------------------------------------


def _unit(normals: np.ndarray, what: str) -> None:
    length = np.linalg.norm(np.asarray(normals, np.float64).reshape(-1, 3), axis=1)
    assert len(length) and np.abs(length - 1).max() < 1e-3, (what, "normals not of unit length")


def _faces_ok(vertices: np.ndarray, faces: np.ndarray, what: str) -> None:
    from dtpipe import meshes

    found = meshes.problems(np.asarray(vertices, np.float64), np.asarray(faces).reshape(-1, 3), None)
    assert found == [], (what, found)


def glb_meshes(data: bytes) -> dict[str, dict]:
    """Each named node's mesh in a GLB, read from its accessors: {name: {positions (n, 3) in the
    node's frame, normals (n, 3) or None, faces (m, 3), matrix (4, 4) node -> scene (Y-up), extras}}."""
    import struct

    doc = gltf_json(data)
    length = struct.unpack_from("<I", data, 12)[0]
    binary = data[20 + length + 8 :]
    kinds = {5126: np.float32, 5125: np.uint32, 5123: np.uint16, 5121: np.uint8}
    width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}

    def read(i: int) -> np.ndarray:
        a = doc["accessors"][i]
        view = doc["bufferViews"][a["bufferView"]]
        start = view.get("byteOffset", 0) + a.get("byteOffset", 0)
        dtype = np.dtype(kinds[a["componentType"]])
        n = a["count"] * width[a["type"]]
        assert "byteStride" not in view, "dtpipe's GLBs are tightly packed"
        return np.frombuffer(binary, dtype, n, start).reshape(a["count"], -1)

    out = {}
    for node in doc["nodes"]:
        if "mesh" not in node:
            continue
        (prim,) = doc["meshes"][node["mesh"]]["primitives"]
        attrs = prim["attributes"]
        matrix = np.array(node.get("matrix", np.eye(4).ravel().tolist()), float).reshape(4, 4).T
        out[node["name"]] = {
            "positions": read(attrs["POSITION"]).astype(np.float64),
            "normals": read(attrs["NORMAL"]) if "NORMAL" in attrs else None,
            "faces": read(prim["indices"]).reshape(-1, 3).astype(np.int64),
            "matrix": matrix,
            "extras": node.get("extras", {}),
        }
    return out


def check_twin(out: Path) -> dict[str, int]:
    """Every model file in a run's output folder, each read by an independent reader, against the
    GLB: the Khronos glTF-Validator on twin.glb and on every GLB in run.mcap (0 errors, 0 warnings),
    pxr.UsdValidation (nothing at all), ufbx on the FBX (Blender: `check_fbx_in_blender`),
    meshio on the OBJ, plyfile on the PLYs; in every one the same objects with the same vertex and
    face counts, unit normals and no degenerate or duplicate faces, and (FBX) the same bounding
    boxes within 1 mm. Returns how many files of each kind it checked."""
    from dtpipe.io import usd

    checked: dict[str, int] = {}
    glb_path = out / "twin.glb"
    glb = glb_meshes(glb_path.read_bytes())
    assert_valid_glb(glb_path.read_bytes(), str(glb_path))
    for name, m in glb.items():
        _unit(m["normals"], f"twin.glb {name}")
        _faces_ok(m["positions"], m["faces"], f"twin.glb {name}")
        assert m["extras"].get("name") == name and "kind" in m["extras"], (name, m["extras"])
    checked["glb"] = 1
    if (out / "run.mcap").exists():
        embedded = record_glbs(out / "run.mcap")
        for what, data in embedded:
            assert_valid_glb(data, what)
        checked["record glb"] = len(embedded)
    counts = {name: (len(m["positions"]), len(m["faces"])) for name, m in glb.items()}
    for path in sorted(out.glob("twin.usd?")):
        from pxr import UsdGeom

        with usd.opened(path.read_bytes(), path.suffix[1:]) as stage:
            assert usd.validate(stage) == [], path
            seen = {}
            for prim in stage.Traverse():
                if prim.IsA(UsdGeom.Mesh):
                    mesh = UsdGeom.Mesh(prim)
                    pts = np.array(mesh.GetPointsAttr().Get())
                    faces = np.array(mesh.GetFaceVertexIndicesAttr().Get())
                    _unit(np.array(mesh.GetNormalsAttr().Get()), f"{path.name} {prim.GetPath()}")
                    _faces_ok(pts, faces, f"{path.name} {prim.GetPath()}")
                    seen[prim.GetParent().GetCustomData()["dtpipe"]["name"]] = (len(pts), len(faces) // 3)
            assert seen == counts, path
        checked[path.suffix[1:]] = 1
    if (out / "twin.fbx").exists():
        data = (out / "twin.fbx").read_bytes()
        got = ufbx_read(data, strict=True)
        assert got["warnings"] == 0
        assert {n for n, d in got["nodes"].items() if d["mesh"]} == set(glb)
        for name, m in glb.items():
            mesh = got["nodes"][name]["mesh"]
            assert mesh["counts"][0] == len(m["positions"]) and mesh["counts"][2] == len(m["faces"]), name
            _unit(mesh["normals"], f"twin.fbx {name}")
            world = m["positions"] @ m["matrix"][:3, :3].T + m["matrix"][:3, 3]  # both Y-up metres
            assert np.abs(mesh["vertices"].min(0) - world.min(0)).max() < 1e-3, name
            assert np.abs(mesh["vertices"].max(0) - world.max(0)).max() < 1e-3, name
        checked["fbx"] = 1
    if (out / "twin.obj").exists():
        import meshio

        read = meshio.read(out / "twin.obj")
        assert len(read.points) == sum(n for n, _ in counts.values())
        faces = np.vstack([c.data for c in read.cells])
        assert len(faces) == sum(m for _, m in counts.values())
        _faces_ok(read.points[:, :3], faces, "twin.obj")  # x y z (then r g b under colors: scan)
        _unit(read.point_data["obj:vn"], "twin.obj")
        checked["obj"] = 1
    for path in sorted(out.glob("twin*.ply")):
        from plyfile import PlyData

        ply = PlyData.read(str(path))
        if "face" not in ply:  # the cloud
            continue
        v = ply["vertex"]
        faces = np.vstack(ply["face"]["vertex_indices"])
        _faces_ok(np.c_[v["x"], v["y"], v["z"]], faces, path.name)
        _unit(np.c_[v["nx"], v["ny"], v["nz"]], path.name)
        checked["ply"] = checked.get("ply", 0) + 1
    return checked


def check_fbx_in_blender(out: Path) -> int:
    """twin.fbx through Blender's own importer: the GLB's objects, with the same vertex and face counts
    and bounding boxes within 1 mm (Blender turns the file's Y-up into its Z-up). -> objects checked."""
    from dtpipe.io.gltf import Z_UP_TO_Y_UP

    glb = glb_meshes((out / "twin.glb").read_bytes())
    objects = blender_read(out / "twin.fbx")
    z_up = np.linalg.inv(Z_UP_TO_Y_UP[:3, :3])
    for name, m in glb.items():
        o = objects[name]
        assert (o["vertices"], o["polygons"]) == (len(m["positions"]), len(m["faces"])), name
        world = (m["positions"] @ m["matrix"][:3, :3].T + m["matrix"][:3, 3]) @ z_up.T
        assert np.abs(np.array(o["lo"]) - world.min(0)).max() < 1e-3, name
        assert np.abs(np.array(o["hi"]) - world.max(0)).max() < 1e-3, name
        assert o["materials"] and o["props"]["dtpipe_kind"] == m["extras"]["kind"], name
    return len(glb)


THREE = REPO / ".venv" / "node" / "node_modules" / "three"


def three_clicks(data: bytes) -> dict:
    """A GLB as three.js's GLTFLoader shows it (tests/three_click.mjs): {meshes: [{name, userData (the
    node's extras), color (hex), vertexColors, material}], clicks: [{aimed, hit, userData}]}, a click
    on each object's largest triangle. Skips the test where Node.js or three is missing."""
    node = shutil.which("node")
    if node is None or not THREE.is_dir():
        pytest.skip("three.js is not installed (scripts/setup.sh installs it with npm)")
    with tempfile.NamedTemporaryFile(suffix=".glb") as f:
        f.write(data)
        f.flush()
        r = subprocess.run([node, str(REPO / "tests" / "three_click.mjs"), str(THREE), f.name], capture_output=True,
                           text=True, timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def assert_clicks_name_each_object(data: bytes) -> dict:
    """In three.js, each object has its own material, and a click on it reads its name, kind, class
    and role from the GLB alone. -> three_clicks' report."""
    from dtpipe.stages._classes import SHIPPED, UNKNOWN, Classifier

    classes = {*Classifier.load(SHIPPED).classes, UNKNOWN}
    seen = three_clicks(data)
    assert [c["hit"] for c in seen["clicks"]] == [c["aimed"] for c in seen["clicks"]], seen["clicks"]
    for c in seen["clicks"]:
        info = c["userData"]
        assert info["name"] == c["hit"] and info["kind"] in ("object", "structure"), c
        assert info["kind"] == "object" or info["role"] in ("floor", "wall", "ceiling"), c
        assert info["class"] in classes if info["kind"] == "object" else info["class"] == info["role"], c
    colours = [
        m["color"] for m in seen["meshes"] if m["userData"]["kind"] == "object" and not m["vertexColors"]
    ]
    assert len(set(colours)) == len(colours), colours  # every machine its own colour
    return seen

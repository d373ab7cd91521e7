"""Export: USD (usda, usdc, usdz) reopens with the same objects and counts and passes every registered
pxr.UsdValidation validator; GLB reopens in trimesh with one node per mesh."""

from __future__ import annotations

import io

import numpy as np
import pytest

from dtpipe import registry
from dtpipe.artifacts import Collection, Files, Mesh, PointCloud
from dtpipe.config import validated
from dtpipe.errors import BadInput, ConfigError
from dtpipe.io import usd
from dtpipe.stage import providing

ORIGIN = np.array([500123.25, 5700456.5, 210.0])
PROVENANCE = {
    "run_id": "20250101-120000-abcd",
    "config_hash": "30af0da8c1d2e3f4",
    "pipeline": "workshop",
    "key": "f" * 64,
    "dtpipe": "0.1.0",
    "sources": [["scans/a.ply", "a" * 64], ["scans/b.e57", "b" * 64]],
}


def call(stage_type, /, *inputs, **params):
    """Run a stage as the engine does: optional inputs left out are None."""
    st = registry.get(stage_type)
    padded = tuple(inputs) + (None,) * (len(st.takes) - len(inputs))
    return st.run(padded, validated(st.config, params))


def box(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """vertices (8, 3), faces (12, 3) of an axis-aligned box, outward winding."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    v = lo + corners * (hi - lo)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    f = [[a, b, c] for a, b, c, d in quads] + [[a, c, d] for a, b, c, d in quads]
    return v, np.array(f)


def rz(deg: float, t) -> np.ndarray:
    a = np.radians(deg)
    pose = np.eye(4)
    pose[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    pose[:3, 3] = t
    return pose


def scene() -> tuple[Collection, PointCloud]:
    v, f = box([-0.5, -0.4, 0], [0.5, 0.4, 1.8])
    normals = v - v.mean(axis=0)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    press = Mesh(
        vertices=v,
        faces=f,
        vertex_normals=normals,
        vertex_colors=np.tile([200, 40, 40], (8, 1)),
        pose=rz(30, [4.0, 2.5, 0.0]),
        origin=ORIGIN,
        name="Press 01",
        meta={"class": "press", "bbox": [[-0.5, -0.4, 0], [0.5, 0.4, 1.8]], "source": "scans/a.ply"},
    )
    v2, f2 = box([0, 0, 0], [0.6, 0.6, 0.9])
    printer = Mesh(vertices=v2, faces=f2, origin=ORIGIN, name="3d-printer", meta={"class": "printer"})
    floor = Mesh(
        vertices=[[-5, -5, 0], [5, -5, 0], [5, 5, 0], [-5, 5, 0]],
        faces=[[0, 1, 2], [0, 2, 3]],
        vertex_normals=np.tile([0, 0, 1.0], (4, 1)),
        origin=ORIGIN,
        name="floor",
        meta={"kind": "structure", "class": "floor"},
    )
    rng = np.random.default_rng(0)
    cloud = PointCloud(
        points=rng.uniform([-5, -5, 0], [5, 5, 3], (2000, 3)),
        intensity=rng.random(2000),
        origin=ORIGIN,
        name="scan",
    )
    return Collection.of([press, printer, floor], Mesh), cloud


PATHS = {
    "Press 01": "/World/Workshop/Press_01",
    "3d-printer": "/World/Workshop/_3d_printer",
    "floor": "/World/Structure/floor",
}


def export_usd(tmp_path, fmt, **params):
    """Export the scene as `fmt` inside a run (provenance given) and open it; -> (stage, meshes, cloud)."""
    from pxr import Usd

    meshes, cloud = scene()
    with providing(PROVENANCE):
        files = call("export", meshes, cloud, formats=[fmt], name="site", **params)
    assert isinstance(files, Files) and sorted(files.files) == [f"site.{fmt}", "site_cloud.ply"]
    path = tmp_path / f"site.{fmt}"
    path.write_bytes(files.files[f"site.{fmt}"])
    stage = Usd.Stage.Open(str(path))
    assert stage is not None
    return stage, meshes, cloud


@pytest.mark.parametrize("fmt", usd.FORMATS)
def test_usd_reopens_with_the_same_objects_kinds_and_counts(tmp_path, fmt):
    from pxr import UsdGeom

    stage, meshes, cloud = export_usd(tmp_path, fmt)
    s = usd.summary(stage)
    assert s["metersPerUnit"] == 1.0 and s["upAxis"] == "Z" and s["defaultPrim"] == "/World"
    prims = s["prims"]
    assert prims["/World"]["kind"] == "assembly"
    assert prims["/World/Workshop"]["kind"] == "group" and prims["/World/Structure"]["kind"] == "group"
    models = {p for p, e in prims.items() if e.get("kind") == "component"}
    assert models == {*PATHS.values(), "/World/Scan"}
    for m in meshes:
        xf = stage.GetPrimAtPath(PATHS[m.name])
        assert xf.GetTypeName() == "Xform"
        geom = prims[f"{PATHS[m.name]}/Geom"]
        assert geom["type"] == "Mesh"
        assert (geom["points"], geom["faces"]) == (len(m.vertices), len(m.faces))
        assert geom["normals"]  # given, or made by export (the printer has none)
        assert geom["displayColor"]  # its vertex colours, else its material colour
        np.testing.assert_allclose(np.array(geom["extent"]), [m.vertices.min(0), m.vertices.max(0)])
        data = xf.GetCustomData()["dtpipe"]
        assert data["name"] == m.name and data["class"] == m.meta["class"]
        assert xf.GetDisplayName() == (m.name if xf.GetName() != m.name else "")
    press = stage.GetPrimAtPath(PATHS["Press 01"]).GetCustomData()["dtpipe"]
    assert press["source"] == "scans/a.ply"
    np.testing.assert_allclose(np.array(press["bbox"]), [[-0.5, -0.4, 0], [0.5, 0.4, 1.8]])
    scan = prims["/World/Scan/Points"]
    assert scan["type"] == "Points" and scan["points"] == len(cloud) and scan["displayColor"]
    (width,) = UsdGeom.Points(stage.GetPrimAtPath("/World/Scan/Points")).GetWidthsAttr().Get()
    assert 0 < width < 1
    lo, hi = np.array(scan["extent"])
    np.testing.assert_allclose([lo, hi], [cloud.points.min(0) - width / 2, cloud.points.max(0) + width / 2])
    assert stage.GetPrimAtPath("/World/Scan").GetDisplayName() == ""


@pytest.mark.parametrize("fmt", usd.FORMATS)
def test_usd_layer_data_holds_provenance_and_the_origin(tmp_path, fmt):
    stage, _, _ = export_usd(tmp_path, fmt)
    info = stage.GetRootLayer().customLayerData["dtpipe"]
    assert info["runId"] == PROVENANCE["run_id"] and info["configHash"] == PROVENANCE["config_hash"]
    assert info["cacheKey"] == PROVENANCE["key"]
    assert info["pipeline"] == "workshop" and info["dtpipeVersion"] == "0.1.0"
    assert list(info["sources"]) == [f"scans/a.ply {'a' * 64}", f"scans/b.e57 {'b' * 64}"]
    assert tuple(info["origin"]) == tuple(ORIGIN) and info["originApplied"] is True


@pytest.mark.parametrize("fmt", usd.FORMATS)
def test_usd_world_positions_are_pose_times_vertex_plus_the_origin(tmp_path, fmt):
    from pxr import Usd, UsdGeom

    stage, meshes, cloud = export_usd(tmp_path, fmt)
    cache = UsdGeom.XformCache(Usd.TimeCode.Default())
    for m in meshes:
        prim = stage.GetPrimAtPath(f"{PATHS[m.name]}/Geom")
        world = np.array(cache.GetLocalToWorldTransform(prim))  # row-vector convention
        pts = np.array(UsdGeom.Mesh(prim).GetPointsAttr().Get(), np.float64)
        got = np.c_[pts, np.ones(len(pts))] @ world
        want = pts @ m.pose[:3, :3].T + m.pose[:3, 3] + m.origin
        np.testing.assert_allclose(got[:, :3], want, rtol=0, atol=1e-6)
    scan = np.array(cache.GetLocalToWorldTransform(stage.GetPrimAtPath("/World/Scan/Points")))
    np.testing.assert_allclose(scan[3, :3], ORIGIN, rtol=0, atol=1e-9)


@pytest.mark.parametrize("fmt", usd.FORMATS)
def test_usd_passes_every_registered_validator(tmp_path, fmt):
    from pxr import UsdValidation

    assert len(UsdValidation.ValidationRegistry().GetOrLoadAllValidators()) >= 20
    stage, _, _ = export_usd(tmp_path, fmt)
    found = usd.validate(stage)
    assert [e for e in found if e[0] == "Error"] == []
    assert found == []  # no warnings either, today


def test_usd_binds_each_mesh_a_preview_surface_in_the_glb_colour(tmp_path):
    from pxr import UsdGeom, UsdShade
    from validators import gltf_json

    from dtpipe import meshes as looks
    from dtpipe.io.gltf import glb_bytes

    stage, meshes, _ = export_usd(tmp_path, "usda")
    glb = gltf_json(glb_bytes(meshes))
    factor = {n["name"]: glb["materials"][glb["meshes"][n["mesh"]]["primitives"][0]["material"]]
              ["pbrMetallicRoughness"]["baseColorFactor"][:3] for n in glb["nodes"]}  # fmt: skip
    by_name = {
        p.GetParent().GetCustomData()["dtpipe"]["name"]: p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)
    }
    seen = set()
    for m in meshes:
        material, _ = UsdShade.MaterialBindingAPI(by_name[m.name]).ComputeBoundMaterial()
        shader = UsdShade.Shader(stage.GetPrimAtPath(material.GetPath().AppendChild("Surface")))
        assert shader.GetIdAttr().Get() == "UsdPreviewSurface"
        rgb = tuple(round(c, 4) for c in shader.GetInput("diffuseColor").Get())
        assert rgb == looks.color(m.name, m.meta)
        # the GLB: the same colour, or white under the mesh's own vertex colours
        assert tuple(factor[m.name]) == ((1.0, 1.0, 1.0) if m.vertex_colors is not None else rgb)
        seen.add(rgb)
    assert len(seen) == len(meshes)  # two objects and a floor: three colours


def test_usd_scanners_and_registration_are_typed_attributes_in_world_frame(tmp_path):
    from pxr import Sdf

    meshes, cloud = scene()
    stations = np.stack([rz(90, [1.0, 2.0, 1.5]), rz(-45, [-3.0, 0.5, 1.6])])
    report = {
        "method": "tls",
        "requested": "auto",
        "poses": {"s1": stations[0].tolist(), "s2": stations[1].tolist()},
        "pairs": [{"a": "s1", "b": "s2", "fitness": 0.8, "rmse": 0.02, "used": True}],
        "refinement": [],
        "dropped": ["s3"],
    }
    cloud = cloud.replace(
        pose=rz(10, [0.5, 0, 0]), sensors=stations, sensor_names=("s1", "s2"), meta={"registration": report}
    )
    files = call("export", meshes, cloud, formats=["usda"])
    with usd.opened(files.files["twin.usda"], "usda") as stage:
        assert usd.validate(stage) == []
        scan = stage.GetPrimAtPath("/World/Scan")
        attr = scan.GetAttribute
        assert "registration" not in scan.GetCustomData()["dtpipe"]  # typed, not a JSON string
        assert attr("dtpipe:scanners:poses").GetTypeName() == Sdf.ValueTypeNames.Matrix4dArray
        assert attr("dtpipe:scanners:positions").GetTypeName() == Sdf.ValueTypeNames.Point3dArray
        assert list(attr("dtpipe:scanners:names").Get()) == ["s1", "s2"]
        poses = np.array([np.array(m).T for m in attr("dtpipe:scanners:poses").Get()])
        want = np.stack([cloud.pose @ S for S in stations])  # /World's frame: the cloud's pose applied
        np.testing.assert_allclose(poses, want, atol=1e-12)
        np.testing.assert_allclose(
            np.array(attr("dtpipe:scanners:positions").Get()), want[:, :3, 3], atol=1e-12
        )
        assert attr("dtpipe:registration:method").Get() == "tls"
        assert list(attr("dtpipe:registration:dropped").Get()) == ["s3"]
        assert list(attr("dtpipe:registration:poses:names").Get()) == ["s1", "s2"]
        reg = np.array([np.array(m).T for m in attr("dtpipe:registration:poses:poses").Get()])
        np.testing.assert_allclose(reg, want, atol=1e-12)  # registered scan -> /World
        assert list(attr("dtpipe:registration:pairs:fitness").Get()) == [0.8]
        assert list(attr("dtpipe:registration:pairs:used").Get()) == [True]
        assert list(attr("dtpipe:registration:pairs:b").Get()) == ["s2"]


def test_usd_validation_does_catch_a_broken_stage():
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.CreateInMemory()
    UsdGeom.Mesh.Define(stage, "/World")  # no upAxis, metersPerUnit or defaultPrim
    names = {name for _, name, _ in usd.validate(stage)}
    assert "usdGeomValidators:StageMetadataChecker" in names


def test_usd_outside_a_run_has_no_provenance_and_origin_can_stay_out():
    from pxr import UsdGeom

    meshes, cloud = scene()
    files = call("export", meshes, cloud, formats=["usda"], restore_origin=False, usd_points=False)
    with usd.opened(files.files["twin.usda"], "usda") as stage:
        info = stage.GetRootLayer().customLayerData["dtpipe"]
        assert set(info) == {"units", "origin", "originApplied"} and info["originApplied"] is False
        assert UsdGeom.Xformable(stage.GetPrimAtPath("/World")).GetOrderedXformOps() == []
        assert not stage.GetPrimAtPath("/World/Scan")
        assert usd.validate(stage) == []


def test_usd_without_structure_or_cloud_has_only_the_workshop():
    meshes, _ = scene()
    objects = Collection.of([m for m in meshes if m.meta.get("kind") != "structure"], Mesh)
    files = call("export", objects, formats=["usdc"])
    with usd.opened(files.files["twin.usdc"], "usdc") as stage:
        prims = usd.summary(stage)["prims"]
        assert "/World/Structure" not in prims and "/World/Scan" not in prims
        assert usd.validate(stage) == []


def test_usdz_is_a_package_with_one_usdc_inside():
    import zipfile

    meshes, _ = scene()
    data = call("export", meshes, formats=["usdz"], name="site").files["site.usdz"]
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        assert z.namelist() == ["site.usdc"]
        assert z.getinfo("site.usdc").compress_type == zipfile.ZIP_STORED


def test_identifiers_are_valid_and_unique():
    from pxr import Sdf

    names = ["Press 01", "Press_01", "3d-printer", "", "Ölpumpe", "ok"]
    ids = usd.unique_identifiers(names)
    assert ids == ["Press_01", "Press_01_2", "_3d_printer", "_", "_lpumpe", "ok"]
    assert all(Sdf.Path.IsValidIdentifier(i) for i in ids)


def test_point_spacing_of_a_sampled_plane():
    rng = np.random.default_rng(1)
    for n in (1000, 100_000):
        plane = np.c_[rng.uniform(0, 10, (n, 2)), np.zeros(n)]
        assert usd.point_spacing(plane) == pytest.approx(np.sqrt(100 / n), rel=0.1)
    assert usd.point_spacing(np.zeros((5, 3))) == 0.01


def test_default_formats_are_glb_and_usdc():
    meshes, cloud = scene()
    assert sorted(call("export", meshes, cloud).files) == ["twin.glb", "twin.usdc", "twin_cloud.ply"]


def test_glb_reopens_in_trimesh_with_one_node_per_mesh():
    import trimesh

    meshes, _ = scene()
    files = call("export", meshes, formats=["glb"])
    loaded = trimesh.load(io.BytesIO(files.files["twin.glb"]), file_type="glb")
    assert sorted(loaded.geometry) == sorted(m.name for m in meshes)
    assert set(meshes.names) <= set(loaded.graph.nodes_geometry)
    for m in meshes:
        assert len(loaded.geometry[m.name].faces) == len(m.faces)
        assert len(loaded.geometry[m.name].vertices) == len(m.vertices)


def test_export_rejects_an_empty_collection_and_unknown_formats():
    with pytest.raises(BadInput, match="nothing to export"):
        call("export", Collection.of([], Mesh), formats=["usdc"])
    with pytest.raises(ConfigError, match="formats"):
        validated(registry.get("export").config, {"formats": ["stl"]})


def _coloured():
    """The scene's meshes, each carrying the scan's colour at every vertex (as mesh makes them)."""
    meshes, cloud = scene()
    rng = np.random.default_rng(5)
    items = [
        m.replace(vertex_colors=rng.integers(0, 256, (len(m.vertices), 3), dtype=np.uint8)) for m in meshes
    ]
    return Collection.of(items, Mesh), cloud


def test_colors_scan_writes_each_vertex_colour_in_every_format(tmp_path):
    import meshio
    from plyfile import PlyData
    from pxr import UsdGeom, UsdShade
    from validators import assert_valid_glb, gltf_json

    meshes, _ = _coloured()
    files = call("export", meshes, formats=["glb", "usda", "obj", "ply"], colors="scan", restore_origin=False)
    glb = files.files["twin.glb"]
    assert_valid_glb(glb, "twin.glb, colors: scan")
    doc = gltf_json(glb)
    for mesh in doc["meshes"]:
        (prim,) = mesh["primitives"]
        assert "COLOR_0" in prim["attributes"]
        assert doc["materials"][prim["material"]]["pbrMetallicRoughness"]["baseColorFactor"] == [1, 1, 1, 1]
    with usd.opened(files.files["twin.usda"], "usda") as stage:
        assert usd.validate(stage) == []
        for m in meshes:
            geom = UsdGeom.Mesh(stage.GetPrimAtPath(f"{PATHS[m.name]}/Geom"))
            primvar = geom.GetDisplayColorPrimvar()
            assert primvar.GetInterpolation() == "vertex" and len(primvar.Get()) == len(m.vertices)
            material, _ = UsdShade.MaterialBindingAPI(geom.GetPrim()).ComputeBoundMaterial()
            surface = UsdShade.Shader(stage.GetPrimAtPath(material.GetPath().AppendChild("Surface")))
            (source,) = surface.GetInput("diffuseColor").GetConnectedSources()[0]
            reader = UsdShade.Shader(source.source.GetPrim())
            assert reader.GetIdAttr().Get() == "UsdPrimvarReader_float3"
            assert reader.GetInput("varname").Get() == "displayColor"
    for m in meshes:  # PLY, read by plyfile: positions, unit normals and the colours
        ply = PlyData.read(io.BytesIO(files.files[f"twin_{m.name}.ply"]))
        vert = ply["vertex"]
        world = m.vertices.astype(float) @ m.pose[:3, :3].T + m.pose[:3, 3]
        np.testing.assert_allclose(np.c_[vert["x"], vert["y"], vert["z"]], world, atol=1e-5)
        assert np.c_[vert["red"], vert["green"], vert["blue"]].tolist() == m.vertex_colors.tolist()
        assert len(ply["face"]) == len(m.faces)
        if m.vertex_normals is not None:
            n = np.c_[vert["nx"], vert["ny"], vert["nz"]]
            np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
            np.testing.assert_allclose(n, m.vertex_normals @ m.pose[:3, :3].T, atol=1e-5)
    (tmp_path / "twin.obj").write_bytes(files.files["twin.obj"])  # OBJ, read by meshio
    (tmp_path / "twin.mtl").write_bytes(files.files["twin.mtl"])
    read = meshio.read(tmp_path / "twin.obj")
    assert len(read.points) == sum(len(m.vertices) for m in meshes)
    assert sum(len(c.data) for c in read.cells) == sum(len(m.faces) for m in meshes)
    obj_rgb = np.array(
        [line.split()[4:] for line in files.files["twin.obj"].decode().splitlines() if line.startswith("v ")],
        float,
    )
    np.testing.assert_allclose(obj_rgb * 255, np.vstack([m.vertex_colors for m in meshes]), atol=0.02)


def test_colors_object_is_the_default_and_drops_vertex_colours():
    from plyfile import PlyData
    from validators import gltf_json

    meshes, _ = _coloured()
    files = call("export", meshes, formats=["glb", "ply", "obj"])
    doc = gltf_json(files.files["twin.glb"])
    assert all("COLOR_0" not in m["primitives"][0]["attributes"] for m in doc["meshes"])
    names = PlyData.read(io.BytesIO(files.files["twin_floor.ply"]))["vertex"].data.dtype.names
    assert names == ("x", "y", "z", "nx", "ny", "nz")
    assert all(
        len(line.split()) == 4
        for line in files.files["twin.obj"].decode().splitlines()
        if line.startswith("v ")
    )

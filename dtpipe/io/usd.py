"""OpenUSD (`.usda`, `.usdc`, `.usdz`) of a twin's meshes and scan, through pxr (usd-core).

The stage is Z-up with `metersPerUnit = 1` and `defaultPrim = /World`:

    /World              Xform, kind assembly; the georeferenced origin as a double `xformOp:translate`
      Workshop          Xform, kind group
        <name>          Xform, kind component, the mesh's pose as a double `xformOp:transform`
          Geom          Mesh: points (float3), triangles, vertex normals, extent, displayColor,
                        bound to Look
          Look          Material: a UsdPreviewSurface in the mesh's colour (as in the GLB), or
                        reading its vertex colours (displayColor) where it has them
      Structure         Xform, kind group: the floors and walls (meta kind "structure")
        <name>          as above
      Scan              Xform, kind component, the cloud's pose; the scanners and the registration
                        report as typed attributes (below)
        Points          Points: widths and displayColor (from colours, else intensity)

Structure meshes are `component` models, not `subcomponent`: a subcomponent marks an important prim
*inside* a component, while a wall is a leaf asset of its own, and `component` under a `group` keeps
the model hierarchy contiguous (assembly -> group -> component), so model-aware tools (usdview's
model picking, `Usd.PrimRange` with the model predicate, kind queries) find floors and walls too.

Prim names are USD identifiers (ASCII letters, digits, `_`, not starting with a digit), made unique;
a changed name keeps the original as the prim's `displayName` and in `customData.dtpipe.name`.
A mesh's `meta` (class, bbox, source scan, ...) goes into the prim's `customData` under one `dtpipe`
dictionary with plain keys (a `:` in a `SetCustomDataByKey` key path would nest dictionaries).
On /World/Scan, typed `dtpipe:` attributes say where each scanner stood and how registration went,
all in /World's frame (USD's row-vector matrices, the transpose of dtpipe's 4 x 4):

    dtpipe:scanners:names, :poses, :positions          string[], matrix4d[], point3d[]
    dtpipe:registration:method, :requested, :dropped   string, string, string[]
    dtpipe:registration:poses:names, :poses            string[], matrix4d[] (each scan -> /World)
    dtpipe:registration:pairs:<column>                 one array per column (a, b: string[];
    dtpipe:registration:refinement:<column>            fitness, rmse: double[]; used: bool[])

Provenance (run id, the run's configHash as in summary.json, the export's cacheKey, the scans) and
the origin go into the root layer's `customLayerData.dtpipe`. Colours are taken as sRGB and written
linear, as `displayColor` is.

pxr cannot serialise `.usdc` or `.usdz` to memory, so `usd_bytes` writes them into a
`tempfile.TemporaryDirectory()` and reads the bytes back (`.usda` comes from
`SdfLayer.ExportToString`); the caller still sees bytes in, bytes out, no files of its own.
pxr is imported inside the functions: importing it takes a while.
"""

from __future__ import annotations

import json
import re
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Literal

import numpy as np

UsdFormat = Literal["usda", "usdc", "usdz"]
FORMATS: tuple[str, ...] = ("usda", "usdc", "usdz")


def identifier(name: str) -> str:
    """A USD prim name for `name`: other characters become `_`, and a leading digit gets a `_` before it."""
    ident = re.sub(r"[^A-Za-z0-9_]", "_", name) or "_"
    return "_" + ident if ident[0].isdigit() else ident


def unique_identifiers(names: Sequence[str]) -> list[str]:
    """`identifier` of each name, with `_2`, `_3`, ... appended where two would be the same."""
    out: list[str] = []
    taken: set[str] = set()
    for name in names:
        base = ident = identifier(name)
        k = 1
        while ident in taken:
            k += 1
            ident = f"{base}_{k}"
        taken.add(ident)
        out.append(ident)
    return out


def usd_bytes(
    meshes: Sequence[Any],
    cloud: Any | None,
    formats: Sequence[UsdFormat],
    *,
    name: str = "twin",
    restore_origin: bool = True,
    provenance: Mapping[str, Any] | None = None,
) -> dict[UsdFormat, bytes]:
    """The twin as USD, one file per format in `formats`; the stage is built once.

    meshes : dtpipe.artifacts.Mesh, at least one; meta "kind" == "structure" puts one under /World/Structure
    cloud : dtpipe.artifacts.PointCloud or None, written as /World/Scan/Points
    name : the root layer's file name inside a `.usdz` (`<name>.usdc`)
    restore_origin : put the first mesh's origin on /World as a double translate
    provenance : what `dtpipe.stage.provenance()` returns (run_id, config_hash, key, pipeline, dtpipe, sources)
    """
    from pxr import Sdf, UsdUtils

    stage = build_stage(meshes, cloud, restore_origin=restore_origin, provenance=provenance)
    layer = stage.GetRootLayer()
    out: dict[UsdFormat, bytes] = {}
    if "usda" in formats:
        out["usda"] = layer.ExportToString().encode()
    if "usdc" in formats or "usdz" in formats:
        with tempfile.TemporaryDirectory(prefix="dtpipe-usd-") as tmp:
            usdc = Path(tmp) / f"{name}.usdc"
            if not layer.Export(str(usdc)):
                raise RuntimeError(f"pxr could not write {usdc}")
            if "usdc" in formats:
                out["usdc"] = usdc.read_bytes()
            if "usdz" in formats:
                usdz = Path(tmp) / f"{name}.usdz"
                if not UsdUtils.CreateNewUsdzPackage(Sdf.AssetPath(str(usdc)), str(usdz)):
                    raise RuntimeError(f"pxr could not package {usdc} as {usdz}")
                out["usdz"] = usdz.read_bytes()
    return {f: out[f] for f in formats}


def build_stage(
    meshes: Sequence[Any],
    cloud: Any | None = None,
    *,
    restore_origin: bool = True,
    provenance: Mapping[str, Any] | None = None,
):
    """An in-memory Usd.Stage of the twin (see the module docstring for its layout)."""
    from pxr import Gf, Kind, Usd, UsdGeom, Vt

    if not meshes:
        raise ValueError("build_stage: expected at least one mesh, got none")
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageMetersPerUnit(stage, UsdGeom.LinearUnits.meters)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    Usd.ModelAPI(world.GetPrim()).SetKind(Kind.Tokens.assembly)

    origin = np.asarray(meshes[0].origin, np.float64)
    if restore_origin and np.any(origin != 0):  # double precision: no float32 loss at 5e6 m
        world.AddTranslateOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Vec3d(*origin.tolist()))

    groups = {"Workshop": [], "Structure": []}
    for m in meshes:
        groups["Structure" if m.meta.get("kind") == "structure" else "Workshop"].append(m)
    for group, items in groups.items():
        if not items and group == "Structure":
            continue
        parent = UsdGeom.Xform.Define(stage, f"/World/{group}")
        Usd.ModelAPI(parent.GetPrim()).SetKind(Kind.Tokens.group)
        for m, ident in zip(items, unique_identifiers([m.name for m in items]), strict=True):
            xf = _model(stage, f"/World/{group}/{ident}", m, origin)
            _mesh(stage, f"{xf.GetPath()}/Geom", m)
            _look(stage, f"{xf.GetPath()}/Look", f"{xf.GetPath()}/Geom", m)

    if cloud is not None:
        scan = _model(stage, "/World/Scan", cloud, origin, named=False)
        _points(stage, "/World/Scan/Points", cloud)
        _scanners(scan.GetPrim(), cloud, origin)

    applied = bool(restore_origin and np.any(origin != 0))
    info: dict[str, Any] = {"units": "m", "origin": Gf.Vec3d(*origin.tolist()), "originApplied": applied}
    prov = dict(provenance or {})
    names = (
        ("runId", "run_id"),
        ("configHash", "config_hash"),
        ("cacheKey", "key"),
        ("pipeline", "pipeline"),
    )
    for key, src in names:
        if prov.get(src) is not None:
            info[key] = str(prov[src])
    if prov.get("dtpipe") is not None:
        info["dtpipeVersion"] = str(prov["dtpipe"])
    if prov.get("sources"):
        info["sources"] = Vt.StringArray([" ".join(map(str, s)) for s in prov["sources"]])
    layer = stage.GetRootLayer()
    layer.customLayerData = {"dtpipe": info}
    layer.documentation = "dtpipe digital twin"
    return stage


def _model(stage, path: str, item: Any, origin: np.ndarray, named: bool = True):
    """An Xform of kind component at `path` holding `item`'s pose (and its origin's offset from `origin`);
    `named`: the prim is named after the item, so a changed name becomes its displayName."""
    from pxr import Gf, Kind, Usd, UsdGeom

    xf = UsdGeom.Xform.Define(stage, path)
    prim = xf.GetPrim()
    Usd.ModelAPI(prim).SetKind(Kind.Tokens.component)
    pose = np.array(item.pose, np.float64)
    pose[:3, 3] += np.asarray(item.origin, np.float64) - origin  # items on another origin stay in place
    # USD multiplies row vectors: its matrix is the transpose of dtpipe's column-vector pose.
    xf.AddTransformOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Matrix4d(pose.T.tolist()))
    meta = {k: v for k, v in dict(item.meta).items() if v is not None and k not in _TYPED}
    data = {**{k: _value(v) for k, v in meta.items()}, "name": item.name}
    prim.SetCustomDataByKey("dtpipe", data)
    if named and prim.GetName() != item.name:
        prim.SetDisplayName(item.name)
    return xf


_TYPED = ("registration",)  # meta written as typed attributes (_scanners), not as customData


def _scanners(prim, cloud: Any, origin: np.ndarray) -> None:
    """The scanners' poses and the registration report as typed attributes on `prim` (/World/Scan),
    in /World's frame: the cloud's pose applied, its origin's offset from `origin` added."""
    from pxr import Gf, Sdf, Vt

    shift = np.asarray(cloud.origin, np.float64) - origin

    def world(T: Any) -> np.ndarray:
        W = np.asarray(T, np.float64).copy()
        W[:3, 3] += shift
        return W

    def matrices(Ts: Sequence[np.ndarray]):
        return Vt.Matrix4dArray([Gf.Matrix4d(T.T.tolist()) for T in Ts])  # USD: row vectors

    def put(name: str, kind, value) -> None:
        prim.CreateAttribute(f"dtpipe:{name}", kind, custom=True, variability=Sdf.VariabilityUniform).Set(
            value
        )

    T = Sdf.ValueTypeNames
    if len(cloud.sensors):
        poses = [world(cloud.pose @ S) for S in cloud.sensors]
        put("scanners:names", T.StringArray, Vt.StringArray(list(cloud.sensor_names)))
        put("scanners:poses", T.Matrix4dArray, matrices(poses))
        put(
            "scanners:positions", T.Point3dArray, Vt.Vec3dArray([Gf.Vec3d(*P[:3, 3].tolist()) for P in poses])
        )
    report = cloud.meta.get("registration")
    if not isinstance(report, dict):
        return
    for key in ("method", "requested"):
        if isinstance(report.get(key), str):
            put(f"registration:{key}", T.String, report[key])
    put("registration:dropped", T.StringArray, Vt.StringArray([str(x) for x in report.get("dropped") or []]))
    scans = report.get("poses") or {}
    put("registration:poses:names", T.StringArray, Vt.StringArray(list(scans)))
    put(
        "registration:poses:poses",
        T.Matrix4dArray,
        matrices([world(cloud.pose @ np.asarray(P)) for P in scans.values()]),
    )
    for table in ("pairs", "refinement"):
        rows = [r for r in report.get(table) or [] if isinstance(r, dict)]
        for column in dict.fromkeys(k for r in rows for k in r):
            values = [r.get(column) for r in rows]
            if all(isinstance(v, bool) for v in values):
                put(f"registration:{table}:{column}", T.BoolArray, Vt.BoolArray(values))
            elif all(isinstance(v, int | float) and not isinstance(v, bool) for v in values):
                put(
                    f"registration:{table}:{column}",
                    T.DoubleArray,
                    Vt.DoubleArray([float(v) for v in values]),
                )
            else:
                put(f"registration:{table}:{column}", T.StringArray, Vt.StringArray([str(v) for v in values]))


def _mesh(stage, path: str, m: Any) -> None:
    from pxr import UsdGeom, Vt

    mesh = UsdGeom.Mesh.Define(stage, path)
    points = Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(m.vertices, np.float32))
    mesh.CreatePointsAttr(points)
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(m.faces), 3, np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.ascontiguousarray(m.faces, np.int32).ravel()))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    if len(points):
        mesh.CreateExtentAttr(UsdGeom.Mesh.ComputeExtent(points))
    if m.vertex_normals is not None:
        mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(m.vertex_normals, np.float32)))
        mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    if m.vertex_colors is not None:
        _display_color(mesh, _linear(m.vertex_colors))


def _look(stage, path: str, geom: str, m: Any) -> None:
    """A UsdPreviewSurface in the mesh's colour (`dtpipe.meshes.color`, as in the GLB), bound to it;
    its displayColor too, for viewers that draw no materials. Vertex colours, when the mesh has
    them, are its displayColor, and the surface reads them through a UsdPrimvarReader_float3."""
    from pxr import Gf, Sdf, UsdGeom, UsdShade

    from dtpipe import meshes

    rgb = Gf.Vec3f(*meshes.color(m.name, m.meta))
    material = UsdShade.Material.Define(stage, path)
    shader = UsdShade.Shader.Define(stage, f"{path}/Surface")
    shader.CreateIdAttr("UsdPreviewSurface")
    diffuse = shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f)
    diffuse.Set(rgb)
    if m.vertex_colors is not None:  # the surface reads the vertex colours (displayColor)
        reader = UsdShade.Shader.Define(stage, f"{path}/VertexColor")
        reader.CreateIdAttr("UsdPrimvarReader_float3")
        reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("displayColor")
        reader.CreateInput("fallback", Sdf.ValueTypeNames.Float3).Set(Gf.Vec3f(rgb))
        diffuse.ConnectToSource(reader.ConnectableAPI(), "result", UsdShade.AttributeType.Output,
                                Sdf.ValueTypeNames.Float3)  # fmt: skip
    shader.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(0.7)
    shader.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(0.1)
    material.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(geom))
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)
    if m.vertex_colors is None:
        mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set([rgb])


def _points(stage, path: str, cloud: Any) -> None:
    from pxr import UsdGeom, Vt

    pts = UsdGeom.Points.Define(stage, path)
    points = Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(cloud.points, np.float32))
    pts.CreatePointsAttr(points)
    width = point_spacing(cloud.points)
    pts.CreateWidthsAttr(Vt.FloatArray([width]))
    pts.SetWidthsInterpolation(UsdGeom.Tokens.constant)
    if len(points):  # Points.ComputeExtent wants one width per point; the extent includes the radius
        lo, hi = cloud.points.min(axis=0) - width / 2, cloud.points.max(axis=0) + width / 2
        pts.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.array([lo, hi], np.float32)))
    if cloud.colors is not None:
        _display_color(pts, _linear(cloud.colors))
    elif cloud.intensity is not None and len(cloud.intensity):
        lo, hi = np.percentile(cloud.intensity, [1, 99])
        grey = np.clip((cloud.intensity - lo) / (hi - lo if hi > lo else 1.0), 0, 1)
        _display_color(pts, np.repeat(grey[:, None], 3, axis=1))


def point_spacing(points: np.ndarray) -> float:
    """A scan's typical point spacing in metres, taken as a surface: sqrt(occupied area / points).

    The area counts the voxels (2 cm or coarser, doubled until most hold several points) that hold
    any of up to 200k evenly strided points, so it is cheap and needs no neighbour search.
    0.01 for fewer than two distinct points.
    """
    n = len(points)
    sample = np.asarray(points[:: max(1, n // 200_000)], np.float64)
    sample = sample[np.isfinite(sample).all(axis=1)]
    if len(sample) < 2 or not np.ptp(sample, axis=0).any():
        return 0.01
    rel = sample - sample.min(axis=0)
    extent = rel.max(axis=0)
    size = max(0.02, float(extent.max()) / 1000)
    while True:
        cell = (rel / size).astype(np.int64)  # non-negative: truncation is floor
        dims = (extent / size).astype(np.int64) + 1
        keys = np.sort((cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2])
        occupied = 1 + int(np.count_nonzero(np.diff(keys)))
        if len(sample) >= 8 * occupied or occupied <= 8:
            return float(np.sqrt(occupied * size * size / n))
        size *= 2


def _display_color(gprim, rgb: np.ndarray) -> None:
    from pxr import UsdGeom, Vt

    primvar = gprim.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex)
    primvar.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(rgb, np.float32)))


def _linear(rgb8: np.ndarray) -> np.ndarray:
    """(n, 3) uint8 sRGB -> (n, 3) float32 linear in [0, 1]."""
    c = np.asarray(rgb8, np.float32) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4).astype(np.float32)


def _value(v: Any) -> Any:
    """A JSON value as a customData value: scalars and dicts as themselves, uniform lists as typed
    arrays (3-vectors as double3[]), anything else as its JSON text."""
    from pxr import Vt

    if isinstance(v, dict):
        return {str(k): _value(x) for k, x in v.items() if x is not None}
    if not isinstance(v, list) or not v:
        return json.dumps(v) if isinstance(v, list) else v
    if all(isinstance(x, str) for x in v):
        return Vt.StringArray(v)
    if all(isinstance(x, bool) for x in v):
        return Vt.BoolArray(v)
    if all(isinstance(x, int) and not isinstance(x, bool) for x in v) and all(abs(x) < 2**63 for x in v):
        return Vt.Int64Array(v)
    if all(isinstance(x, int | float) and not isinstance(x, bool) for x in v):
        return Vt.DoubleArray([float(x) for x in v])
    if all(isinstance(x, list) and len(x) == 3 and _numbers(x) for x in v):
        return Vt.Vec3dArray([tuple(float(c) for c in x) for x in v])
    return json.dumps(v)


def _numbers(xs: list) -> bool:
    return all(isinstance(x, int | float) and not isinstance(x, bool) for x in xs)


# -- reading back (tests, checks)


@contextmanager
def opened(data: bytes, fmt: UsdFormat) -> Iterator[Any]:
    """Open USD bytes as a Usd.Stage (written to a temporary folder, removed on exit)."""
    from pxr import Usd

    with tempfile.TemporaryDirectory(prefix="dtpipe-usd-") as tmp:
        path = Path(tmp) / f"twin.{fmt}"
        path.write_bytes(data)
        stage = Usd.Stage.Open(str(path))
        if stage is None:
            raise ValueError(f"pxr could not open {len(data)} bytes as .{fmt}")
        try:
            yield stage
        finally:
            del stage


def summary(stage) -> dict[str, Any]:
    """What a USD stage holds, as plain Python: stage metadata, layer data and, per prim, its type,
    kind, and counts (points, faces) with whether normals, extent and displayColor are there."""
    from pxr import Usd, UsdGeom

    prims: dict[str, dict[str, Any]] = {}
    for prim in stage.Traverse():
        entry: dict[str, Any] = {"type": str(prim.GetTypeName())}
        kind = Usd.ModelAPI(prim).GetKind()
        if kind:
            entry["kind"] = str(kind)
        if prim.IsA(UsdGeom.PointBased):
            geom = UsdGeom.PointBased(prim)
            entry["points"] = len(geom.GetPointsAttr().Get() or [])
            entry["normals"] = bool(geom.GetNormalsAttr().HasAuthoredValue())
            entry["extent"] = geom.GetExtentAttr().Get()
            entry["displayColor"] = bool(UsdGeom.Gprim(prim).GetDisplayColorAttr().HasAuthoredValue())
        if prim.IsA(UsdGeom.Mesh):
            entry["faces"] = len(UsdGeom.Mesh(prim).GetFaceVertexCountsAttr().Get() or [])
        prims[str(prim.GetPath())] = entry
    default = stage.GetDefaultPrim()
    return {
        "metersPerUnit": UsdGeom.GetStageMetersPerUnit(stage),
        "upAxis": str(UsdGeom.GetStageUpAxis(stage)),
        "defaultPrim": str(default.GetPath()) if default else None,
        "customLayerData": dict(stage.GetRootLayer().customLayerData),
        "prims": prims,
    }


def validate(stage) -> list[tuple[str, str, str]]:
    """Run every validator registered with `pxr.UsdValidation` on `stage`: [(type, validator, message)],
    type being "Error", "Warn" or "Info"."""
    from pxr import UsdValidation

    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    errors = UsdValidation.ValidationContext(validators).Validate(stage)
    return [
        (
            e.GetType().displayName,
            e.GetValidator().GetMetadata().name if e.GetValidator() else "",
            e.GetMessage(),
        )
        for e in errors
        if not e.HasNoError()
    ]

"""Scan readers and writers: round trips per format, georeferenced precision, organized clouds,
malformed files (always `BadInput` naming the file) and the real scans in ../shared/data."""

from __future__ import annotations

import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dtpipe.errors import BadInput
from dtpipe.io import RawScan, pose_from_quaternion, quaternion_from_pose, read_scans, write_scan

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "scans"


def make_scan(n: int = 5000, offset=(0.0, 0.0, 0.0), seed: int = 0) -> RawScan:
    rng = np.random.default_rng(seed)
    return RawScan(
        points=rng.normal(scale=10.0, size=(n, 3)) + offset,
        intensity=rng.integers(0, 4096, n).astype(np.float32),  # integral: LAS keeps it exactly
        colors=rng.integers(0, 256, (n, 3)).astype(np.uint8),
        pose=pose_from_quaternion([0.9, 0.1, -0.2, 0.3], [1.5, -2.0, 0.25]),
        name="cloud",
        grid=None,
    )


def read_one(path: Path) -> RawScan:
    scans = read_scans(path)
    assert len(scans) == 1
    return scans[0]


# (suffix, writer options, point tolerance, keeps intensity, keeps colours, keeps pose)
FORMATS = [
    (".ply", {}, 1e-5, True, True, False),
    (".pcd", {"data": "binary"}, 1e-5, True, True, True),
    (".pcd", {"data": "ascii"}, 1e-5, True, True, True),
    (".pcd", {"data": "binary_compressed"}, 1e-5, True, True, True),
    (".xyz", {}, 1e-6, True, True, False),
    (".csv", {}, 1e-6, True, True, False),
    (".pts", {}, 1e-6, True, True, False),
    (".las", {}, 0.5e-4 + 1e-9, True, True, False),  # 0.1 mm quantisation
    (".laz", {}, 0.5e-4 + 1e-9, True, True, False),
    (".e57", {}, 0.0, True, True, True),
]
IDS = [f"{s}-{o.get('data', '')}".rstrip("-") for s, o, *_ in FORMATS]


@pytest.mark.parametrize(("suffix", "options", "tol", "has_i", "has_c", "has_pose"), FORMATS, ids=IDS)
def test_round_trip_keeps_points_intensity_colours_pose(
    tmp_path, suffix, options, tol, has_i, has_c, has_pose
):
    scan = make_scan()
    path = tmp_path / f"cloud{suffix}"
    write_scan(path, scan, **options)
    back = read_one(path)
    assert back.points.dtype == np.float64 and back.points.shape == (5000, 3)
    np.testing.assert_allclose(back.points, scan.points, rtol=0, atol=tol)
    if has_i:
        assert back.intensity.dtype == np.float32
        np.testing.assert_array_equal(back.intensity, scan.intensity)
    if has_c:
        assert back.colors.dtype == np.uint8
        np.testing.assert_array_equal(back.colors, scan.colors)
    if has_pose:
        np.testing.assert_allclose(back.pose, scan.pose, atol=1e-12)
    else:
        assert back.pose is None
    assert back.name == "cloud" and back.grid is None


GEO = [
    (".ply", {}),
    (".pcd", {"data": "binary"}),
    (".pcd", {"data": "ascii"}),
    (".las", {}),
    (".laz", {}),
    (".e57", {}),
    (".xyz", {}),
    (".csv", {}),
    (".pts", {}),
    (".txt", {}),
]


@pytest.mark.parametrize(("suffix", "options"), GEO, ids=[s + o.get("data", "") for s, o in GEO])
@pytest.mark.parametrize(
    "offset",
    [(500_000.123, 5_700_000.456, 312.789), (-98_123.457, 2_345.678, -61.234)],
    ids=["utm", "98km"],  # UTM; a local grid 98 km out, where float32 steps are 8 mm
)
def test_georeferenced_coordinates_survive_to_half_a_millimetre(tmp_path, suffix, options, offset):
    scan = make_scan(n=1000, offset=offset)
    path = tmp_path / f"geo{suffix}"
    write_scan(path, scan, **options)
    back = read_one(path)
    assert np.abs(back.points - scan.points).max() < 5e-4


def test_ply_switches_to_double_for_large_coordinates(tmp_path):
    write_scan(tmp_path / "small.ply", make_scan(n=10))
    write_scan(tmp_path / "geo.ply", make_scan(n=10, offset=(5e5, 5.7e6, 0)))
    write_scan(tmp_path / "near.ply", make_scan(n=10, offset=(-98_000.0, 0, 0)))
    assert b"property float x" in (tmp_path / "small.ply").read_bytes()[:200]
    assert b"property double x" in (tmp_path / "geo.ply").read_bytes()[:200]
    assert b"property double x" in (tmp_path / "near.ply").read_bytes()[:200]


@pytest.mark.parametrize("data", ["ascii", "binary", "binary_compressed"])
def test_organized_pcd_keeps_nan_pixels_and_grid(tmp_path, data):
    scan = make_scan(n=12 * 7)
    points = scan.points.copy()
    points[::5] = np.nan
    organized = RawScan(points, scan.intensity, scan.colors, None, "org", (7, 12))
    write_scan(tmp_path / "org.pcd", organized, data=data)
    back = read_one(tmp_path / "org.pcd")
    assert back.grid == (7, 12) and back.pose is None  # identity VIEWPOINT -> no pose
    assert np.isnan(back.points[::5]).all() and np.isfinite(back.points).all(axis=1).sum() == 84 - 17
    np.testing.assert_allclose(back.points, points, atol=1e-5)
    np.testing.assert_array_equal(back.colors, scan.colors)


def test_organized_e57_keeps_invalid_points_and_grid(tmp_path):
    scan = make_scan(n=6 * 5)
    points = scan.points.copy()
    points[[0, 7, 29]] = np.nan
    write_scan(tmp_path / "org.e57", RawScan(points, scan.intensity, scan.colors, None, "org", (6, 5)))
    back = read_one(tmp_path / "org.e57")
    assert back.grid == (6, 5) and back.name == "org"
    np.testing.assert_array_equal(back.points, points)


def test_e57_sparse_grid_is_scattered_row_major(tmp_path):
    from pye57 import E57

    from dtpipe.io.e57 import append_scan

    xyz = np.arange(9.0).reshape(3, 3)
    fields = dict(
        cartesianX=xyz[:, 0],
        cartesianY=xyz[:, 1],
        cartesianZ=xyz[:, 2],
        rowIndex=np.array([1, 0, 1]),
        columnIndex=np.array([0, 1, 1]),
    )
    with E57(str(tmp_path / "sparse.e57"), mode="w") as e57:
        append_scan(e57, fields, name="", rotation=[1, 0, 0, 0], translation=[0, 0, 0])
    back = read_one(tmp_path / "sparse.e57")
    assert back.grid == (2, 2) and back.name == "sparse"
    assert np.isnan(back.points[0]).all()
    np.testing.assert_array_equal(back.points[[1, 2, 3]], xyz[[1, 0, 2]])


def test_e57_spherical_only_scan_is_converted_and_several_scans_are_named_read_or_streamed(tmp_path):
    from pye57 import E57

    from dtpipe.io.e57 import append_scan

    rng = np.random.default_rng(1)
    r, az, el = rng.uniform(1, 20, 50), rng.uniform(-np.pi, np.pi, 50), rng.uniform(-1.2, 1.2, 50)
    xyz = np.column_stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)])
    with E57(str(tmp_path / "two.e57"), mode="w") as e57:
        append_scan(
            e57,
            dict(sphericalRange=r, sphericalAzimuth=az, sphericalElevation=el),
            name="",
            rotation=[1, 0, 0, 0],
            translation=[10, 0, 0],
        )
        append_scan(
            e57,
            dict(cartesianX=r, cartesianY=az, cartesianZ=el),
            name="station 2",
            rotation=[1, 0, 0, 0],
            translation=[0, 0, 0],
        )
    for first, second in (read_scans(tmp_path / "two.e57"), streamed(tmp_path / "two.e57", chunk=7)):
        np.testing.assert_allclose(first.points, xyz, atol=1e-12)
        assert first.name == "two_0" and second.name == "station 2"
        np.testing.assert_array_equal(first.pose[:3, 3], [10, 0, 0])
        assert second.pose is None and first.intensity is None and first.colors is None
        assert len(second.points) == 50


def test_pcd_extra_fields_counts_padding_and_integer_rgba(tmp_path):
    n = 4
    rec = np.zeros(
        n,
        dtype=[
            ("x", "<f4"),
            ("pad", "u1", 4),
            ("y", "<f4"),
            ("z", "<f4"),
            ("normal", "<f4", 3),
            ("intensity", "<u2"),
            ("rgba", "<u4"),
        ],
    )
    rec["x"], rec["y"], rec["z"] = np.arange(n), 10 + np.arange(n), 20 + np.arange(n)
    rec["intensity"] = [0, 1000, 65535, 7]
    rec["rgba"] = 0xFF000000 | (np.arange(n, dtype=np.uint32) << 16) | (5 << 8) | 200
    header = (
        "VERSION .7\nFIELDS x _ y z normal intensity rgba\nSIZE 4 1 4 4 4 2 4\nTYPE F U F F F U U\n"
        "COUNT 1 4 1 1 3 1 1\nWIDTH 4\nHEIGHT 1\nPOINTS 4\nDATA binary\n"
    )
    (tmp_path / "extra.pcd").write_bytes(header.encode() + rec.tobytes())
    back = read_one(tmp_path / "extra.pcd")
    np.testing.assert_array_equal(back.points[:, 1], 10 + np.arange(n))
    np.testing.assert_array_equal(back.intensity, [0, 1000, 65535, 7])
    np.testing.assert_array_equal(back.colors, np.column_stack([np.arange(n), [5] * n, [200] * n]))
    assert back.pose is None and back.grid is None


def test_pcd_ascii_reads_pcl_style_integer_rgb_and_float_rgb(tmp_path):
    packed = np.array([(10 << 16) | (20 << 8) | 30], dtype=np.uint32)
    as_float = f"{packed.view(np.float32)[0]:.9g}"
    body = f"1 2 3 {packed[0]}\n4 5 6 {as_float}\n"
    header = "FIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F F\nWIDTH 2\nHEIGHT 1\n"
    header += "VIEWPOINT 1 2 3 1 0 0 0\nPOINTS 2\nDATA ascii\n"
    (tmp_path / "a.pcd").write_text(header + body)
    back = read_one(tmp_path / "a.pcd")
    np.testing.assert_array_equal(back.colors, [[10, 20, 30], [10, 20, 30]])
    np.testing.assert_array_equal(back.pose[:3, 3], [1, 2, 3])


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
def test_ply_mesh_reads_vertices_and_skips_faces(tmp_path, fmt):
    verts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float32)
    faces = [[0, 1, 2], [0, 2, 3, 1]]
    # faces first, to exercise skipping a list element before the vertices
    header = (
        f"ply\nformat {fmt} 1.0\ncomment made by hand\n"
        "element face 2\nproperty list uchar int vertex_indices\n"
        "element vertex 4\nproperty float x\nproperty float y\nproperty float z\nproperty float nx\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    if fmt == "ascii":
        body = "".join(f"{len(f)} {' '.join(map(str, f))}\n" for f in faces)
        body += "".join(f"{x} {y} {z} 0.5 {i} 2 3\n" for i, (x, y, z) in enumerate(verts))
        raw = body.encode()
    else:
        o = "<" if fmt == "binary_little_endian" else ">"
        raw = b"".join(struct.pack(f"{o}B{len(f)}i", len(f), *f) for f in faces)
        rec = np.zeros(
            4,
            dtype=[
                ("x", o + "f4"),
                ("y", o + "f4"),
                ("z", o + "f4"),
                ("nx", o + "f4"),
                ("r", "u1"),
                ("g", "u1"),
                ("b", "u1"),
            ],
        )
        rec["x"], rec["y"], rec["z"], rec["r"], rec["g"], rec["b"] = *verts.T, np.arange(4), 2, 3
        raw += rec.tobytes()
    (tmp_path / "mesh.ply").write_bytes(header.encode() + raw)
    back = read_one(tmp_path / "mesh.ply")
    np.testing.assert_array_equal(back.points, verts)
    np.testing.assert_array_equal(back.colors[:, 0], np.arange(4))
    assert back.intensity is None


def test_csv_header_names_columns_in_any_order(tmp_path):
    (tmp_path / "h.csv").write_text(
        "blue,x,intensity,z,y,green,red,label\n3,1.5,100,2.5,2,20,10,7\n6,4,200,5,4.5,50,40,8\n"
    )
    back = read_one(tmp_path / "h.csv")
    np.testing.assert_array_equal(back.points, [[1.5, 2, 2.5], [4, 4.5, 5]])
    np.testing.assert_array_equal(back.intensity, [100, 200])
    np.testing.assert_array_equal(back.colors, [[10, 20, 3], [40, 50, 6]])


def test_text_column_counts_and_pts_count_line(tmp_path):
    (tmp_path / "a.xyz").write_text("1 2 3\n4 5 6\n")
    (tmp_path / "b.txt").write_text("x y z r g b\n1 2 3 255 0 0\n")
    (tmp_path / "c.pts").write_text("2\n1 2 3 -100 1 2 3\n4 5 6 50 4 5 6\n")
    a, b, c = (read_one(tmp_path / f) for f in ("a.xyz", "b.txt", "c.pts"))
    assert a.intensity is None and a.colors is None and a.points.shape == (2, 3)
    assert b.intensity is None and b.colors.tolist() == [[255, 0, 0]]
    assert c.intensity.tolist() == [-100, 50] and c.colors.tolist() == [[1, 2, 3], [4, 5, 6]]


def _binary_pcd(tmp_path: Path, n: int = 5000) -> bytes:
    write_scan(tmp_path / "ok.pcd", make_scan(n), data="binary")
    return (tmp_path / "ok.pcd").read_bytes()


def _compressed_pcd(tmp_path: Path) -> bytes:
    write_scan(tmp_path / "ok.pcd", make_scan(), data="binary_compressed")
    return (tmp_path / "ok.pcd").read_bytes()


def _corrupt_lzf() -> bytes:
    head = b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 10\nHEIGHT 1\nPOINTS 10\nDATA binary_compressed\n"
    return head + struct.pack("<II", 50, 120) + bytes(range(200, 250))


def _truncated(tmp_path: Path, suffix: str) -> bytes:
    write_scan(tmp_path / f"ok{suffix}", make_scan())
    raw = (tmp_path / f"ok{suffix}").read_bytes()
    return raw[: len(raw) // 2]


PCD_HEAD = (
    "VERSION 0.7\nFIELDS {f}\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA {d}\n"
)
RNG_BYTES = np.random.default_rng(7).integers(0, 256, 4096, dtype=np.uint8).tobytes()
MALFORMED = {
    "truncated binary pcd": (
        "t.pcd",
        lambda d: _binary_pcd(d)[:-40000],
        "expected 100,000 bytes of binary data, file has 60,000",
    ),
    "truncated compressed pcd": ("c.pcd", lambda d: _compressed_pcd(d)[:-1000], "bytes of compressed data"),
    "pcd DATA foo": ("foo.pcd", lambda d: PCD_HEAD.format(f="x y z", d="foo").encode(), "unknown DATA 'foo'"),
    "pcd without x": (
        "nox.pcd",
        lambda d: PCD_HEAD.format(f="a y z", d="ascii").encode() + b"1 2 3\n",
        "no x, y, z",
    ),
    "pcd bad header": (
        "h.pcd",
        lambda d: b"FIELDS x y z\nSIZE 4 4\nTYPE F F F\nWIDTH 1\nDATA ascii\n",
        "bad header",
    ),
    "pcd bad WIDTH": (
        "w.pcd",
        lambda d: PCD_HEAD.replace("WIDTH 1", "WIDTH one").format(f="x y z", d="ascii").encode(),
        "WIDTH",
    ),
    "ply without vertices": (
        "nov.ply",
        lambda d: b"ply\nformat ascii 1.0\nelement face 0\nproperty list uchar int v\nend_header\n",
        "no vertex element",
    ),
    "ply without x": (
        "nox.ply",
        lambda d: b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float y\nend_header\n1\n",
        "no x, y, z",
    ),
    "ply truncated": (
        "t.ply",
        lambda d: (
            b"ply\nformat binary_little_endian 1.0\nelement vertex 10\nproperty float x\n"
            b"property float y\nproperty float z\nend_header\n" + bytes(100)
        ),
        "expected 120 bytes",
    ),
    "ply vertex list": (
        "l.ply",
        lambda d: (
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
            b"property float z\nproperty list uchar int n\nend_header\n"
        ),
        "list property",
    ),
    "not a ply": ("junk.ply", lambda d: RNG_BYTES, "not a PLY file"),
    "empty xyz": ("empty.xyz", lambda d: b"", "empty file"),
    "blank xyz": ("blank.xyz", lambda d: b"\n\n  \n", "no point rows"),
    "abc in row 3": (
        "abc.xyz",
        lambda d: b"1 2 3\n4 5 6\nabc 8 9\n10 11 12\n",
        "line 3: non-numeric value 'abc'",
    ),
    "ragged rows": ("rag.csv", lambda d: b"x,y,z\n1,2,3\n4,5\n", "line 3: 2 values"),
    "five columns": ("five.txt", lambda d: b"1 2 3 4 5\n", "5 columns"),
    "pts count mismatch": ("m.pts", lambda d: b"3\n1 2 3\n", "says 3 points"),
    "corrupt lzf": ("z.pcd", lambda d: _corrupt_lzf(), "corrupt LZF data"),
    "truncated las": ("t.las", lambda d: _truncated(d, ".las"), "the file is truncated"),
    "truncated laz": ("t.laz", lambda d: _truncated(d, ".laz"), "damaged LAZ chunk table"),
    "truncated e57": ("t.e57", lambda d: _truncated(d, ".e57"), "not a readable E57 file"),
    "unknown suffix": ("scan.foo", lambda d: b"1 2 3\n", "unsupported file type '.foo'"),
    "random e57": ("r.e57", lambda d: RNG_BYTES, "not a readable E57 file"),
    "random las": ("r.las", lambda d: RNG_BYTES, "not a LAS/LAZ file"),
    "random laz": ("r.laz", lambda d: RNG_BYTES, "not a LAS/LAZ file"),
}


@pytest.mark.parametrize("case", list(MALFORMED))
def test_malformed_file_raises_bad_input_naming_the_file(tmp_path, case):
    name, content, found = MALFORMED[case]
    path = tmp_path / name
    path.write_bytes(content(tmp_path))
    with pytest.raises(BadInput) as err:
        read_scans(path)
    assert str(path) in str(err.value) and err.value.source == str(path)
    assert found in str(err.value)


DAMAGE = [
    (".ply", {}),
    (".pcd", {"data": "binary"}),
    (".pcd", {"data": "binary_compressed"}),
    (".pcd", {"data": "ascii"}),
    (".xyz", {}),
    (".csv", {}),
    (".pts", {}),
    (".las", {}),
    (".laz", {}),
    (".e57", {}),
]


def damaged(tmp_path: Path, suffix: str, options: dict, seed: int, trials: int = 40):
    """Paths of `trials` damaged copies of a small scan: truncated, or a few bytes changed (mostly in
    the header)."""
    write_scan(tmp_path / f"ok{suffix}", make_scan(n=300), **options)
    good = (tmp_path / f"ok{suffix}").read_bytes()
    rng = np.random.default_rng(seed)
    for trial in range(trials):
        if trial % 2:  # truncated
            raw = bytearray(good[: rng.integers(1, len(good))])
        else:
            raw = bytearray(good)
            for _ in range(rng.integers(1, 6)):
                raw[rng.integers(0, min(len(raw), 400))] = rng.integers(0, 256)
        path = tmp_path / f"damaged_{trial}{suffix}"
        path.write_bytes(bytes(raw))
        yield path


@pytest.mark.parametrize(("suffix", "options"), DAMAGE, ids=[s + o.get("data", "") for s, o in DAMAGE])
def test_damaged_files_give_bad_input_or_a_scan_never_a_raw_error(tmp_path, suffix, options):
    for path in damaged(tmp_path, suffix, options, seed=11):
        try:
            scans = read_scans(path)
        except BadInput as err:
            assert err.source == str(path) and "\n" not in str(err)
        else:
            assert all(isinstance(s, RawScan) for s in scans)


@pytest.mark.parametrize("suffix", [".ply", ".pcd", ".las", ".laz", ".e57"])
def test_empty_cloud_round_trips(tmp_path, suffix):
    empty = RawScan(np.zeros((0, 3)), np.zeros(0, np.float32), np.zeros((0, 3), np.uint8), None, "e", None)
    write_scan(tmp_path / f"e{suffix}", empty)
    back = read_one(tmp_path / f"e{suffix}")
    assert back.points.shape == (0, 3) and back.colors.shape == (0, 3)


def test_export_ply_bytes_read_back_as_vertices(tmp_path):
    from dtpipe.io.ply import cloud_ply_bytes, mesh_ply_bytes

    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64) + [5e5, 5.7e6, 0]
    (tmp_path / "mesh.ply").write_bytes(mesh_ply_bytes(vertices, np.array([[0, 1, 2], [0, 2, 3]])))
    mesh = read_one(tmp_path / "mesh.ply")
    np.testing.assert_array_equal(mesh.points, vertices)
    assert b"element face 2" in (tmp_path / "mesh.ply").read_bytes()[:300]
    scan = make_scan(n=50)
    (tmp_path / "cloud.ply").write_bytes(cloud_ply_bytes(scan.points, scan.intensity, None))
    cloud = read_one(tmp_path / "cloud.ply")
    np.testing.assert_allclose(cloud.points, scan.points, atol=1e-5)
    assert cloud.colors is None and cloud.intensity is not None


def test_missing_file_raises_bad_input(tmp_path):
    with pytest.raises(BadInput, match="no such file"):
        read_scans(tmp_path / "absent.ply")


def test_unknown_suffix_fix_names_the_formats(tmp_path):
    with pytest.raises(BadInput) as err:
        write_scan(tmp_path / "x.obj", make_scan(10))
    assert err.value.fix == "convert to PLY, PCD, LAS/LAZ, E57 or XYZ"


def test_quaternion_round_trip_including_half_turns():
    rng = np.random.default_rng(3)
    quats = [*rng.normal(size=(20, 4)), [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0, 1, 1, 0]]
    for q in quats:
        pose = pose_from_quaternion(q, [1, 2, 3])
        q2, t = quaternion_from_pose(pose)
        np.testing.assert_allclose(pose_from_quaternion(q2, t), pose, atol=1e-12)
        np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-12)


def test_import_is_cheap():
    heavy = "{'laspy', 'pye57', 'lzf', 'open3d', 'torch'}"
    code = f"import sys, dtpipe.io; print(sorted({heavy} & set(sys.modules)))"
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        cwd=Path(__file__).resolve().parents[1],
    )
    assert out.stdout.strip() == "[]"


# --- real scans (../shared/data/scans); skipped when the data folder is absent ---

REAL_PCD = [
    ("pcl_kinect_office/office1.pcd", 307200, 254456, (480, 640), True),
    ("pcl_room_laser_pair/room_scan1.pcd", 112586, 112586, None, False),
    ("pcl_kinect_pairwise_seq/capture0001.pcd", 307200, 249647, (480, 640), False),
]


@pytest.mark.parametrize(
    ("rel", "n", "finite", "grid", "has_rgb"), REAL_PCD, ids=[r[0].split("/")[0] for r in REAL_PCD]
)
def test_real_pcd(rel, n, finite, grid, has_rgb):
    path = DATA / rel
    if not path.is_file():
        pytest.skip(f"{path} not present")
    scan = read_one(path)
    assert scan.points.shape == (n, 3) and np.isfinite(scan.points).all(axis=1).sum() == finite
    assert scan.grid == grid and (scan.colors is not None) == has_rgb
    if grid is None:  # VIEWPOINT 0 0 0 1 0 0 0: identity, no pose
        assert scan.pose is None
    else:  # the Kinect files record VIEWPOINT 0 0 0 0 1 0 0: a half turn about x
        np.testing.assert_array_equal(scan.pose, np.diag([1.0, -1.0, -1.0, 1.0]))


def test_real_e57_pump():
    path = DATA / "pump_tls_e57" / "pumpAVisualReferenceImage.e57"
    if not path.is_file():
        pytest.skip(f"{path} not present")
    scan = read_one(path)
    assert np.isfinite(scan.points).all(axis=1).sum() == 155201  # points in the file
    assert scan.grid == (1074, 345) and len(scan.points) == 1074 * 345  # sparse grid, empty pixels NaN
    assert scan.intensity is not None and scan.colors is not None and scan.name == "pumpA"
    valid = np.isfinite(scan.points).all(axis=1)
    assert scan.intensity[valid].min() > 0 and scan.colors[valid].max() == 255


def test_python_lzf_matches_the_c_module(shared_data):
    """The fallback used where python-lzf cannot be built decodes what PCL wrote, byte for byte."""
    import struct

    from dtpipe.io import lzf

    if lzf._c is None:
        pytest.skip("python-lzf is not installed: nothing to compare with")
    raw = (shared_data / "scans" / "pcl_kinect_office" / "office1.pcd").read_bytes()
    body = raw[raw.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n") :]
    csize, usize = struct.unpack_from("<II", body)
    comp = body[8 : 8 + csize]
    assert lzf._decompress(comp, usize) == lzf._c.decompress(comp, usize)


def test_python_lzf_round_trip_and_corrupt_streams():
    from dtpipe.io import lzf

    rng = np.random.default_rng(0)
    data = rng.random(5000).astype(np.float32).tobytes() + b"\x00" * 3000 + b"abc" * 500
    assert lzf._decompress(lzf._literals(data), len(data)) == data
    assert lzf.decompress(lzf.compress(data), len(data)) == data
    with pytest.raises(ValueError, match="expands to"):
        lzf._decompress(lzf._literals(data), len(data) + 1)
    with pytest.raises(ValueError, match="before the start"):
        lzf._decompress(bytes([0b00100000, 5]), 10)


def test_pcd_binary_compressed_without_the_c_module(tmp_path, monkeypatch):
    from dtpipe.io import lzf

    rng = np.random.default_rng(3)
    scan = RawScan(rng.normal(size=(2000, 3)), rng.random(2000).astype(np.float32), None, None, "s", None)
    with_c = tmp_path / "c.pcd"
    write_scan(with_c, scan, data="binary_compressed")
    monkeypatch.setattr(lzf, "_c", None)
    without = tmp_path / "py.pcd"
    write_scan(without, scan, data="binary_compressed")
    for path in (with_c, without):
        (back,) = read_scans(path)
        np.testing.assert_array_equal(back.points, scan.points.astype(np.float32))


# -- streaming: a chunk of points at a time -------------------------------------------------------


def streamed(path: Path, chunk: int) -> list[RawScan]:
    """Each scan of `path` read through stream_scans, its chunks joined (and checked to be <= chunk)."""
    from dtpipe.io import stream_scans

    out = []
    for scan in stream_scans(path, chunk):
        parts = list(scan)
        assert parts and all(len(p.points) <= chunk for p in parts)
        assert len({(p.name, None if p.pose is None else p.pose.tobytes()) for p in parts}) == 1
        joined = {k: None if getattr(parts[0], k) is None else np.concatenate([getattr(p, k) for p in parts])
                  for k in ("points", "intensity", "colors")}  # fmt: skip
        out.append(RawScan(**joined, pose=parts[0].pose, name=parts[0].name, grid=None))
    return out


@pytest.mark.parametrize(("suffix", "options", "tol", "has_i", "has_c", "has_pose"), FORMATS, ids=IDS)
def test_streaming_gives_the_points_of_the_whole_read(tmp_path, suffix, options, tol, has_i, has_c, has_pose):
    path = tmp_path / f"scan{suffix}"
    write_scan(path, make_scan(n=5003), **options)
    whole, parts = read_scans(path), streamed(path, chunk=997)
    assert len(whole) == len(parts)
    for a, b in zip(whole, parts, strict=True):
        np.testing.assert_array_equal(a.points, b.points)
        for k in ("intensity", "colors"):
            assert (getattr(a, k) is None) == (getattr(b, k) is None)
            if getattr(a, k) is not None:
                np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
        assert a.name == b.name and ((a.pose is None and b.pose is None) or np.array_equal(a.pose, b.pose))


@pytest.mark.parametrize(("suffix", "options", "streams"), [
    (".ply", {}, True), (".pcd", {"data": "binary"}, True), (".pcd", {"data": "ascii"}, False),
    (".pcd", {"data": "binary_compressed"}, False), (".las", {}, True), (".laz", {}, True),
    (".e57", {}, True)])  # fmt: skip
def test_binary_ply_pcd_las_and_e57_stream_without_reading_the_whole_file(tmp_path, suffix, options, streams):
    import importlib

    from dtpipe.io import STREAMS

    path = tmp_path / f"scan{suffix}"
    write_scan(path, make_scan(n=2000), **options)
    module, name = STREAMS[suffix]
    got = getattr(importlib.import_module(f"dtpipe.io.{module}"), name)(path, 500)
    assert (got is not None) == streams
    if streams:  # each scan's chunks taken before the next scan is asked for
        assert [[len(c.points) for c in chunks] for chunks in got] == [[500] * 4]


@pytest.mark.parametrize(("suffix", "options"), DAMAGE, ids=[s + o.get("data", "") for s, o in DAMAGE])
def test_streaming_a_damaged_file_gives_bad_input_or_scans_never_a_raw_error(tmp_path, suffix, options):
    for path in damaged(tmp_path, suffix, options, seed=12):
        try:
            scans = streamed(path, chunk=64)
        except BadInput as err:
            assert err.source == str(path) and "\n" not in str(err)
        else:
            assert all(isinstance(s, RawScan) for s in scans)


@pytest.mark.parametrize("suffix", [".ply", ".pcd", ".las", ".laz", ".e57"])
def test_an_empty_cloud_streams_as_one_empty_scan(tmp_path, suffix):
    empty = RawScan(np.zeros((0, 3)), np.zeros(0, np.float32), np.zeros((0, 3), np.uint8), None, "e", None)
    write_scan(tmp_path / f"e{suffix}", empty)
    (back,) = streamed(tmp_path / f"e{suffix}", chunk=10)
    assert back.points.shape == (0, 3)


def test_an_organized_e57_streams_its_valid_points_in_file_order(tmp_path):
    rows, cols = 7, 11
    pts = np.random.default_rng(4).normal(size=(rows * cols, 3))
    pts[::5] = np.nan  # invalid pixels
    grid = RawScan(pts, np.ones(rows * cols, np.float32), None, None, "grid", (rows, cols))
    write_scan(tmp_path / "g.e57", grid)
    (whole,) = read_scans(tmp_path / "g.e57")
    (part,) = streamed(tmp_path / "g.e57", chunk=10)
    assert whole.grid == (rows, cols) and part.grid is None
    finite = lambda a: a[np.isfinite(a).all(axis=1)]  # noqa: E731
    np.testing.assert_array_equal(finite(part.points), finite(whole.points))  # row-major both

"""The hostile-input catalogue: broken scan files, hostile YAML, tampered caches and models, special
files, full and read-only disks, kills. Each case runs the real CLI in a subprocess under a timeout and
asserts the exit code, the one line on stderr (no traceback, naming the file), that no native crash
took more than its own stage, and that nothing finished was lost or half-written data read back.

The cases are listed in CASES (ids say what each does); `dtpipe.io`'s formats are fuzzed in
FORMAT_CASES. The default suite runs the cases not marked slow; `make test` runs them all.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from dtpipe.io import RawScan, write_scan

TIMEOUT = 90  # seconds: every case, so that a hang is a failure, not a stuck suite
ROOT = os.geteuid() == 0
CAPSH = shutil.which("capsh")

LIGHT = """name: light
inputs: [scans/*]
output: out
stages:
  - type: ingest
  - type: downsample
    ratio: 0.5
"""

MESH = """name: mesh
inputs: [scans/*]
output: out
stages:
  - type: ingest
  - type: register
  - type: mesh
    depth: 6
  - type: export
    formats: [ply]
"""


@dataclass
class Project:
    """A folder with scans/, a pipeline and its own cache; `dtpipe(...)` runs the CLI there."""

    root: Path
    env: dict[str, str] = field(default_factory=dict)

    @property
    def cache(self) -> Path:
        return self.root / "cache"

    @property
    def out(self) -> Path:
        return self.root / "out"

    def dtpipe(
        self, *args: str, unprivileged: bool = False, timeout: float = TIMEOUT
    ) -> subprocess.CompletedProcess:
        cmd = [sys.executable, "-m", "dtpipe", *args]
        if unprivileged and ROOT:  # root reads anything: drop the capabilities that let it
            cmd = [CAPSH, "--drop=cap_dac_override,cap_dac_read_search", "--", "-c", 'exec "$0" "$@"', *cmd]
        env = {**os.environ, "DTPIPE_CACHE": str(self.cache), "COLUMNS": "200", **self.env}
        env.pop("DTPIPE_DEBUG", None)
        return subprocess.run(cmd, cwd=self.root, env=env, capture_output=True, text=True, timeout=timeout,
                              errors="backslashreplace")  # fmt: skip


def good_points(n: int = 2000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(0, 1, (n, 3)) * [4.0, 3.0, 2.0]


def scan(points: np.ndarray, name: str = "s") -> RawScan:
    n = len(points)
    return RawScan(points, np.arange(n, dtype=np.float32) % 255, None, None, name, None)


def project(tmp: Path, pipeline: str = LIGHT, n: int = 2000) -> Project:
    (tmp / "scans").mkdir(parents=True, exist_ok=True)
    write_scan(tmp / "scans" / "good.ply", scan(good_points(n)))
    (tmp / "p.yaml").write_text(pipeline)
    return Project(tmp)


def assert_one_line(r: subprocess.CompletedProcess, code: int, *needles: str) -> str:
    """The run exited `code` with one line on stderr holding every needle, and no traceback."""
    assert r.returncode >= 0, f"killed by signal {-r.returncode}: {r.stderr[-2000:]}"
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    assert "internal error" not in r.stderr, r.stderr
    assert r.returncode == code, (r.returncode, r.stdout[-2000:], r.stderr[-2000:])
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    if code == 0:
        assert not lines, r.stderr[-2000:]  # a run that went well says nothing on stderr
        return ""
    assert len(lines) == 1, r.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


def no_temporaries(*folders: Path) -> None:
    """No temporary of a finished (or failed) process is left behind to be mistaken for data."""
    for f in folders:
        if f.exists():
            left = [p for p in f.rglob("*") if ".dtpipe-" in p.name]
            assert not left, left


def summary(p: Project) -> dict:
    return json.loads((p.out / "summary.json").read_text())


# ---------------------------------------------------------------------------- scan file formats


def _ascii_ply(points: np.ndarray) -> bytes:
    head = f"ply\nformat ascii 1.0\nelement vertex {len(points)}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    return (head + "\n".join(f"{x:.4f} {y:.4f} {z:.4f}" for x, y, z in points) + "\n").encode()


def _writer(suffix: str, **options) -> Callable[[Path], None]:
    def write(path: Path) -> None:
        write_scan(path, scan(good_points(600)), **options)

    return write


FORMATS: dict[str, tuple[str, Callable[[Path], None]]] = {
    "ply": (".ply", _writer(".ply")),
    "ply-ascii": (".ply", lambda p: p.write_bytes(_ascii_ply(good_points(600)))),
    "pcd-ascii": (".pcd", _writer(".pcd", data="ascii")),
    "pcd-binary": (".pcd", _writer(".pcd", data="binary")),
    "pcd-compressed": (".pcd", _writer(".pcd", data="binary_compressed")),
    "xyz": (".xyz", _writer(".xyz")),
    "csv": (".csv", _writer(".csv")),
    "pts": (".pts", _writer(".pts")),
    "txt": (".txt", _writer(".txt")),
    "las": (".las", _writer(".las")),
    "laz": (".laz", _writer(".laz")),
    "e57": (".e57", _writer(".e57")),
}
TEXT = {"xyz", "csv", "pts", "txt", "ply-ascii", "pcd-ascii"}


def _header_end(data: bytes, fmt: str) -> int:
    """Where the header of a file of `fmt` ends (a guess good enough to cut there)."""
    for mark in (b"end_header\n", b"DATA ascii\n", b"DATA binary\n", b"DATA binary_compressed\n"):
        i = data.find(mark)
        if i >= 0:
            return i + len(mark)
    if fmt in ("las", "laz"):
        return int.from_bytes(data[96:100], "little")  # offset to point data
    return min(len(data) // 4, 1024)


def _damage(kind: str, data: bytes, fmt: str, seed: int) -> bytes:
    rng = np.random.default_rng(seed)
    if kind == "empty":
        return b""
    if kind == "random":
        return rng.bytes(4096)
    if kind == "half":
        return data[: len(data) // 2]
    if kind == "header-only":
        return data[: _header_end(data, fmt)]
    if kind == "first-10-bytes":
        return data[:10]
    if kind.startswith("header-flips"):
        out = bytearray(data)
        end = max(_header_end(data, fmt), 16)
        for i in rng.integers(0, min(end, len(out)), 8):
            out[i] = int(rng.integers(0, 256))
        return bytes(out)
    if kind == "data-flips":
        out = bytearray(data)
        start = _header_end(data, fmt)
        for i in rng.integers(start, len(out), 32):
            out[i] = int(rng.integers(0, 256))
        return bytes(out)
    raise ValueError(kind)


# Damage that must always be refused; the others may happen to leave a readable file.
ALWAYS_BAD = {"empty", "random", "first-10-bytes"}
DAMAGE = ["empty", "random", "half", "header-only", "first-10-bytes", "header-flips-1", "header-flips-2",
          "header-flips-3", "data-flips"]  # fmt: skip
FAST_DAMAGE = {"random"}

FORMAT_CASES = [
    pytest.param(fmt, kind, id=f"{fmt}-{kind}", marks=() if kind in FAST_DAMAGE else pytest.mark.slow)
    for fmt in FORMATS
    for kind in DAMAGE
]


@pytest.mark.parametrize(("fmt", "kind"), FORMAT_CASES)
def test_a_damaged_scan_file_is_refused_by_name_or_read(tmp_path, fmt, kind):
    suffix, write = FORMATS[fmt]
    p = project(tmp_path)
    good = tmp_path / f"ref{suffix}"
    write(good)
    bad = tmp_path / "scans" / f"bad{suffix}"
    bad.write_bytes(_damage(kind, good.read_bytes(), fmt, seed=DAMAGE.index(kind)))
    r = p.dtpipe("run", "p.yaml")
    may_pass = kind not in ALWAYS_BAD and (kind != "half" or fmt in TEXT)
    if r.returncode == 0 and may_pass:
        assert summary(p)["status"] == "ok"
    else:
        line = assert_one_line(r, 2, f"bad{suffix}")
        assert "stage 'ingest'" in line or "scans/bad" in line
        if (p.out / "summary.json").exists():
            assert summary(p)["status"] == "failed"
    no_temporaries(p.out, p.cache)


# ---------------------------------------------------------------------------- the other cases


@dataclass(frozen=True)
class Case:
    """`run(tmp)` sets a project up, runs the CLI and asserts; `slow` keeps it out of the quick suite."""

    id: str
    run: Callable[[Path], None]
    slow: bool = False
    needs: str | None = None  # "mount" or "capsh": skipped where this machine cannot


CASES: list[Case] = []


def case(id: str, *, slow: bool = False, needs: str | None = None):
    def add(fn: Callable[[Path], None]) -> Callable[[Path], None]:
        CASES.append(Case(id, fn, slow, needs))
        return fn

    return add


def _refused(tmp: Path, content: bytes, *needles: str, name: str = "bad.ply", pipeline: str = LIGHT) -> None:
    p = project(tmp, pipeline)
    (tmp / "scans" / name).write_bytes(content)
    assert_one_line(p.dtpipe("run", "p.yaml"), 2, *needles)


# -- scan files: what the fuzzing does not reach


@case("ply-negative-vertex-count")
def _(tmp):
    _refused(tmp, b"ply\nformat ascii 1.0\nelement vertex -5\nproperty float x\nproperty float y\n"
                  b"property float z\nend_header\n", "bad.ply", "element vertex -5")  # fmt: skip


@case("ply-vertex-count-far-past-the-file")
def _(tmp):
    _refused(tmp, b"ply\nformat binary_little_endian 1.0\nelement vertex 1000000000000\nproperty float x\n"
                  b"property float y\nproperty float z\nend_header\n" + bytes(120), "bad.ply")  # fmt: skip


@case("ply-without-coordinates")
def _(tmp):
    _refused(
        tmp,
        b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float a\nend_header\n1\n2\n",
        "bad.ply",
        "x, y, z",
    )


@case("pcd-points-field-past-the-data")
def _(tmp):
    _refused(tmp, b"VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 99999999\nHEIGHT 1\n"
                  b"POINTS 99999999\nDATA binary\n" + bytes(48), "bad.pcd", name="bad.pcd")  # fmt: skip


@case("xyz-words-not-numbers")
def _(tmp):
    _refused(tmp, b"one two three\nfour five six\n", "bad.xyz", name="bad.xyz")


@case("a-scan-of-nan-only")
def _(tmp):
    p = project(tmp)
    write_scan(tmp / "scans" / "nan.ply", scan(np.full((50, 3), np.nan)))
    assert_one_line(p.dtpipe("run", "p.yaml"), 2, "nan.ply")


@case("a-file-of-another-format-under-a-scan-suffix")
def _(tmp):
    write_scan(tmp / "x.ply", scan(good_points(100)))
    _refused(tmp, (tmp / "x.ply").read_bytes(), "bad.las", name="bad.las")


@case("an-unknown-suffix")
def _(tmp):
    _refused(tmp, b"1 2 3\n", "bad.obj", name="bad.obj")


@case("5000-identical-points-reach-mesh", slow=True)
def _(tmp):
    p = project(tmp, MESH)
    (tmp / "scans" / "good.ply").unlink()
    write_scan(tmp / "scans" / "same.ply", scan(np.ones((5000, 3))))
    line = assert_one_line(p.dtpipe("run", "p.yaml"), 2, "stage 'mesh'", "within")
    assert "points lie" in line
    assert summary(p)["status"] == "failed"  # the run said so: no segfault


@case("a-single-point-through-the-mesh-pipeline", slow=True)
def _(tmp):
    p = project(tmp, MESH)
    (tmp / "scans" / "good.ply").unlink()
    write_scan(tmp / "scans" / "one.ply", scan(np.ones((1, 3))))
    assert_one_line(p.dtpipe("run", "p.yaml"), 2, "stage '")


@case("collinear-points-through-the-mesh-pipeline", slow=True)
def _(tmp):
    p = project(tmp, MESH)
    (tmp / "scans" / "good.ply").unlink()
    t = np.linspace(0, 1, 3000)
    write_scan(tmp / "scans" / "line.ply", scan(np.c_[t, 2 * t, 3 * t]))
    r = p.dtpipe("run", "p.yaml")
    assert_one_line(r, r.returncode if r.returncode in (0, 2) else 2, "stage '")


def _workshop(tmp: Path, points: np.ndarray) -> subprocess.CompletedProcess:
    from conftest import REPO

    p = project(tmp, (REPO / "pipelines" / "workshop.yaml").read_text())
    (tmp / "scans" / "good.ply").unlink()
    write_scan(tmp / "scans" / "s.ply", scan(points))
    return p.dtpipe("run", "p.yaml", "--input", "scans/*", timeout=300)


@case("collinear-points-through-the-workshop-pipeline", slow=True)
def _(tmp):
    t = np.random.default_rng(0).random(5000)  # on one ray from the scanner: its depth maps had 1e12 cells
    r = _workshop(tmp, np.c_[t, 2 * t, 3 * t])
    assert_one_line(r, r.returncode if r.returncode in (0, 2) else 2, "stage '")


@case("identical-points-through-the-workshop-pipeline", slow=True)
def _(tmp):
    assert_one_line(_workshop(tmp, np.ones((5000, 3))), 2, "stage '")


@case("a-flat-patch-through-the-workshop-pipeline", slow=True)
def _(tmp):
    rng = np.random.default_rng(0)
    r = _workshop(tmp, np.c_[rng.random((5000, 2)) * 3, np.zeros(5000)])
    assert_one_line(r, r.returncode if r.returncode in (0, 2) else 2, "stage '")


# -- special files among the inputs


@case("a-fifo-matched-by-the-glob")
def _(tmp):
    p = project(tmp)
    os.mkfifo(tmp / "scans" / "pipe.ply")
    assert_one_line(p.dtpipe("run", "p.yaml", timeout=30), 2, "scans/pipe.ply", "FIFO")


@case("a-symlink-to-dev-zero-matched-by-the-glob")
def _(tmp):
    p = project(tmp)
    (tmp / "scans" / "zero.ply").symlink_to("/dev/zero")
    assert_one_line(p.dtpipe("run", "p.yaml", timeout=30), 2, "scans/zero.ply", "character device")


@case("input-dev-zero")
def _(tmp):
    p = project(tmp)
    assert_one_line(p.dtpipe("run", "p.yaml", "--input", "/dev/zero", timeout=30), 2, "/dev/zero", "device")


@case("a-dangling-symlink-matched-by-the-glob")
def _(tmp):
    p = project(tmp)
    (tmp / "scans" / "gone.ply").symlink_to(tmp / "nowhere.ply")
    assert_one_line(p.dtpipe("run", "p.yaml"), 2, "scans/gone.ply", "dangling")


@case("a-folder-named-like-a-scan")
def _(tmp):
    p = project(tmp)
    (tmp / "scans" / "dir.ply").mkdir()
    assert_one_line(p.dtpipe("run", "p.yaml", "--input", "scans/dir.ply"), 2, "is a folder")


@case("a-glob-that-matches-nothing")
def _(tmp):
    p = project(tmp)
    assert_one_line(p.dtpipe("run", "p.yaml", "--input", "scans/*.e57"), 2, "matches no file")


@case("a-scan-file-name-that-is-not-utf8")
def _(tmp):
    p = project(tmp)
    raw = os.fsencode(tmp / "scans") + b"/b\xff.ply"
    shutil.copy(tmp / "scans" / "good.ply", raw)
    r = p.dtpipe("run", "p.yaml")
    assert_one_line(r, 2, "b\\xff.ply", "UTF-8")


@case("an-unreadable-scan", needs="capsh")
def _(tmp):
    p = project(tmp)
    (tmp / "scans" / "good.ply").chmod(0)
    assert_one_line(p.dtpipe("run", "p.yaml", unprivileged=True), 2, "good.ply", "ermission")


# -- the pipeline file


def _pipeline(tmp: Path, text: str | bytes, *needles: str, timeout: float = 30) -> None:
    p = project(tmp)
    (tmp / "p.yaml").write_bytes(text if isinstance(text, bytes) else text.encode())
    t0 = time.perf_counter()
    assert_one_line(p.dtpipe("run", "p.yaml", timeout=timeout), 2, *needles)
    assert time.perf_counter() - t0 < timeout


BOMB = (
    "name: x\n"
    + "\n".join(
        f"l{i}: &l{i} [" + ",".join([f"*l{i - 1}"] * 9 if i else ['"lol"'] * 9) + "]" for i in range(9)
    )
    + "\ninputs: [scans/*]\nstages: [{type: ingest}]\n"
)


@case("yaml-alias-bomb")
def _(tmp):
    assert len(BOMB) < 600
    _pipeline(tmp, BOMB, "p.yaml", "aliases expand", timeout=20)


@case("yaml-recursive-alias")
def _(tmp):
    _pipeline(tmp, "name: &a [*a]\n", "p.yaml", "recursive alias")


@case("yaml-python-tag")
def _(tmp):
    _pipeline(tmp, "name: !!python/object/apply:os.system ['echo pwned']\n", "p.yaml", "not valid YAML")


@case("yaml-a-list-not-a-mapping")
def _(tmp):
    _pipeline(tmp, "- a\n- b\n", "p.yaml", "expected a mapping")


@case("yaml-binary-garbage")
def _(tmp):
    _pipeline(tmp, np.random.default_rng(1).bytes(3000), "p.yaml")


@case("yaml-nested-ten-thousand-deep")
def _(tmp):
    _pipeline(tmp, "name: " + "[" * 10000 + "]" * 10000 + "\n", "p.yaml")


@case("yaml-two-megabytes")
def _(tmp):
    _pipeline(tmp, "name: x\n" + "#" * (2 << 20) + "\n", "p.yaml", "bytes")


@case("yaml-not-utf8")
def _(tmp):
    _pipeline(tmp, b"name: caf\xe9\ninputs: [scans/*]\n", "p.yaml", "UTF-8")


@case("yaml-duplicate-key")
def _(tmp):
    _pipeline(tmp, LIGHT.replace("ratio: 0.5", "ratio: 0.5\n    ratio: 0.2"), "p.yaml:8", "appears twice")


@case("yaml-unknown-stage")
def _(tmp):
    _pipeline(tmp, LIGHT.replace("type: downsample", "type: downsampel"), "p.yaml:6", "downsample")


@case("yaml-a-parameter-of-the-wrong-type")
def _(tmp):
    _pipeline(tmp, LIGHT.replace("ratio: 0.5", "ratio: [1, 2]"), "p.yaml:7", "ratio")


@case("pipeline-is-a-fifo")
def _(tmp):
    p = project(tmp)
    os.mkfifo(tmp / "fifo.yaml")
    assert_one_line(p.dtpipe("run", "fifo.yaml", timeout=20), 2, "fifo.yaml", "FIFO")


@case("pipeline-is-dev-zero")
def _(tmp):
    p = project(tmp)
    assert_one_line(p.dtpipe("run", "/dev/zero", timeout=20), 2, "/dev/zero")


@case("pipeline-is-a-folder")
def _(tmp):
    p = project(tmp)
    assert_one_line(p.dtpipe("run", "scans"), 2, "scans", "folder")


@case("an-override-alias-bomb")
def _(tmp):
    p = project(tmp)
    assert_one_line(p.dtpipe("run", "p.yaml", "--set", "downsample.ratio=&a [*a]"), 2, "recursive alias")


@case("export-name-leading-out-of-the-output-folder")
def _(tmp):
    p = project(tmp, MESH)
    assert_one_line(
        p.dtpipe("run", "p.yaml", "--set", "export.name=../../escape"), 2, "export.name", "plain name"
    )
    assert not (tmp.parent / "escape.ply").exists()


# -- model weights

COMPLETE = LIGHT + "  - type: complete\n    inputs: [ingest]\n    model: models/m.safetensors\n"


def _model(tmp: Path, weights: bytes | None = None, desc: dict | str | None = None) -> Project:
    from dtpipe.completion.shipped import SHIPPED

    p = project(tmp, COMPLETE)
    (tmp / "models").mkdir()
    shutil.copy(SHIPPED.with_suffix(".safetensors"), tmp / "models" / "m.safetensors")
    shutil.copy(SHIPPED.with_suffix(".json"), tmp / "models" / "m.json")
    if weights is not None:
        (tmp / "models" / "m.safetensors").write_bytes(weights)
    if desc is not None:
        (tmp / "models" / "m.json").write_text(desc if isinstance(desc, str) else json.dumps(desc))
    return p


def _shipped_desc() -> dict:
    from dtpipe.completion.shipped import SHIPPED

    return json.loads(SHIPPED.with_suffix(".json").read_text())


def _resigned(weights: bytes) -> dict:
    import hashlib

    return {**_shipped_desc(), "weights_sha256": hashlib.sha256(weights).hexdigest()}


@case("weights-truncated", slow=True)
def _(tmp):
    p = _model(tmp)
    data = (tmp / "models" / "m.safetensors").read_bytes()[:5000]
    (tmp / "models" / "m.safetensors").write_bytes(data)
    (tmp / "models" / "m.json").write_text(json.dumps(_resigned(data)))  # as if the description matched
    assert_one_line(p.dtpipe("run", "p.yaml"), 2, "m.safetensors", "safetensors")


@case("weights-random-bytes", slow=True)
def _(tmp):
    data = np.random.default_rng(2).bytes(4096)
    p = _model(tmp, data, _resigned(data))
    assert_one_line(p.dtpipe("run", "p.yaml"), 2, "m.safetensors")


@case("weights-not-matching-their-description", slow=True)
def _(tmp):
    p = _model(tmp, np.random.default_rng(3).bytes(4096))
    assert_one_line(p.dtpipe("run", "p.yaml"), 2, "m.safetensors", "SHA-256")


@case("model-json-asks-for-481e9-parameters", slow=True)
def _(tmp):
    doc = _shipped_desc()
    doc["model"] = {**doc["model"], "width": 6_000_000, "heads": 6}
    p = _model(tmp, desc=doc)
    line = assert_one_line(p.dtpipe("run", "p.yaml"), 2, "m.json", "values")
    assert "device" not in line


@case("model-json-garbage", slow=True)
def _(tmp):
    p = _model(tmp, desc="{not json")
    assert_one_line(p.dtpipe("run", "p.yaml"), 2, "m.json", "not JSON")


@case("model-json-a-list", slow=True)
def _(tmp):
    p = _model(tmp, desc="[1, 2]")
    assert_one_line(p.dtpipe("run", "p.yaml"), 2, "m.json")


@case("model-json-missing", slow=True)
def _(tmp):
    p = _model(tmp)
    (tmp / "models" / "m.json").unlink()
    assert_one_line(p.dtpipe("run", "p.yaml"), 2, "m.json")


# -- the equipment classifier

SEGMENT = """name: seg
inputs: [scans/*]
output: out
stages:
  - type: ingest
  - type: register
  - type: segment
    cluster_eps: 0.6
    min_object_points: 50
    classifier: models/c.json
"""


def _classifier(tmp: Path, text: str | None = None, edit=None) -> Project:
    from dtpipe.stages._classes import SHIPPED

    p = project(tmp, SEGMENT)
    (tmp / "models").mkdir()
    doc = json.loads(SHIPPED.read_text())
    if edit is not None:
        edit(doc)
    (tmp / "models" / "c.json").write_text(text if text is not None else json.dumps(doc))
    return p


@case("classifier-as-shipped-classes-the-object")
def _(tmp):
    p = _classifier(tmp)
    assert_one_line(p.dtpipe("run", "p.yaml"), 0)


@case("classifier-json-garbage")
def _(tmp):
    p = _classifier(tmp, "{not json")
    assert_one_line(p.dtpipe("run", "p.yaml"), 2, "c.json", "not a dtpipe classifier")


@case("classifier-json-nested-100k-deep", slow=True)
def _(tmp):
    p = _classifier(tmp, "[" * 100_000 + "]" * 100_000)
    assert_one_line(p.dtpipe("run", "p.yaml"), 2, "c.json", "not a dtpipe classifier")


@case("classifier-weights-nan")
def _(tmp):
    p = _classifier(tmp, edit=lambda d: d["members"][0][0]["b"].__setitem__(0, float("nan")))
    assert_one_line(p.dtpipe("run", "p.yaml"), 2, "c.json", "not finite")


@case("classifier-layers-of-the-wrong-shape", slow=True)
def _(tmp):
    p = _classifier(tmp, edit=lambda d: d["members"][0][1]["w"].pop())
    assert_one_line(p.dtpipe("run", "p.yaml"), 2, "c.json", "not a dtpipe classifier")


@case("classifier-file-of-65-mib", slow=True)
def _(tmp):
    p = _classifier(tmp, " " * (65 << 20))
    assert_one_line(p.dtpipe("run", "p.yaml"), 2, "c.json", "bytes, over")


# -- the cache and the output folder, tampered


def _ran(p: Project) -> dict[str, str]:
    return {s["tag"]: s["status"] for s in summary(p)["stages"]}


def _entry(p: Project, stage: str) -> Path:
    return next((p.cache / "entries" / stage).iterdir())


def _points(p: Project) -> np.ndarray:
    from dtpipe.cache import Cache

    store = Cache(p.cache)
    s = summary(p)["stages"][-1]
    return np.asarray(store.load(store.lookup(s["type"], s["key"])).items[0].points)


@case("cache-a-byte-flipped-in-an-array")
def _(tmp):
    p = project(tmp)
    assert_one_line(p.dtpipe("run", "p.yaml"), 0)
    clean = _points(p)
    blob = next(_entry(p, "ingest").glob("b*.npy"))
    data = bytearray(blob.read_bytes())
    data[-7] ^= 0x10
    blob.write_bytes(bytes(data))
    assert_one_line(p.dtpipe("run", "p.yaml", "--force", "downsample"), 0)
    assert _ran(p) == {"ingest": "run", "downsample": "run"}
    np.testing.assert_array_equal(_points(p), clean)


@case("cache-an-array-truncated")
def _(tmp):
    p = project(tmp)
    p.dtpipe("run", "p.yaml")
    clean = _points(p)
    blob = next(_entry(p, "ingest").glob("b*.npy"))
    blob.write_bytes(blob.read_bytes()[:100])
    assert_one_line(p.dtpipe("run", "p.yaml", "--set", "downsample.seed=0", "--force", "downsample"), 0)
    np.testing.assert_array_equal(_points(p), clean)


@case("cache-status-json-garbage")
def _(tmp):
    p = project(tmp)
    p.dtpipe("run", "p.yaml")
    (_entry(p, "ingest") / "status.json").write_text("{garbage")
    assert_one_line(p.dtpipe("run", "p.yaml"), 0)
    assert _ran(p)["ingest"] == "run"


@case("cache-status-json-of-the-wrong-shape")
def _(tmp):
    p = project(tmp)
    p.dtpipe("run", "p.yaml")
    status = _entry(p, "ingest") / "status.json"
    doc = json.loads(status.read_text())
    status.write_text(json.dumps({**doc, "counts": 5, "seconds": "slow"}))
    assert_one_line(p.dtpipe("run", "p.yaml"), 0)
    assert _ran(p)["ingest"] == "run"


@case("cache-status-json-a-list")
def _(tmp):
    p = project(tmp)
    p.dtpipe("run", "p.yaml")
    (_entry(p, "downsample") / "status.json").write_text("[1, 2, 3]")
    assert_one_line(p.dtpipe("run", "p.yaml"), 0)
    assert _ran(p) == {"ingest": "cached", "downsample": "run"}


@case("cache-artifact-json-garbage")
def _(tmp):
    p = project(tmp)
    p.dtpipe("run", "p.yaml")
    clean = _points(p)
    art = _entry(p, "ingest") / "artifact.json"
    art.write_bytes(b"{" + art.read_bytes()[1:-1].replace(b'"', b"'") + b"}")
    assert_one_line(p.dtpipe("run", "p.yaml", "--force", "downsample"), 0)
    np.testing.assert_array_equal(_points(p), clean)


@case("cache-a-blob-path-out-of-its-entry", slow=True)
def _(tmp):
    p = project(tmp)
    p.dtpipe("run", "p.yaml")
    clean = _points(p)
    (tmp / "secret.npy").write_bytes(b"\x93NUMPY not yours")
    art = _entry(p, "ingest") / "artifact.json"
    doc = json.loads(art.read_text())
    first = next(iter(doc["blobs"]))
    doc["blobs"][first]["file"] = "../../../../secret.npy"
    art.write_text(json.dumps(doc))
    assert_one_line(p.dtpipe("run", "p.yaml", "--force", "downsample"), 0)
    np.testing.assert_array_equal(_points(p), clean)


@case("cache-key-json-garbage-then-verify-and-gc")
def _(tmp):
    p = project(tmp)
    p.dtpipe("run", "p.yaml")
    key = _entry(p, "ingest") / "key.json"
    key.write_text("]" * len(key.read_bytes()))  # same size: only its digest tells
    r = p.dtpipe("cache", "verify")
    assert r.returncode == 1 and "corrupt" in r.stdout and "Traceback" not in r.stderr
    assert_one_line(p.dtpipe("cache", "gc", "--keep-last", "1"), 0)
    assert_one_line(p.dtpipe("run", "p.yaml"), 0)


@case("cache-runs-json-of-the-wrong-shape", slow=True)
def _(tmp):
    p = project(tmp)
    p.dtpipe("run", "p.yaml")
    for i, text in enumerate(['{"time": "now"}', "[]", '{"time": 1, "keys": 7}', "garbage"]):
        (p.cache / "runs" / f"bad{i}.json").write_text(text)
    assert_one_line(p.dtpipe("cache", "gc", "--keep-last", "1"), 0)
    assert_one_line(p.dtpipe("cache", "ls"), 0)
    assert_one_line(p.dtpipe("run", "p.yaml"), 0)
    assert set(_ran(p).values()) == {"cached"}


@case("cache-hash-memo-garbage")
def _(tmp):
    p = project(tmp)
    p.dtpipe("run", "p.yaml")
    for f in (p.cache / "hashes").iterdir():
        f.write_text('{"stamp": 5, "sha256": 0}')
    assert_one_line(p.dtpipe("run", "p.yaml"), 0)
    assert set(_ran(p).values()) == {"cached"}


@case("cache-root-is-a-file")
def _(tmp):
    p = project(tmp)
    p.cache.write_text("not a folder")
    assert_one_line(p.dtpipe("run", "p.yaml"), 2, str(p.cache))


@case("output-summary-json-a-list", slow=True)
def _(tmp):
    p = project(tmp)
    p.dtpipe("run", "p.yaml")
    (p.out / "summary.json").write_text("[1, 2]")
    assert_one_line(p.dtpipe("run", "p.yaml"), 0)
    assert_one_line(p.dtpipe("run", "p.yaml", "--dry-run"), 0)


@case("output-summary-json-stages-of-the-wrong-shape")
def _(tmp):
    p = project(tmp)
    p.dtpipe("run", "p.yaml")
    (p.out / "summary.json").write_text(json.dumps({"stages": [1, {"tag": 2}], "outputs": {"a": 1}}))
    assert_one_line(p.dtpipe("run", "p.yaml", "--set", "downsample.ratio=0.4"), 0)


@case("output-is-a-file")
def _(tmp):
    p = project(tmp)
    p.out.write_text("a file")
    assert_one_line(p.dtpipe("run", "p.yaml"), 2, "out")


@case("a-users-old-dot-tmp-file-in-the-output-survives")
def _(tmp):
    p = project(tmp)
    p.out.mkdir()
    mine = p.out / ".draft.tmp"
    mine.write_text("mine")
    old = time.time() - 7200
    os.utime(mine, (old, old))
    assert_one_line(p.dtpipe("run", "p.yaml"), 0)
    assert mine.read_text() == "mine"


# -- disks: read-only, full, not ours


@pytest.fixture
def mounts():
    made: list[Path] = []
    yield made
    for m in reversed(made):
        subprocess.run(["umount", "-l", str(m)], capture_output=True)


def _readonly(where: Path, mounts: list) -> Path:
    """`where` (made if missing) bind-mounted read-only onto itself."""
    where.mkdir(parents=True, exist_ok=True)
    for opts in (["--bind", str(where), str(where)], ["-o", "remount,bind,ro", str(where)]):
        r = subprocess.run(["mount", *opts], capture_output=True)
        if r.returncode:
            pytest.skip(f"cannot mount here: {r.stderr.decode().strip()}")
        if opts[0] == "--bind":
            mounts.append(where)
    return where


def _tmpfs(tmp: Path, name: str, size: str, mounts: list) -> Path:
    where = tmp / name
    where.mkdir()
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], capture_output=True
    )
    if r.returncode:
        pytest.skip(f"cannot mount here: {r.stderr.decode().strip()}")
    mounts.append(where)
    return where


DISKS = ["output-read-only", "cache-read-only", "output-disk-full", "cache-disk-full", "cache-partly-read-only",
         "output-permission-denied", "cache-permission-denied"]  # fmt: skip


@pytest.mark.parametrize("which", DISKS)
def test_disks(tmp_path, mounts, which):
    p = project(tmp_path, n=60_000)
    if which == "output-read-only":
        (tmp_path / "ro" / "x").mkdir(parents=True)
        _readonly(tmp_path / "ro", mounts)
        assert_one_line(
            p.dtpipe("run", "p.yaml", "--output", "ro/x/out"), 2, "ro/x/out", "Read-only", "--output"
        )
    elif which == "cache-read-only":
        (tmp_path / "ro" / "x").mkdir(parents=True)
        ro = _readonly(tmp_path / "ro", mounts)
        assert_one_line(
            p.dtpipe("run", "p.yaml", "--cache", str(ro / "x")), 2, "ro/x", "Read-only", "--cache"
        )
    elif which == "output-disk-full":
        _tmpfs(tmp_path, "full", "600k", mounts)
        line = assert_one_line(p.dtpipe("run", "p.yaml", "--output", "full/out"), 2, "full/out", "No space")
        assert "free space" in line
        # what finished is in the cache: a run with room takes it from there
        assert_one_line(p.dtpipe("run", "p.yaml"), 0)
        assert set(_ran(p).values()) == {"cached"}
    elif which == "cache-disk-full":
        full = _tmpfs(tmp_path, "full", "1m", mounts)
        p.env["DTPIPE_CACHE"] = str(full / "cache")
        assert_one_line(p.dtpipe("run", "p.yaml"), 2, "full/cache", "No space")
        no_temporaries(full)
        assert summary(p)["status"] == "failed"
    elif which == "cache-partly-read-only":
        p.dtpipe("run", "p.yaml", "--set", "downsample.ratio=0.4")
        _readonly(p.cache / "entries" / "downsample", mounts)  # another user's part of a shared cache
        assert_one_line(p.dtpipe("run", "p.yaml"), 2, "entries/downsample", "Read-only")
    else:
        if not (CAPSH or not ROOT):
            pytest.skip("root without capsh reads and writes anything")
        target = tmp_path / "locked"
        target.mkdir()
        target.chmod(0o555)
        if which == "output-permission-denied":
            r = p.dtpipe("run", "p.yaml", "--output", "locked/out", unprivileged=True)
            assert_one_line(r, 2, "locked/out", "ermission")
        else:
            r = p.dtpipe("run", "p.yaml", "--cache", "locked/cache", unprivileged=True)
            assert_one_line(r, 2, "locked/cache")


# -- kills


def _wait_for(path: Path, proc: subprocess.Popen, limit: float = 60) -> None:
    deadline = time.time() + limit
    while not path.exists():
        assert proc.poll() is None, proc.communicate()
        assert time.time() < deadline, "never got there"
        time.sleep(0.05)


TOY = """name: toy
inputs: [scans/*.txt]
output: out
stages:
  - type: toy_source
  - type: toy_merge
  - type: toy_shift
  - type: toy_slow
  - type: toy_sample
"""


KILLS = ["in-the-slow-stage", "right-after-it", "while-the-record-closes"]


@pytest.mark.slow
@pytest.mark.parametrize("when", KILLS)
def test_kill_9_then_a_run_finishes_with_the_same_result(tmp_path, toy, when):
    (tmp_path / "scans").mkdir()
    (tmp_path / "scans" / "a.txt").write_text("\n".join(f"{i} {i * 2} {i * 3}" for i in range(200)))
    (tmp_path / "p.yaml").write_text(TOY)
    p = Project(tmp_path)
    assert_one_line(p.dtpipe("run", "p.yaml", "--output", "ref"), 0)
    ref = json.loads((tmp_path / "ref" / "summary.json").read_text())
    shutil.rmtree(p.cache)
    flag = tmp_path / "flag"
    pause = {"in-the-slow-stage": "30", "right-after-it": "0.3", "while-the-record-closes": "0.0"}[when]
    env = {
        **os.environ,
        "DTPIPE_CACHE": str(p.cache),
        "DTPIPE_TEST_SIGNAL": str(flag),
        "DTPIPE_TEST_PAUSE": pause,
    }
    proc = subprocess.Popen([sys.executable, "-m", "dtpipe", "run", "p.yaml", "--quiet"], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
    _wait_for(flag, proc)
    time.sleep({"in-the-slow-stage": 0.2, "right-after-it": 0.4, "while-the-record-closes": 0.05}[when])
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert_one_line(p.dtpipe("run", "p.yaml"), 0)
    again = summary(p)
    assert [s["key"] for s in again["stages"]] == [s["key"] for s in ref["stages"]]
    from dtpipe.cache import Cache

    store = Cache(p.cache)
    assert all(store.verify(e) is None for e in store.entries())
    no_temporaries(p.out)


@pytest.mark.slow
def test_kill_9_of_a_batch_then_a_rerun_finishes_it(tmp_path, toy):
    for i in range(3):
        (tmp_path / "archive" / f"site_{i}").mkdir(parents=True)
        (tmp_path / "archive" / f"site_{i}" / "a.txt").write_text("\n".join(f"{i} {j} 1" for j in range(50)))
    (tmp_path / "p.yaml").write_text(TOY)
    flag = tmp_path / "flag"
    env = {**os.environ, "DTPIPE_CACHE": str(tmp_path / "cache"), "DTPIPE_TEST_SIGNAL": str(flag),
           "DTPIPE_TEST_PAUSE": "30"}  # fmt: skip
    proc = subprocess.Popen([sys.executable, "-m", "dtpipe", "batch", "archive", "-p", "p.yaml", "-o", "twins"],
                            cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True)  # fmt: skip
    _wait_for(flag, proc)
    os.killpg(proc.pid, signal.SIGKILL)  # the batch and its worker
    proc.wait(timeout=30)
    p = Project(tmp_path)
    assert_one_line(p.dtpipe("batch", "archive", "-p", "p.yaml", "-o", "twins"), 0)
    doc = json.loads((tmp_path / "twins" / "batch.json").read_text())
    assert doc["counts"]["ok"] == 3


# -- batch


@pytest.mark.slow
def test_a_native_crash_costs_its_folder_only(tmp_path, toy):
    for i, n in enumerate((40, 777, 60)):  # site_1's scan makes toy_crash segfault
        d = tmp_path / "archive" / f"site_{i}"
        d.mkdir(parents=True)
        (d / "a.txt").write_text("\n".join(f"{j} {j} 1" for j in range(n)))
    (tmp_path / "p.yaml").write_text(
        TOY.replace("  - type: toy_slow\n", "  - type: toy_crash\n    crash_at: 777\n")
    )
    p = Project(tmp_path)
    r = p.dtpipe("batch", "archive", "-p", "p.yaml", "-o", "twins", "--retries", "0")
    assert r.returncode == 3, r.stderr
    assert "Traceback" not in r.stderr
    doc = json.loads((tmp_path / "twins" / "batch.json").read_text())
    status = {f["name"]: f["status"] for f in doc["folders"]}
    assert status == {"site_0": "ok", "site_1": "failed", "site_2": "ok"}


@pytest.mark.slow
def test_batch_goes_on_past_a_folder_with_a_name_that_is_not_utf8(tmp_path):
    from dtpipe.io import RawScan

    for name in (b"site_a", b"site_\xff"):
        d = os.fsencode(tmp_path / "archive") + b"/" + name
        os.makedirs(d)
        write_scan(os.fsdecode(d + b"/s.ply"), RawScan(good_points(500), None, None, None, "s", None))
    (tmp_path / "p.yaml").write_text(LIGHT)
    p = Project(tmp_path)
    r = p.dtpipe("batch", "archive", "-p", "p.yaml", "-o", "twins")
    assert r.returncode == 3, (r.stdout, r.stderr)
    assert "Traceback" not in r.stderr
    doc = json.loads((tmp_path / "twins" / "batch.json").read_text())
    status = {f["name"]: (f["status"], f["error"]) for f in doc["folders"]}
    assert status["site_a"] == ("ok", None)
    bad = next(v for k, v in status.items() if k != "site_a")
    assert bad[0] == "failed" and "UTF-8" in bad[1]


# The quick suite keeps one case of each kind the issue named; `make test` runs every case.
QUICK = {"ply-negative-vertex-count", "a-fifo-matched-by-the-glob", "a-symlink-to-dev-zero-matched-by-the-glob",
         "input-dev-zero", "a-scan-file-name-that-is-not-utf8", "an-unreadable-scan", "yaml-alias-bomb",
         "yaml-recursive-alias", "cache-a-byte-flipped-in-an-array", "cache-a-blob-path-out-of-its-entry",
         "cache-runs-json-of-the-wrong-shape", "output-summary-json-a-list",
         "a-users-old-dot-tmp-file-in-the-output-survives"}  # fmt: skip


@pytest.mark.skipif(ROOT and not CAPSH, reason="root without capsh reads anything")
def test_batch_goes_on_past_a_folder_with_an_unreadable_scan(tmp_path):
    for name in ("site_a", "site_b"):
        (tmp_path / "archive" / name).mkdir(parents=True)
        write_scan(tmp_path / "archive" / name / "s.ply", scan(good_points(500)))
    (tmp_path / "archive" / "site_b" / "s.ply").chmod(0)
    (tmp_path / "p.yaml").write_text(LIGHT)
    r = Project(tmp_path).dtpipe("batch", "archive", "-p", "p.yaml", "-o", "twins", unprivileged=True)
    assert r.returncode == 3 and "Traceback" not in r.stderr, (r.stdout, r.stderr)
    doc = json.loads((tmp_path / "twins" / "batch.json").read_text())
    status = {f["name"]: (f["status"], f["error"], f["exit_code"]) for f in doc["folders"]}
    assert status["site_a"] == ("ok", None, 0)
    assert status["site_b"][0] == "failed" and status["site_b"][2] == 2
    assert "site_b/s.ply" in status["site_b"][1] and "Permission denied" in status["site_b"][1]


@pytest.mark.parametrize(
    "c",
    [
        pytest.param(c, id=c.id, marks=[] if c.id in QUICK and not c.slow else [pytest.mark.slow])
        for c in CASES
    ],
)
def test_case(tmp_path, c):
    if c.needs == "capsh" and ROOT and not CAPSH:
        pytest.skip("root without capsh reads anything")
    c.run(tmp_path)


def test_the_catalogue_holds_at_least_120_cases():
    alone = [test_kill_9_of_a_batch_then_a_rerun_finishes_it, test_a_native_crash_costs_its_folder_only,
             test_batch_goes_on_past_a_folder_with_a_name_that_is_not_utf8,
             test_batch_goes_on_past_a_folder_with_an_unreadable_scan]  # fmt: skip
    n = len(FORMAT_CASES) + len(CASES) + len(DISKS) + len(KILLS) + len(alone)
    assert n >= 120, n

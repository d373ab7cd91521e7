"""Independent validators the tests run on what dtpipe writes (installed by scripts/setup.sh)."""

from __future__ import annotations

import json
import shutil
import subprocess
import tempfile
from pathlib import Path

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

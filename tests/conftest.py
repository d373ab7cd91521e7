"""Shared fixtures: an isolated cache, the toy-stage plugin, and the shared data folder."""

from __future__ import annotations

import os
import shutil
import sys
import textwrap
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
SHARED_DATA = REPO.parent / "shared" / "data"


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path, monkeypatch):
    """Every test gets its own cache folder (via $DTPIPE_CACHE)."""
    monkeypatch.setenv("DTPIPE_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("DTPIPE_DEBUG", raising=False)


@pytest.fixture(scope="session")
def plugin_site(tmp_path_factory) -> Path:
    """A folder that, on sys.path, makes tests/toy_stages.py an installed `dtpipe.stages` plugin."""
    from toy_stages import STAGES

    site = tmp_path_factory.mktemp("site")
    shutil.copy(HERE / "toy_stages.py", site / "dtpipe_toy_stages.py")
    info = site / "dtpipe_toy-0.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: dtpipe-toy\nVersion: 0.0\n")
    eps = "\n".join(f"toy_{s} = dtpipe_toy_stages:{s}" for s in STAGES)
    (info / "entry_points.txt").write_text(f"[dtpipe.stages]\n{eps}\n")
    return site


def _clear_registry():
    from dtpipe import registry

    registry._plugins.cache_clear()
    registry.get.cache_clear()


@pytest.fixture
def toy(plugin_site, monkeypatch):
    """Toy stages available in this process and in subprocesses (via PYTHONPATH)."""
    monkeypatch.syspath_prepend(str(plugin_site))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(plugin_site), os.environ.get("PYTHONPATH", "")]))
    _clear_registry()
    yield plugin_site
    sys.modules.pop("dtpipe_toy_stages", None)
    _clear_registry()


@pytest.fixture
def toy_pipeline(tmp_path, toy):
    """Write a toy pipeline (and its two input files); returns a function(stages_yaml) -> path."""
    scans = tmp_path / "scans"
    scans.mkdir()
    (scans / "a.txt").write_text("\n".join(f"{i} {i * 2} {i * 3}" for i in range(100)))
    (scans / "b.txt").write_text("\n".join(f"{-i} {i} 0.5" for i in range(80)))

    def write(stages: str, name: str = "toy.yaml", extra: str = "") -> Path:
        text = f"name: toy\ninputs: [scans/*.txt]\noutput: out\n{extra}stages:\n" + textwrap.indent(
            textwrap.dedent(stages).strip(), "  "
        )
        path = tmp_path / name
        path.write_text(text + "\n")
        return path

    return write


TOY_CHAIN = """
- type: toy_source
- type: toy_merge
- type: toy_shift
  offset: 1.0
- type: toy_sample
  ratio: 0.5
- type: toy_slow
"""


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data is not available")
    return SHARED_DATA

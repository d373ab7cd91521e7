"""Pipeline files: every mistake is one line naming file, line and key; the CLI exits 2 without a traceback."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from dtpipe import config
from dtpipe.errors import ConfigError

GOOD = """\
name: shop
inputs: [scans/*.txt]
units: m
output: out
stages:
  - type: toy_source
  - type: toy_merge
  - type: toy_shift
    offset: 0.5
  - type: toy_sample
    ratio: 0.5
"""


@pytest.fixture
def project(tmp_path, toy):
    (tmp_path / "scans").mkdir()
    (tmp_path / "scans" / "a.txt").write_text("0 0 0\n1 1 1\n")

    def write(text: str) -> Path:
        p = tmp_path / "shop.yaml"
        p.write_text(textwrap.dedent(text))
        return p

    return write


def error_of(path: Path, **kw) -> str:
    with pytest.raises(ConfigError) as e:
        config.load(path, **kw)
    return str(e.value)


def test_good_file_loads_with_defaults_and_wiring(project):
    pipe = config.load(project(GOOD))
    assert pipe.tags == ["toy_source", "toy_merge", "toy_shift", "toy_sample"]
    assert pipe.node("toy_merge").inputs == ("toy_source",)
    assert pipe.node("toy_sample").config.seed == 0
    assert pipe.input_names == ("scans/a.txt",)
    assert pipe.output == project(GOOD).parent / "out"
    assert pipe.downstream("toy_shift") == ["toy_shift", "toy_sample"]
    assert pipe.upstream("toy_shift") == ["toy_source", "toy_merge", "toy_shift"]


def test_unknown_stage_key_names_line_and_suggests(project):
    p = project(GOOD.replace("    ratio: 0.5", "    ratoi: 0.5"))
    assert error_of(p) == f"{p}:11: stages[3] (toy_sample): unknown key 'ratoi'; did you mean 'ratio'?"


def test_out_of_bounds_value(project):
    p = project(GOOD.replace("ratio: 0.5", "ratio: -0.05"))
    assert error_of(p) == f"{p}:11: stages[3] (toy_sample): 'ratio' must be > 0, got -0.05"


def test_wrong_type(project):
    p = project(GOOD.replace("offset: 0.5", "offset: half"))
    assert error_of(p) == f"{p}:9: stages[2] (toy_shift): 'offset' must be a number, got 'half'"


def test_unknown_stage_type(project):
    p = project(GOOD.replace("type: toy_merge", "type: toy_merj"))
    assert error_of(p) == f"{p}:7: stages[1]: unknown stage type 'toy_merj'; did you mean 'toy_merge'?"


def test_missing_input_file(project):
    p = project(GOOD.replace("scans/*.txt", "scans/*.e57"))
    assert error_of(p) == f"{p}:2: inputs[0]: 'scans/*.e57' matches no file (looked in {p.parent})"


def test_unknown_top_level_key(project):
    p = project(GOOD.replace("units: m", "unit: m"))
    assert error_of(p) == f"{p}:3: unknown key 'unit'; did you mean 'units'?"


def test_bad_units(project):
    p = project(GOOD.replace("units: m", "units: meters"))
    assert error_of(p) == f"{p}:3: 'units' must be one of mm, cm, m, in, ft; got 'meters'"


def test_missing_required_key(project):
    p = project(GOOD.replace("name: shop\n", ""))
    assert error_of(p) == f"{p}:1: missing required key 'name'"


def test_duplicate_key(project):
    p = project(GOOD.replace("    offset: 0.5", "    offset: 0.5\n    offset: 0.7"))
    assert error_of(p) == f"{p}:10: stages[2] (toy_shift): key 'offset' appears twice"


def test_yaml_syntax_error(project):
    p = project(GOOD.replace("  - type: toy_merge", "  - type: toy_merge\n   bad: [unclosed"))
    assert error_of(p).startswith(f"{p}:")
    assert "not valid YAML" in error_of(p)


def test_input_must_be_an_earlier_tag(project):
    p = project(GOOD.replace("  - type: toy_merge", "  - type: toy_merge\n    inputs: [toy_sample]"))
    assert error_of(p) == (
        f"{p}:8: stages[1] (toy_merge): input 'toy_sample' comes later; inputs must name earlier stages; earlier tags: toy_source"
    )


def test_unknown_input_tag_suggests(project):
    p = project(GOOD.replace("  - type: toy_merge", "  - type: toy_merge\n    inputs: [toy_sorce]"))
    assert error_of(p).endswith(
        "input 'toy_sorce' is not a tag of an earlier stage; did you mean 'toy_source'?"
    )


def test_wrong_artifact_type_between_stages(project):
    p = project(GOOD.replace("  - type: toy_merge\n", "  - type: toy_merge\n  - type: decimate\n"))
    assert (
        error_of(p)
        == f"{p}:8: stages[2] (decimate): input 'toy_merge' gives PointCloud, but port 'mesh' takes Mesh"
    )


def test_duplicate_tags(project):
    p = project(GOOD + "  - type: toy_sample\n")
    assert (
        error_of(p)
        == f"{p}:12: stages[4] (toy_sample): tag 'toy_sample' is already used by stages[3]; give this stage its own 'tag'"
    )


def test_first_stage_must_be_a_source(project):
    p = project(GOOD.replace("  - type: toy_source\n", ""))
    assert "nothing comes before it; start with a source stage such as 'ingest'" in error_of(p)


def test_per_item_mapping_is_inferred(project):
    pipe = config.load(project(GOOD.replace("  - type: toy_merge\n", "")))
    shift = pipe.node("toy_shift")
    assert shift.mapped and shift.links == ("map",)
    assert pipe.node("toy_sample").mapped


def test_a_stage_that_writes_files_is_not_run_once_per_item(tmp_path):
    (tmp_path / "p.yaml").write_text(
        "name: x\ninputs: [a.ply]\nstages:\n  - type: ingest\n  - type: export\n"
    )
    (tmp_path / "a.ply").write_text("")
    msg = error_of(tmp_path / "p.yaml")
    assert msg.startswith(
        f"{tmp_path / 'p.yaml'}:5: stages[1] (export): input 'ingest' gives Collection[PointCloud]"
    )
    assert "a stage that writes files takes it whole, not once per item; merge the items first" in msg


def test_override_sets_a_param_and_errors_name_the_flag(project):
    p = project(GOOD)
    assert config.load(p, overrides=["toy_shift.offset=2"]).node("toy_shift").config.offset == 2.0
    assert (
        error_of(p, overrides=["toy_shift.ofset=2"])
        == "--set toy_shift.ofset=2: stages[2] (toy_shift): unknown key 'ofset'; did you mean 'offset'?"
    )
    assert (
        error_of(p, overrides=["toy_shiftt.offset=2"])
        == "--set toy_shiftt.offset=2: no stage tagged 'toy_shiftt'; did you mean 'toy_shift'?"
    )
    assert (
        error_of(p, overrides=["toy_sample.ratio=2"])
        == "--set toy_sample.ratio=2: stages[3] (toy_sample): 'ratio' must be <= 1, got 2"
    )
    assert config.load(p, overrides=["units=mm"]).units == "mm"
    assert config.load(p, overrides=["record.max_points=10"]).record.max_points == 10


def test_output_flag_overrides_file(project, tmp_path):
    assert config.load(project(GOOD), output=tmp_path / "elsewhere").output == tmp_path / "elsewhere"


def test_resolved_config_has_every_default(project):
    res = config.load(project(GOOD)).resolved()
    assert res["stages"][3] == {
        "type": "toy_sample",
        "tag": "toy_sample",
        "inputs": ["toy_shift"],
        "ratio": 0.5,
        "seed": 0,
        "warn": False,
    }
    assert res["record"] == {"max_points": 200000}


def _dtpipe(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "dtpipe", *args], cwd=cwd, capture_output=True, text=True, timeout=120
    )


@pytest.mark.parametrize(
    "change, key",
    [
        (("ratio: 0.5", "radus: 0.5"), "unknown key 'radus'"),
        (("offset: 0.5", "offset: [1, 2]"), "'offset' must be a number"),
        (("scans/*.txt", "scans/missing.txt"), "'scans/missing.txt' matches no file"),
        (("type: toy_merge", "type: denoize"), "unknown stage type 'denoize'; did you mean 'denoise'?"),
    ],
)
def test_cli_broken_yaml_exits_2_with_one_line_and_no_traceback(project, change, key):
    p = project(GOOD.replace(*change))
    for cmd in ("validate", "run"):
        r = _dtpipe(cmd, str(p), cwd=p.parent)
        assert r.returncode == 2, r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"error {p}:") and key in lines[0], r.stderr
        assert "Traceback" not in r.stderr + r.stdout


def test_cli_debug_shows_the_traceback(project):
    p = project(GOOD.replace("ratio: 0.5", "radus: 0.5"))
    r = _dtpipe("--debug", "validate", str(p), cwd=p.parent)
    assert r.returncode != 0 and "Traceback" in r.stderr and "ConfigError" in r.stderr


def test_cli_validate_ok(project):
    p = project(GOOD)
    r = _dtpipe("validate", str(p), cwd=p.parent)
    assert (
        r.returncode == 0
        and "ok" in r.stdout
        and "toy_source -> toy_merge -> toy_shift -> toy_sample" in r.stdout
    )


def test_inputs_wire_to_ports_by_type_in_any_order(tmp_path):
    (tmp_path / "scans").mkdir()
    (tmp_path / "scans" / "a.xyz").write_text("0 0 0\n1 1 1\n")
    head = "name: t\ninputs: [scans/a.xyz]\nstages:\n  - type: ingest\n  - type: register\n  - type: mesh\n  - type: decimate\n"
    for order in ("[decimate, register]", "[register, decimate]"):
        p = tmp_path / "t.yaml"
        p.write_text(head + f"  - type: export\n    inputs: {order}\n")
        export = config.load(p).node("export")
        assert dict(zip(export.inputs, export.ports, strict=True)) == {"decimate": 0, "register": 1}
        assert dict(zip(export.inputs, export.links, strict=True))["decimate"] == "wrap"
    p.write_text(head + "  - type: export\n    inputs: [register]\n")  # a cloud alone: poses and cloud
    assert config.load(p).node("export").ports == (1,)
    p.write_text(head + "  - type: export\n    inputs: [register, ingest]\n")
    with pytest.raises(
        ConfigError,
        match="input 'ingest' gives Collection\\[PointCloud\\], but port 'meshes' takes Collection\\[Mesh\\]",
    ):
        config.load(p)


WHOLE_AND_ITEMS = """\
name: shop
inputs: [scans/*.txt]
stages:
  - type: ingest
  - type: register
  - type: segment
  - type: complete
    inputs: {inputs}
"""


def test_a_stage_runs_once_per_item_of_one_input_and_takes_the_other_whole(project):
    for inputs in ("[segment, register]", "[register, segment]"):  # the order does not matter
        node = config.load(project(WHOLE_AND_ITEMS.format(inputs=inputs))).nodes[-1]
        ports = dict(zip(node.inputs, zip(node.ports, node.links, strict=True), strict=True))
        assert ports == {
            "segment": (0, "map"),
            "register": (1, "direct"),
        }  # objects on 'cloud', the cloud whole
    err = error_of(project(WHOLE_AND_ITEMS.format(inputs="[segment, ingest]")))
    assert "stages[3] (complete)" in err and "once per item of one input only" in err

"""`dtpipe report`: report.html after every run, one self-contained page (pictures, tables, the twin
in three.js), checked as HTML here and in a real browser (Debian's Chromium driven by Playwright).
The tests on a whole run are slow (one run of the example pipeline, about a minute, shared)."""

from __future__ import annotations

import base64
import functools
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
PIPELINE = REPO / "examples" / "workshop.yaml"


def dtpipe(root: Path, *args: str, ok: bool = True) -> subprocess.CompletedProcess:
    env = {**os.environ, "DTPIPE_CACHE": str(root / "cache")}
    r = subprocess.run([sys.executable, "-m", "dtpipe", *args], capture_output=True, text=True, env=env, cwd=root,
                       timeout=600)  # fmt: skip
    assert not ok or r.returncode == 0, r.stderr
    return r


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A small workshop (3 machines, 2 stations) through the example pipeline, then scored: the
    report is written at the end of the run and again after `eval run` by `dtpipe report`."""
    root = tmp_path_factory.mktemp("report")
    dtpipe(root, "synth", "scene", "scans", "--seed", "2", "--stations", "2", "--objects", "3", "--room", "8x6",
           "--resolution", "0.6")  # fmt: skip
    shutil.copy(PIPELINE, root / "workshop.yaml")
    r = dtpipe(root, "run", "workshop.yaml", "--set", "export.formats=[glb]")
    assert "report.html" in r.stdout
    first = (root / "out" / "report.html").read_bytes()
    dtpipe(root, "eval", "run", "out", "--truth", "scans/truth.json")
    r = dtpipe(root, "report", "out")
    assert "Wrote" in r.stdout and r.stderr == ""
    return root, first, (root / "out" / "report.html").read_text()


@pytest.mark.slow
def test_the_run_writes_a_report_and_report_adds_the_scores(run):
    root, first, page = run
    assert b'id="scores"' not in first and 'id="scores"' in page  # eval.json arrived in between
    summary = json.loads((root / "out" / "summary.json").read_text())
    for stage in summary["stages"]:
        assert f"<td>{stage['tag']}</td>" in page and stage["key"][:12] in page
    for section in ("run", "registration", "cleaning", "segmentation", "completion", "twin", "scores"):
        assert f'<section id="{section}">' in page, section
    for name in (i["name"] for i in summary["inputs"]):
        assert name in page


@pytest.mark.slow
def test_the_page_is_self_contained_and_embeds_the_twin(run):
    root, _, page = run
    assert not re.search(r'(src|href)="(?!data:)', page)  # nothing fetched: opens offline from disk
    glb = re.search(r'<script type="application/octet-stream" id="twin-glb">([^<]+)</script>', page)[1]
    assert base64.b64decode(glb) == (root / "out" / "twin.glb").read_bytes()
    pictures = re.findall(r'<img src="data:image/png;base64,([^"]+)"', page)
    assert len(pictures) >= 5 and all(base64.b64decode(p)[:8] == b"\x89PNG\r\n\x1a\n" for p in pictures)
    assert len(page.encode()) < 20 * 2**20


def test_report_on_a_folder_that_is_no_run_is_one_clear_line(tmp_path):
    r = dtpipe(tmp_path, "report", str(tmp_path), ok=False)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert "summary.json" in r.stderr and str(tmp_path) in r.stderr


@pytest.mark.slow
def test_report_without_the_cache_entries_says_what_it_left_out(run, tmp_path):
    root, _, _ = run
    out = tmp_path / "out"
    shutil.copytree(root / "out", out)
    r = dtpipe(tmp_path, "report", str(out), "--cache", str(tmp_path / "empty-cache"))
    assert "left out" in r.stdout
    page = (out / "report.html").read_text()
    assert '<section id="notes">' in page and '<section id="registration">' not in page
    assert '<section id="twin">' in page  # the twin comes from the output folder, not the cache


@pytest.mark.slow
def test_no_report_writes_none(run, tmp_path):
    root, _, _ = run
    shutil.copy(root / "workshop.yaml", tmp_path / "workshop.yaml")
    (tmp_path / "scans").symlink_to(root / "scans")
    env_root = tmp_path
    r = dtpipe(env_root, "run", "workshop.yaml", "--set", "export.formats=[glb]", "--no-report", "--cache",
               str(root / "cache"))  # fmt: skip
    assert not (tmp_path / "out" / "report.html").exists() and "report.html" not in r.stdout


# -- the page's parts, without a run --------------------------------------------------------------


def test_the_static_twin_reads_the_glb_back_into_the_world_frame():
    import trimesh

    from dtpipe import report
    from dtpipe.artifacts import Mesh
    from dtpipe.io.gltf import glb_bytes

    box = trimesh.creation.box((2.0, 1.0, 0.5))
    pose = np.eye(4)
    pose[:3, 3] = (3.0, -1.0, 0.25)
    mesh = Mesh(box.vertices.astype(np.float32), box.faces.astype(np.int32), pose=pose, name="press",
                meta={"kind": "object", "class": "box"})  # fmt: skip
    slab = trimesh.creation.box((6.0, 4.0, 0.01))
    floor = Mesh(
        slab.vertices.astype(np.float32), slab.faces.astype(np.int32), name="floor", meta={"role": "floor"}
    )
    back = report._glb_meshes(glb_bytes([mesh, floor]))
    assert list(back) == ["press", "floor"]
    np.testing.assert_allclose(back["press"]["world"], box.vertices + pose[:3, 3], atol=1e-6)
    assert back["press"]["top"] == pytest.approx(0.5) and len(back["press"]["faces"]) == 12
    picture = report._static_twin(back)
    assert base64.b64decode(picture.split(",", 1)[1])[:4] == b"\x89PNG"


@pytest.mark.parametrize("chunk", [4_000_000, 500])
def test_the_plan_rasteriser_shows_the_highest_surface_at_each_pixel(chunk):
    from dtpipe import report

    def square(x0, x1, z):  # two triangles, (2, 3, 3)
        a, b, c, d = (x0, x0, z), (x1, x0, z), (x1, x1, z), (x0, x1, z)
        return np.array([[a, b, c], [a, c, d]], float)

    raster = report._Raster((0.0, 10.0, 0.0, 10.0), width=100)  # 10 cm pixels
    top, floor = square(2.0, 4.0, 1.0), square(0.0, 10.0, 0.0)
    grey, red = (0.5, 0.5, 0.5), (1.0, 0.0, 0.0)
    raster.fill(np.concatenate([top, floor]), np.array([red, red, grey, grey]), chunk=chunk)  # the top first
    image = raster.image
    assert image.shape == (100, 100, 3)
    is_red = np.all(image == red, axis=2)
    assert np.all(image[~is_red] == grey)  # the floor covers every pixel the box does not
    rows, cols = np.nonzero(is_red)
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (20, 39, 20, 39)  # 2-4 m, pixel centres inside


def test_a_report_is_stale_once_what_it_shows_is_newer(tmp_path):
    from dtpipe import report

    (tmp_path / "summary.json").write_text("{}")
    assert report.stale(tmp_path)
    (tmp_path / "report.html").write_text("<html>")
    os.utime(tmp_path / "summary.json", ns=(1, 1))
    assert not report.stale(tmp_path)
    (tmp_path / "eval.json").write_text("{}")  # scored after the page was written
    os.utime(tmp_path / "report.html", ns=(2, 2))
    assert report.stale(tmp_path)


def test_a_summary_that_is_not_json_is_one_clear_error(tmp_path):
    from dtpipe import report
    from dtpipe.errors import BadInput

    (tmp_path / "summary.json").write_text("[1, 2")
    with pytest.raises(BadInput, match="summary.json.*not JSON"):
        report.build(tmp_path)
    (tmp_path / "summary.json").write_text("[1, 2]")
    with pytest.raises(BadInput, match="found list"):
        report.build(tmp_path)


@pytest.mark.parametrize(
    "glb", [b"", b"glTF\x02\x00\x00\x00", b"not a glb at all", b"glTF" + bytes(16) + b"{"]
)
def test_a_twin_glb_it_cannot_read_is_left_out_with_a_note(tmp_path, glb):
    from dtpipe import report

    (tmp_path / "summary.json").write_text(json.dumps({"pipeline": "p", "status": "ok", "stages": []}))
    (tmp_path / "twin.glb").write_bytes(glb)
    page, notes = report.build(tmp_path)
    assert b'<section id="twin">' not in page and any("twin.glb is not a GLB" in n for n in notes)


def test_the_batch_page_links_each_report_and_escapes_errors(tmp_path):
    from dtpipe import report

    (tmp_path / "twins" / "a").mkdir(parents=True)
    (tmp_path / "twins" / "a" / "report.html").write_text("<html>")
    doc = {"pipeline": "workshop.yaml", "root": "archive", "seconds": 3.0, "executor": "local",
           "counts": {"ok": 1, "failed": 1},
           "folders": [{"name": "a", "status": "ok", "attempts": 1, "seconds": 2.0, "stages_run": 9,
                        "summary": str(tmp_path / "twins" / "a" / "summary.json")},
                       {"name": "b", "status": "failed", "attempts": 2, "seconds": 1.0, "stages_run": 0,
                        "error": "b/x.e57: <bad> header", "summary": None}]}  # fmt: skip
    page = report.batch_page(doc, tmp_path / "twins").decode()
    assert '<a href="a/report.html">report</a>' in page and page.count("<a ") == 1
    assert '<tr class="failed">' in page and "&lt;bad&gt; header" in page and "<bad>" not in page


# -- in a real browser -------------------------------------------------------------------------------

CHROMIUM = shutil.which("chromium")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--no-first-run", "--disable-sync", "--use-angle=swiftshader",
         "--enable-unsafe-swiftshader"]  # fmt: skip


@pytest.fixture(scope="module")
def playwright():
    if CHROMIUM is None:
        pytest.skip("chromium is not installed (CHROMIUM=1 scripts/setup.sh installs it)")
    sync = pytest.importorskip("playwright.sync_api")
    with sync.sync_playwright() as p:
        yield p


@pytest.fixture
def chromium(playwright):
    """launch(flags) -> the machine's Chromium driven by Playwright, closed when the test ends."""
    opened = []

    def launch(flags=FLAGS):
        opened.append(playwright.chromium.launch(executable_path=CHROMIUM, args=flags))
        return opened[-1]

    yield launch
    for b in opened:
        b.close()


def _open(browser, path: Path):
    page = browser.new_page(viewport={"width": 1280, "height": 900})
    problems: list[str] = []
    page.on(
        "console", lambda m: problems.append(f"console {m.type}: {m.text}") if m.type == "error" else None
    )
    page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
    page.on("requestfailed", lambda r: problems.append(f"failed request: {r.url}"))
    page.goto(path.as_uri())
    page.wait_for_function(
        "window.dtpipeViewer && (dtpipeViewer.ready || dtpipeViewer.error)", timeout=60_000
    )
    return page, problems


@pytest.mark.slow
def test_in_chromium_the_twin_draws_lists_every_object_and_a_click_names_it(run, chromium, tmp_path):
    from validators import glb_meshes

    root, _, _ = run
    if not (REPO / "dtpipe" / "viewer" / "viewer.min.js").is_file():
        pytest.skip("the viewer is not bundled (scripts/setup.sh bundles it with npm)")
    page, problems = _open(chromium(), root / "out" / "report.html")
    assert page.evaluate("dtpipeViewer.error") is None and page.evaluate("dtpipeViewer.ready")
    names = list(glb_meshes((root / "out" / "twin.glb").read_bytes()))
    listed = page.locator("#twin-objects li").evaluate_all("els => els.map(e => e.dataset.name)")
    assert listed == names
    page.wait_for_timeout(300)
    shot = tmp_path / "canvas.png"
    page.locator("#twin-view canvas").screenshot(path=str(shot))
    from PIL import Image

    pixels = np.asarray(Image.open(shot).convert("RGB"), float)
    assert pixels.std() > 10 and len(np.unique(pixels.reshape(-1, 3)[::50], axis=0)) > 50  # not blank
    clicked = 0
    for name in names:  # a real mouse click on each object whose spot shows it
        aim = page.evaluate("n => dtpipeViewer.aim(n)", name)
        if not aim["visible"]:
            continue
        page.mouse.click(aim["x"], aim["y"])
        assert page.evaluate("dtpipeViewer.selectedName()") == name
        shown = page.locator("#twin-selected").inner_text()
        assert name in shown and "kind" in shown
        clicked += 1
    assert clicked >= len(names) // 2, (clicked, names)
    page.locator("#twin-objects li").first.click()  # the list selects too
    assert page.evaluate("dtpipeViewer.selectedName()") == names[0]
    canvas = page.locator("#twin-view canvas")
    before = canvas.screenshot()
    box = canvas.bounding_box()
    page.mouse.move(box["x"] + 300, box["y"] + 300)
    page.mouse.down()
    page.mouse.move(box["x"] + 420, box["y"] + 330, steps=8)  # a drag orbits, and selects nothing
    page.mouse.up()
    page.wait_for_timeout(200)
    assert canvas.screenshot() != before and page.evaluate("dtpipeViewer.selectedName()") == names[0]
    for img in ("img-registration", "img-denoise", "img-segments"):
        assert page.evaluate(f"document.getElementById('{img}').naturalWidth") > 100, img
    assert problems == []


@pytest.mark.slow
def test_in_chromium_without_webgl_the_page_falls_back_to_a_picture(run, chromium):
    root, _, _ = run
    if not (REPO / "dtpipe" / "viewer" / "viewer.min.js").is_file():
        pytest.skip("the viewer is not bundled (scripts/setup.sh bundles it with npm)")
    page = chromium([*FLAGS[:-2], "--disable-webgl", "--disable-3d-apis"]).new_page()
    page.goto((root / "out" / "report.html").as_uri())
    page.wait_for_function(
        "window.dtpipeViewer && (dtpipeViewer.ready || dtpipeViewer.error)", timeout=60_000
    )
    assert page.evaluate("dtpipeViewer.error") is not None
    assert page.locator("#twin-static").is_visible() and page.locator("#twin-static-img").is_visible()


@pytest.mark.slow
def test_view_serves_the_report_and_the_twin_on_localhost(run):
    import signal
    import urllib.request

    root, _, _ = run
    env = {**os.environ, "DTPIPE_CACHE": str(root / "cache")}
    # Ctrl-C as a terminal sends it, even where the tests run in the background (a shell's `&`
    # ignores SIGINT, and children inherit that)
    default_int = functools.partial(signal.signal, signal.SIGINT, signal.SIG_DFL)
    proc = subprocess.Popen([sys.executable, "-m", "dtpipe", "view", "out", "--port", "0", "--no-browser"],
                            cwd=root, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=default_int)  # fmt: skip
    try:
        line = proc.stdout.readline()
        url = re.search(r"http://127\.0\.0\.1:\d+/report\.html", line)[0]
        with urllib.request.urlopen(url, timeout=30) as r:
            assert r.status == 200 and b'<section id="twin">' in r.read()
        with urllib.request.urlopen(url.replace("report.html", "twin.glb"), timeout=30) as r:
            assert r.read() == (root / "out" / "twin.glb").read_bytes()
    finally:
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0 and proc.stderr.read() == ""


@pytest.mark.slow
def test_view_on_a_port_in_use_is_one_clear_line(run):
    import socket

    root, _, _ = run
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        r = dtpipe(root, "view", "out", "--port", str(taken.getsockname()[1]), "--no-browser", ok=False)
    assert r.returncode == 2 and "in use" in r.stderr and len(r.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_batch_writes_each_folders_report_and_a_batch_page_linking_them(run, tmp_path):
    root, _, _ = run
    for k, name in enumerate(("hall_a", "hall_b"), 1):
        (tmp_path / "archive" / name).mkdir(parents=True)
        shutil.copy(root / "scans" / f"station_{k}.pcd", tmp_path / "archive" / name)
    dtpipe(tmp_path, "batch", "archive", "--pipeline", str(root / "workshop.yaml"), "--output", "twins", "--set",
           "export.formats=[glb]")  # fmt: skip
    page = (tmp_path / "twins" / "batch.html").read_text()
    for name in ("hall_a", "hall_b"):
        assert (tmp_path / "twins" / name / "report.html").is_file()
        assert f'<a href="{name}/report.html">' in page and f"<td>{name}</td><td>ok</td>" in page

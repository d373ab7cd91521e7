"""docs/img/report.png and docs/img/report-plans.png: the example's report.html as Chromium shows it.

    python docs/figures/report.py [--output examples/out] [--chromium /usr/bin/chromium]

Needs a finished, scored run in OUTPUT (`make demo` makes one) and the set-up's Chromium and
Playwright (`CHROMIUM=1 scripts/setup.sh`). Writes report.html again, opens it, selects the largest
machine in the 3D view and takes two pictures: the twin section (report.png) and the registration
and segmentation plans side by side (report-plans.png).
"""

from __future__ import annotations

import argparse
import io
import shutil
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--no-first-run", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]  # fmt: skip


def largest_machine(glb: Path) -> str:
    """The name of the twin's largest completed machine (by bounding box), else its largest one."""
    import json
    import struct

    data = glb.read_bytes()
    doc = json.loads(data[20 : 20 + struct.unpack_from("<I", data, 12)[0]])
    machines = [n["extras"] for n in doc["nodes"] if n.get("extras", {}).get("kind") == "object"]

    def rank(e: dict) -> tuple[bool, float]:
        completed = (e.get("completion") or {}).get("method", "none") != "none"
        return completed, float(np.prod(e["bbox"]["size"]))

    return max(machines, key=rank)["name"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--output", type=Path, default=REPO / "examples" / "out")
    ap.add_argument("--chromium", default=shutil.which("chromium") or "/usr/bin/chromium")
    ap.add_argument("--img", type=Path, default=REPO / "docs" / "img")
    args = ap.parse_args()
    if not (args.output / "eval.json").is_file():
        sys.exit(f"{args.output}: no eval.json; run `make demo` first")
    from PIL import Image
    from playwright.sync_api import sync_playwright

    from dtpipe import report

    page_path, _ = report.write(args.output)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=args.chromium, args=FLAGS)
        page = browser.new_page(viewport={"width": 1280, "height": 900}, device_scale_factor=1)
        page.goto(page_path.resolve().as_uri())
        page.wait_for_function(
            "window.dtpipeViewer && (dtpipeViewer.ready || dtpipeViewer.error)", timeout=120_000
        )
        if page.evaluate("dtpipeViewer.error"):
            sys.exit(f"the viewer did not start: {page.evaluate('dtpipeViewer.error')}")
        biggest = largest_machine(args.output / "twin.glb")
        page.locator(f'#twin-objects li[data-name="{biggest}"]').click()
        page.wait_for_timeout(500)
        args.img.mkdir(parents=True, exist_ok=True)
        twin = page.locator("#twin").screenshot()
        Image.open(io.BytesIO(twin)).convert("RGB").save(args.img / "report.png", optimize=True)
        shots = [
            Image.open(io.BytesIO(page.locator(f"#{i}").screenshot()))
            for i in ("img-registration", "img-segments")
        ]
        browser.close()
    height = max(s.height for s in shots)
    plans = Image.new("RGB", (sum(s.width for s in shots) + 16, height), "white")
    x = 0
    for s in shots:
        plans.paste(s.convert("RGB"), (x, 0))
        x += s.width + 16
    plans.save(args.img / "report-plans.png", optimize=True)
    print(f"wrote {args.img / 'report.png'} ({biggest} selected) and {args.img / 'report-plans.png'}")


if __name__ == "__main__":
    main()

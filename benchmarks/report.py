"""`dtpipe report` on a run of about a million points (or --points N), by hand; not part of the tests.

    python benchmarks/report.py [--points 1000000] [--repeat 3] [--work DIR]

Generates a synthetic workshop (4 stations, 5 machines, 10 x 7 m) at the scan resolution that gives
about N points over its stations, runs examples/workshop.yaml on it (formats glb), scores it, then
times `dtpipe report` as a user runs it (a process: imports included) and `report.build` inside one
(medians of --repeat), and prints the page's size and what each part of it weighs.
Reuses DIR's scene and run when given one that has them.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def dtpipe(*args: str, env: dict[str, str], cwd: Path) -> float:
    t = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "dtpipe", *args], check=True, env=env, cwd=cwd, stdout=subprocess.DEVNULL
    )
    return time.perf_counter() - t


def prepare(work: Path, points: int, env: dict[str, str]) -> Path:
    """work/scans at a resolution for about `points` points, and its scored run in work/out."""
    out = work / "out"
    if (out / "eval.json").is_file():
        return out
    # the example's scene has about 0.36M points at 0.6 degrees; points grow as 1 / resolution^2
    res = 0.6 * (360_000 / points) ** 0.5
    dtpipe("synth", "scene", "scans", "--seed", "7", "--stations", "4", "--objects", "5", "--room", "10x7",
           "--resolution", f"{res:.4f}", "--force", env=env, cwd=work)  # fmt: skip
    (work / "workshop.yaml").write_text((REPO / "examples" / "workshop.yaml").read_text())
    dtpipe(
        "run", "workshop.yaml", "--set", "export.formats=[glb]", "--no-report", "--quiet", env=env, cwd=work
    )
    dtpipe("eval", "run", "out", "--truth", "scans/truth.json", env=env, cwd=work)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--work", type=Path)
    a = ap.parse_args()
    work = a.work or Path(tempfile.mkdtemp(prefix="dtpipe-report-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "DTPIPE_CACHE": str(work / "cache")}
    out = prepare(work, a.points, env)
    summary = json.loads((out / "summary.json").read_text())
    ingested = next(s for s in summary["stages"] if s["type"] == "ingest")["counts"]["points"]

    from dtpipe import report

    cli = [dtpipe("report", "out", env=env, cwd=work) for _ in range(a.repeat)]
    os.environ["DTPIPE_CACHE"] = env["DTPIPE_CACHE"]
    inside = []
    for _ in range(a.repeat):
        t = time.perf_counter()
        page, _ = report.build(out)
        inside.append(time.perf_counter() - t)
    text = page.decode()
    pngs = sum(len(m) for m in re.findall(r'src="data:image/png;base64,([^"]+)"', text))
    glb = len(re.search(r'id="twin-glb">([^<]*)<', text)[1])
    viewer = len(re.search(r"<script>(.*?)</script>", text, re.S)[1]) if "<script>" in text else 0
    mib = 2**20
    print(f"## `dtpipe report` on a {ingested:,}-point run ({work})\n")
    print("| measure | value |\n|---|---|")
    print(f"| `dtpipe report` (process, median of {a.repeat}) | {statistics.median(cli):.2f} s |")
    print(f"| `report.build` (in process, median of {a.repeat}) | {statistics.median(inside):.2f} s |")
    print(f"| page | {len(page) / mib:.2f} MiB |")
    print(f"| pictures (PNG, base64) | {pngs / mib:.2f} MiB |")
    print(
        f"| twin.glb (base64; on disk {(out / 'twin.glb').stat().st_size / mib:.2f} MiB) | {glb / mib:.2f} MiB |"
    )
    print(f"| 3D viewer (three.js + dtpipe/viewer) | {viewer / mib:.2f} MiB |")


if __name__ == "__main__":
    main()

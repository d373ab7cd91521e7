"""Fine-tuning on a plant's own scans, measured by hand (`python benchmarks/plant_finetune.py`); not a test.

The workflow of docs/completion.md on synthetic plants whose truth is known: `dtpipe batch` segments
--sites workshops (seeds 100..), `dtpipe objects` collects their objects as partial scans, `dtpipe
finetune` adapts the shipped model to them self-supervised (--steps), and the example workshop
(seed 7, which no site shares) is run with the shipped and with the fine-tuned model and scored
by `dtpipe eval run`: mean distance from the true surface to each mesh (completeness), mean
Chamfer-L1, worst 95th-percentile mesh error; and the same without `complete` for reference.

Options: --sites N (8), --steps N (300), --keep DIR.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SEGMENT = """name: segment-only
inputs: [scans/*]
stages:
  - type: ingest
  - type: register
    on_failure: drop
  - type: downsample
    ratio: 0.7
  - type: denoise
    radius: 0.12
    min_neighbors: 4
  - type: segment
    cluster_eps: 0.25
    min_object_points: 100
"""


def dtpipe(*args: str, cwd: Path, env: dict) -> float:
    t = time.perf_counter()
    r = subprocess.run(
        [sys.executable, "-m", "dtpipe", *args], cwd=cwd, env=env, capture_output=True, text=True
    )
    if r.returncode not in (0, 3):
        sys.exit(f"dtpipe {' '.join(args)} failed ({r.returncode}):\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}")
    return time.perf_counter() - t


def scores(out: Path) -> tuple[float, float, float]:
    m = json.loads((out / "eval.json").read_text())["meshes"]
    return (float(np.mean([o["mean_truth_to_mesh"] for o in m["objects"]])), m["mean_chamfer_l1"],
            m["max_p95_mesh_to_truth"])  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sites", type=int, default=8)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--keep", type=Path)
    a = ap.parse_args()
    root = a.keep or Path(tempfile.mkdtemp(prefix="dtpipe-plant-"))
    root.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "DTPIPE_CACHE": str(root / "cache")}
    for i in range(a.sites):
        if not (root / "sites" / f"site_{i:02d}" / "truth.json").is_file():
            dtpipe("synth", "scene", str(root / "sites" / f"site_{i:02d}"), "--seed", str(100 + i), "--stations",
                   "4", "--objects", "5", "--room", "10x7", "--resolution", "0.6", cwd=root, env=env)  # fmt: skip
    (root / "segment.yaml").write_text(SEGMENT)
    t_batch = dtpipe("batch", "sites", "-p", "segment.yaml", "-o", "twins", "--jobs", "2", cwd=root, env=env)
    shutil.rmtree(root / "plant-objects", ignore_errors=True)
    dtpipe("objects", "twins", "--out", "plant-objects", cwd=root, env=env)
    n = len(json.loads((root / "plant-objects" / "index.json").read_text())["pairs"])
    shipped = REPO / "dtpipe" / "completion" / "weights" / "fmpnet-small"
    t_ft = dtpipe("finetune", "plant-objects", "--from", str(shipped), "--out", "plant-model", "--steps",
                  str(a.steps), cwd=root, env=env)  # fmt: skip

    example = root / "example"
    if not (example / "scans" / "truth.json").is_file():
        dtpipe("synth", "scene", str(example / "scans"), "--seed", "7", "--stations", "4", "--objects", "5", "--room",
               "10x7", "--resolution", "0.6", "--force", cwd=root, env=env)  # fmt: skip
    text = (REPO / "examples" / "workshop.yaml").read_text()
    (example / "workshop.yaml").write_text(text)
    plain = "\n".join(line for line in text.splitlines() if "type: complete" not in line) + "\n"
    (example / "plain.yaml").write_text(plain.replace("output: out", "output: out-plain"))
    rows = []
    for label, args in (("without complete", ["plain.yaml"]), ("shipped model", ["workshop.yaml"]),
                        ("fine-tuned on the plant's scans", ["workshop.yaml", "--set",
                         f"complete.model={root / 'plant-model' / 'model.safetensors'}", "--output", "out-ft"])):  # fmt: skip
        dtpipe("run", *args, cwd=example, env=env)
        out = example / (
            "out-plain" if label.startswith("without") else "out-ft" if "fine" in label else "out"
        )
        dtpipe("eval", "run", str(out), "--truth", "scans/truth.json", cwd=example, env=env)
        rows.append((label, *scores(out)))
    print(
        f"{a.sites} sites segmented in {t_batch:.0f} s; {n} objects; fine-tuned {a.steps} steps in {t_ft:.0f} s\n"
    )
    print(
        "| example workshop (seed 7) | true surface to mesh, cm | Chamfer-L1, cm | worst p95 mesh error, cm |"
    )
    print("|---|---:|---:|---:|")
    for label, comp, ch, p95 in rows:
        print(f"| {label} | {comp * 100:.2f} | {ch * 100:.2f} | {p95 * 100:.1f} |")
    if not a.keep:
        shutil.rmtree(root)


if __name__ == "__main__":
    main()

"""How well the segment stage names equipment in whole scenes, measured by hand (`python benchmarks/classes.py`); not a test.

Synthetic workshops (`dtpipe synth scene`, four TLS stations, E57): seeds 1-3 with five procedural
machines of the scenes' seven kinds, seeds 4-6 with five of all ten kinds (conveyors, carts and
bins too), and, where ../shared/data/meshes is present, seeds 7-9 with two procedural machines and
three CAD meshes each (real products the classifier never saw). Each is run through
`pipelines/workshop.yaml` up to `segment` and scored by `dtpipe eval run`: per placed object, its
class, the segment found for it and the class that segment was given. A CAD class counts as right
when the classifier gives its name in dtpipe's vocabulary (`ALIASES`); a gripper, which dtpipe has
no class for, is right when left `unknown`.

Options: --seeds 1 2 ..., --keep DIR (keep scenes and runs), --json FILE. Prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
MESHES = REPO.parent / "shared" / "data" / "meshes"
ALIASES = {"robot_arm": "robot", "table_workbench": "table", "shelf_rack": "shelving"}
MIXED = {
    4: "conveyor,cart,bin,cabinet,robot",
    5: "cart,bin,conveyor,table,tank",
    6: "bin,conveyor,cart,shelving,machine_tool",
}


def scene_args(seed: int) -> list[str]:
    common = f"--seed {seed} --stations 4 --room 11x8 --resolution 0.4 --format e57".split()
    if seed <= 3:
        return [*common, "--objects", "5"]
    if seed <= 6:  # the three kinds only the classifier's views had, and two of the seven
        return [*common, "--objects", "5", "--kinds", MIXED[seed]]
    return [*common, "--objects", "2", "--meshes", str(MESHES), "--pick", "3"]


def dtpipe(*args: str, cwd: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "dtpipe", *args], cwd=cwd, capture_output=True, text=True,
                       env={**os.environ, "DTPIPE_CACHE": str(cwd / "cache")})  # fmt: skip
    if r.returncode:
        raise SystemExit(f"dtpipe {' '.join(args)} failed:\n{r.stderr}")


def run_seed(seed: int, work: Path) -> list[dict]:
    work.mkdir(parents=True, exist_ok=True)
    dtpipe("synth", "scene", "scans", *scene_args(seed), cwd=work)
    doc = yaml.safe_load((REPO / "pipelines" / "workshop.yaml").read_text())
    doc["stages"] = doc["stages"][: [s["type"] for s in doc["stages"]].index("segment") + 1]
    doc["inputs"] = ["scans/*.e57"]
    (work / "segment.yaml").write_text(yaml.safe_dump(doc))
    dtpipe("run", "segment.yaml", "--no-report", "--no-record", cwd=work)
    dtpipe("eval", "run", "out", "--truth", "scans/truth.json", cwd=work)
    rows = json.loads((work / "out" / "eval.json").read_text())["segmentation"]["objects"]
    return [{"seed": seed, "object": r["object"], "class": r["class"], "segment": r["segment"],
             "predicted": r.get("predicted_class"), "expected": ALIASES.get(r["class"], r["class"])
             if r["class"] != "gripper" else "unknown"} for r in rows]  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5, 6, 7, 8, 9])
    ap.add_argument("--keep", type=Path)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    seeds = [s for s in a.seeds if s <= 6 or MESHES.is_dir()]
    with tempfile.TemporaryDirectory() as tmp:
        base = a.keep or Path(tmp)
        rows = []
        for seed in seeds:
            rows += run_seed(seed, base / f"seed_{seed}")
            print(f"seed {seed}: " + ", ".join(f"{r['class']}->{r['predicted']}" for r in rows if r["seed"] == seed),
                  file=sys.stderr, flush=True)  # fmt: skip
    print("| seed | object | class | segment | given | right |\n|---:|---|---|---|---|:---:|")
    for r in rows:
        ok = r["predicted"] == r["expected"]
        print(f"| {r['seed']} | {r['object']} | {r['class']} | {r['segment'] or 'not found'} | "
              f"{r['predicted'] or ''} | {'yes' if ok else 'no'} |")  # fmt: skip
    found = [r for r in rows if r["segment"]]
    right = sum(r["predicted"] == r["expected"] for r in found)
    unknown = sum(r["predicted"] == "unknown" and r["expected"] != "unknown" for r in found)
    print(f"\n{len(rows)} objects placed, {len(found)} found; of those {right} named right "
          f"({right / max(len(found), 1):.0%}), {unknown} left unknown, {len(found) - right - unknown} named wrong")  # fmt: skip
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()

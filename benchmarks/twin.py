"""How complete the shipped pipeline's twins are, measured by hand (`python benchmarks/twin.py`); not a test.

Three synthetic workshops (`dtpipe synth scene`, seeds 1-3), each with three procedural machines,
three CAD meshes of ../shared/data/meshes (together every mesh the shipped model holds out from
training, and others) and one object 0.3-0.7 m from a wall, four TLS stations at 0.3 degrees in
E57. Each is run through `pipelines/workshop.yaml` as shipped and without its `complete` stage,
and scored by `dtpipe eval run --compare`: per object the share of its seen and its hidden
surface within 5 cm of the twin, and over the scene the equipment surface within 5 cm, structure
(floor and walls) within 5 cm, the twin's 95th-percentile distance to the truth, the objects
found as their own segment and which candidate the `complete` stage's self-check chose for each.

Options: --seeds 1 2 3 (4 to 26: `UNSEEN`), --meshes DIR, --keep DIR (keep the scenes
and runs there), --json FILE.
Prints Markdown tables (docs/completion.md, the issue's closing note).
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

import yaml

REPO = Path(__file__).resolve().parents[1]
# Per seed: the CAD meshes placed. The shipped model holds out kuka_kr6r900sixx, ur10e,
# ifra_conveyor, aws_desk_c and gz_cabinet (docs/model-card.md); every one of them is here.
SCENES = {
    1: ["kuka_kr6r900sixx", "aws_shelf_d", "gz_control_console"],
    2: ["ur10e", "ifra_conveyor", "ariac_parts_bin"],
    3: ["aws_desk_c", "gz_cabinet", "fanuc_m20ia"],
}
# Workshops no setting was first tuned on (--seeds 4 5: other meshes; 6-26: other layouts, poses and meshes).
UNSEEN = {
    4: ["abb_irb2400", "ariac_conveyor", "aws_pallet_jack_b"],
    5: ["ariac_kit_tray_table", "fanuc_lrmate200ic", "gz_control_console"],
    6: ["kuka_kr120r2500pro", "aws_shelf_d", "ariac_kit_tray_table"],
    7: ["kuka_kr6r900sixx", "aws_desk_c", "ifra_conveyor"],
    8: ["fanuc_m20ia", "aws_desk_c", "ariac_kit_tray_table"],
    9: ["abb_irb2400", "aws_shelf_d", "gz_cabinet"],
    # seed 1's meshes in other layouts: run once, then fixed where they failed (a tank split in
    # two, a console mirrored front to back, a console's folds read as a pipe)
    **{seed: ["kuka_kr6r900sixx", "aws_shelf_d", "gz_control_console"] for seed in range(10, 15)},
    # run after those fixes; seed 16 then failed to register (fixed), nothing else changed for them
    15: ["ur10e", "aws_pallet_jack_b", "gz_control_console"],
    16: ["fanuc_m20ia", "ariac_conveyor", "gz_cabinet"],
    17: ["abb_irb2400", "ifra_conveyor", "aws_shelf_d"],
    # run once on the lids' roofs; 19's shelving then gave the sparse faces of `boards`
    18: ["kuka_kr120r2500pro", "ariac_kit_tray_table", "gz_control_console"],
    19: ["fanuc_lrmate200ic", "ariac_parts_bin", "aws_pallet_jack_b"],
    # run once, on the skirts of `boards`
    20: ["ur10e", "robotiq_2f85", "ifra_conveyor"],
    21: ["abb_irb2400", "aws_desk_c", "gz_cabinet"],
    # run once, before the thin boards' edges (which change none of their priors)
    22: ["fanuc_lrmate200ic", "ariac_parts_bin", "aws_pallet_jack_b"],
    23: ["kuka_kr6r900sixx", "gz_cabinet", "ifra_conveyor"],
    # added with the footprints squared to their walls' returns: 24's shelving and rack shaped it, 25 and 26 checked it
    24: ["ur10e", "aws_shelf_d", "ariac_conveyor"],
    25: ["kuka_kr120r2500pro", "gz_cabinet", "aws_desk_c"],
    26: ["fanuc_m20ia", "ariac_parts_bin", "gz_control_console"],
}


def dtpipe(*args: str, cwd: Path, env: dict) -> float:
    t = time.perf_counter()
    r = subprocess.run(
        [sys.executable, "-m", "dtpipe", *args], cwd=cwd, env=env, capture_output=True, text=True
    )
    if r.returncode != 0:
        sys.exit(f"dtpipe {' '.join(args)} failed ({r.returncode}):\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}")
    return time.perf_counter() - t


def without_complete(pipeline: Path, out: Path) -> Path:
    """The pipeline with its `complete` stage taken out (the next stage reads what complete read)."""
    doc = yaml.safe_load(pipeline.read_text())
    stages = doc["stages"]
    i = next(k for k, s in enumerate(stages) if s["type"] == "complete")
    stages.pop(i)
    doc["name"] = f"{doc['name']}-without-complete"
    out.write_text(yaml.safe_dump(doc, sort_keys=False))
    return out


def chosen(output: Path) -> dict[str, str]:
    """Each completed object's segment -> the candidate the self-check chose (the USD's customData)."""
    from pxr import Usd

    stage = Usd.Stage.Open(str(output / "twin.usdc"))
    out = {}
    for prim in stage.Traverse():
        info = prim.GetCustomData().get("dtpipe")
        if isinstance(info, dict) and "completion" in info:
            out[prim.GetName()] = info["completion"]["method"]
    return out


def pct(v) -> str:
    return "-" if v is None else f"{100 * v:.1f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=sorted(SCENES))
    ap.add_argument("--meshes", type=Path, default=REPO.parent / "shared" / "data" / "meshes")
    ap.add_argument("--pipeline", type=Path, default=REPO / "pipelines" / "workshop.yaml")
    ap.add_argument("--keep", type=Path, default=None)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    if not args.meshes.is_dir():
        sys.exit(f"no CAD meshes at {args.meshes} (pass --meshes DIR)")
    work = args.keep or Path(tempfile.mkdtemp(prefix="dtpipe-twin-"))
    work.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "DTPIPE_CACHE": str(work / "cache")}
    plain = without_complete(args.pipeline, work / "without-complete.yaml")
    results = {}
    for seed in args.seeds:
        site = work / f"site_{seed}"
        only = [a for m in {**SCENES, **UNSEEN}.get(seed, SCENES[1]) for a in ("--only", m)]
        if not (site / "truth.json").exists():
            dtpipe("synth", "scene", str(site), "--seed", str(seed), "--stations", "4", "--objects", "3",
                   "--meshes", str(args.meshes), *only, "--near-wall", "1", "--resolution", "0.3",
                   "--format", "e57", cwd=work, env=env)  # fmt: skip
        t = {}
        for name, pipe in (("shipped", args.pipeline), ("without", plain)):
            t[name] = dtpipe("run", str(pipe), "--input", str(site / "*.e57"), "--output", str(site / name),
                             cwd=work, env=env)  # fmt: skip
        dtpipe("eval", "run", str(site / "shipped"), "--truth", str(site / "truth.json"),
               "--compare", str(site / "without"), cwd=work, env=env)  # fmt: skip
        results[seed] = {
            "seconds": t,
            "chosen": chosen(site / "shipped"),
            "shipped": json.loads((site / "shipped" / "eval.json").read_text()),
            "without": json.loads((site / "without" / "eval.json").read_text()),
        }
        print(
            f"seed {seed}: {t['shipped']:.0f} s shipped, {t['without']:.0f} s without complete",
            file=sys.stderr,
        )

    print(
        "| seed | object | class | seen share | seen 5 cm | hidden 5 cm | hidden 5 cm without complete | found | chosen |"
    )
    print("|---:|---|---|---:|---:|---:|---:|---|---|")
    wins: dict[str, int] = {}
    for seed, r in results.items():
        a = {s["surface"]: s for s in r["shipped"]["coverage"]["surfaces"] if s["kind"] == "object"}
        b = {s["surface"]: s for s in r["without"]["coverage"]["surfaces"]}
        found = {o["object"]: o["found"] for o in r["shipped"]["segmentation"]["objects"]}
        segment = {o["object"]: o.get("segment") for o in r["shipped"]["segmentation"]["objects"]}
        for k, s in a.items():
            method = r["chosen"].get(segment.get(k), "-")
            wins[method] = wins.get(method, 0) + 1
            print(f"| {seed} | {k} | {s['class']} | {pct(s['seen_share'])} | {pct(s['seen']['5cm'])} | "
                  f"{pct(s['hidden']['5cm'])} | {pct(b[k]['hidden']['5cm'])} | {'yes' if found.get(k) else '**no**'} | "
                  f"{method} |")  # fmt: skip
    print("\nchosen by the self-check: " + ", ".join(f"{k} {v}" for k, v in sorted(wins.items())))
    print()
    print("| seed | equipment 5 cm | seen 5 cm | hidden 5 cm, mean over objects | floor 5 cm | walls 5 cm | "
          "equipment p95 cm | found | complete s |")  # fmt: skip
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for seed, r in results.items():
        c, w = r["shipped"]["coverage"], r["without"]["coverage"]
        eq, st = c["equipment"], c["structure"]
        seg = r["shipped"]["segmentation"]
        summary = json.loads((work / f"site_{seed}" / "shipped" / "summary.json").read_text())
        took = next(
            s["compute_seconds"] for s in summary["stages"] if s["type"] == "complete"
        )  # cached: when it ran
        print(f"| {seed} | {pct(eq['all']['5cm'])} ({pct(w['equipment']['all']['5cm'])}) | {pct(eq['seen']['5cm'])} | "
              f"{pct(eq['mean_over_objects']['hidden']['5cm'])} ({pct(w['equipment']['mean_over_objects']['hidden']['5cm'])}) | "
              f"{pct(st.get('floor', {}).get('all', {}).get('5cm'))} | {pct(st.get('wall', {}).get('all', {}).get('5cm'))} | "
              f"{100 * c['accuracy']['equipment']['p95_m']:.1f} ({100 * w['accuracy']['equipment']['p95_m']:.1f}) | "
              f"{seg['found']}/{seg['placed']} | {took:.1f} |")  # fmt: skip
    print("\n(in brackets: the same pipeline without `complete`)")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1) + "\n")
    if args.keep is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()

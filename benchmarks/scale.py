"""A whole site through a pipeline at growing sizes, by hand: time, peak memory and scores against the points.

    python benchmarks/scale.py --work DIR [--points 10e6,30e6,100e6,300e6] [--set TAG.PARAM=VALUE ...]
        [--pipeline pipelines/workshop.yaml] [--stations 8] [--seed 7] [--out table.md] [--keep-cache]

Generates one synthetic workshop (`dtpipe synth scene`: 5 machines in a 14 x 9 m room, --stations
TLS stations) per size into DIR/site_<size>, the same scene each time at the scan resolution that
gives about that many points over its stations (calibrated on a coarse scan of the scene), in E57,
then rewrites every other station as LAZ (no scanner pose: those are registered from the points).
Each size is run end to end (`dtpipe run`, a fresh process and a fresh cache, no report) and scored
(`dtpipe eval run`). Prints, and writes to --out, a table of points, wall time, peak RSS, each
stage's seconds and the scores, and one of each stage's peak RSS. Every number goes to
DIR/results.json, keyed by size and --set overrides and merged across invocations, so the tables
show earlier runs too. A site folder with a truth.json is reused; a run that fails in a stage is
recorded as such and the next size runs. The LAZ rewrite reads and writes each station whole
(`dtpipe.io`), about 100 bytes a point at its peak: 4 GB for a 40M-point station.

Peak RSS: each stage's `peak_rss_bytes` from summary.json (the engine restarts the process's VmHWM
at each stage), and for the whole run the largest of those and of the child's VmHWM read from
/proc/<pid>/status every 20 ms while it runs (ru_maxrss is no use: Linux carries it over fork and
exec, and the engine's VmHWM restarts lower it). Wall time is the `dtpipe run` process's, imports included.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
ROOM, OBJECTS = "14x9", 5
CALIBRATION_RES = 2.0  # degrees: a coarse scan of the scene (thousands of points a station) to count hits
POLL_S = 0.02


def label(n: int) -> str:
    """10_000_000 -> '10M', 2_500_000 -> '2.5M', 300_000 -> '300k'."""
    return f"{n / 1e6:g}M" if n >= 1e6 else f"{n / 1e3:g}k"


def dtpipe(*args: str) -> str:
    """Run the dtpipe CLI in a fresh process; its stdout, or exit with its error."""
    r = subprocess.run([sys.executable, "-m", "dtpipe", *args], capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"dtpipe {' '.join(args)} failed ({r.returncode}):\n{r.stderr[-3000:]}")
    return r.stdout


def synth(site: Path, resolution: float, a: argparse.Namespace) -> dict:
    """The scene at `resolution` in `site` (generated unless its truth.json exists); its truth."""
    truth_path = site / "truth.json"
    if not truth_path.is_file():
        print(f"generating {site.name} at {resolution:.4f} degrees", flush=True)
        dtpipe("synth", "scene", str(site), "--seed", str(a.seed), "--stations", str(a.stations),
               "--objects", str(OBJECTS), "--room", ROOM, "--resolution", f"{resolution:.4f}",
               "--format", "e57", "--force")  # fmt: skip
    truth = json.loads(truth_path.read_text())
    spec = truth["spec"]
    if (spec["seed"], spec["stations"]) != (a.seed, a.stations):
        sys.exit(f"{site} holds seed {spec['seed']} with {spec['stations']} stations, not seed {a.seed} "
                 f"with {a.stations}: use another --work")  # fmt: skip
    return truth


def rays(resolution: float) -> int:
    """Rays a station casts at `resolution` degrees (both axes)."""
    from dtpipe.synth.scanner import TLS

    el, az = TLS(h_res_deg=resolution, v_res_deg=resolution).grid()
    return len(el) * len(az)


def resolution_for(points: int, calibration: dict) -> float:
    """The scan resolution (degrees) at which the stations return about `points` points in all:
    the calibration's share of rays that return, times the rays at that resolution (bisection)."""
    stations = calibration["stations"]
    hits = sum(s["points"] for s in stations) / sum(s["rays"] for s in stations)
    lo, hi = 0.01, 10.0
    for _ in range(50):
        mid = (lo + hi) / 2
        if hits * len(stations) * rays(mid) > points:
            lo = mid
        else:
            hi = mid
    return round((lo + hi) / 2, 4)


def convert(e57: Path, laz: Path, points: int) -> None:
    """Write the E57 station as `laz`, the same `points` points in the same order (the labels'),
    under a temporary name then renamed. A whole read and write: about 100 bytes a point at peak."""
    import laspy
    import numpy as np

    from dtpipe.io import read_scans, write_scan
    from dtpipe.synth.dataset import LAS_DATE

    (scan,) = read_scans(e57)
    if len(scan.points) != points or not np.isfinite(scan.points).all():  # LAS drops what is not finite
        sys.exit(
            f"{e57}: {len(scan.points):,} points, not {points:,} finite ones: the labels would not match"
        )
    tmp = laz.with_name(f".tmp-{laz.name}")  # keeps the suffix, which picks the writer
    write_scan(tmp, scan, created=LAS_DATE)
    with laspy.open(tmp) as f:
        if f.header.point_count != points:
            sys.exit(f"{tmp}: {f.header.point_count:,} points written of {points:,}")
    os.replace(tmp, laz)


def to_laz(site: Path, truth: dict) -> None:
    """Rewrite every other station (station_2, station_4, ...) as LAZ, resumably: each LAZ is
    renamed into place, then truth.json (atomically) names it, then its E57 goes."""
    from dtpipe.atomic import write_atomic

    for s in truth["stations"][1::2]:
        e57, laz = site / f"{s['name']}.e57", site / f"{s['name']}.laz"
        if s["file"] == e57.name:
            convert(e57, laz, s["points"])
            s["file"], s["pose_in_file"] = laz.name, False
            write_atomic(site / "truth.json", (json.dumps(truth, indent=1) + "\n").encode())
            print(f"  {e57.name} -> {laz.name} ({s['points']:,} points)", flush=True)
        e57.unlink(missing_ok=True)


def site_for(points: int, a: argparse.Namespace) -> tuple[Path, dict]:
    calibration = synth(a.work / f"calibration_seed{a.seed}_{a.stations}st", CALIBRATION_RES, a)
    site = a.work / f"site_{label(points)}"
    truth = synth(site, resolution_for(points, calibration), a)
    to_laz(site, truth)
    total = sum(s["points"] for s in truth["stations"])
    kinds = [Path(s["file"]).suffix[1:].upper() for s in truth["stations"]]
    print(f"{site.name}: {total:,} points ({total / points - 1:+.1%} of {points:,}) in "
          f"{kinds.count('E57')} E57 and {kinds.count('LAZ')} LAZ stations", flush=True)  # fmt: skip
    return site, truth


def vm_hwm(pid: int) -> int:
    """The process's VmHWM in bytes, 0 once it has gone."""
    try:
        with open(f"/proc/{pid}/status") as f:
            return next((int(ln.split()[1]) * 1024 for ln in f if ln.startswith("VmHWM:")), 0)
    except OSError:
        return 0


def run_pipeline(site: Path, run_dir: Path, a: argparse.Namespace) -> dict:
    """`dtpipe run` on the site in a fresh process and cache: wall seconds, polled peak RSS, summary."""
    out, cache = run_dir / "out", run_dir / "cache"
    for d in (out, cache):
        shutil.rmtree(d, ignore_errors=True)
    run_dir.mkdir(parents=True, exist_ok=True)
    sets = [x for s in a.set for x in ("--set", s)]
    cmd = [sys.executable, "-m", "dtpipe", "run", str(a.pipeline), "--input", str(site / "station_*"),
           "--output", str(out), "--cache", str(cache), "--no-report", *sets]  # fmt: skip
    peak = 0
    t = time.perf_counter()
    with open(run_dir / "run.log", "w") as log:
        child = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        while child.poll() is None:
            peak = max(peak, vm_hwm(child.pid))
            time.sleep(POLL_S)
    wall = time.perf_counter() - t
    if not (out / "summary.json").is_file():  # a failed stage writes one; a bad pipeline or flag does not
        sys.exit(f"dtpipe run failed ({child.returncode}):\n{(run_dir / 'run.log').read_text()[-3000:]}")
    summary = json.loads((out / "summary.json").read_text())
    if child.returncode != 0:
        print(f"dtpipe run failed ({child.returncode}): {summary.get('error')}", flush=True)
    stage_peak = max((s.get("peak_rss_bytes") or 0 for s in summary["stages"]), default=0)
    return {"wall_s": wall, "polled_peak_rss_bytes": peak, "peak_rss_bytes": max(peak, stage_peak),
            "out": str(out), "cache": str(cache), "summary": summary}  # fmt: skip


def score(run: dict, site: Path) -> dict:
    t = time.perf_counter()
    result = json.loads(dtpipe("eval", "run", run["out"], "--truth", str(site / "truth.json"), "--json"))
    run["eval_s"] = time.perf_counter() - t
    return result


def headline(ev: dict) -> dict:
    """The numbers the table shows of one eval.json (fractions, degrees, metres; None where absent)."""
    cov, reg, seg = ev.get("coverage") or {}, ev.get("registration") or {}, ev.get("segmentation") or {}
    eq, st = cov.get("equipment", {}), cov.get("structure", {})
    return {
        "equipment_5cm": {p: eq.get(p, {}).get("5cm") for p in ("all", "seen", "hidden")},
        "floor_5cm": st.get("floor", {}).get("all", {}).get("5cm"),
        "walls_5cm": st.get("wall", {}).get("all", {}).get("5cm"),
        "structure_5cm": st.get("all", {}).get("all", {}).get("5cm"),
        "max_rotation_deg": reg.get("max_rotation_deg"),
        "max_translation_m": reg.get("max_translation_m"),
        "stations_registered": reg.get("registered"),
        "objects_found": seg.get("found"),
    }


def key_of(points: int, sets: list[str]) -> str:
    return " ".join([label(points), *sets])


def merge(results_path: Path, key: str, row: dict) -> dict:
    """Add `row` under `key` to results.json (written atomically) and return all of it."""
    from dtpipe.atomic import write_atomic

    results = json.loads(results_path.read_text()) if results_path.is_file() else {}
    results[key] = row
    write_atomic(results_path, (json.dumps(results, indent=1) + "\n").encode())
    return results


def pct(v) -> str:
    return "-" if v is None else f"{100 * v:.1f}"


def num(v) -> str:
    return "-" if v is None else f"{v:,}"


def gib(v) -> str:
    return "-" if not v else f"{v / 2**30:.2f}"


def status(row: dict) -> str:
    """'ok', or 'failed at <stage>'."""
    failed = [s["tag"] for s in row["stages"] if s["status"] == "failed"]
    return f"failed at {failed[0]}" if failed else row["status"]


def stage_tags(rows: list[dict]) -> list[str]:
    return list(dict.fromkeys(s["tag"] for r in rows for s in r["stages"]))


def times_table(rows: list[dict]) -> list[str]:
    """Markdown: per row the points, wall time, peak RSS, each stage's seconds and the scores."""
    tags = stage_tags(rows)
    head = ["size", "--set", "points in", "after ingest", "wall s", "peak RSS GiB", *(f"{t} s" for t in tags),
            "equipment 5 cm all / seen / hidden %", "floor / walls 5 cm %", "worst station ° / cm", "status"]  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|---|---|" + "---:|" * (len(head) - 2)]
    for r in rows:
        by_tag, h = {s["tag"]: s for s in r["stages"]}, r["headline"]
        eq = " / ".join(pct(h["equipment_5cm"][p]) for p in ("all", "seen", "hidden"))
        rot, trans = h["max_rotation_deg"], h["max_translation_m"]
        worst = "-" if rot is None else f"{rot:.3f} / {100 * trans:.2f}"
        cells = [label(r["points_target"]), " ".join(r["sets"]) or "-", f"{r['points_in']:,}",
                 num(r["points_after_ingest"]), f"{r['wall_s']:.0f}", gib(r["peak_rss_bytes"]),
                 *(f"{by_tag[t]['seconds']:.1f}" if t in by_tag else "-" for t in tags),
                 eq, f"{pct(h['floor_5cm'])} / {pct(h['walls_5cm'])}", worst, status(r)]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def memory_table(rows: list[dict]) -> list[str]:
    """Markdown: per row each stage's peak RSS (summary.json) and the whole run's, GiB."""
    tags = stage_tags(rows)
    lines = [
        "| size | --set | " + " | ".join(tags) + " | whole run |",
        "|---|---|" + "---:|" * (len(tags) + 1),
    ]
    for r in rows:
        by_tag = {s["tag"]: s for s in r["stages"]}
        cells = [label(r["points_target"]), " ".join(r["sets"]) or "-"]
        cells += [gib(by_tag.get(t, {}).get("peak_rss_bytes")) for t in tags] + [gib(r["peak_rss_bytes"])]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def tables(results: dict) -> str:
    """Both tables, a row per result, smallest first."""
    rows = sorted(results.values(), key=lambda r: (r["points_target"], r["sets"]))
    return "\n".join([*times_table(rows), "", "Peak RSS per stage, GiB:", "", *memory_table(rows)])


def run_dir_for(points: int, sets: list[str]) -> str:
    """run_10M, or run_10M_<hash of the overrides> with --set."""
    tail = f"_{hashlib.sha1(' '.join(sets).encode()).hexdigest()[:8]}" if sets else ""
    return f"run_{label(points)}{tail}"


STAGE_KEYS = (
    "tag",
    "type",
    "status",
    "seconds",
    "persist_seconds",
    "record_seconds",
    "peak_rss_bytes",
    "counts",
)


def row_of(points: int, a: argparse.Namespace, site: Path, truth: dict, run: dict, ev: dict) -> dict:
    """What results.json keeps of one size's run: its numbers, the stages' and the whole eval.json."""
    summary = run.pop("summary")
    stages = [{k: s.get(k) for k in STAGE_KEYS} for s in summary["stages"]]
    ingest = next(s for s in stages if s["type"] == "ingest")
    kinds = [Path(s["file"]).suffix[1:] for s in truth["stations"]]
    return {"points_target": points, "sets": a.set, "pipeline": str(a.pipeline), "site": str(site),
            "stations": {k: kinds.count(k) for k in ("e57", "laz")},
            "points_in": sum(s["points"] for s in truth["stations"]),
            "points_after_ingest": ingest["counts"].get("points"), **run, "run_seconds": summary.get("seconds"),
            "status": summary["status"], "error": summary.get("error"), "stages": stages,
            "headline": headline(ev), "eval": ev, "when": time.strftime("%Y-%m-%d %H:%M:%S"),
            "machine": f"{platform.node()}, {os.cpu_count()} CPUs"}  # fmt: skip


def bench(points: int, a: argparse.Namespace) -> tuple[str, dict]:
    """Generate (or reuse) the site of `points`, run and score it; (results key, row)."""
    site, truth = site_for(points, a)
    key = key_of(points, a.set)
    print(f"running {a.pipeline.name} on {site.name} {' '.join(a.set)}", flush=True)
    run = run_pipeline(site, a.work / run_dir_for(points, a.set), a)
    ev = score(run, site) if run["summary"]["status"] == "ok" else {}
    if not a.keep_cache:
        shutil.rmtree(run.pop("cache"), ignore_errors=True)
    print(f"{key}: {run['summary']['status']}, {run['wall_s']:.0f} s, peak {gib(run['peak_rss_bytes'])} GiB")
    return key, row_of(points, a, site, truth, run, ev)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--points", default="10e6,30e6,100e6,300e6")
    ap.add_argument("--set", action="append", default=[], metavar="TAG.PARAM=VALUE")
    ap.add_argument("--pipeline", type=Path, default=REPO / "pipelines" / "workshop.yaml")
    ap.add_argument("--stations", type=int, default=8)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--keep-cache", action="store_true", help="keep the runs' caches (for eval or report)")
    a = ap.parse_args()
    a.work, a.pipeline = a.work.resolve(), a.pipeline.resolve()
    a.work.mkdir(parents=True, exist_ok=True)
    results = {}
    for n in (int(float(x)) for x in a.points.split(",")):
        results = merge(a.work / "results.json", *bench(n, a))
    text = tables(results)
    print(f"\n## {a.pipeline.name} at scale ({a.work})\n\n{text}")
    if a.out:
        a.out.write_text(text + "\n")


if __name__ == "__main__":
    main()

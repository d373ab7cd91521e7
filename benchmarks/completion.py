"""Completion benchmarks, run by hand (`python benchmarks/completion.py`); not tests.

Per preset (`small`, `paper`): parameters and multiply-accumulates of one forward pass (2048 points,
torch's FLOP counter / 2), inference milliseconds per object at batch 1 and 8, seconds per
self-supervised training step at batch 8 (forward, the four losses, backward, AdamW), and the peak
resident memory of each measurement. Prints a Markdown table; the paper's figures (64.92 M,
3.22 GMac, 13.3 ms on an RTX 4070) for comparison. Then the `complete` stage with the shipped model
on one 20,000-point object, end to end (resampling, alignment, the network, free space, normals).

Options: --repeat N (default 5, medians), --threads N (default: torch's).
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time

import torch


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def timed(fn, repeat: int) -> float:
    fn()  # warm-up
    out = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return statistics.median(out)


def main() -> None:
    from dtpipe.completion.losses import self_supervised
    from dtpipe.completion.model import PRESETS, FMPNet, count_macs, count_parameters

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--threads", type=int, default=0)
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads\n")
    print(
        "| preset | parameters | GMac | ms/object, batch 1 | ms/object, batch 8 | s/training step (batch 8) | peak RSS MiB |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name in ("small", "paper"):
        torch.manual_seed(0)
        model = FMPNet(PRESETS[name])
        params, macs = count_parameters(model), count_macs(model)
        model.eval()
        x1, x8 = torch.randn(1, 2048, 3) * 0.3, torch.randn(8, 2048, 3) * 0.3
        with torch.no_grad():
            b1 = timed(lambda: model(x1), a.repeat) * 1000  # noqa: B023
            b8 = timed(lambda: model(x8), a.repeat) * 1000 / 8  # noqa: B023
        model.train()
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=1e-4)
        g = torch.Generator().manual_seed(0)

        def step() -> None:
            loss, _ = self_supervised(model, x8, generator=g)  # noqa: B023
            opt.zero_grad()  # noqa: B023
            loss.backward()
            opt.step()  # noqa: B023

        s = timed(step, max(2, a.repeat // 2))
        print(
            f"| {name} | {params / 1e6:.2f} M | {macs / 1e9:.2f} | {b1:.0f} | {b8:.0f} | {s:.2f} | {peak_rss_mib():.0f} |"
        )
    print("| FMPNet (paper, Table 6) | 64.92 M | 3.22 | 13.3 (GPU) | | | |")
    stage_timings(a.repeat)


def stage_timings(repeat: int) -> None:
    """The `complete` stage with the shipped model on one object as a scanner sees it: three faces
    of a 1 x 0.6 x 0.8 m box, 20,000 points, one station 1.6 m up at the origin."""
    import numpy as np

    from dtpipe import registry
    from dtpipe.artifacts import PointCloud

    rng = np.random.default_rng(0)
    pts = rng.uniform([2.5, 1.7, 0.0], [3.5, 2.3, 0.8], (20_000, 3))
    face = rng.integers(0, 3, len(pts))
    for axis, value in ((0, 2.5), (1, 1.7), (2, 0.8)):
        pts[face == axis, axis] = value
    head = np.eye(4)
    head[2, 3] = 1.6
    cloud = PointCloud(pts.astype(np.float32), sensor_index=np.zeros(len(pts), np.uint16), sensors=head[None],
                       sensor_names=("st",), name="object_01", meta={"kind": "object"})  # fmt: skip
    stage = registry.get("complete")
    print()
    for free in (True, False):
        config = stage.config.model_validate({"free_space": free})
        ms = timed(lambda: stage.run((cloud,), config), repeat) * 1000  # noqa: B023
        print(f"complete stage, shipped model, one 20,000-point object, free_space {free}: {ms:.0f} ms")


if __name__ == "__main__":
    main()

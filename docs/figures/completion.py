"""Draw docs/img/completion.png: the shipped model on held-out CAD scans, one row per object.

Columns: the partial scan, the model's completion, the ground truth (all 2048 points in the
evaluation frame: complete shape's box centred, longest side 1), seen from the side the scanner
did not see (the view direction is the opposite of the partial's centroid offset from the box
centre, in plan). Each row is titled with the pair's CD-l2 x 1e4 for the partial and the model.

    .venv/bin/python docs/figures/completion.py [--pairs build/weights/cad] [--model shipped]
        [--objects kuka_kr6r900sixx,ur10e,ifra_conveyor,aws_desk_c,gz_cabinet] [--view 0]
        [--out docs/img/completion.png]

Deterministic (the model runs in eval mode on the stored pairs).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]


def main() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from dtpipe.completion import checkpoint
    from dtpipe.completion.data import PairSet, box_frame, normalise
    from dtpipe.completion.evaluate import complete, metrics
    from dtpipe.completion.shipped import SHIPPED

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", default=str(ROOT / "build/weights/cad"))
    ap.add_argument("--model", default="shipped")
    ap.add_argument("--objects", default="kuka_kr6r900sixx,ur10e,ifra_conveyor,aws_desk_c,gz_cabinet")
    ap.add_argument("--view", type=int, default=0, help="which view of each object")
    ap.add_argument("--out", default=str(ROOT / "docs/img/completion.png"))
    a = ap.parse_args()

    names = a.objects.split(",")
    pairs = PairSet.load(a.pairs, set(names))
    model, _ = checkpoint.load(SHIPPED if a.model == "shipped" else a.model)
    model.eval()
    rows = []
    for name in names:
        picks = [i for i, o in enumerate(pairs.objects) if o == name]
        i = picks[min(a.view, len(picks) - 1)]
        gt_raw, part_raw = pairs.complete[i : i + 1], pairs.partial[i : i + 1]
        frame = box_frame(gt_raw)
        gt, part = normalise(gt_raw, *frame), normalise(part_raw, *frame)
        with torch.no_grad():
            pred = complete(model, part)
        cd = (float(metrics(part, gt)["cd_l2"][0]), float(metrics(pred, gt)["cd_l2"][0]))
        rows.append((name, pairs.classes[i], part[0].numpy(), pred[0].numpy(), gt[0].numpy(), cd))

    fig = plt.figure(figsize=(9, 3 * len(rows)))
    for r, (name, cls, part, pred, gt, (cd_part, cd_pred)) in enumerate(rows):
        off = part[:, :2].mean(0)
        azim = float(np.degrees(np.arctan2(-off[1], -off[0]))) if np.linalg.norm(off) > 1e-3 else 45.0
        panels = ((part, "partial scan", f"CD-l2 {cd_part:.0f}", "0.35"),
                  (pred, "FMPNet (shipped)", f"CD-l2 {cd_pred:.0f}", "tab:blue"),
                  (gt, "ground truth", f"{name} ({cls})", "tab:green"))  # fmt: skip
        for c, (pts, title, sub, colour) in enumerate(panels):
            ax = fig.add_subplot(len(rows), 3, 3 * r + c + 1, projection="3d")
            ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=0.6, c=colour, depthshade=False, linewidths=0)
            ax.set_xlim(-0.5, 0.5), ax.set_ylim(-0.5, 0.5), ax.set_zlim(-0.5, 0.5)
            ax.set_box_aspect((1, 1, 1))
            ax.view_init(elev=20, azim=azim)
            ax.set_axis_off()
            ax.set_title(f"{title}\n{sub}", fontsize=9)
    fig.suptitle("Held-out CAD scans, seen from the side the scanner missed (x 1e4)", fontsize=11)
    fig.tight_layout()
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(a.out, dpi=110)
    print(f"wrote {a.out}")
    for name, _, _, _, _, (cd_part, cd_pred) in rows:
        print(f"{name}: partial CD-l2 {cd_part:.1f}, model {cd_pred:.1f}")


if __name__ == "__main__":
    main()

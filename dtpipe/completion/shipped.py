"""Where the model shipped inside the package lives: the `small` preset, pretrained on procedural
equipment and fine-tuned on virtual scans of CAD meshes by `make weights` (scripts/train_shipped.sh).
Until that model is committed the files are absent, and `complete` / `dtpipe eval completion` need
a model given explicitly."""

from __future__ import annotations

from pathlib import Path

SHIPPED = Path(__file__).resolve().parent / "weights" / "fmpnet-small"  # .safetensors + .json

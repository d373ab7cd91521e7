"""Where the model shipped inside the package lives: the `small` preset, pretrained on procedural
equipment and fine-tuned on virtual scans of CAD meshes by `make weights` (scripts/train_shipped.sh);
data, recipe and scores in docs/model-card.md. It is the `complete` stage's default model and
`dtpipe eval completion`'s."""

from __future__ import annotations

from pathlib import Path

SHIPPED = Path(__file__).resolve().parent / "weights" / "fmpnet-small"  # .safetensors + .json

"""The model shipped inside the package: the `small` preset, pretrained on procedural equipment
and fine-tuned on virtual scans of CAD meshes (docs/model-card.md says how, and how well)."""

from __future__ import annotations

from pathlib import Path

SHIPPED = Path(__file__).resolve().parent / "weights" / "fmpnet-small"  # .safetensors + .json

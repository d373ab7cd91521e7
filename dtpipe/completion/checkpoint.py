"""Model files: weights as safetensors plus a JSON description, never pickle.

A model is two files side by side: ``<name>.safetensors`` (the state dict) and ``<name>.json``
(``{"format": 1, "model": FMPNetConfig, "weights_sha256": ..., ...}`` plus whatever the trainer
adds: data, steps, seed, losses). Loading builds the network from the JSON config and fills it from
the tensors; nothing in either file is executed. Files are written to a temporary name and renamed.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch

from dtpipe.completion.model import FMPNet, FMPNetConfig
from dtpipe.errors import BadInput

FORMAT = 1
MAX_WEIGHTS_BYTES = 4 << 30  # read whole into memory to be checked


def paths(stem: str | Path) -> tuple[Path, Path]:
    """(weights, description) of a model named by its stem or either file."""
    p = Path(stem)
    if p.suffix in (".safetensors", ".json"):
        p = p.with_suffix("")
    return p.with_suffix(".safetensors"), p.with_suffix(".json")


def _replace(path: Path, data: bytes) -> None:
    from dtpipe.atomic import write_atomic

    write_atomic(path, data)


def save(stem: str | Path, model: FMPNet, info: dict | None = None) -> Path:
    """Write the model's weights and description; returns the weights path."""
    from safetensors.torch import save

    weights, desc = paths(stem)
    weights.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    blob = save(state, metadata={"format": str(FORMAT)})
    _replace(weights, blob)
    doc = {"format": FORMAT, **(info or {}), "model": model.config.to_dict(),
           "weights_sha256": hashlib.sha256(blob).hexdigest()}  # fmt: skip
    _replace(desc, (json.dumps(doc, indent=1) + "\n").encode())
    return weights


def describe(stem: str | Path) -> dict:
    """The JSON description of a model."""
    _, desc = paths(stem)
    if not desc.is_file():
        raise BadInput(
            str(desc),
            "no model description",
            fix="pass a model saved by `dtpipe train` (name.json + name.safetensors)",
        )
    try:
        doc = json.loads(desc.read_text())
    except ValueError as err:
        raise BadInput(str(desc), f"not JSON: {err}") from None
    if not isinstance(doc, dict):
        raise BadInput(str(desc), f"not a dtpipe model description (a JSON {type(doc).__name__})")
    if doc.get("format") != FORMAT or "model" not in doc:
        raise BadInput(str(desc), f"not a dtpipe model description (format {doc.get('format')})",
                       expected=f"format {FORMAT} with a 'model' config")  # fmt: skip
    return doc


def load(stem: str | Path, device: str | torch.device = "cpu") -> tuple[FMPNet, dict]:
    """The model and its description. Checks the weights against the recorded SHA-256."""
    from safetensors.torch import load as load_tensors

    weights, desc = paths(stem)
    doc = describe(stem)
    if not weights.is_file():
        raise BadInput(str(weights), "no weights file next to the description", fix="copy both files")
    if weights.stat().st_size > MAX_WEIGHTS_BYTES:
        raise BadInput(str(weights), f"{weights.stat().st_size:,} bytes; dtpipe reads models up to "
                       f"{MAX_WEIGHTS_BYTES:,} (the shipped one is 12 MB)")  # fmt: skip
    blob = weights.read_bytes()
    if hashlib.sha256(blob).hexdigest() != doc.get("weights_sha256"):
        raise BadInput(str(weights), "weights do not match the SHA-256 in their description",
                       fix="the files are from different models or damaged; save them again")  # fmt: skip
    try:
        config = FMPNetConfig.from_dict(doc["model"])
    except (TypeError, ValueError, AttributeError) as err:
        raise BadInput(str(desc), f"bad model config: {err}") from None
    try:
        tensors = load_tensors(blob)
    except Exception as err:  # safetensors' own error type, for a truncated or foreign file
        raise BadInput(str(weights), f"not a safetensors file ({str(err).splitlines()[0]})",
                       fix="pass the .safetensors file `dtpipe train` wrote") from None  # fmt: skip
    stored = sum(t.numel() for t in tensors.values())
    with torch.device("meta"):  # sizes only: a config asking for billions of parameters allocates nothing
        wanted = sum(p.numel() for p in FMPNet(config).state_dict().values())
    if wanted != stored:
        raise BadInput(str(desc), f"the config describes a network of {wanted:,} values, the weights hold {stored:,}",
                       fix="the description does not belong to these weights; save the model again")  # fmt: skip
    model = FMPNet(config)
    try:
        model.load_state_dict(tensors, strict=True)
    except RuntimeError as err:
        raise BadInput(
            str(weights), f"weights do not fit the described network: {str(err).splitlines()[0]}"
        ) from None
    return model.to(device).eval(), doc


def weights_sha256(stem: str | Path) -> str:
    """The recorded SHA-256 of a model's weights (what cache keys use)."""
    return describe(stem)["weights_sha256"]


def save_state(path: Path, tensors: dict[str, torch.Tensor], info: dict) -> None:
    """Trainer state (optimizer moments, RNG) as safetensors, with JSON-able `info` in its metadata."""
    from safetensors.torch import save

    blob = save(
        {k: v.detach().cpu().contiguous() for k, v in tensors.items()}, metadata={"info": json.dumps(info)}
    )
    _replace(path, blob)


def load_state(path: Path) -> tuple[dict[str, torch.Tensor], dict]:
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:
        info = json.loads(f.metadata()["info"])
        return {k: f.get_tensor(k) for k in f.keys()}, info

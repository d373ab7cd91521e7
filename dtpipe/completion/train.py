"""Training and fine-tuning FMPNet (paper 5.1-5.2, 4.5), resumable.

`train(data, out, config)` trains into the folder `out`:

    out/model.safetensors, out/model.json   the latest weights and their description (checkpoint.py)
    out/state.safetensors                    optimizer moments and the RNG, to resume exactly
    out/curves.json, curves.png, curves.mcap the loss curves (every `log_every` steps)

and, rerun with the same config, resumes from the last checkpoint. Defaults are the paper's recipe
(P2C's): AdamW, lr 1e-4, weight decay 1e-4, lr factor ``max(0.9 ** (epoch / 20), 0.02)``, batch-norm
momentum ``max(0.9 * 0.5 ** (epoch / 21), 0.01)``, both per whole epoch, augmentation as in 5.1.

Fine-tuning (`TrainConfig.init` a trained model) freezes the encoder levels in `freeze` and gives
levels their own learning rates (`level_lr`); the paper's Table 4 is `FINETUNE`. Levels are
numbered 1..6: level 1 includes the patch embedding, every level its geometric attention, its
self-attention and its projection to the next level. "fpn" names the pyramid (laterals, output
convs, memory positions); the decoder always trains at `lr`.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from pathlib import Path

import torch
from pydantic import Field, model_validator

from dtpipe.completion import ABLATIONS, checkpoint
from dtpipe.completion.data import Augment, PairSet, box_frame, normalise
from dtpipe.completion.frozen import FrozenConfig
from dtpipe.completion.losses import LossConfig, self_supervised, supervised
from dtpipe.completion.model import PRESETS, FMPNet, FMPNetConfig, set_bn_momentum
from dtpipe.errors import BadInput

MODES = ("self-supervised", "supervised")


class TrainConfig(FrozenConfig):
    """A training run: network preset (or `init`), schedules, fine-tuning, augmentation and losses.
    Saved with every checkpoint; resuming needs the same one (`steps` and logging aside)."""

    preset: str = "small"
    mode: str = "self-supervised"
    steps: int = 10_000
    batch: int = 8
    lr: float = 1e-4
    weight_decay: float = 1e-4
    lr_decay: float = Field(
        0.9, description="Factor every `lr_every` epochs (smoothly), floored at `lr_floor`."
    )
    lr_every: float = 20.0
    lr_floor: float = 0.02
    bn_momentum: float = 0.9
    bn_decay: float = 0.5
    bn_every: float = 21.0
    bn_floor: float = 0.01
    seed: int = 0
    log_every: int = 10
    checkpoint_every: int = 250
    init: str | None = Field(None, description="A model to start from (fine-tuning).")
    freeze: tuple[int, ...] = Field((), description="Encoder levels kept fixed.")
    level_lr: dict[str, float] = Field(
        default_factory=dict, description='"1".."6" or "fpn" -> learning rate.'
    )
    without: tuple[str, ...] = Field((), description="Ablations (ABLATIONS), for a new model.")
    augment: Augment = Augment()
    loss: LossConfig = LossConfig()

    @model_validator(mode="after")
    def _check(self) -> TrainConfig:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.init is None and self.preset not in PRESETS:
            raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {self.preset!r}")
        if self.steps < 1 or self.batch < 1 or self.lr <= 0:
            raise ValueError(
                f"need steps >= 1, batch >= 1, lr > 0; got {self.steps}, {self.batch}, {self.lr}"
            )
        bad = sorted(set(self.level_lr) - {*map(str, range(1, 7)), "fpn"})
        if bad:
            raise ValueError(f"level_lr keys are encoder levels '1'..'6' or 'fpn', got {bad}")
        unknown = sorted(set(self.without) - set(ABLATIONS))
        if unknown:
            raise ValueError(f"without names ablations {sorted(ABLATIONS)}, got {unknown}")
        if self.init and set(self.without) - {"normal-term"}:
            raise ValueError(
                "an ablated network is trained from scratch: without takes only normal-term with init"
            )
        return self

    def network(self) -> FMPNetConfig:
        """The preset's network with this config's ablations applied."""
        off = set(self.without)
        return PRESETS[self.preset].replace(geometric_attention="geometric-attention" not in off,
                                            pyramid="pyramid" not in off, cross_attention="cross-attention" not in off)  # fmt: skip

    def losses(self) -> LossConfig:
        return self.loss.replace(normal=0.0) if "normal-term" in self.without else self.loss


# Paper Table 4: encoder levels 1-3 frozen, 4-5 at 1e-5, level 6 and the pyramid at 1e-4.
FINETUNE = {"freeze": (1, 2, 3), "level_lr": {"4": 1e-5, "5": 1e-5, "6": 1e-4, "fpn": 1e-4}}


def _part_of(name: str) -> str:
    """Which part of FMPNet a parameter belongs to: an encoder level "1".."6", "fpn" or "decoder"."""
    head, _, rest = name.partition(".")
    if head in ("embed", "pos"):
        return "1"
    if head in ("geo", "attn", "down"):
        return str(int(rest.split(".")[0]) + 1)
    if head in ("lateral", "smooth", "mem_pos"):
        return "fpn"
    return "decoder"


def param_groups(model: FMPNet, config: TrainConfig) -> list[dict]:
    """AdamW groups: frozen levels get requires_grad False; each other part its learning rate."""
    groups: dict[float, list] = {}
    for name, p in model.named_parameters():
        part = _part_of(name)
        if part.isdigit() and int(part) in config.freeze:
            p.requires_grad_(False)
            continue
        p.requires_grad_(True)
        groups.setdefault(config.level_lr.get(part, config.lr), []).append(p)
    return [{"params": ps, "lr": lr, "initial_lr": lr} for lr, ps in sorted(groups.items())]


def schedules(config: TrainConfig, epoch: int) -> tuple[float, float]:
    """(learning-rate factor, batch-norm momentum) at a whole epoch."""
    lr = max(config.lr_decay ** (epoch / config.lr_every), config.lr_floor)
    bn = max(config.bn_momentum * config.bn_decay ** (epoch / config.bn_every), config.bn_floor)
    return lr, bn


def _state_tensors(opt: torch.optim.Optimizer, g: torch.Generator) -> tuple[dict, dict]:
    sd = opt.state_dict()
    tensors = {"rng": g.get_state()}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            tensors[f"opt.{pid}.{k}"] = v if torch.is_tensor(v) else torch.tensor(v)
    groups = [
        {k: v for k, v in grp.items() if k != "params"} | {"params": grp["params"]}
        for grp in sd["param_groups"]
    ]
    return tensors, {"param_groups": groups}


def _restore(opt: torch.optim.Optimizer, g: torch.Generator, tensors: dict, info: dict) -> None:
    state: dict[int, dict] = {}
    for key, v in tensors.items():
        if key.startswith("opt."):
            _, pid, name = key.split(".", 2)
            state.setdefault(int(pid), {})[name] = v
    opt.load_state_dict({"state": state, "param_groups": info["param_groups"]})
    g.set_state(tensors["rng"])


def _curves(out: Path, history: list[dict], title: str) -> None:
    """curves.json always; curves.png (matplotlib) and curves.mcap (Foxglove: /train/loss) when written."""
    (out / "curves.json").write_text(json.dumps(history) + "\n")
    _plot(out / "curves.png", history, title)
    _record(out / "curves.mcap", history)


def _plot(path: Path, history: list[dict], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    steps = [h["step"] for h in history]
    for key in ("total", *[k for k in history[-1] if k not in ("step", "epoch", "lr", "total", "seconds")]):
        ax.plot(steps, [h[key] for h in history], label=key, lw=1.6 if key == "total" else 1.0)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("weighted loss")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(f".tmp-{path.name}")
    fig.savefig(tmp, format="png")
    plt.close(fig)
    tmp.replace(path)


def _record(path: Path, history: list[dict]) -> None:
    from mcap.writer import Writer

    tmp = path.with_name(f".tmp-{path.name}")
    with open(tmp, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="dtpipe")
        keys = sorted({k for h in history for k in h})
        schema = w.register_schema(
            "dtpipe.TrainLoss", "jsonschema",
            json.dumps({"type": "object", "properties": {k: {"type": "number"} for k in keys}}).encode(),
        )  # fmt: skip
        channel = w.register_channel("/train/loss", "json", schema)
        for h in history:
            ns = int(h.get("seconds", 0) * 1e9)
            w.add_message(channel, log_time=ns, data=json.dumps(h).encode(), publish_time=ns)
        w.finish()
    tmp.replace(path)


def _comparable(config: dict) -> dict:
    """What must match to resume: everything but how long and how often to log and save."""
    return {k: v for k, v in config.items() if k not in ("steps", "log_every", "checkpoint_every")}


def train(data: PairSet, out: str | Path, config: TrainConfig,
          progress: Callable[[int, int, dict], None] | None = None) -> dict:  # fmt: skip
    """Train (or resume training) into `out`; returns the final description of the model."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if len(data) < config.batch:
        raise BadInput(
            str(data.root),
            f"{len(data)} pairs for a batch of {config.batch}",
            fix="make more pairs or lower --batch",
        )
    if config.mode == "supervised" and data.complete is None:
        raise BadInput(str(data.root / "index.json"), "partial scans only: supervised training needs complete shapes",
                       fix="train self-supervised (the default), which learns from partial scans alone")  # fmt: skip
    torch.manual_seed(config.seed)
    g = torch.Generator().manual_seed(config.seed)
    if config.init:
        model, init_doc = checkpoint.load(config.init)
        model.train()
    else:
        model, init_doc = FMPNet(config.network()), None
    opt = torch.optim.AdamW(param_groups(model, config), lr=config.lr, weight_decay=config.weight_decay)
    base = [grp["lr"] for grp in opt.param_groups]
    history: list[dict] = []
    step, elapsed = 0, 0.0
    state_path = out / "state.safetensors"
    if state_path.is_file() and checkpoint.paths(out / "model")[1].is_file():
        tensors, info = checkpoint.load_state(state_path)
        if _comparable(info["config"]) != _comparable(config.to_dict()):
            raise BadInput(str(state_path), "holds a run with another configuration",
                           fix="train into an empty folder, or rerun with the same options to resume")  # fmt: skip
        resumed, _ = checkpoint.load(out / "model")
        model.load_state_dict(resumed.state_dict())
        model.train()
        _restore(opt, g, tensors, info)
        step, elapsed, history = info["step"], info["seconds"], info["history"]

    per_epoch = max(1, len(data) // config.batch)
    title = f"FMPNet {config.preset if not config.init else 'fine-tuning'} ({config.mode}), {len(data)} pairs"
    if config.without:
        title += ", without " + ", ".join(config.without)
    info_base = {"data": str(data.root), "pairs": len(data), "train": config.to_dict(),
                 "init": init_doc.get("weights_sha256") if init_doc else None}  # fmt: skip

    def save() -> dict:
        desc = {**info_base, "steps": step, "epochs": step / per_epoch, "seconds": round(elapsed, 1),
                "final_loss": history[-1] if history else None}  # fmt: skip
        checkpoint.save(out / "model", model, desc)
        tensors, st = _state_tensors(opt, g)
        checkpoint.save_state(state_path, tensors, {**st, "config": config.to_dict(), "step": step,
                                                    "seconds": elapsed, "history": history})  # fmt: skip
        if history:
            _curves(out, history, title)
        return desc

    model.train()
    window: dict[str, float] = {}
    while step < config.steps:
        t0 = time.perf_counter()
        epoch = step // per_epoch
        factor, momentum = schedules(config, epoch)
        for grp, lr in zip(opt.param_groups, base, strict=True):
            grp["lr"] = lr * factor
        set_bn_momentum(model, momentum)
        idx = torch.randint(0, len(data), (config.batch,), generator=g)
        partial = data.partial[idx]
        frame = box_frame(partial)
        x = normalise(partial, *frame)
        if config.mode == "self-supervised":
            x = config.augment(x, g)
            loss, parts = self_supervised(model, x, config.losses(), g)
        else:
            x, y = config.augment(x, g, normalise(data.complete[idx], *frame))
            loss, parts = supervised(model, x, y, config.losses())
        if not math.isfinite(loss.item()):
            raise FloatingPointError(
                f"loss became {loss.item()} at step {step}; lower --lr or check the data"
            )
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        elapsed += time.perf_counter() - t0
        for k, v in {"total": loss.item(), **parts}.items():
            window[k] = window.get(k, 0.0) + v
        if step % config.log_every == 0 or step == config.steps:
            n = (step - 1) % config.log_every + 1
            row = {"step": step, "epoch": step / per_epoch, "lr": opt.param_groups[-1]["lr"], "seconds": elapsed,
                   **{k: v / n for k, v in window.items()}}  # fmt: skip
            history.append(row)
            window = {}
        if progress:
            progress(step, config.steps, parts)
        if step % config.checkpoint_every == 0:
            save()
    return save()


def with_finetune_defaults(config: TrainConfig) -> TrainConfig:
    """`config` with the paper's Table 4 freezing and per-level learning rates where it sets none."""
    return config.replace(
        freeze=config.freeze or FINETUNE["freeze"],
        level_lr=config.level_lr or dict(FINETUNE["level_lr"]),
    )

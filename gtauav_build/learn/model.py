"""The retrieval encoder: a timm backbone shared by both views, L2-normalised output.

A checkpoint carries ``config`` (backbone, img_size, mean/std, embedding size,
separate_weights, training arguments), so ``load_checkpoint`` rebuilds the
model with nothing else.
"""

from __future__ import annotations

import difflib
import math
import os
import pickle
from pathlib import Path

import torch
from torch import nn

from ..errors import InputError, UsageError, one_line
from ..log import get_logger
from ..tables.atomic import atomic_path
from ..tables.reports import BEST_PT, LAST_PT, TRAIN_LOG
from ..tables.schema import check
from . import MAX_IMG_SIZE
from .release import load_parts, non_finite, release_parts, to_release
from .weights import PACKAGED, load_packaged, no_source_message, read_state_file

log = get_logger("train")

DEFAULT_BACKBONE = "mobilenetv3_small_100"


def check_backbone(name: str) -> None:
    """Refuse a name timm does not know, suggesting the closest ones."""
    import timm

    if name in timm.list_models() or timm.is_model(name):
        return
    close = difflib.get_close_matches(name, timm.list_models(), n=5, cutoff=0.5)
    hint = f"; did you mean {', '.join(close)}?" if close else "; see timm.list_models()"
    raise UsageError(f"--backbone {name!r} is not a timm model{hint}")


def create_backbone(name: str, hub: bool = False, **kwargs) -> nn.Module:
    """timm.create_model(name, num_classes=0), dropping kwargs that are None (model defaults win).

    ``hub=True`` asks timm for its hub weights (a network); packaged and file
    weights are loaded afterwards by :func:`build_model`.
    """
    import timm

    check_backbone(name)
    kwargs = {k: v for k, v in kwargs.items() if v is not None}
    try:
        return timm.create_model(name, pretrained=hub, num_classes=0, **kwargs)
    except Exception as exc:  # hub downloads fail offline with several kinds of errors
        if hub:
            raise UsageError(
                f"--hub: cannot fetch weights for {name} from timm's hub ({type(exc).__name__}: {str(exc)[:160]}); "
                "this needs a network; use --weights FILE for local weights"
            ) from exc
        raise UsageError(f"--backbone {name}: {exc}") from exc


class Encoder(nn.Module):
    """The retrieval encoder: one timm backbone for both views (or one per view), L2-normalised output, a
    learnable temperature."""
    def __init__(self, config: dict, hub: bool = False):
        super().__init__()
        self.config = dict(config)
        extra = {"img_size": config["img_size"]} if config.get("pass_img_size") else {}
        self.drone = create_backbone(config["backbone"], hub, **extra)
        self.satellite = create_backbone(config["backbone"], hub, **extra) if config.get("separate_weights") else None
        self.logit_scale = nn.Parameter(torch.tensor(math.log(1.0 / config.get("temperature", 1.0))))
        self.frozen: list[nn.Module] = []

    def backbones(self) -> list[nn.Module]:
        """The drone backbone, and the satellite one with separate weights."""
        return [self.drone] + ([self.satellite] if self.satellite is not None else [])

    def freeze(self, stages: int) -> None:
        """Freeze the stem and the first ``stages`` stages of each backbone (no gradient, BatchNorm
        statistics kept): the early, high-resolution layers are the costly ones to train on a CPU and
        the ones ImageNet features serve best as they are. ``stages < 0`` freezes nothing."""
        self.frozen = [m for net in self.backbones() for m in early_modules(net, stages)] if stages >= 0 else []
        for m in self.frozen:
            m.requires_grad_(False)
        self.train(self.training)

    def train(self, mode: bool = True):
        """Set train/eval mode; frozen layers stay in eval mode (their BatchNorm statistics kept)."""
        super().train(mode)
        for m in self.frozen:
            m.eval()
        return self

    def encode(self, x: torch.Tensor, view: str = "drone") -> torch.Tensor:
        """L2-normalised embeddings of a batch of images of ``view`` (drone or satellite)."""
        net = self.satellite if (view == "satellite" and self.satellite is not None) else self.drone
        return nn.functional.normalize(net(x).float(), dim=-1)

    def forward(self, drone: torch.Tensor, satellite: torch.Tensor):
        """Embeddings of both views."""
        return self.encode(drone, "drone"), self.encode(satellite, "satellite")

    def scale(self) -> torch.Tensor:
        """The logit scale 1 / temperature, capped at 100."""
        return self.logit_scale.exp().clamp(max=100.0)


def early_modules(net: nn.Module, stages: int) -> list[nn.Module]:
    """The stem and the first ``stages`` stages of a timm backbone, in forward order.

    Stages are the children of its ``blocks`` / ``stages`` / ``layers`` container
    (EfficientNet, MobileNet, ConvNeXt, ...) or its ``layer1`` .. ``layer4``
    children (ResNet); the stem is every child before the first stage."""
    children = list(net.named_children())
    for i, (name, child) in enumerate(children):
        if name in ("blocks", "stages", "layers") and isinstance(child, (nn.Sequential, nn.ModuleList)):
            stem, stage_list = [c for _, c in children[:i]], list(child)
            break
        if name == "layer1":
            stem = [c for _, c in children[:i]]
            stage_list = [c for n, c in children[i:] if n.startswith("layer")]
            break
    else:
        raise UsageError(f"--freeze: cannot find the stages of {type(net).__name__}; use --freeze -1 (train all layers)")
    if stages > len(stage_list):
        raise UsageError(f"--freeze {stages}: {type(net).__name__} has {len(stage_list)} stages")
    return stem + stage_list[:stages]


def set_grad_checkpointing(model: "Encoder") -> None:
    """timm's activation checkpointing on every backbone (recomputes activations in the backward pass)."""
    for net in model.backbones():
        if not hasattr(net, "set_grad_checkpointing"):
            raise UsageError(f"--grad-checkpointing: timm's {model.config['backbone']} does not offer it; "
                             "use --grad-cache CHUNK to save memory instead")
        net.set_grad_checkpointing(True)


def data_config(backbone: nn.Module, img_size: int) -> dict:
    """The backbone's input normalisation (mean, std) and the square input size."""
    import timm

    cfg = timm.data.resolve_data_config({}, model=backbone)
    return {"mean": list(cfg["mean"]), "std": list(cfg["std"]), "img_size": img_size}


def check_init(backbone: str, pretrained: bool, weights, hub: bool) -> bool:
    """Refuse a backbone or weights choice that cannot work, before any data is read.

    Args:
        backbone: the timm name.
        pretrained: ImageNet weights wanted.
        weights: a local weights file, or None.
        hub: allow timm's hub for names without a packaged source.

    Returns:
        True when the weights come from a packaged source.

    Raises:
        UsageError, InputError: naming the option and what would work.
    """
    check_backbone(backbone)
    if weights is not None and pretrained:
        raise UsageError("give --pretrained or --weights FILE, not both")
    if hub and not pretrained:
        raise UsageError("--hub goes with --pretrained (timm's hub weights for names without a packaged source)")
    if weights is not None and not Path(weights).is_file():
        raise InputError(f"{weights}: weights file not found")
    packaged = pretrained and backbone in PACKAGED
    if pretrained and not packaged and not hub:
        raise UsageError(no_source_message(backbone))
    return packaged


def build_model(backbone: str, img_size: int, separate_weights: bool = False, pretrained: bool = False,
                weights: Path | None = None, temperature: float = 1.0, hub: bool = False) -> Encoder:
    """The encoder with its initial weights.

    Args:
        backbone: the timm name.
        img_size: the input side in pixels.
        separate_weights: one backbone per view instead of the shared one.
        pretrained: packaged ImageNet weights (or timm's hub with ``hub``).
        weights: a local weights file (timm, Game4Loc or Sample4Geo checkpoint).
        temperature: the initial temperature of the logit scale.
        hub: allow timm's hub for names without a packaged source.

    Returns:
        The Encoder; ``config["init"]`` records where its weights came from, so a checkpoint says so too.
    """
    packaged = check_init(backbone, pretrained, weights, hub)
    parts = release_parts(read_state_file(Path(weights))) if weights is not None else None
    if parts is not None and parts.satellite is not None and not separate_weights:
        log.info(f"{weights}: holds a drone and a satellite backbone (model1 / model2): separate weights, as it has")
        separate_weights = True
    config = {"backbone": backbone, "img_size": img_size, "separate_weights": separate_weights,
              "temperature": temperature}
    if "vit" in backbone or "deit" in backbone or "swin" in backbone:
        config["pass_img_size"] = True
    model = Encoder(config, hub=pretrained and not packaged)
    model.config.update(data_config(model.drone, img_size))  # the backbone's own mean/std
    if parts is not None:
        init = load_parts(parts, model, backbone, weights)
        _log_placed(weights, init)
    elif packaged:
        init = load_packaged(backbone, model.drone)
        if model.satellite is not None:  # read and checked once, for both
            model.satellite.load_state_dict(model.drone.state_dict())
    elif pretrained:
        init = {"kind": "hub", "model": backbone, "source": "timm hub"}
    else:
        init = {"kind": "random"}
    model.config["init"] = init
    model.eval()
    try:
        with torch.no_grad():
            out = model.encode(torch.zeros(1, 3, img_size, img_size))
    except Exception as exc:
        raise UsageError(f"--img-size {img_size}: the {backbone} backbone cannot take it ({exc})") from exc
    model.config["embedding_dim"] = int(out.shape[-1])
    return model


def _log_placed(weights, init: dict) -> None:
    """One line saying what --weights did with the file's keys; a warning when tensors stay random."""
    placed = ", ".join(f"{n} in the {view} backbone" for view, n in init["tensors"].items())
    scale = "" if init["logit_scale"] is None else f", logit scale {init['logit_scale']:.3f} (its temperature)"
    prefix = f", '{init['prefix_stripped']}' prefix removed" if init["prefix_stripped"] else ""
    log.info(f"{weights}: {init['layout']} layout{prefix}: {placed}{scale}; {init['unused']} key(s) unused"
             + "".join(f"; {d} left out" for d in init["dropped"]))
    missing = sum(init["missing"].values())
    if missing:
        log.warning(f"{weights}: {missing} backbone tensor(s) keep their random start, e.g. {init['missing_first']}")


def save_checkpoint(path: Path, model: Encoder, extra: dict) -> None:
    """The model's config and weights, with ``extra``, into ``path`` atomically.

    Args:
        path: the checkpoint file.
        model: the Encoder.
        extra: more entries (optimizer, epoch, ...).
    """
    with atomic_path(Path(path)) as tmp:
        torch.save({"config": model.config, "state_dict": model.state_dict(), **extra}, tmp)


def load_checkpoint(path: Path, map_location="cpu") -> tuple[Encoder, dict]:
    """The model a checkpoint describes (its own config) and the checkpoint dict."""
    path = Path(path)
    try:  # tensors and plain types only: a file that smuggles in Python objects is refused, never run
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        raise InputError(f"{path}: holds Python objects besides tensors and plain values, which are not loaded "
                         f"(they could run code); give a checkpoint written by `gtauav train` "
                         f"({one_line(exc, 160)})") from None
    except Exception as exc:
        raise InputError(f"{path}: not a readable checkpoint ({one_line(exc, 200)})") from None
    if not isinstance(ckpt, dict) or "config" not in ckpt or "state_dict" not in ckpt:
        raise InputError(f"{path}: not a gtauav checkpoint (no config/state_dict)")
    check(ckpt["config"], CHECKPOINT_CONFIG, f"{path}: config", "give a checkpoint written by `gtauav train`",
          InputError)
    try:
        model = Encoder(ckpt["config"])
    except UsageError as exc:  # the backbone named inside the file, not an option the user gave
        raise InputError(f"{path}: its config names backbone {ckpt['config']['backbone']!r}, which this timm "
                         f"cannot build ({str(exc).partition(': ')[2][:160]}); update timm, or give another "
                         "checkpoint") from None
    bad = non_finite(ckpt["state_dict"]) if isinstance(ckpt["state_dict"], dict) else None
    if bad is not None:
        raise InputError(f"{path}: tensor {bad} holds NaN or infinite values (a run that diverged); give an "
                         f"earlier checkpoint, e.g. {BEST_PT}")
    try:
        model.load_state_dict(ckpt["state_dict"])
    except (RuntimeError, TypeError) as exc:
        raise InputError(f"{path}: its weights do not fit backbone {ckpt['config']['backbone']} "
                         f"({one_line(exc)})") from None
    return model, ckpt


CHECKPOINT_CONFIG = {  # what a checkpoint's config must hold for a model to be built from it
    "type": "object",
    "required": ["backbone", "img_size", "mean", "std"],
    "properties": {
        "backbone": {"type": "string", "minLength": 1},
        "img_size": {"type": "integer", "minimum": 8, "maximum": MAX_IMG_SIZE},
        "mean": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3},
        "std": {"type": "array", "items": {"type": "number", "exclusiveMinimum": 0}, "minItems": 3, "maxItems": 3},
        "temperature": {"type": "number", "exclusiveMinimum": 0},
        "separate_weights": {"type": "boolean"},
        "pass_img_size": {"type": "boolean"},
        "embedding_dim": {"type": "integer", "minimum": 1},
    },
}


RUN_CHECKPOINTS = (BEST_PT, LAST_PT)


def export_release(checkpoint: Path, out: Path, overwrite: bool = False) -> dict:
    """`gtauav export checkpoint`: a checkpoint in the official layout (release.to_release) at ``out``.

    Args:
        checkpoint: a `gtauav train` checkpoint.
        out: the .pth to write: never the input itself, nor a training run's best.pt or last.pt.
        overwrite: replace another file at ``out``.

    Returns:
        The model's config.

    Raises:
        UsageError: naming --out.
    """
    checkpoint, out = Path(checkpoint), Path(out)
    if out.exists() and checkpoint.exists() and os.path.samefile(out, checkpoint):
        raise UsageError(f"--out {out}: that is the checkpoint being exported; write the release beside it, "
                         f"e.g. --out {checkpoint.with_suffix('.pth').name}")
    if out.name in RUN_CHECKPOINTS and (out.parent / TRAIN_LOG).is_file():
        raise UsageError(f"--out {out}: that is a training run's own checkpoint ({out.parent} holds {TRAIN_LOG}); "
                         "give the release another name, e.g. --out release.pth")
    if out.exists() and not overwrite:
        raise UsageError(f"--out {out} exists; pass --overwrite to replace it")
    model, _ = load_checkpoint(checkpoint)
    with atomic_path(out) as tmp:
        torch.save(to_release(model), tmp)
    return model.config


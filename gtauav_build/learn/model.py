"""The retrieval encoder: a timm backbone shared by both views, L2-normalised output.

A checkpoint carries ``config`` (backbone, img_size, mean/std, embedding size,
separate_weights, training arguments), so ``load_checkpoint`` rebuilds the
model with nothing else.
"""

from __future__ import annotations

import difflib
import math
from pathlib import Path

import torch
from torch import nn

from ..errors import InputError, UsageError

DEFAULT_BACKBONE = "mobilenetv3_small_100"


def check_backbone(name: str) -> None:
    import timm

    if name in timm.list_models() or timm.is_model(name):
        return
    close = difflib.get_close_matches(name, timm.list_models(), n=5, cutoff=0.5)
    hint = f"; did you mean {', '.join(close)}?" if close else "; see timm.list_models()"
    raise UsageError(f"--backbone {name!r} is not a timm model{hint}")


def create_backbone(name: str, pretrained: bool = False, **kwargs) -> nn.Module:
    """timm.create_model(name, num_classes=0), dropping kwargs that are None (model defaults win)."""
    import timm

    check_backbone(name)
    kwargs = {k: v for k, v in kwargs.items() if v is not None}
    try:
        return timm.create_model(name, pretrained=pretrained, num_classes=0, **kwargs)
    except Exception as exc:  # hub downloads fail offline with several kinds of errors
        if pretrained:
            raise UsageError(
                f"--pretrained: cannot fetch weights for {name} from timm's hub ({type(exc).__name__}: {exc}); "
                "this needs a network; use --weights FILE for local weights"
            ) from exc
        raise UsageError(f"--backbone {name}: {exc}") from exc


class Encoder(nn.Module):
    def __init__(self, config: dict, pretrained: bool = False):
        super().__init__()
        self.config = dict(config)
        extra = {"img_size": config["img_size"]} if config.get("pass_img_size") else {}
        self.drone = create_backbone(config["backbone"], pretrained, **extra)
        self.satellite = create_backbone(config["backbone"], pretrained, **extra) if config.get("separate_weights") else None
        self.logit_scale = nn.Parameter(torch.tensor(math.log(1.0 / config.get("temperature", 1.0))))

    def encode(self, x: torch.Tensor, view: str = "drone") -> torch.Tensor:
        net = self.satellite if (view == "satellite" and self.satellite is not None) else self.drone
        return nn.functional.normalize(net(x).float(), dim=-1)

    def forward(self, drone: torch.Tensor, satellite: torch.Tensor):
        return self.encode(drone, "drone"), self.encode(satellite, "satellite")

    def scale(self) -> torch.Tensor:
        return self.logit_scale.exp().clamp(max=100.0)


def data_config(backbone: nn.Module, img_size: int) -> dict:
    import timm

    cfg = timm.data.resolve_data_config({}, model=backbone)
    return {"mean": list(cfg["mean"]), "std": list(cfg["std"]), "img_size": img_size}


def build_model(backbone: str, img_size: int, separate_weights: bool = False, pretrained: bool = False,
                weights: Path | None = None, temperature: float = 1.0) -> Encoder:
    config = {"backbone": backbone, "img_size": img_size, "separate_weights": separate_weights,
              "temperature": temperature}
    if "vit" in backbone or "deit" in backbone or "swin" in backbone:
        config["pass_img_size"] = True
    model = Encoder(config, pretrained=pretrained)
    model.config.update(data_config(model.drone, img_size))  # the backbone's own mean/std
    if weights is not None:
        report = load_backbone_weights(model, Path(weights))
        model.config["weights"] = str(weights)
        model.weights_report = report
    model.eval()
    try:
        with torch.no_grad():
            out = model.encode(torch.zeros(1, 3, img_size, img_size))
    except Exception as exc:
        raise UsageError(f"--img-size {img_size}: the {backbone} backbone cannot take it ({exc})") from exc
    model.config["embedding_dim"] = int(out.shape[-1])
    return model


def load_backbone_weights(model: Encoder, path: Path) -> dict:
    if not path.exists():
        raise InputError(f"{path}: weights file not found")
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            state = load_file(str(path))
        else:
            state = torch.load(path, map_location="cpu", weights_only=True)
            state = state.get("state_dict", state.get("model", state)) if isinstance(state, dict) else state
    except Exception as exc:
        raise InputError(f"{path}: cannot read weights ({exc})") from exc
    res = model.drone.load_state_dict(state, strict=False)
    if model.satellite is not None:
        model.satellite.load_state_dict(state, strict=False)
    report = {"missing": list(res.missing_keys), "unexpected": list(res.unexpected_keys)}
    from ..log import get_logger

    get_logger("train").info(
        f"{path}: loaded; {len(report['missing'])} missing key(s){' e.g. ' + report['missing'][0] if report['missing'] else ''}, "
        f"{len(report['unexpected'])} unexpected{' e.g. ' + report['unexpected'][0] if report['unexpected'] else ''}"
    )
    return report


def save_checkpoint(path: Path, model: Encoder, extra: dict) -> None:
    from ..tables.atomic import atomic_path

    with atomic_path(Path(path)) as tmp:
        torch.save({"config": model.config, "state_dict": model.state_dict(), **extra}, tmp)


def load_checkpoint(path: Path, map_location="cpu") -> tuple[Encoder, dict]:
    path = Path(path)
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as exc:
        raise InputError(f"{path}: not a readable checkpoint ({exc})") from exc
    if not isinstance(ckpt, dict) or "config" not in ckpt or "state_dict" not in ckpt:
        raise InputError(f"{path}: not a gtauav checkpoint (no config/state_dict)")
    model = Encoder(ckpt["config"])
    try:
        model.load_state_dict(ckpt["state_dict"])
    except RuntimeError as exc:
        raise InputError(f"{path}: its weights do not fit backbone {ckpt['config'].get('backbone')} ({str(exc)[:200]})") from exc
    return model, ckpt

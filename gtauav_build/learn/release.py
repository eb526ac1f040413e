"""Checkpoints of the official Game4Loc and Sample4Geo code, in and out.

Their models keep the timm backbone under ``model`` (shared weights) or under
``model1`` (the query view: drone) and ``model2`` (the reference view:
satellite), beside a ``logit_scale`` parameter holding log(1 / temperature), as
ours does. DataParallel adds a ``module.`` prefix. Plain timm state dicts (no
prefix) load too. :func:`release_parts` splits a state dict into these parts,
:func:`load_parts` places them into an Encoder and says what it did with every
key, :func:`to_release` writes ours in the official layout.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ..errors import InputError
from ..tables.manifest import file_sha256


@dataclass
class ReleaseParts:
    """A state dict split by the official layout."""
    layout: str  # "game4loc-shared", "game4loc-separate" or "timm"
    drone: dict
    satellite: dict | None
    logit_scale: torch.Tensor | None
    other: list = field(default_factory=list)  # keys of none of the parts
    stripped: str | None = None  # "module." when DataParallel's prefix was removed


def _sub(state: dict, prefix: str) -> dict:
    return {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}


def release_parts(state: dict) -> ReleaseParts:
    """Split ``state`` into drone and satellite backbones and the logit scale (see the module docstring)."""
    stripped = None
    if state and all(k.startswith("module.") for k in state):
        state, stripped = _sub(state, "module."), "module."
    scale = state.get("logit_scale")
    if any(k.startswith(("model1.", "model2.")) for k in state):
        drone, sat, layout = _sub(state, "model1."), _sub(state, "model2."), "game4loc-separate"
        known = ("model1.", "model2.")
    elif any(k.startswith("model.") for k in state):
        drone, sat, layout, known = _sub(state, "model."), None, "game4loc-shared", ("model.",)
    else:
        drone = {k: v for k, v in state.items() if k != "logit_scale"}
        return ReleaseParts("timm", drone, None, scale, [], stripped)
    other = [k for k in state if not k.startswith(known) and k != "logit_scale"]
    return ReleaseParts(layout, drone, sat or None, scale, other, stripped)


def non_finite(state: dict) -> str | None:
    """The first key of ``state`` whose floating tensor holds NaN or inf (None when every one is finite)."""
    return next((k for k, v in state.items() if torch.is_tensor(v) and v.is_floating_point()
                 and not bool(torch.isfinite(v).all())), None)


def _place(part: dict, backbone: torch.nn.Module, path) -> tuple[int, list[str], list[str]]:
    """Load the tensors of ``part`` that fit ``backbone`` by name and shape: (how many weights fit, the
    backbone's tensors left as they were, the part's unused keys). Counters (BatchNorm's num_batches_tracked)
    are loaded but not counted: a file of which only they fit gives the model nothing."""
    own = backbone.state_dict()
    fitting = {k: v for k, v in part.items() if k in own and tuple(own[k].shape) == tuple(v.shape)}
    bad = non_finite(fitting)
    if bad is not None:
        raise InputError(f"{path}: tensor {bad} holds NaN or infinite values; every embedding would be NaN: give "
                         "weights that trained without diverging")
    backbone.load_state_dict(fitting, strict=False)
    missing = [k for k in own if k not in fitting and not k.endswith("num_batches_tracked")]
    weights = sum(not k.endswith("num_batches_tracked") for k in fitting)
    return weights, missing, [k for k in part if k not in fitting]


def load_parts(parts: ReleaseParts, model, name: str, path) -> dict:
    """Place a release's tensors into ``model`` by key and shape.

    Args:
        parts: the release's drone and satellite state dicts (ReleaseParts).
        model: the Encoder.
        name: the release kind, for the record.
        path: the file, for the record and errors.

    Returns:
        The init record: what went where.

    Raises:
        InputError: the drone part places no tensor.
    """
    placed, missing, unused = {}, {}, {}
    for view, net in (("drone", model.drone), ("satellite", model.satellite)):
        if net is None:
            continue
        part = parts.satellite if view == "satellite" and parts.satellite is not None else parts.drone
        placed[view], missing[view], unused[view] = _place(part, net, path)
    if not placed["drone"]:
        raise InputError(f"{path}: none of its {len(parts.drone)} backbone tensors ({parts.layout} layout) fits timm's "
                         f"{name} by name and shape; give a state dict of this backbone (timm key names, or a "
                         "Game4Loc / Sample4Geo checkpoint of it)")
    scale = parts.logit_scale
    fix = "drop the key, or give the checkpoint its training wrote"
    if scale is not None and scale.numel() != 1:
        raise InputError(f"{path}: its logit_scale is a {' x '.join(map(str, scale.shape))} tensor, not one number "
                         f"(log(1 / temperature)); {fix}")
    if scale is not None and not bool(torch.isfinite(scale).all()):
        raise InputError(f"{path}: its logit_scale is {float(scale)}, not a finite number; {fix}")
    if parts.logit_scale is not None:
        with torch.no_grad():
            model.logit_scale.copy_(parts.logit_scale.reshape(()).to(model.logit_scale.dtype))
    dropped = (["model2 (satellite weights; the model shares one backbone)"] if parts.satellite is not None
               and model.satellite is None else [])
    return {"kind": "file", "model": name, "file": str(path), "sha256": file_sha256(path), "layout": parts.layout,
            "prefix_stripped": parts.stripped,
            "tensors": placed, "missing": {v: len(m) for v, m in missing.items()},
            "missing_first": next((m[0] for m in missing.values() if m), None),
            "unused": sum(len(u) for u in unused.values()) + len(parts.other), "dropped": dropped,
            "logit_scale": None if parts.logit_scale is None else float(parts.logit_scale)}


def to_release(model) -> dict:
    """Our Encoder's weights in the official layout: ``model.*`` (or ``model1.*`` / ``model2.*`` with separate
    weights) and ``logit_scale``, as Game4Loc's DesModel and Sample4Geo's TimmModel name them."""
    if model.satellite is None:
        out = {f"model.{k}": v for k, v in model.drone.state_dict().items()}
    else:
        out = {f"model1.{k}": v for k, v in model.drone.state_dict().items()}
        out.update({f"model2.{k}": v for k, v in model.satellite.state_dict().items()})
    out["logit_scale"] = model.logit_scale.detach().clone()
    return out

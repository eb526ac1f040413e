"""Official Game4Loc / Sample4Geo checkpoints in and out, with state dicts built the way their model classes
build them (not the way our loader expects)."""

import numpy as np
import pytest
import timm
import torch

from gtauav_build.learn.model import build_model, save_checkpoint

from .conftest import invoke

NAME, SIZE = "mobilenetv3_small_050", 64


class DesModel(torch.nn.Module):
    """As the official Game4Loc code lays its model out: the timm backbone under `model` (shared weights) or
    `model1` (query: drone) and `model2` (reference: satellite), and `logit_scale` = log(1 / 0.07)."""

    def __init__(self, model_name, share_weights=True):
        super().__init__()
        self.share_weights = share_weights
        if share_weights:
            self.model = timm.create_model(model_name, pretrained=False, num_classes=0)
        else:
            self.model1 = timm.create_model(model_name, pretrained=False, num_classes=0)
            self.model2 = timm.create_model(model_name, pretrained=False, num_classes=0)
        self.logit_scale = torch.nn.Parameter(torch.ones([]) * np.log(1 / 0.07))


def _same(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_a_game4loc_checkpoint_loads_with_every_backbone_tensor_placed(tmp_path):
    torch.manual_seed(5)
    official = DesModel(NAME)
    with torch.no_grad():
        official.logit_scale.fill_(3.3)
    wrapped = tmp_path / "dp.pth"  # saved from a DataParallel: every key under module.
    torch.save({f"module.{k}": v for k, v in official.state_dict().items()}, wrapped)
    model = build_model(NAME, SIZE, weights=wrapped)
    init = model.config["init"]
    assert init["layout"] == "game4loc-shared" and init["prefix_stripped"] == "module."
    weights = [k for k in official.model.state_dict() if not k.endswith("num_batches_tracked")]  # counters not counted
    assert init["tensors"] == {"drone": len(weights)} and sum(init["missing"].values()) == 0
    assert _same(model.drone, official.model) and float(model.logit_scale.detach()) == pytest.approx(3.3)
    # separate weights: model1 is the drone's, model2 the satellite's; the model follows the file
    separate = DesModel(NAME, share_weights=False)
    torch.save(separate.state_dict(), tmp_path / "sep.pth")
    model = build_model(NAME, SIZE, weights=tmp_path / "sep.pth")
    assert model.satellite is not None and _same(model.drone, separate.model1) and _same(model.satellite, separate.model2)
    assert model.config["separate_weights"] and model.config["init"]["layout"] == "game4loc-separate"


def test_export_writes_what_the_official_model_loads(tmp_path):
    torch.manual_seed(6)
    ours = build_model(NAME, SIZE)
    with torch.no_grad():
        ours.logit_scale.fill_(2.5)
    save_checkpoint(tmp_path / "best.pt", ours, {"epoch": 0})
    out = tmp_path / "best-game4loc.pth"
    r = invoke("export", "checkpoint", tmp_path / "best.pt", "--format", "game4loc", "--out", out)
    assert r.exit_code == 0 and str(out) in r.output, r.output
    official = DesModel(NAME)
    result = official.load_state_dict(torch.load(out, weights_only=True), strict=True)
    assert not result.missing_keys and not result.unexpected_keys  # every tensor placed
    assert _same(official.model, ours.drone) and float(official.logit_scale.detach()) == pytest.approx(2.5)
    x = torch.randn(2, 3, SIZE, SIZE)
    official.eval()
    ours.eval()
    with torch.no_grad():
        torch.testing.assert_close(torch.nn.functional.normalize(official.model(x), dim=-1), ours.encode(x))
    r = invoke("export", "checkpoint", tmp_path / "best.pt", "--out", out)
    assert r.exit_code == 2 and "--overwrite" in r.output

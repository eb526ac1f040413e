"""The paper's recipe on the CPU: label smoothing, the gradient cache (exact against a full-batch step), precision."""

import pytest
import torch
import torch.nn.functional as F

from gtauav_build.learn.loss import InfoNCE, WeightedInfoNCE
from gtauav_build.learn.recipes import RECIPES, apply_recipe
from gtauav_build.learn.step import cached_backward, plain_backward

from .conftest import invoke


def test_label_smoothed_infonce_is_torch_cross_entropy_with_label_smoothing():
    g = torch.Generator().manual_seed(0)
    q = F.normalize(torch.randn(6, 5, generator=g, dtype=torch.float64), dim=1)
    r = F.normalize(torch.randn(6, 5, generator=g, dtype=torch.float64), dim=1)
    scale = torch.tensor(7.0, dtype=torch.float64)
    logits = scale * q @ r.T
    labels = torch.arange(6)
    want = (F.cross_entropy(logits, labels, label_smoothing=0.1) + F.cross_entropy(logits.T, labels, label_smoothing=0.1)) / 2
    got = InfoNCE(smoothing=0.1)(q, r, torch.rand(6, generator=g, dtype=torch.float64), scale)
    assert float(got) == pytest.approx(float(want), rel=1e-12)
    iou = torch.rand(6, generator=g, dtype=torch.float64)  # weighted: the smoothing mixes in the uniform row too
    alpha = torch.sigmoid(5 * iou)
    t = 0.8 * (torch.diag(alpha) + ((1 - alpha) / 6)[:, None]) + 0.2 / 6
    by_hand = (-(t * logits.log_softmax(1)).sum(1).mean() - (t * logits.T.log_softmax(1)).sum(1).mean()) / 2
    assert float(WeightedInfoNCE(5.0, 0.2)(q, r, iou, scale)) == pytest.approx(float(by_hand), rel=1e-12)


class TinyPair(torch.nn.Module):
    """A two-view encoder with dropout and BatchNorm: what the cache must replay and must not double-count."""

    def __init__(self, dropout: float):
        super().__init__()
        torch.manual_seed(3)
        self.net = torch.nn.Sequential(torch.nn.Linear(12, 16), torch.nn.BatchNorm1d(16), torch.nn.ReLU(),
                                       torch.nn.Dropout(dropout), torch.nn.Linear(16, 8))
        self.logit_scale = torch.nn.Parameter(torch.tensor(2.0))

    def scale(self):
        return self.logit_scale.exp()

    def forward(self, d, t):
        return F.normalize(self.net(d), dim=1), F.normalize(self.net(t), dim=1)


def _grads(model):
    return {n: p.grad.detach().clone() for n, p in model.named_parameters() if p.grad is not None}


def test_grad_cache_gives_the_chunked_batch_gradient_with_dropout_replayed():
    """With dropout and train-mode BatchNorm, the gradient is that of the whole batch embedded chunk by chunk
    (the same masks in both passes), and BatchNorm's running statistics move once per chunk."""
    g = torch.Generator().manual_seed(1)
    d, t, iou = torch.randn(10, 12, generator=g), torch.randn(10, 12, generator=g), torch.rand(10, generator=g)
    loss_fn, cpu = WeightedInfoNCE(5.0, 0.1), torch.device("cpu")

    ref = TinyPair(0.3).train()
    torch.manual_seed(7)
    parts = [ref(d[a:b], t[a:b]) for a, b in ((0, 3), (3, 7), (7, 10))]  # chunks of 3-4, with graphs
    loss = loss_fn(torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts]), iou, ref.scale())
    loss.backward()

    got = TinyPair(0.3).train()
    torch.manual_seed(7)
    cached, n = cached_backward(got, got, d, t, iou, loss_fn, "fp32", cpu, 1, None, chunk=4)  # 10 in 3 chunks
    assert n == 10 and float(cached) == pytest.approx(float(loss.detach()), rel=1e-6)
    want, have = _grads(ref), _grads(got)
    assert want.keys() == have.keys() and "logit_scale" in have
    for k in want:
        torch.testing.assert_close(have[k], want[k], rtol=1e-5, atol=1e-7)
    bn_ref, bn_got = ref.net[1], got.net[1]
    torch.testing.assert_close(bn_got.running_mean, bn_ref.running_mean)
    assert int(bn_got.num_batches_tracked) == int(bn_ref.num_batches_tracked) == 6  # 3 chunks x 2 views, once


@pytest.mark.slow
def test_grad_cache_equals_a_full_batch_step_on_a_vit():
    """LayerNorm model, no dropout: the cached gradient is the full-batch gradient (MES-sized batch, IoU weights)."""
    from gtauav_build.learn.model import build_model

    g = torch.Generator().manual_seed(2)
    d, t, iou = torch.randn(8, 3, 64, 64, generator=g), torch.randn(8, 3, 64, 64, generator=g), torch.rand(8, generator=g)
    loss_fn, cpu = WeightedInfoNCE(5.0), torch.device("cpu")
    grads, losses = [], []
    for cache in (0, 3):
        torch.manual_seed(0)
        model = build_model("vit_tiny_patch16_224", 64).train()
        if cache:
            loss, _ = cached_backward(model, model, d, t, iou, loss_fn, "fp32", cpu, 1, None, chunk=cache)
        else:
            loss, _ = plain_backward(model, model, d, t, iou, loss_fn, "fp32", cpu, 1, None)
        grads.append(_grads(model))
        losses.append(float(loss))
    assert losses[0] == pytest.approx(losses[1], rel=1e-6)
    worst = max(float((grads[1][k] - grads[0][k]).norm() / grads[0][k].norm().clamp_min(1e-12)) for k in grads[0])
    assert worst < 1e-5, worst


def test_a_recipe_fills_in_what_the_command_line_leaves_out():
    given = {"backbone": "resnet18", "lr": 3e-4, "loss": "infonce", "epochs": 1, "clip": 5.0}
    opts, lines = apply_recipe("game4loc-cross", given, explicit={"backbone", "lr", "loss"})
    assert opts["backbone"] == "resnet18" and opts["lr"] == 3e-4  # given: kept
    assert opts["clip"] == 100.0 and opts["epochs"] == 5 and opts["img_size"] == 384 and opts["recipe"] == "game4loc-cross"
    assert opts["label_smoothing"] == 0.1  # the official InfoNCE baseline
    assert any("lr = 0.0003 (given; the recipe's is 0.0001)" in line for line in lines)
    assert apply_recipe("game4loc-same", {}, set())[0]["epochs"] == 20
    assert RECIPES["game4loc-cross"]["backbone"] == "vit_base_patch16_rope_reg1_gap_256.sbb_in1k"


@pytest.mark.slow
def test_train_cli_records_the_recipe_and_trains_with_a_gradient_cache(small_dataset, tmp_path):
    import torch

    run = tmp_path / "run"
    r = invoke("train", small_dataset, "--out", run, "--recipe", "game4loc-cross", "--backbone", "mobilenetv3_small_050",
               "--no-pretrained", "--no-hub", "--img-size", "32", "--batch-size", "16", "--epochs", "1",
               "--grad-cache", "5", "--eval-every", "0", "--precision", "bf16", "--train-pairs", "positive")
    assert r.exit_code == 0, r.output
    train = torch.load(run / "last.pt", weights_only=True)["config"]["train"]
    assert train["recipe"] == "game4loc-cross" and train["clip"] == 100.0 and train["warmup_epochs"] == 0.1
    assert train["grad_cache"] == 5 and train["precision"] == "bf16" and train["label_smoothing"] == 0.0
    assert train["backbone"] == "mobilenetv3_small_050" and train["temperature"] == 0.07


def test_bf16_embeddings_are_normalised_fp32_and_close_to_fp32(tmp_path):
    import cv2
    import numpy as np

    from gtauav_build.learn.data import embed_images
    from gtauav_build.learn.model import build_model

    rng = np.random.default_rng(0)
    paths = []
    for i in range(4):
        paths.append(tmp_path / f"{i}.png")
        cv2.imwrite(str(paths[-1]), rng.integers(0, 255, (40, 40, 3), dtype=np.uint8))
    torch.manual_seed(0)
    model = build_model("resnet18", 32)
    cpu = torch.device("cpu")
    full = embed_images(model, paths, "drone", 2, cpu, precision="fp32")
    half = embed_images(model, paths, "drone", 2, cpu, precision="bf16")
    assert half.dtype == np.float32 and np.allclose(np.linalg.norm(half, axis=1), 1, atol=1e-5)
    assert (full * half).sum(1).min() > 0.99 and not np.array_equal(full, half)  # bf16 really ran


def test_the_gpu_check_runs_at_toy_sizes():
    """#39 item 4: benchmarks/gpu_check.py runs anywhere with --tiny, so it cannot rot before a GPU runs it."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, str(root / "benchmarks" / "gpu_check.py"), "--tiny", "--device", "cpu",
                          "--matchers", "xfeat"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    text = out.stdout
    assert "gpu_check on cpu" in text and "fp32      plain" in text and "fp32      cache" in text, text
    assert "eval embedding, fp32:" in text and "xfeat " in text, text


def test_auto_precision_is_bf16_on_a_gpu_for_every_backbone_and_fp32_on_the_cpu(monkeypatch):
    """#39 item 1: five paired seeds of the quick demo's BatchNorm recipe trained and retrieved in bf16 and fp16
    as in fp32 (docs/training.md), so auto no longer keeps BatchNorm backbones in fp32."""
    from gtauav_build.learn.step import resolve_precision

    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: True)
    gpu, cpu = torch.device("cuda", 0), torch.device("cpu")
    assert resolve_precision("auto", gpu) == "bf16" and resolve_precision("auto", cpu) == "fp32"
    assert resolve_precision("fp16", cpu) == "fp16" and resolve_precision("fp32", gpu) == "fp32"
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: False)
    assert resolve_precision("auto", gpu) == "fp16"
